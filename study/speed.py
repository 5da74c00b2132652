"""`drivelab study speed`: the paper's study of task shift between slow and fast driving (Tables 3-5, Fig. 3).

The steps (`build_steps`; stages in brackets):

1. [teacher] with ``driver: model`` (the paper's way): the simulator's expert drives at each of
   ``teacher_model.speeds_m_s`` (``collect/teacher/speed-<v>``), each session is cleaned, and one
   single-frame model with no speed input is trained on all of them (random 80/20 split for early
   stopping): the first-generation teacher (``train/teacher``). With ``driver: expert`` there is no
   teacher stage and the simulator's expert drives the collection at its calibrated slow/fast plans.
2. [collect] the teacher drives teacher-only (no injected recoveries) at each regime's lap time
   (``collect/slow``, ``collect/fast``; each its own seed, like different days), enough laps that about
   `frames` remain after cleaning; ``clean/<speed>`` erases the `erase_before_s` before every wall hit.
3. [tune] the constant throttle giving each regime's lap time (`steps.tune_throttle`), for on-policy.
4. [train] per speed and architecture, `folds` cross-validation models (single-frame: contiguous time
   blocks; multi-frame: interleaved periods, as the paper did) and a sixth on all the data for the median of
   the folds' best epochs (``train/<speed>/<arch>/fold-<k>`` and ``/all``).
5. [onpolicy] every all-data model at both speeds at the tuned constant throttle
   (``onpolicy/<speed>-<arch>/at-<speed>``), `onpolicy_laps` laps, hits classified inside/outside.
6. [offpolicy] every fold model: MAE on its validation fold and on the whole other-speed dataset.
7. [ood] every multi-frame fold model: 5-NN distances and AUROC against the other speed
   (``ood/<speed>/fold-<k>``) and, for slow models, against their own validation fold with every other
   frame skipped (``ood/slow/skip/fold-<k>``: the synthetic-faster control).
8. [report-data] the teacher's per-turn steering shift between the two datasets.

`build_report` turns the step results into the paper's tables beside the paper's numbers, the detail
tables (per-turn margins beside every hit count, the steering shift beside the datasets), the path plots of
Figure 3 and a line per finding of the paper judged by a rule written beside it.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from study.config import HZ, SpeedRegime, SpeedStudyConfig
from study.graph import Step, StepOutput
from study.report import Finding, Report, Section
from study.speed_eval import learnt
from trainer.reports import Table

SPEEDS = ("slow", "fast")
ARCH_LABELS = {"linear": "single frame", "conv3d": "multi-frame"}
POINTS = ("dense", "batchnorm", "relu")
METRICS = ("euclidean", "cosine")
RECORD_MARGIN = 1.10  # record 10 % more than the frames to keep: the cleaning erases some (target vs kept)
AUROC_BAR = 0.7  # "above-random performance": the paper's lowest AUROC is 0.718
SKIP = 2  # the synthetic-faster control keeps every other frame

# ---- the paper's numbers (/work/shared/paper.tex) ---------------------------------------------------------

# Table 3 (tab:offpol), off-policy MAE: (model speed, architecture, validation data speed) -> MAE
PAPER_TABLE3: dict[tuple[str, str, str], float] = {
    ("slow", "linear", "slow"): 0.0232,
    ("slow", "linear", "fast"): 0.0473,
    ("fast", "linear", "fast"): 0.0237,
    ("fast", "linear", "slow"): 0.0266,
    ("slow", "conv3d", "slow"): 0.0888,
    ("slow", "conv3d", "fast"): 0.1298,
    ("fast", "conv3d", "fast"): 0.0612,
    ("fast", "conv3d", "slow"): 0.0614,
}
PAPER_TABLE3_AVERAGES: dict[tuple[str, str], float] = {
    ("linear", "known"): 0.0235,
    ("linear", "novel"): 0.0367,
    ("conv3d", "known"): 0.0754,
    ("conv3d", "novel"): 0.0947,
}
# Table 4 (tab:onpol), infractions per 10 laps: (model speed, architecture, deployment speed) -> count
PAPER_TABLE4: dict[tuple[str, str, str], int] = {
    ("slow", "linear", "slow"): 0,
    ("slow", "linear", "fast"): 10,
    ("fast", "linear", "fast"): 2,
    ("fast", "linear", "slow"): 16,
    ("slow", "conv3d", "slow"): 0,
    ("slow", "conv3d", "fast"): 20,
    ("fast", "conv3d", "fast"): 8,
    ("fast", "conv3d", "slow"): 19,
}
# Table 5 (tab:distances), mean 5-NN distance, multi-frame, over 5 folds and 3 points: (train speed, metric)
PAPER_TABLE5: dict[tuple[str, str], tuple[float, float]] = {
    ("slow", "euclidean"): (0.81, 1.82),
    ("slow", "cosine"): (0.004, 0.019),
    ("fast", "euclidean"): (0.81, 1.21),
    ("fast", "cosine"): (0.006, 0.013),
}
# Results, "Additional cause": mean AUROC, Euclidean after ReLU (the best combination), and the range of all
PAPER_AUROC_EUCLIDEAN_RELU = {"fast": 0.83, "slow": 0.91}
PAPER_AUROC_RANGE = (0.718, 0.932)
# Methods, Data preparation: the two datasets (20 Hz); Methods, OOD analysis: mean squared difference between
# the pixels of consecutive frames
PAPER_DATASETS = {
    "slow": {"lap_time_s": 24.25, "lap_time_sd_s": 1.9, "frames": 20304, "interframe_msd": 22.4},
    "fast": {"lap_time_s": 14.85, "lap_time_sd_s": 0.8, "frames": 19250, "interframe_msd": 38.2},
}


# ---- keys and parameters -----------------------------------------------------------------------------------


def derive_seed(base: int, name: str) -> int:
    """A seed of its own for each named part of the study, from the config's seed (stable across runs)."""
    return int.from_bytes(hashlib.sha256(f"{base}/{name}".encode()).digest()[:4], "big") % (2**31)


def regime(cfg: SpeedStudyConfig, speed: str) -> SpeedRegime:
    return {str(k): v for k, v in cfg.speeds.items()}[speed]


def other(speed: str) -> str:
    return "fast" if speed == "slow" else "slow"


def model_type(speed: str, arch: str) -> str:
    return f"{speed} {ARCH_LABELS[arch]}"


def _teacher_key(v: float) -> str:
    return f"speed-{v:g}"


def train_key(speed: str, arch: str, fold: int | None) -> str:
    return f"train/{speed}/{arch}/{'all' if fold is None else f'fold-{fold}'}"


def onpolicy_key(speed: str, arch: str, at: str) -> str:
    return f"onpolicy/{speed}-{arch}/at-{at}"


def _world(cfg: SpeedStudyConfig, name: str) -> dict[str, Any]:
    return {
        "track": cfg.track,
        "seed": derive_seed(cfg.seed, name),
        "variance": cfg.variance,
        "compute_ms": cfg.compute_ms,
    }


def _train_params(cfg: SpeedStudyConfig, name: str) -> dict[str, Any]:
    return {**cfg.train.model_dump(mode="json"), "threads": cfg.threads, "seed": derive_seed(cfg.seed, name)}


def dataset_params(cfg: SpeedStudyConfig, arch: str) -> dict[str, Any]:
    crop = {str(k): v for k, v in cfg.crop_top.items()}
    return {"frames": 1 if arch == "linear" else 3, "crop_top": crop[arch], "hz": HZ}


