"""The speed study's own steps (study.speed builds the graph): the all-data model, on-policy runs at a tuned
throttle, off-policy MAE, the OOD analysis and the teacher's per-turn steering shift.

Each is a step function (`study.graph`), a pure function of its parameters and its dependencies' folders.
Collection, cleaning, training and driving are study.steps' own (`train_all` and `drive_at` only fill in
what a dependency decided, then call them); datasets are always rebuilt from the dependency folders
(`steps.open_data`), never from paths stored in a card.

`train_all`      the on-policy model of one type: trained on all the data (split ``all``) for the median of
                 its cross-validation folds' best epochs (the folds are its dependencies ``fold0``..; only
                 the folds that learnt count, `all_data_epochs`).
`drive_at`       an on-policy run of the ``model`` dependency at the constant throttle the ``tune``
                 dependency found for the deployment speed; keeps the driven path (``path.npz``: time, pose,
                 steering of every frame) and each wall hit with its side of the turn (``hits.json``; the
                 result counts those of the counted laps, as the run's infractions), then drops the session
                 (its images) unless `keep_session`.
`offpolicy`      one fold model: MAE on its own validation fold (known speed) and on the whole other-speed
                 dataset (novel speed), in fp32.
`ood`            one multi-frame fold model: `trainer.ood.ood_for_model` with the training samples as the
                 reference set, the validation fold as same-speed data, and as novel data either the whole
                 other-speed dataset or (``novel: "skip"``) the same validation fold cut with every other
                 frame skipped (the paper's synthetic faster data: identical images and labels, twice the
                 inter-frame difference). Writes ``distances.npz`` (every distance) for the histograms.
`turn_shift`     the teacher's steering per turn of the track in the two collected datasets (kept frames,
                 averaged over laps into a profile along the centreline): peak steering at each speed and how
                 many cm earlier the fast driver turns in (`drivelab.sim.characterize.shift_per_turn`, the
                 measure `turn_shift` takes of the simulator's own teacher).
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from study import steps

STEP_VERSION = "2"
PATH_FILE = "path.npz"
HITS_FILE = "hits.json"
DISTANCES_FILE = "distances.npz"
PROFILE_BIN_M = 0.02  # the steering profile's resolution along the centreline


# ---- the all-data model ------------------------------------------------------------------------------------


LEARNT_BELOW = 0.5  # a model "learnt" when its validation MAE is below this fraction of the mean's


def learnt(metrics: dict[str, Any]) -> bool | None:
    """Whether a model's validation MAE is below LEARNT_BELOW x that of always predicting the training mean
    (None without validation). One still at the label mean scores about 1x; trained ones here 0.05-0.2x."""
    mae, base = metrics.get("val_mae"), metrics.get("val_mae_mean_baseline")
    if not isinstance(mae, int | float) or not isinstance(base, int | float):
        return None
    return bool(mae < LEARNT_BELOW * base)


def fold_epochs(deps: dict[str, Any]) -> list[tuple[int, bool]]:
    """(best epoch, learnt) of each fold dependency (fold0, fold1, ...)."""
    out = []
    i = 0
    while f"fold{i}" in deps:
        m = deps[f"fold{i}"].result["metrics"]
        out.append((int(m["best_epoch"]), bool(learnt(m))))
        i += 1
    if not out:
        raise ValueError("train_all needs its cross-validation folds as dependencies fold0, fold1, ...")
    return out


def all_data_epochs(folds: list[tuple[int, bool]]) -> int:
    """The median best epoch of the folds that learnt (`learnt`), or of all folds when none did: a fold
    stopped early while the network still sat at the label mean (the single-frame net's first hundreds of
    updates) says nothing about how long to train."""
    learnt = [e for e, ok in folds if ok] or [e for e, _ in folds]
    return max(1, round(statistics.median(learnt)))


def train_all(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Train on every sample (split all) for `all_data_epochs` of the folds (module docstring)."""
    folds = fold_epochs(deps)
    epochs = all_data_epochs(folds)
    train = {**params["train"], "max_epochs": epochs}
    result = steps.train({**params, "train": train}, deps, out)
    return {**result, "epochs": epochs, "fold_best_epochs": [e for e, _ in folds]}


# ---- on-policy ---------------------------------------------------------------------------------------------


def classify_hit(track: Any, progress: float, lateral: float) -> dict[str, Any]:
    """The turn window a wall hit at `progress` fell in and whether it was to the inside of that turn
    (lateral offset towards the side the turn bends to) or the outside."""
    from drivelab.sim.margins import turn_windows

    windows = turn_windows(track)
    p = progress % track.length
    w = next((w for w in windows if w.start <= p < w.end), windows[-1])
    return {
        "turn": w.number,
        "direction": w.turn.direction,
        "side": "inside" if lateral * w.sign > 0 else "outside",
    }