def split_params(cfg: SpeedStudyConfig, arch: str, fold: int | None) -> dict[str, Any]:
    """The paper's folds: contiguous time blocks for single-frame models, interleaved periods for
    multi-frame ones; ``all`` (every sample trains) for the on-policy model."""
    if fold is None:
        return {"kind": "all", "n_folds": cfg.folds, "fold": 0, "seed": cfg.seed}
    if arch == "linear":
        return {"kind": "blocks", "n_folds": cfg.folds, "fold": fold, "seed": cfg.seed}
    return {
        "kind": "interleaved",
        "n_folds": cfg.folds,
        "fold": fold,
        "n_periods": cfg.periods,
        "seed": cfg.seed,
    }


def record_frames(cfg: SpeedStudyConfig, speed: str) -> int:
    """Frames to record at a regime so that about its `frames` remain after cleaning."""
    return math.ceil(cfg.frames(regime(cfg, speed).frames) * RECORD_MARGIN)


def _collect_frames_param(cfg: SpeedStudyConfig, speed: str) -> int:
    """steps.collect's `frames` for a model driver: it drives ceil(frames / lap frames) counted laps plus the
    out lap, so ask for one lap less than `record_frames` to record about that many (whole laps)."""
    want = record_frames(cfg, speed)
    if cfg.driver == "expert":
        return want
    lap = regime(cfg, speed).lap_time_s * HZ
    return max(1, math.ceil(want - lap))


# ---- the graph ---------------------------------------------------------------------------------------------


def build_steps(cfg: SpeedStudyConfig) -> list[Step]:
    """The study's steps, the slowest independent work first (module docstring)."""
    out: list[Step] = []
    folds = list(range(cfg.folds))
    teacher_deps: dict[str, str] = {}
    if cfg.driver == "model":
        tm = cfg.teacher_model
        for i, v in enumerate(tm.speeds_m_s):
            key = f"collect/teacher/{_teacher_key(v)}"
            out.append(
                Step(
                    key,
                    "teacher",
                    "study.steps:collect",
                    {
                        "driver": "expert",
                        "speed": v,
                        "frames": cfg.frames(tm.frames_per_speed),
                        "name": f"teacher data {v:g} m/s",
                        **_world(cfg, key),
                    },
                    weight=0.2,
                )
            )
            out.append(
                Step(
                    f"clean/teacher/{_teacher_key(v)}",
                    "teacher",
                    "study.steps:clean",
                    {"erase_before_s": cfg.erase_before_s},
                    {"data": key},
                    weight=0.05,
                )
            )
            teacher_deps[f"data{i}"] = key
            teacher_deps[f"clean{i}"] = f"clean/teacher/{_teacher_key(v)}"
        out.append(
            Step(
                "train/teacher",
                "teacher",
                "study.steps:train",
                {
                    "architecture": "linear",
                    "dataset": dataset_params(cfg, "linear"),
                    "split": {"kind": "random", "val_fraction": 0.2, "seed": cfg.seed},
                    "train": _train_params(cfg, "train/teacher"),
                    "name": "teacher",
                },
                teacher_deps,
                weight=5.0,
            )
        )
    for speed in SPEEDS:
        reg = regime(cfg, speed)
        params: dict[str, Any] = {
            "driver": cfg.driver,
            "frames": _collect_frames_param(cfg, speed),
            "record_frames": record_frames(cfg, speed),
            "name": f"{speed} data",
            "speed_label": speed,
            **_world(cfg, f"collect/{speed}"),
        }
        if cfg.driver == "model":
            params["lap_time_s"] = reg.lap_time_s
        else:
            params["speed"] = speed  # the simulator's calibrated plan (drivelab.sim.teacher.REGIMES)
        deps = {"model": "train/teacher"} if cfg.driver == "model" else {}
        out.append(Step(f"collect/{speed}", "collect", "study.steps:collect", params, deps, weight=0.5))
        out.append(
            Step(
                f"clean/{speed}",
                "collect",
                "study.steps:clean",
                {"erase_before_s": cfg.erase_before_s},
                {"data": f"collect/{speed}"},
                weight=0.05,
            )
        )
    for speed in SPEEDS:
        out.append(
            Step(
                f"tune/{speed}",
                "tune",
                "study.steps:tune_throttle",
                {"lap_time_s": regime(cfg, speed).lap_time_s, "laps": 2, **_world(cfg, f"tune/{speed}")},
            )
        )
    data = {speed: {"data0": f"collect/{speed}", "clean0": f"clean/{speed}"} for speed in SPEEDS}
    # single-frame training is the slowest work: first
    archs = sorted(cfg.architectures, key=lambda a: a != "linear")
    for arch in archs:
        for speed in SPEEDS:
            for fold in folds:
                key = train_key(speed, arch, fold)
                out.append(
                    Step(
                        key,
                        "train",
                        "study.steps:train",
                        {
                            "architecture": arch,
                            "dataset": dataset_params(cfg, arch),
                            "split": split_params(cfg, arch, fold),
                            "train": _train_params(cfg, key),
                            "name": f"{speed}-{arch}-fold-{fold}",
                            "speed_label": speed,
                        },
                        data[speed],
                        weight=3.0 if arch == "linear" else 1.0,
                    )
                )
    for arch in archs:
        for speed in SPEEDS:
            key = train_key(speed, arch, None)
            out.append(
                Step(
                    key,
                    "train",
                    "study.speed_eval:train_all",
                    {
                        "architecture": arch,
                        "dataset": dataset_params(cfg, arch),
                        "split": split_params(cfg, arch, None),
                        "train": _train_params(cfg, key),
                        "name": f"{speed}-{arch}-all",
                        "speed_label": speed,
                    },
                    {**data[speed], **{f"fold{k}": train_key(speed, arch, k) for k in folds}},
                    weight=3.0 if arch == "linear" else 1.0,
                )
            )
    laps = cfg.laps(cfg.onpolicy_laps)
    for arch in archs:
        for speed in SPEEDS:
            for at in SPEEDS:
                out.append(
                    Step(
                        onpolicy_key(speed, arch, at),
                        "onpolicy",
                        "study.speed_eval:drive_at",
                        {
                            "spec": {
                                "laps": laps,
                                "compute_ms": cfg.compute_ms,
                                "track": cfg.track,
                                "seed": derive_seed(cfg.seed, f"onpolicy/at-{at}"),  # one world per speed
                                "variance": cfg.variance,
                                "name": f"{model_type(speed, arch)} at {at}",
                            },
                        },
                        {"model": train_key(speed, arch, None), "tune": f"tune/{at}"},
                    )
                )
    for arch in archs:
        for speed in SPEEDS:
            for fold in folds:
                eval_params = {
                    "dataset": dataset_params(cfg, arch),
                    "split": split_params(cfg, arch, fold),
                    "threads": cfg.threads,
                }
                deps = {
                    "model": train_key(speed, arch, fold),
                    "data": f"collect/{speed}",
                    "clean": f"clean/{speed}",
                    "novel_data": f"collect/{other(speed)}",
                    "novel_clean": f"clean/{other(speed)}",
                }
                out.append(
                    Step(
                        f"offpolicy/{speed}/{arch}/fold-{fold}",
                        "offpolicy",
                        "study.speed_eval:offpolicy",
                        eval_params,
                        deps,
                        weight=0.3,
                    )
                )
                if arch != "conv3d" or not cfg.ood:
                    continue
                out.append(
                    Step(
                        f"ood/{speed}/fold-{fold}",
                        "ood",
                        "study.speed_eval:ood",
                        {**eval_params, "novel": "other-speed"},
                        deps,
                    )
                )
                if speed == "slow" and cfg.skip_control:
                    out.append(
                        Step(
                            f"ood/slow/skip/fold-{fold}",
                            "ood",
                            "study.speed_eval:ood",
                            {**eval_params, "novel": "skip", "skip": SKIP},
                            {k: v for k, v in deps.items() if not k.startswith("novel")},
                        )
                    )
    out.append(
        Step(
            "report-data/turn-shift",
            "report-data",
            "study.speed_eval:turn_shift",
            {"track": cfg.track},
            {
                "slow_data": "collect/slow",
                "slow_clean": "clean/slow",
                "fast_data": "collect/fast",
                "fast_clean": "clean/fast",
            },
            weight=0.2,
        )
    )
    return out


# ---- tables from step results ------------------------------------------------------------------------------

Results = dict[str, dict[str, Any]]


def _mean(xs: Sequence[float]) -> float:
    return float(np.mean(xs)) if len(xs) else math.nan


def _sd(xs: Sequence[float]) -> float | None:
    return float(np.std(xs, ddof=1)) if len(xs) > 1 else None


def _fold_results(results: Results, prefix: str) -> list[dict[str, Any]]:
    """The results of `prefix`/fold-0, fold-1, ... in fold order."""
    out = []
    k = 0
    while f"{prefix}/fold-{k}" in results:
        out.append(results[f"{prefix}/fold-{k}"])
        k += 1
    return out


def offpolicy_table(archs: Sequence[str], results: Results) -> Table:
    """Table 3's layout from the offpolicy steps: per model, MAE at its known speed (mean of the fold models
    on their validation folds) and at the novel speed (mean of the fold models on the whole other-speed
    dataset), then per architecture the averages over the two models."""
    rows: list[dict[str, Any]] = []
    for arch in archs:
        known_means: list[float] = []
        novel_means: list[float] = []
        for speed in ("slow", "fast"):
            folds = _fold_results(results, f"offpolicy/{speed}/{arch}")
            if not folds:
                continue
            for val_speed, field in ((speed, "known_mae"), (other(speed), "novel_mae")):
                vals = [float(r[field]) for r in folds]
                rows.append(
                    {
                        "model type": model_type(speed, arch),
                        "validation data speed": val_speed,
                        "mean absolute error": _mean(vals),
                        "sd (folds)": _sd(vals),
                        "folds": len(vals),
                        "samples": int(
                            np.mean(
                                [r["val_samples" if field == "known_mae" else "novel_samples"] for r in folds]
                            )
                        ),
                        "architecture": arch,
                        "trained on": speed,
                        "known": field == "known_mae",
                    }
                )
                (known_means if field == "known_mae" else novel_means).append(_mean(vals))
        if known_means:
            for which, vals in (("known", known_means), ("novel", novel_means)):
                rows.append(
                    {
                        "model type": "on average:" if which == "known" else "",
                        "validation data speed": which,
                        "mean absolute error": _mean(vals),
                        "architecture": arch,
                        "average": which,
                    }
                )
    return Table(
        "Off-policy evaluation: mean absolute error (Table 3)",
        ["model type", "validation data speed", "mean absolute error", "sd (folds)", "folds", "samples"],
        rows,
    )


def training_table(archs: Sequence[str], folds: int, results: Results) -> Table:
    """Every model's training: epochs, validation MAE against always predicting the training mean, and
    whether it learnt (`speed_eval.learnt`: below half the mean's MAE; one near 1x stopped while still
    predicting the label mean)."""
    rows: list[dict[str, Any]] = []
    for arch in archs:
        for speed in ("slow", "fast"):
            for fold in [*range(folds), None]:
                r = results.get(train_key(speed, arch, fold))
                if r is None:
                    continue
                m = r.get("metrics", {})
                rows.append(
                    {
                        "model type": model_type(speed, arch),
                        "model": "all data" if fold is None else f"fold {fold}",
                        "epochs run": m.get("epochs_run"),
                        "best epoch": m.get("best_epoch"),
                        "val MAE": m.get("val_mae"),
                        "val MAE of the mean": m.get("val_mae_mean_baseline"),
                        "learnt": learnt(m),
                        "fold best epochs": r.get("fold_best_epochs"),
                        "architecture": arch,
                        "trained on": speed,
                        "fold": fold,
                    }
                )
    return Table(
        "Training of every model (learnt: validation MAE below half the training mean's; the all-data model "
        "trains for the median best epoch of the folds that learnt)",
        [
            "model type",
            "model",
            "epochs run",
            "best epoch",
            "val MAE",
            "val MAE of the mean",
            "learnt",
            "fold best epochs",
        ],
        rows,
    )


def paper_table3(archs: Sequence[str]) -> Table:
    rows: list[dict[str, Any]] = []
    for arch in archs:
        for speed in ("slow", "fast"):
            for val in (speed, other(speed)):
                rows.append(
                    {
                        "model type": model_type(speed, arch),
                        "validation data speed": val,
                        "mean absolute error": PAPER_TABLE3[(speed, arch, val)],
                    }
                )
        rows.append(
            {
                "model type": "on average:",
                "validation data speed": "known",
                "mean absolute error": PAPER_TABLE3_AVERAGES[(arch, "known")],
            }
        )
        rows.append(
            {
                "model type": "",
                "validation data speed": "novel",
                "mean absolute error": PAPER_TABLE3_AVERAGES[(arch, "novel")],
            }
        )
    return Table("The paper's Table 3", ["model type", "validation data speed", "mean absolute error"], rows)


def _min_margin(run: dict[str, Any]) -> float | None:
    turns = run.get("turns") or []
    return min((float(t["min_margin_cm"]) for t in turns), default=None)


def onpolicy_tables(archs: Sequence[str], results: Results) -> tuple[Table, Table]:
    """Table 4's layout (infractions per 10 laps of each all-data model at each speed) with the run's hits by
    side and smallest wall margin; and every run's per-turn margins (cm) beside its hit counts."""
    rows: list[dict[str, Any]] = []
    turn_rows: list[dict[str, Any]] = []
    for arch in archs:
        for speed in ("slow", "fast"):
            for at in (speed, other(speed)):
                r = results.get(onpolicy_key(speed, arch, at))
                if r is None:
                    continue
                run = r["run"]
                hits = r.get("hits", {})
                rows.append(
                    {
                        "model type": model_type(speed, arch),
                        "deployment speed": at,
                        "infractions per 10 laps": run.get("infractions_per_10_laps"),
                        "infractions": run.get("infractions"),
                        "laps": len(run.get("laps") or []),
                        "throttle": r.get("throttle"),
                        "mean lap s": _mean([lap["lap_time_s"] for lap in run.get("laps") or []]),
                        "hits inside": hits.get("inside"),
                        "hits outside": hits.get("outside"),
                        "min margin cm": _min_margin(run),
                        "architecture": arch,
                        "trained on": speed,
                        "known": at == speed,
                    }
                )
                for t in run.get("turns") or []:
                    turn_rows.append(
                        {
                            "model type": model_type(speed, arch),
                            "deployment speed": at,
                            "turn": t["turn"],
                            "direction": t["direction"],
                            "laps": t["laps"],
                            "hits": t["hits"],
                            "min margin cm": t["min_margin_cm"],
                            "mean margin cm": t["mean_margin_cm"],
                            "max inside cm": t["max_inside_cm"],
                            "max outside cm": t["max_outside_cm"],
                        }
                    )
    return (
        Table(
            "On-policy evaluation: infractions per 10 laps at a constant throttle (Table 4)",
            [
                "model type",
                "deployment speed",
                "infractions per 10 laps",
                "infractions",
                "laps",
                "throttle",
                "mean lap s",
                "hits inside",
                "hits outside",
                "min margin cm",
            ],
            rows,
        ),
        Table(
            "Per-turn excursion margins of every on-policy run (cm; margin = closest body corner to an edge)",
            [
                "model type",
                "deployment speed",
                "turn",
                "direction",
                "laps",
                "hits",
                "min margin cm",
                "mean margin cm",
                "max inside cm",
                "max outside cm",
            ],
            turn_rows,
        ),
    )