def drive_at(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """One on-policy run at the tuned constant throttle, its path and its hits by side (module docstring)."""
    from drivelab.core.events import EventKind
    from drivelab.core.recording import SessionReader
    from drivelab.sim.tracks import get_track

    throttle = float(deps["tune"].result["throttle"])
    spec = {**params["spec"], "speed": {"kind": "throttle", "throttle": throttle}}
    result = steps.drive({"spec": spec, "keep_session": True}, {"model": deps["model"]}, out)
    session = out / "sessions" / "run"
    reader = SessionReader(session)
    try:
        cols = reader.telemetry()
        events = reader.events()
    finally:
        reader.close()
    np.savez_compressed(
        out / PATH_FILE,
        t=cols["capture_time"],
        x=cols["pose_x"],
        y=cols["pose_y"],
        steering=cols["steering"],
    )
    track = get_track(spec["track"])
    laps = [
        (lap["start_time"], lap["end_time"])
        for lap in result["run"]["laps"]
        if lap.get("start_time") is not None and lap.get("end_time") is not None
    ]
    hits = []
    for e in events:
        if e.kind != EventKind.INFRACTION:
            continue
        progress, lateral = e.data.get("progress"), e.data.get("lateral")
        if not isinstance(progress, int | float) or not isinstance(lateral, int | float):
            continue
        x, y = e.position if e.position is not None else track.pose_at(float(progress))[:2]
        hits.append(
            {
                "time": e.time,
                "x": float(x),
                "y": float(y),
                "progress": float(progress),
                "lateral": float(lateral),
                # in a counted lap (the out lap's hits are in no figure of the run, nor in the side counts)
                "counted": e.time is not None and any(t0 < e.time <= t1 for t0, t1 in laps),
                **classify_hit(track, float(progress), float(lateral)),
            }
        )
    (out / HITS_FILE).write_text(json.dumps(hits, indent=1) + "\n", encoding="utf-8")
    if not params.get("keep_session", False):
        shutil.rmtree(out / "sessions", ignore_errors=True)
    sides = [h["side"] for h in hits if h["counted"]]
    return {
        **result,
        "throttle": throttle,
        "hits": {"inside": sides.count("inside"), "outside": sides.count("outside"), "all": len(sides)},
    }


# ---- off-policy and OOD ------------------------------------------------------------------------------------


def _dataset(deps: dict[str, Any], data: str, clean: str, dataset: dict[str, Any], threads: int) -> Any:
    """The dataset of one (collect, clean) dependency pair, cut with `dataset` (a DatasetConfig's fields)."""
    from trainer.datasets import DatasetConfig, build_dataset

    sources = steps.open_data(deps, [(data, clean)])
    try:
        return build_dataset(sources, DatasetConfig(**dataset), threads=threads)
    finally:
        for s in sources:
            s.close()


def _fold_data(params: dict[str, Any], deps: dict[str, Any]) -> tuple[Any, Any, Any, dict[str, Any]]:
    """(model, own dataset, its split, card) of a fold model, the split rebuilt exactly as training made it
    (checked against the card's sample counts)."""
    from trainer.runs import load_run
    from trainer.splits import SplitConfig, make_split

    card, model = load_run(deps["model"].path / "model")
    threads = int(params.get("threads", 1))
    ds = _dataset(deps, "data", "clean", params["dataset"], threads)
    split = make_split(ds.index.spans, SplitConfig(**params["split"]))
    want = card["split"]
    if (len(split.train), len(split.val)) != (want["train_samples"], want["val_samples"]):
        raise ValueError(
            f"the rebuilt split has {len(split.train)}/{len(split.val)} train/validation samples, the "
            f"model's card {want['train_samples']}/{want['val_samples']}: the data or the split differ from "
            "training"
        )
    return model, ds, split, card


def offpolicy(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Known-speed MAE on the fold's validation samples, novel-speed MAE on every other-speed sample."""
    from trainer.evaluation import mae

    model, ds, split, card = _fold_data(params, deps)
    novel = _dataset(deps, "novel_data", "novel_clean", params["dataset"], int(params.get("threads", 1)))
    return {
        "known_mae": mae(model, ds, split.val),
        "novel_mae": mae(model, novel, np.arange(len(novel))),
        "card_val_mae": card["metrics"].get("val_mae"),
        "val_samples": len(split.val),
        "novel_samples": len(novel),
    }


def _skip_fold(params: dict[str, Any], deps: dict[str, Any], split: Any, ds: Any, skip: int) -> Any:
    """The validation fold's records alone, cut with every `skip`-th frame kept (the synthetic control)."""
    import dataclasses

    from trainer.datasets import DatasetConfig, build_dataset

    sources = steps.open_data(deps, [("data", "clean")])
    try:
        (rs,) = sources
        val_records = np.zeros(len(rs), dtype=bool)  # every record a validation sample touches
        for lo, hi in ds.index.spans[split.val]:
            val_records[lo : hi + 1] = True
        only_val = dataclasses.replace(rs, deleted=rs.deleted | ~val_records)
        config = DatasetConfig(**{**params["dataset"], "skip": int(params["dataset"].get("skip", 1)) * skip})
        return build_dataset([only_val], config, threads=int(params.get("threads", 1)))
    finally:
        for s in sources:
            s.close()


def ood(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """One multi-frame fold model's OOD analysis, every metric and extraction point (module docstring)."""
    from trainer.ood import ood_for_model

    model, ds, split, _ = _fold_data(params, deps)
    if params["novel"] == "other-speed":
        novel = _dataset(deps, "novel_data", "novel_clean", params["dataset"], int(params.get("threads", 1)))
    elif params["novel"] == "skip":
        novel = _skip_fold(params, deps, split, ds, int(params["skip"]))
    else:
        raise ValueError(f"novel must be 'other-speed' or 'skip', got {params['novel']!r}")
    results = ood_for_model(model, (ds, split.train), (ds, split.val), (novel, np.arange(len(novel))))
    arrays: dict[str, np.ndarray] = {}
    rows = []
    for r in results:
        arrays[f"{r.metric}.{r.point}.same"] = r.same
        arrays[f"{r.metric}.{r.point}.novel"] = r.novel
        rows.append(
            {
                "metric": r.metric,
                "point": r.point,
                "same": float(r.same.mean()),
                "novel": float(r.novel.mean()),
                "auroc": r.auroc,
            }
        )
    np.savez_compressed(out / DISTANCES_FILE, **arrays)  # type: ignore[arg-type]
    return {
        "results": rows,
        "reference_samples": len(split.train),
        "same_samples": len(split.val),
        "novel_samples": len(novel),
    }


# ---- the teacher's steering per turn -----------------------------------------------------------------------


def steering_profile(track: Any, x: np.ndarray, y: np.ndarray, steering: np.ndarray) -> np.ndarray:
    """(bins, 2): progress along the centreline (bin centres, m) and the mean steering of the frames in each
    bin, for frames with a known pose; bins with no frame are left out."""
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(steering)
    progress = np.array([track.locate(float(a), float(b))[0] for a, b in zip(x[ok], y[ok], strict=True)])
    bins = np.floor(progress / PROFILE_BIN_M).astype(np.int64)
    n = math.ceil(track.length / PROFILE_BIN_M)
    total = np.bincount(bins, weights=steering[ok], minlength=n)
    count = np.bincount(bins, minlength=n)
    has = count > 0
    centres = (np.arange(len(total)) + 0.5) * PROFILE_BIN_M
    return np.stack([centres[has], total[has] / count[has]], axis=1)


def _kept_profile(deps: dict[str, Any], data: str, clean: str, track: Any) -> tuple[np.ndarray, int]:
    from drivelab.core.recording import SessionReader

    reader = SessionReader(deps[data].path / steps.SESSION)
    try:
        cols = reader.telemetry()
    finally:
        reader.close()
    erased = np.load(deps[clean].path / "erased.npy")
    keep = ~erased & ~cols["deleted"]
    prof = steering_profile(track, cols["pose_x"][keep], cols["pose_y"][keep], cols["steering"][keep])
    return prof, int(keep.sum())


def turn_shift(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Per turn: the collected data's peak steering at each speed and the fast driver's earlier turn-in."""
    from drivelab.sim.characterize import shift_per_turn
    from drivelab.sim.physics import CarParams
    from drivelab.sim.tracks import get_track

    track = get_track(params["track"])
    deg = CarParams().max_steer_deg  # the profiles in commanded wheel degrees, as turn_shift measures
    slow, n_slow = _kept_profile(deps, "slow_data", "slow_clean", track)
    fast, n_fast = _kept_profile(deps, "fast_data", "fast_clean", track)
    slow[:, 1] *= deg
    fast[:, 1] *= deg
    np.savez_compressed(out / "profiles.npz", slow=slow, fast=fast)

    def covered(rows: np.ndarray, turn: Any) -> bool:  # shift_per_turn looks for the peak in this stretch
        return bool(((rows[:, 0] >= turn.start_s - 0.6) & (rows[:, 0] <= turn.end_s)).any())

    numbered = list(enumerate(track.turns(), start=1))
    measurable = [(k, t) for k, t in numbered if covered(slow, t) and covered(fast, t)]
    shifts = shift_per_turn(slow, fast, [t for _, t in measurable])
    turns = [
        {
            **s.__dict__,
            "turn": k,  # the track's own turn number, also when a turn before it could not be measured
            "peak_slow": round(s.peak_slow_deg / deg, 4),
            "peak_fast": round(s.peak_fast_deg / deg, 4),
        }
        for (k, _), s in zip(measurable, shifts, strict=True)
    ]
    return {
        "turns": turns,
        "unmeasured_turns": [k for k, _ in numbered if k not in {m for m, _ in measurable}],
        "frames": {"slow": n_slow, "fast": n_fast},
        "max_steer_deg": deg,
    }