def paper_table4(archs: Sequence[str]) -> Table:
    rows = [
        {
            "model type": model_type(speed, arch),
            "deployment speed": at,
            "infractions per 10 laps": PAPER_TABLE4[(speed, arch, at)],
        }
        for arch in archs
        for speed in ("slow", "fast")
        for at in (speed, other(speed))
    ]
    return Table("The paper's Table 4", ["model type", "deployment speed", "infractions per 10 laps"], rows)


def ood_tables(
    results: Results, speeds: Sequence[str], prefix: Callable[[str], str]
) -> tuple[Table, Table, Table]:
    """(mean distances per training speed and metric over folds and points, as Table 5; AUROC per metric and
    point over folds; every fold's rows) from the ood steps under prefix(speed)/fold-k."""
    per_fold: list[dict[str, Any]] = []
    for speed in speeds:
        for k, r in enumerate(_fold_results(results, prefix(speed))):
            for row in r["results"]:
                per_fold.append({"training data": speed, "fold": k, **row})
    distances, aurocs = [], []
    for speed in speeds:
        for metric in METRICS:
            sel = [r for r in per_fold if r["training data"] == speed and r["metric"] == metric]
            if not sel:
                continue
            same, novel = _mean([r["same"] for r in sel]), _mean([r["novel"] for r in sel])
            distances.append(
                {
                    "training data": speed,
                    "metric": metric,
                    "same speed": same,
                    "novel speed": novel,
                    "novel / same": novel / same if same > 0 else None,
                    "folds": len({r["fold"] for r in sel}),
                }
            )
            for point in POINTS:
                a = [float(r["auroc"]) for r in sel if r["point"] == point]
                d = [r for r in sel if r["point"] == point]
                if not a:
                    continue
                aurocs.append(
                    {
                        "training data": speed,
                        "metric": metric,
                        "point": point,
                        "same speed": _mean([r["same"] for r in d]),
                        "novel speed": _mean([r["novel"] for r in d]),
                        "mean AUROC": _mean(a),
                        "min": float(min(a)),
                        "max": float(max(a)),
                        "folds": len(a),
                    }
                )
    return (
        Table(
            "Mean 5-NN distance to the reference activations, multi-frame (Table 5)",
            ["training data", "metric", "same speed", "novel speed", "novel / same", "folds"],
            distances,
        ),
        Table(
            "AUROC of 'distance separates novel from same-speed samples', per metric and extraction point",
            [
                "training data",
                "metric",
                "point",
                "same speed",
                "novel speed",
                "mean AUROC",
                "min",
                "max",
                "folds",
            ],
            aurocs,
        ),
        Table(
            "OOD per fold",
            ["training data", "fold", "metric", "point", "same", "novel", "auroc"],
            per_fold,
        ),
    )


def paper_table5() -> Table:
    rows = [
        {
            "training data": s,
            "metric": m,
            "same speed": v[0],
            "novel speed": v[1],
            "novel / same": v[1] / v[0],
        }
        for (s, m), v in PAPER_TABLE5.items()
    ]
    return Table(
        "The paper's Table 5", ["training data", "metric", "same speed", "novel speed", "novel / same"], rows
    )


def _card_stats(out: StepOutput | None) -> dict[str, Any]:
    if out is None:
        return {}
    try:
        card = json.loads((out.path / "model" / "card.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    stats = card.get("data", {}).get("stats", {})
    return stats if isinstance(stats, dict) else {}


def datasets_table(cfg: SpeedStudyConfig, results: Results, interframe: dict[str, float | None]) -> Table:
    """Each collection: who drove, laps and lap times, frames recorded / erased / kept against the target."""
    rows: list[dict[str, Any]] = []
    names: list[tuple[str, str, int | None]] = []
    if cfg.driver == "model":
        names += [
            (f"teacher {v:g} m/s", _teacher_key(v), cfg.frames(cfg.teacher_model.frames_per_speed))
            for v in cfg.teacher_model.speeds_m_s
        ]
    names += [(s, s, cfg.frames(regime(cfg, s).frames)) for s in SPEEDS]
    for label, key, target in names:
        c = (
            results.get(f"collect/teacher/{key}")
            if key.startswith("speed-")
            else results.get(f"collect/{key}")
        )
        cl = results.get(f"clean/teacher/{key}") if key.startswith("speed-") else results.get(f"clean/{key}")
        if c is None or cl is None:
            continue
        rows.append(
            {
                "data": label,
                "driver": "teacher model"
                if label in SPEEDS and cfg.driver == "model"
                else "simulator expert",
                "laps": c.get("laps"),
                "lap time s": c.get("lap_time_mean_s"),
                "lap time sd s": c.get("lap_time_sd_s"),
                "target lap s": regime(cfg, label).lap_time_s if label in SPEEDS else None,
                "frames": cl["frames"],
                "erased": cl["erased"],
                "kept": cl["kept"],
                "target kept": target,
                "kept / target": cl["kept"] / target if target else None,
                "wall hits": cl["infractions"],
                "inter-frame msd": interframe.get(label),
            }
        )
    return Table(
        "The collected datasets (20 Hz; frames before each wall hit erased)",
        [
            "data",
            "driver",
            "laps",
            "lap time s",
            "lap time sd s",
            "target lap s",
            "frames",
            "erased",
            "kept",
            "target kept",
            "kept / target",
            "wall hits",
            "inter-frame msd",
        ],
        rows,
    )


def paper_datasets() -> Table:
    rows = [
        {
            "data": s,
            "lap time s": d["lap_time_s"],
            "lap time sd s": d["lap_time_sd_s"],
            "kept": d["frames"],
            "inter-frame msd": d["interframe_msd"],
        }
        for s, d in PAPER_DATASETS.items()
    ]
    return Table(
        "The paper's datasets", ["data", "lap time s", "lap time sd s", "kept", "inter-frame msd"], rows
    )


def turn_shift_table(result: dict[str, Any] | None) -> Table:
    rows = []
    for t in (result or {}).get("turns", []):
        rows.append(
            {
                "turn": t["turn"],
                "direction": t["direction"],
                "peak slow": t["peak_slow"],
                "peak fast": t["peak_fast"],
                "peak slow deg": t["peak_slow_deg"],
                "peak fast deg": t["peak_fast_deg"],
                "fast turns in earlier cm": t["earlier_cm"],
            }
        )
    return Table(
        "The teacher's steering per turn in the two datasets (mean profile over the kept frames; peak "
        "|steering| towards the turn, and how far before the slow driver the fast one reaches half the slow "
        "peak)",
        [
            "turn",
            "direction",
            "peak slow",
            "peak fast",
            "peak slow deg",
            "peak fast deg",
            "fast turns in earlier cm",
        ],
        rows,
    )


def failures_table(archs: Sequence[str], results: Results) -> Table:
    """The novel-speed runs' failures: hits by side, and the excursions of the turn with most hits."""
    rows = []
    for arch in archs:
        for speed in ("slow", "fast"):
            r = results.get(onpolicy_key(speed, arch, other(speed)))
            if r is None:
                continue
            turns = r["run"].get("turns") or []
            worst = max(turns, key=lambda t: (t["hits"], -t["min_margin_cm"]), default=None)
            hits = r.get("hits", {})
            rows.append(
                {
                    "model type": model_type(speed, arch),
                    "deployment speed": other(speed),
                    "expected side": "outside" if speed == "slow" else "inside",
                    "hits": hits.get("all"),
                    "hits inside": hits.get("inside"),
                    "hits outside": hits.get("outside"),
                    "worst turn": worst["turn"] if worst else None,
                    "its hits": worst["hits"] if worst else None,
                    "its max inside cm": worst["max_inside_cm"] if worst else None,
                    "its max outside cm": worst["max_outside_cm"] if worst else None,
                    "architecture": arch,
                    "trained on": speed,
                }
            )
    return Table(
        "Failures at the novel speed: side of each wall hit (inside = towards the side the turn bends to)",
        [
            "model type",
            "deployment speed",
            "expected side",
            "hits",
            "hits inside",
            "hits outside",
            "worst turn",
            "its hits",
            "its max inside cm",
            "its max outside cm",
        ],
        rows,
    )


# ---- findings: one rule each -------------------------------------------------------------------------------


def _fmt(v: float | None, digits: int = 4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _model_rows(t: Table) -> list[dict[str, Any]]:
    return [r for r in t.rows if "trained on" in r]


def finding_known_vs_novel_average(t3: Table, archs: Sequence[str]) -> Finding:
    """Rule: per architecture, the mean known-speed MAE < the mean novel-speed MAE."""
    parts, verdicts = [], []
    for arch in archs:
        avg = {
            r["average"]: r["mean absolute error"]
            for r in t3.rows
            if r.get("architecture") == arch and "average" in r
        }
        if "known" not in avg or "novel" not in avg:
            continue
        ok = avg["known"] < avg["novel"]
        verdicts.append(ok)
        p = PAPER_TABLE3_AVERAGES
        parts.append(
            f"{ARCH_LABELS[arch]} known {_fmt(avg['known'])} vs novel {_fmt(avg['novel'])} "
            f"({avg['novel'] / avg['known']:.2f}x; paper {p[(arch, 'known')]} vs {p[(arch, 'novel')]})"
        )
    return Finding(
        "known-speed MAE < novel-speed MAE on average, for both architectures (Table 3)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no off-policy results",
    )


def finding_every_model_known_better(t3: Table) -> Finding:
    """Rule: every model's known-speed MAE < its novel-speed MAE."""
    rows = _model_rows(t3)
    parts, verdicts = [], []
    for r in (r for r in rows if r["known"]):
        n = next(x for x in rows if x["model type"] == r["model type"] and not x["known"])
        ok = r["mean absolute error"] < n["mean absolute error"]
        verdicts.append(ok)
        parts.append(
            f"{r['model type']} {_fmt(r['mean absolute error'])} vs {_fmt(n['mean absolute error'])}"
        )
    return Finding(
        "every model predicts its own speed's labels better than the other speed's (Table 3; the paper: "
        "all four, the fast multi-frame model by 0.0612 vs 0.0614)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no off-policy results",
    )


def finding_fast_to_slow_degrades_less(t3: Table, archs: Sequence[str]) -> Finding:
    """Rule: per architecture, (novel - known) MAE of the fast model < that of the slow model."""
    rows = _model_rows(t3)
    parts, verdicts = [], []
    for arch in archs:
        gap = {}
        for speed in ("slow", "fast"):
            sel = {
                r["known"]: r["mean absolute error"]
                for r in rows
                if r["architecture"] == arch and r["trained on"] == speed
            }
            if True in sel and False in sel:
                gap[speed] = sel[False] - sel[True]
        if len(gap) < 2:
            continue
        ok = gap["fast"] < gap["slow"]
        verdicts.append(ok)
        pg = {s: PAPER_TABLE3[(s, arch, other(s))] - PAPER_TABLE3[(s, arch, s)] for s in ("slow", "fast")}
        parts.append(
            f"{ARCH_LABELS[arch]}: fast->slow {gap['fast']:+.4f} vs slow->fast {gap['slow']:+.4f} "
            f"(paper {pg['fast']:+.4f} vs {pg['slow']:+.4f})"
        )
    return Finding(
        "models trained fast lose less on slow data than models trained slow lose on fast data (Table 3)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no off-policy results",
    )


def finding_more_infractions_at_novel(t4: Table) -> Finding:
    """Rule: every model's infractions per 10 laps at its novel speed > at its known speed."""
    rows = _model_rows(t4)
    parts, verdicts = [], []
    for r in (r for r in rows if r["known"]):
        n = next((x for x in rows if x["model type"] == r["model type"] and not x["known"]), None)
        if n is None or r["infractions per 10 laps"] is None or n["infractions per 10 laps"] is None:
            continue
        ok = n["infractions per 10 laps"] > r["infractions per 10 laps"]
        verdicts.append(ok)
        arch, speed = r["architecture"], r["trained on"]
        pk, pn = PAPER_TABLE4[(speed, arch, speed)], PAPER_TABLE4[(speed, arch, other(speed))]
        parts.append(
            f"{r['model type']} {r['infractions per 10 laps']:.1f} known vs "
            f"{n['infractions per 10 laps']:.1f} novel (paper {pk} vs {pn})"
        )
    return Finding(
        "every model makes more infractions at its novel speed (Table 4, per 10 laps)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no on-policy results",
    )


def finding_novel_farther(t5: Table, claim: str) -> Finding:
    """Rule: in every row, the novel-speed mean distance > the same-speed one."""
    parts, verdicts = [], []
    for r in t5.rows:
        ok = r["novel speed"] > r["same speed"]
        verdicts.append(ok)
        ratio = r["novel speed"] / r["same speed"] if r["same speed"] > 0 else math.inf
        parts.append(
            f"{r['training data']}/{r['metric']}{'/' + r['point'] if 'point' in r else ''} "
            f"{r['same speed']:.4g} vs {r['novel speed']:.4g} ({ratio:.2f}x)"
        )
    return Finding(claim, all(verdicts) if verdicts else None, "; ".join(parts) or "no OOD results")


def finding_slow_models_more_ood(t5: Table) -> Finding:
    """Rule: per metric, novel/same distance ratio of slow-trained models > of fast-trained ones."""
    ratio = {(r["training data"], r["metric"]): r["novel / same"] for r in t5.rows}
    parts, verdicts = [], []
    for metric in METRICS:
        a, b = ratio.get(("slow", metric)), ratio.get(("fast", metric))
        if a is None or b is None:
            continue
        verdicts.append(a > b)
        pa = PAPER_TABLE5[("slow", metric)][1] / PAPER_TABLE5[("slow", metric)][0]
        pb = PAPER_TABLE5[("fast", metric)][1] / PAPER_TABLE5[("fast", metric)][0]
        parts.append(f"{metric}: slow {a:.2f}x vs fast {b:.2f}x (paper {pa:.2f}x vs {pb:.2f}x)")
    return Finding(
        "fast data is more out-of-distribution for slow-trained models than slow data for fast-trained ones "
        "(Table 5: novel/same distance ratio)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no OOD results",
    )


def finding_auroc_bar(auroc: Table, claim: str) -> Finding:
    """Rule: every (training speed, metric, point)'s mean AUROC over folds > AUROC_BAR."""
    vals = [r["mean AUROC"] for r in auroc.rows]
    if not vals:
        return Finding(claim, None, "no OOD results")
    low = min(auroc.rows, key=lambda r: r["mean AUROC"])
    below = [r for r in auroc.rows if r["mean AUROC"] <= AUROC_BAR]
    detail = (
        f"mean AUROC {min(vals):.3f}-{max(vals):.3f} over {len(vals)} combinations (lowest: "
        f"{low['training data']}/{low['metric']}/{low['point']}; paper "
        f"{PAPER_AUROC_RANGE[0]}-{PAPER_AUROC_RANGE[1]})"
    )
    if below:
        detail += f"; {len(below)} at or below {AUROC_BAR}"
    return Finding(claim, not below, detail)


def finding_euclidean_relu_best(auroc: Table) -> Finding:
    """Rule: per training speed, Euclidean after ReLU has the highest mean AUROC of all combinations."""
    parts, verdicts = [], []
    for speed in ("slow", "fast"):
        sel = [r for r in auroc.rows if r["training data"] == speed]
        if not sel:
            continue
        best = max(sel, key=lambda r: r["mean AUROC"])
        er = next((r for r in sel if r["metric"] == "euclidean" and r["point"] == "relu"), None)
        if er is None:
            continue
        verdicts.append(er["mean AUROC"] >= best["mean AUROC"])
        parts.append(
            f"{speed}: euclidean/relu {er['mean AUROC']:.3f} (paper {PAPER_AUROC_EUCLIDEAN_RELU[speed]}), "
            f"best {best['metric']}/{best['point']} {best['mean AUROC']:.3f}"
        )
    return Finding(
        "Euclidean distance after ReLU separates novel from same-speed samples best",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no OOD results",
    )


def finding_failure_sides(failures: Table) -> Finding:
    """Rule: each novel-speed run with hits has more hits to its expected side (slow models at fast: outside;
    fast models at slow: inside) than to the other; runs without hits cannot say."""
    parts, verdicts = [], []
    for r in failures.rows:
        if not r["hits"]:
            parts.append(f"{r['model type']} at {r['deployment speed']}: no hit")
            continue
        exp, opp = r["expected side"], "inside" if r["expected side"] == "outside" else "outside"
        ok = r[f"hits {exp}"] > r[f"hits {opp}"]
        verdicts.append(ok)
        parts.append(
            f"{r['model type']} at {r['deployment speed']}: {r['hits inside']} inside / "
            f"{r['hits outside']} outside (expected {exp})"
        )
    return Finding(
        "slow models at fast speed fail to the outside of turns, fast models at slow speed to the inside "
        "(Figure 3)",
        all(verdicts) if verdicts else None,
        "; ".join(parts) or "no on-policy results",
    )


def finding_steeper_when_fast(shift: Table) -> Finding:
    """Rule: in every turn, the fast data's peak steering > the slow data's."""
    if not shift.rows:
        return Finding("the same teacher steers more sharply at fast speed, in every turn", None, "no data")
    more = [r for r in shift.rows if r["peak fast"] > r["peak slow"]]
    detail = ", ".join(f"turn {r['turn']} {r['peak slow']:.3f}->{r['peak fast']:.3f}" for r in shift.rows)
    return Finding(
        "the same teacher steers more sharply at fast speed, in every turn (the paper's appendix figure)",
        len(more) == len(shift.rows),
        f"{len(more)} of {len(shift.rows)} turns: {detail}",
    )


def finding_earlier_when_fast(shift: Table) -> Finding:
    """Rule: in every turn, the fast data's turn-in is earlier (earlier_cm > 0)."""
    if not shift.rows:
        return Finding("the fast teacher turns in earlier, in every turn", None, "no data")
    earlier = [r for r in shift.rows if r["fast turns in earlier cm"] > 0]
    detail = ", ".join(f"turn {r['turn']} {r['fast turns in earlier cm']:+.1f} cm" for r in shift.rows)
    return Finding(
        "the fast teacher turns in earlier, in every turn (what a slow model deployed fast fails to do)",
        len(earlier) == len(shift.rows),
        f"{len(earlier)} of {len(shift.rows)} turns: {detail}",
    )


def finding_interframe(datasets: Table) -> Finding:
    """Rule: the fast data's inter-frame mean squared pixel difference > the slow data's."""
    v = {r["data"]: r["inter-frame msd"] for r in datasets.rows if r["data"] in SPEEDS}
    if v.get("slow") is None or v.get("fast") is None:
        return Finding("consecutive frames differ more at fast speed", None, "no inter-frame statistics")
    p = PAPER_DATASETS
    return Finding(
        "consecutive frames differ more at fast speed (Methods: mean squared pixel difference)",
        v["fast"] > v["slow"],
        f"slow {v['slow']:.1f} vs fast {v['fast']:.1f} ({v['fast'] / v['slow']:.2f}x; paper "
        f"{p['slow']['interframe_msd']} vs {p['fast']['interframe_msd']}, "
        f"{p['fast']['interframe_msd'] / p['slow']['interframe_msd']:.2f}x)",
    )


# ---- plots -------------------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _edges(track: Any) -> tuple[np.ndarray, np.ndarray]:
    """The track's two edges (left, right) as (N+1, 2) closed polylines."""
    half = track.width / 2
    nx, ny = -np.sin(track.heading), np.cos(track.heading)
    left = np.stack([track.x + half * nx, track.y + half * ny], axis=1)
    right = np.stack([track.x - half * nx, track.y - half * ny], axis=1)
    return np.vstack([left, left[:1]]), np.vstack([right, right[:1]])


def plot_failures(
    path: Path, track_name: str, panels: list[tuple[str, str, Path, list[dict[str, Any]], int | None]]
) -> Path:
    """Figure 3: per panel (title, colour, the run's path.npz, its hits, the turn to zoom to) the track's
    walls, the driven path of every lap and each wall hit (x), zoomed to the turn with most hits."""
    from drivelab.sim.margins import turn_windows
    from drivelab.sim.tracks import get_track

    plt = _pyplot()
    track = get_track(track_name)
    left, right = _edges(track)
    windows = {w.number: w for w in turn_windows(track)}
    fig, axes = plt.subplots(
        1, max(1, len(panels)), figsize=(5.2 * max(1, len(panels)), 5.0), dpi=100, squeeze=False
    )
    for ax, (title, colour, path_file, hits, turn) in zip(axes[0], panels, strict=False):
        ax.plot(left[:, 0], left[:, 1], color="0.2", lw=1.5)
        ax.plot(right[:, 0], right[:, 1], color="0.2", lw=1.5)
        ax.plot(track.x, track.y, color="0.7", lw=0.6, ls="--")
        if path_file.is_file():
            p = np.load(path_file)
            x, y = p["x"].astype(float), p["y"].astype(float)
            jump = np.flatnonzero(np.hypot(np.diff(x), np.diff(y)) > 0.1) + 1  # a reset after a hit
            x, y = np.insert(x, jump, np.nan), np.insert(y, jump, np.nan)
            ax.plot(x, y, color=colour, lw=0.7, alpha=0.8)
        for h in hits:
            ax.plot(h["x"], h["y"], marker="x", color="k", ms=8, mew=2)
        if turn is not None and turn in windows:
            w = windows[turn]
            s = np.linspace(w.turn.start_s - 0.8, w.turn.end_s + 0.8, 50)
            pts = np.array([track.pose_at(float(v))[:2] for v in s])
            pad = track.width
            ax.set_xlim(pts[:, 0].min() - pad, pts[:, 0].max() + pad)
            ax.set_ylim(pts[:, 1].min() - pad, pts[:, 1].max() + pad)
            title += f"\nturn {turn} ({w.turn.direction})"
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_profiles(path: Path, profiles: Path, track_name: str) -> Path:
    """The teacher's mean steering along the centreline in both datasets, turns shaded."""
    from drivelab.sim.tracks import get_track

    plt = _pyplot()
    prof = np.load(profiles)
    fig, ax = plt.subplots(figsize=(9, 3.2), dpi=100)
    for t in get_track(track_name).turns():
        ax.axvspan(t.start_s, t.end_s, color="0.9")
    ax.plot(prof["slow"][:, 0], prof["slow"][:, 1], color="tab:blue", lw=1, label="slow data")
    ax.plot(prof["fast"][:, 0], prof["fast"][:, 1], color="tab:red", lw=1, label="fast data")
    ax.set_xlabel("progress along the centreline (m)")
    ax.set_ylabel("mean steering (wheel deg)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ---- the report --------------------------------------------------------------------------------------------


def _stage_compute(cfg: SpeedStudyConfig, outputs: dict[str, StepOutput]) -> dict[str, float]:
    """Compute seconds per stage summed over every step's recorded wall_s (cached steps included: what the
    whole study cost to compute, wherever it ran)."""
    stage_of = {s.key: s.stage for s in build_steps(cfg)}
    out: dict[str, float] = {}
    for key, o in outputs.items():
        if key in stage_of and isinstance(o.result.get("wall_s"), int | float):
            out[stage_of[key]] = out.get(stage_of[key], 0.0) + float(o.result["wall_s"])
    return {k: round(v, 1) for k, v in out.items()}


def build_report(cfg: SpeedStudyConfig, outputs: dict[str, StepOutput], plots_dir: Path) -> Report:
    """The speed study's report from its steps' outputs (module docstring)."""
    from trainer.reports import plot_distance_histograms

    results: Results = {k: o.result for k, o in outputs.items()}
    archs = sorted(cfg.architectures, key=lambda a: a != "linear")
    plots_dir.mkdir(parents=True, exist_ok=True)

    interframe: dict[str, float | None] = {}
    for speed in SPEEDS:
        # from the all-data model's card: every pair of consecutive kept frames, as cropped for that model
        # (the single-frame one's crop first: the whole frame by default)
        cards = [_card_stats(outputs.get(train_key(speed, a, None))) for a in archs]
        interframe[speed] = next(
            (c["interframe_mean_sq_diff"] for c in cards if c.get("interframe_mean_sq_diff") is not None),
            None,
        )
    t_data = datasets_table(cfg, results, interframe)
    shift = results.get("report-data/turn-shift")
    t_shift = turn_shift_table(shift)
    shift_plots = []
    if (
        "report-data/turn-shift" in outputs
        and (outputs["report-data/turn-shift"].path / "profiles.npz").is_file()
    ):
        plot_profiles(
            plots_dir / "steering_profiles.png",
            outputs["report-data/turn-shift"].path / "profiles.npz",
            cfg.track,
        )
        shift_plots.append("steering_profiles.png")
    tune_rows = [
        {
            "speed": s,
            "target lap s": r["target_s"],
            "throttle": r["throttle"],
            "teacher lap s at it": r["lap_time_s"],
            "tries": len(r["tries"]),
        }
        for s in SPEEDS
        if (r := results.get(f"tune/{s}")) is not None
    ]
    t_tune = Table(
        "The constant throttle of each deployment speed (the expert steering, tuned to the lap time)",
        ["speed", "target lap s", "throttle", "teacher lap s at it", "tries"],
        tune_rows,
    )
    extra_data: list[tuple[str, Table]] = [("datasets-turn-shift", t_shift), ("datasets-throttle", t_tune)]
    teacher = results.get("train/teacher")
    if teacher is not None:
        m = teacher["metrics"]
        extra_data.append(
            (
                "datasets-teacher-model",
                Table(
                    "The first-generation teacher model (single frame, no speed input)",
                    ["speeds m/s", "val MAE", "val MAE of the mean", "best epoch", "epochs run"],
                    [
                        {
                            "speeds m/s": " ".join(f"{v:g}" for v in cfg.teacher_model.speeds_m_s),
                            "val MAE": m.get("val_mae"),
                            "val MAE of the mean": m.get("val_mae_mean_baseline"),
                            "best epoch": m.get("best_epoch"),
                            "epochs run": m.get("epochs_run"),
                        }
                    ],
                ),
            )
        )

    t3 = offpolicy_table(archs, results)
    t_train = training_table(archs, cfg.folds, results)
    stuck = [r for r in t_train.rows if r["fold"] is not None and r["learnt"] is False]
    t4, t4_turns = onpolicy_tables(archs, results)
    t_fail = failures_table(archs, results)

    fail_plots = []
    for arch in archs:
        panels = []
        for speed, colour in (("slow", "tab:blue"), ("fast", "tab:red")):
            key = onpolicy_key(speed, arch, other(speed))
            if key not in outputs:
                continue
            folder = outputs[key].path
            try:
                hits = json.loads((folder / "hits.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                hits = []
            turns = outputs[key].result["run"].get("turns") or []
            worst = max(turns, key=lambda t: (t["hits"], -t["min_margin_cm"]), default=None)
            panels.append(
                (
                    f"{model_type(speed, arch)} model at {other(speed)} speed",
                    colour,
                    folder / "path.npz",
                    hits,
                    worst["turn"] if worst else None,
                )
            )
        if panels:
            name = f"figure3_failures_{arch}.png"
            plot_failures(plots_dir / name, cfg.track, panels)
            fail_plots.append(name)

    driver = (
        "the first-generation teacher model (trained on the expert at "
        + ", ".join(f"{v:g}" for v in cfg.teacher_model.speeds_m_s)
        + " m/s, no speed input)"
        if cfg.driver == "model"
        else "the simulator expert at its calibrated slow/fast plans"
    )
    sections = [
        Section(
            "datasets",
            "The datasets",
            t_data,
            paper_datasets(),
            text=(
                f"Driver: {driver}. Recorded about {RECORD_MARGIN:.0%} of the target in whole laps so that "
                "about the target remains after cleaning; 'kept / target' says how close it came. Lap times "
                "are the flying laps "
                "(lap 1 is a standing start). 'inter-frame msd' is the mean squared difference between the "
                "pixels of consecutive kept frames (the paper: 22.4 slow, 38.2 fast). Beside them: the "
                "teacher's steering per turn in each dataset, the tuned constant throttles, and the teacher."
            ),
            plots=shift_plots,
            extra=extra_data,
        ),
        Section(
            "table3-offpolicy-mae",
            "Table 3: off-policy MAE",
            t3,
            paper_table3(archs),
            text=(
                "Known speed: each fold model on its own validation fold (single frame: contiguous "
                "time blocks; multi-frame: interleaved periods, as the paper did); novel speed: each fold "
                "model on the whole other-speed dataset after cleaning; the mean of the "
                f"{cfg.folds} fold models (fp32), with the sd across them. Below: every model's training; "
                "a fold model whose validation MAE is not below half that of always predicting the training "
                "mean did not learn to steer (it stopped while still predicting the label mean); its MAE is "
                "averaged in all the same (it is what that training gave)."
            ),
            extra=[("table3-training", t_train)],
        ),
        Section(
            "table4-onpolicy",
            "Table 4: on-policy infractions per 10 laps",
            t4,
            paper_table4(archs),
            text=(
                f"The all-data model of each type ({cfg.laps(cfg.onpolicy_laps)} laps at each speed, "
                "constant throttle tuned to the speed's lap time, the out lap not counted; a car that hits a "
                "wall is put back on the centreline and goes on). Hit counts are a threshold effect: beside "
                "them each run's smallest wall margin and hits by side, and per turn the margins and "
                "excursions (cm)."
            ),
            extra=[("table4-onpolicy-turns", t4_turns)],
        ),
        Section(
            "figure3-failures",
            "Figure 3: failures at the novel speed",
            t_fail,
            None,
            text=(
                "The paper: models trained slow and deployed fast turn too late and end up at the outside "
                "wall (blue); models trained fast and deployed slow turn too early and hit the inside (red). "
                "Here each wall hit's side comes from its lateral offset against the turn the hit fell in "
                "(inside = towards the side the turn bends to); the plots zoom to each run's turn with most "
                "hits (x = a hit) and draw every lap's path."
            ),
            plots=fail_plots,
        ),
    ]
    findings = [
        finding_known_vs_novel_average(t3, archs),
        finding_every_model_known_better(t3),
        finding_fast_to_slow_degrades_less(t3, archs),
        finding_more_infractions_at_novel(t4),
        finding_failure_sides(t_fail),
    ]
    if "conv3d" in archs and cfg.ood:
        t5, t_auroc, t_fold = ood_tables(results, SPEEDS, lambda s: f"ood/{s}")
        hist: list[tuple[str, np.ndarray, np.ndarray]] = []
        for speed in SPEEDS:
            key = f"ood/{speed}/fold-0"
            if key in outputs and (outputs[key].path / "distances.npz").is_file():
                d = np.load(outputs[key].path / "distances.npz")
                for metric in METRICS:
                    for point in POINTS:
                        r = next(
                            x
                            for x in outputs[key].result["results"]
                            if x["metric"] == metric and x["point"] == point
                        )
                        hist.append(
                            (
                                f"{speed}-trained fold 0 {metric} {point} (AUROC {r['auroc']:.2f})",
                                d[f"{metric}.{point}.same"],
                                d[f"{metric}.{point}.novel"],
                            )
                        )
        ood_plots = []
        if hist:
            plot_distance_histograms(plots_dir / "ood_distances.png", hist)
            ood_plots.append("ood_distances.png")
        sections.append(
            Section(
                "table5-ood-distances",
                "Table 5: multi-frame novel-speed inputs are out-of-distribution",
                t5,
                paper_table5(),
                text=(
                    "For every multi-frame fold model: activations of its training samples at the three "
                    "points after the 256-wide layer (dense, batchnorm, relu) are the reference; each "
                    "validation sample (same speed) and each sample of the whole other-speed dataset (novel) "
                    "gets its mean distance to the 5 nearest reference activations (Euclidean, cosine). "
                    "Table 5 averages over folds and points; the AUROC table gives each point (the paper: "
                    "Euclidean after ReLU best, 0.83 for fast-trained and 0.91 for slow-trained models; all "
                    "between 0.718 and 0.932)."
                ),
                plots=ood_plots,
                extra=[("table5-ood-auroc", t_auroc), ("table5-ood-per-fold", t_fold)],
            )
        )
        findings += [
            finding_novel_farther(
                t5,
                "novel-speed activations are farther from the reference than same-speed ones (every row "
                "of Table 5)",
            ),
            finding_slow_models_more_ood(t5),
            finding_auroc_bar(
                t_auroc,
                f"novel-speed AUROC > {AUROC_BAR} for every training speed, metric and point (paper: "
                f"{PAPER_AUROC_RANGE[0]}-{PAPER_AUROC_RANGE[1]})",
            ),
            finding_euclidean_relu_best(t_auroc),
        ]
        if cfg.skip_control:
            s5, s_auroc, s_fold = ood_tables(results, ["slow"], lambda s: "ood/slow/skip")
            sections.append(
                Section(
                    "skip-control",
                    "The synthetic-faster control: slow data with every other frame skipped",
                    s_auroc,
                    None,
                    text=(
                        "Each slow-trained multi-frame fold model against its own validation fold cut with "
                        "every other frame skipped: identical images and labels, twice the inter-frame "
                        "difference. The paper gives no numbers, only that the results remain qualitatively "
                        "the same: larger inter-frame differences are enough for different activations in "
                        "the final embedding layer."
                    ),
                    extra=[("skip-control-distances", s5), ("skip-control-per-fold", s_fold)],
                )
            )
            findings += [
                finding_novel_farther(
                    s_auroc,
                    "skip-every-other-frame activations are farther from the reference than same-speed "
                    "ones, at every metric and point",
                ),
                finding_auroc_bar(
                    s_auroc,
                    f"the skip-every-other-frame control is detectable too: AUROC > {AUROC_BAR} at every "
                    "metric and point",
                ),
            ]
    findings += [
        finding_steeper_when_fast(t_shift),
        finding_earlier_when_fast(t_shift),
        finding_interframe(t_data),
    ]

    stage_s = _stage_compute(cfg, outputs)
    size_lines = []
    for r in t_data.rows:
        if r["data"] in SPEEDS:
            p = PAPER_DATASETS[r["data"]]
            size_lines.append(
                f"{r['data']}: {r['kept']} of {r['frames']} frames kept (target {r['target kept']}; paper "
                f"{p['frames']}), laps {_fmt(r['lap time s'], 2)} ± {_fmt(r['lap time sd s'], 2)} s (paper "
                f"{p['lap_time_s']} ± {p['lap_time_sd_s']})"
            )
    held = sum(1 for f in findings if f.holds)
    if stuck:
        size_lines.append(
            f"{len(stuck)} of {sum(1 for r in t_train.rows if r['fold'] is not None)} fold models did not "
            "learn: validation MAE not below half of always predicting the mean (table3-training): "
            + ", ".join(f"{r['model type']} {r['model']}" for r in stuck)
        )
    summary = (
        f"Speed study on {cfg.track}, scale {cfg.scale:g}, driver {cfg.driver}, {cfg.folds} folds, "
        f"architectures {', '.join(ARCH_LABELS[a] for a in archs)}. "
        + "; ".join(size_lines)
        + f". Findings: {held} of {len(findings)} hold here. Compute seconds per stage (all steps, cached "
        "included): "
        + ", ".join(f"{k} {v:.0f}" for k, v in stage_s.items())
        + " (the executor and this run's own compute: report.json, data.executor and data.stage_compute_s)."
    )
    return Report(
        "speed",
        "The speed study: task shift between slow and fast driving",
        sections,
        findings,
        summary=summary,
        data={"stage_compute_all_steps_s": stage_s},
    )
