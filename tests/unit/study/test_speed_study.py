"""The speed study: its graph (keys, dependencies, parameters cut from the config), its tables and finding
rules on synthetic step results (a finding that does not hold says so), its hit and steering measures on the
real track, and one tiny study end to end on real worker processes."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from study import speed
from study.config import SpeedStudyConfig, parse_config
from study.graph import hashes, order
from study.speed_eval import all_data_epochs, classify_hit, steering_profile

ARCHS = ["linear", "conv3d"]


def tiny(**changes: Any) -> SpeedStudyConfig:
    """A few hundred frames per speed, two folds, one epoch, one lap: seconds per step."""
    cfg: dict[str, Any] = {
        "kind": "speed",
        "driver": "expert",
        "speeds": {
            "slow": {"lap_time_s": 24.25, "lap_time_sd_s": 1.9, "frames": 500},
            "fast": {"lap_time_s": 14.85, "lap_time_sd_s": 0.8, "frames": 500},
        },
        "folds": 2,
        "periods": 2,
        "onpolicy_laps": 1,
        "crop_top": {"linear": 59, "conv3d": 60},
        "train": {"max_epochs": 1, "patience": 1},
    }
    cfg.update(changes)
    parsed = parse_config(cfg)
    assert isinstance(parsed, SpeedStudyConfig)
    return parsed


# ---- the graph ---------------------------------------------------------------------------------------------


def test_graph_of_the_paper_config_has_every_step_and_orders() -> None:
    cfg = parse_config({"kind": "speed"})
    assert isinstance(cfg, SpeedStudyConfig)
    steps = speed.build_steps(cfg)
    keys = {s.key for s in steps}
    order(steps)  # no missing dependency, no cycle
    assert {f"collect/teacher/speed-{v:g}" for v in cfg.teacher_model.speeds_m_s} <= keys
    assert "train/teacher" in keys
    for sp in ("slow", "fast"):
        for arch in ARCHS:
            assert {speed.train_key(sp, arch, k) for k in range(5)} | {
                speed.train_key(sp, arch, None)
            } <= keys
            for at in ("slow", "fast"):
                assert speed.onpolicy_key(sp, arch, at) in keys
        assert {f"ood/{sp}/fold-{k}" for k in range(5)} <= keys
    assert {f"ood/slow/skip/fold-{k}" for k in range(5)} <= keys
    assert not any(k.startswith("ood/fast/skip") for k in keys)
    by = {s.key: s for s in steps}
    # the collection is driven by the teacher model, each speed in its own world
    assert by["collect/slow"].deps == {"model": "train/teacher"}
    assert by["collect/slow"].params["seed"] != by["collect/fast"].params["seed"]
    # the paper's folds: blocks for single-frame, interleaved periods for multi-frame; all data for on-policy
    assert by["train/slow/linear/fold-2"].params["split"]["kind"] == "blocks"
    assert by["train/slow/conv3d/fold-2"].params["split"] == {
        "kind": "interleaved",
        "n_folds": 5,
        "fold": 2,
        "n_periods": 10,
        "seed": 0,
    }
    assert by["train/fast/linear/all"].params["split"]["kind"] == "all"
    assert set(by["train/fast/linear/all"].deps) == {"data0", "clean0"} | {f"fold{k}" for k in range(5)}
    assert by["onpolicy/slow-conv3d/at-fast"].deps == {"model": "train/slow/conv3d/all", "tune": "tune/fast"}
    # the novel data of an evaluation is the other speed's
    assert by["offpolicy/fast/linear/fold-0"].deps["novel_data"] == "collect/slow"
    # expected frames: about the paper's sizes remain after cleaning
    assert by["collect/slow"].params["record_frames"] == math.ceil(20304 * speed.RECORD_MARGIN)


def test_a_changed_field_recomputes_only_what_reads_it() -> None:
    base = speed.build_steps(tiny())
    h0 = hashes(base)
    h1 = hashes(speed.build_steps(tiny(onpolicy_laps=3)))
    changed = {k for k in h0 if h0[k] != h1[k]}
    assert changed and all(k.startswith("onpolicy/") for k in changed)
    h2 = hashes(speed.build_steps(tiny(train={"max_epochs": 2, "patience": 1})))
    changed = {k for k in h0 if h0[k] != h2[k]}
    assert not any(k.startswith(("collect/", "clean/", "tune/")) for k in changed)
    assert {"train/slow/linear/fold-0", "onpolicy/slow-linear/at-fast", "ood/slow/fold-1"} <= changed


def test_expert_driver_has_no_teacher_stage_and_the_knobs_drop_steps() -> None:
    steps = speed.build_steps(tiny())
    assert not any(s.stage == "teacher" for s in steps)
    assert {s.key: s for s in steps}["collect/fast"].params["speed"] == "fast"
    no_ood = {s.key for s in speed.build_steps(tiny(ood=False))}
    assert not any(k.startswith("ood/") for k in no_ood)
    linear_only = {s.key for s in speed.build_steps(tiny(architectures=["linear"]))}
    assert not any("conv3d" in k or k.startswith("ood/") for k in linear_only)


# ---- tables and findings on synthetic step results --------------------------------------------------------


def offpolicy_results(known: dict[tuple[str, str], float], novel: dict[tuple[str, str], float]) -> dict:
    out = {}
    for (sp, arch), k in known.items():
        for fold, jitter in enumerate((-0.001, 0.001)):
            out[f"offpolicy/{sp}/{arch}/fold-{fold}"] = {
                "known_mae": k + jitter,
                "novel_mae": novel[(sp, arch)] - jitter,
                "val_samples": 100,
                "novel_samples": 400,
            }
    return out


def test_offpolicy_table_averages_the_folds_and_judges_the_paper_claims() -> None:
    known = {
        ("slow", "linear"): 0.02,
        ("fast", "linear"): 0.03,
        ("slow", "conv3d"): 0.08,
        ("fast", "conv3d"): 0.06,
    }
    novel = {
        ("slow", "linear"): 0.05,
        ("fast", "linear"): 0.035,
        ("slow", "conv3d"): 0.13,
        ("fast", "conv3d"): 0.07,
    }
    t3 = speed.offpolicy_table(ARCHS, offpolicy_results(known, novel))
    row = next(
        r for r in t3.rows if r["model type"] == "slow single frame" and r["validation data speed"] == "fast"
    )
    assert row["mean absolute error"] == pytest.approx(0.05)
    assert row["folds"] == 2 and row["sd (folds)"] == pytest.approx(np.std([0.051, 0.049], ddof=1))
    avg = [r for r in t3.rows if r.get("architecture") == "linear" and "average" in r]
    assert [r["mean absolute error"] for r in avg] == pytest.approx([0.025, 0.0425])
    assert speed.finding_known_vs_novel_average(t3, ARCHS).holds is True
    assert speed.finding_every_model_known_better(t3).holds is True
    assert speed.finding_fast_to_slow_degrades_less(t3, ARCHS).holds is True
    # the fast multi-frame model better on slow data than on its own (and on average novel no worse): the
    # claims that say so fail; the fast single-frame model losing more than the slow one fails the third
    novel[("fast", "conv3d")] = 0.05
    novel[("slow", "conv3d")] = 0.085
    novel[("fast", "linear")] = 0.08
    t3 = speed.offpolicy_table(ARCHS, offpolicy_results(known, novel))
    every = speed.finding_every_model_known_better(t3)
    assert every.holds is False and "fast multi-frame 0.0600 vs 0.0500" in every.detail
    assert every.verdict == "does not hold"
    average = speed.finding_known_vs_novel_average(t3, ARCHS)
    assert average.holds is False and "multi-frame known 0.0700 vs novel 0.0675" in average.detail
    assert speed.finding_fast_to_slow_degrades_less(t3, ["conv3d"]).holds is True  # -0.01 vs +0.005
    degrade = speed.finding_fast_to_slow_degrades_less(t3, ARCHS)
    assert degrade.holds is False and "fast->slow +0.0500 vs slow->fast +0.0300" in degrade.detail


def run_result(per10: float, laps: int, turns: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "run": {
            "infractions_per_10_laps": per10,
            "infractions": round(per10 * laps / 10),
            "laps": [{"lap_time_s": 15.0}] * laps,
            "turns": turns,
        },
        "throttle": 0.3,
        "hits": {"inside": 0, "outside": round(per10 * laps / 10), "all": round(per10 * laps / 10)},
    }


def turn(n: int, hits: int, margin: float, inside: float, outside: float) -> dict[str, Any]:
    return {
        "turn": n,
        "direction": "left",
        "laps": 2,
        "hits": hits,
        "min_margin_cm": margin,
        "mean_margin_cm": margin + 2,
        "max_inside_cm": inside,
        "max_outside_cm": outside,
    }


def test_onpolicy_tables_keep_margins_beside_hits_and_the_rule_needs_strictly_more() -> None:
    results = {}
    for sp in ("slow", "fast"):
        for arch in ARCHS:
            results[speed.onpolicy_key(sp, arch, sp)] = run_result(0.0, 2, [turn(1, 0, 9.0, 3.0, 4.0)])
            results[speed.onpolicy_key(sp, arch, speed.other(sp))] = run_result(
                10.0, 2, [turn(1, 2, 0.0, 1.0, 30.0), turn(2, 0, 6.5, 2.0, 3.0)]
            )
    t4, turns = speed.onpolicy_tables(ARCHS, results)
    assert len(t4.rows) == 8 and len(turns.rows) == 4 * 1 + 4 * 2
    novel = next(
        r for r in t4.rows if r["model type"] == "fast multi-frame" and r["deployment speed"] == "slow"
    )
    assert novel["infractions per 10 laps"] == 10.0 and novel["min margin cm"] == 0.0
    assert speed.finding_more_infractions_at_novel(t4).holds is True
    results[speed.onpolicy_key("fast", "linear", "slow")] = run_result(0.0, 2, [turn(1, 0, 2.0, 1.0, 1.0)])
    t4, _ = speed.onpolicy_tables(ARCHS, results)
    f = speed.finding_more_infractions_at_novel(t4)
    assert f.holds is False and "fast single frame 0.0 known vs 0.0 novel" in f.detail


def test_failure_sides_rule() -> None:
    results = {}
    for arch in ARCHS:
        r_sf = run_result(10.0, 2, [turn(3, 2, 0.0, 1.0, 30.0)])
        r_sf["hits"] = {"inside": 0, "outside": 2, "all": 2}
        r_fs = run_result(10.0, 2, [turn(2, 2, 0.0, 25.0, 1.0)])
        r_fs["hits"] = {"inside": 2, "outside": 0, "all": 2}
        results[speed.onpolicy_key("slow", arch, "fast")] = r_sf
        results[speed.onpolicy_key("fast", arch, "slow")] = r_fs
    fail = speed.failures_table(ARCHS, results)
    assert {r["worst turn"] for r in fail.rows} == {2, 3}
    assert speed.finding_failure_sides(fail).holds is True
    results[speed.onpolicy_key("fast", "conv3d", "slow")]["hits"] = {"inside": 1, "outside": 3, "all": 4}
    f = speed.finding_failure_sides(speed.failures_table(ARCHS, results))
    assert f.holds is False and "1 inside / 3 outside (expected inside)" in f.detail
    for arch in ARCHS:
        for sp in ("slow", "fast"):
            results[speed.onpolicy_key(sp, arch, speed.other(sp))]["hits"] = {
                "inside": 0,
                "outside": 0,
                "all": 0,
            }
    assert speed.finding_failure_sides(speed.failures_table(ARCHS, results)).holds is None


def ood_results(same: float, novel: float, auroc: dict[tuple[str, str], float], folds: int = 2) -> list[dict]:
    return [
        {
            "results": [
                {
                    "metric": m,
                    "point": p,
                    "same": same * (1 + 0.01 * k),
                    "novel": novel,
                    "auroc": auroc[(m, p)],
                }
                for m in speed.METRICS
                for p in speed.POINTS
            ]
        }
        for k in range(folds)
    ]


def test_ood_tables_and_rules() -> None:
    au_slow = {(m, p): 0.8 for m in speed.METRICS for p in speed.POINTS} | {("euclidean", "relu"): 0.91}
    au_fast = {(m, p): 0.75 for m in speed.METRICS for p in speed.POINTS} | {("euclidean", "relu"): 0.83}
    results = {}
    for sp, same, nov, au in (("slow", 1.0, 2.0, au_slow), ("fast", 1.0, 1.5, au_fast)):
        for k, r in enumerate(ood_results(same, nov, au)):
            results[f"ood/{sp}/fold-{k}"] = r
    t5, t_auroc, t_fold = speed.ood_tables(results, speed.SPEEDS, lambda s: f"ood/{s}")
    assert len(t5.rows) == 4 and len(t_auroc.rows) == 12 and len(t_fold.rows) == 24
    row = next(r for r in t5.rows if r["training data"] == "slow" and r["metric"] == "cosine")
    assert row["same speed"] == pytest.approx(1.005) and row["novel speed"] == 2.0
    assert speed.finding_novel_farther(t5, "farther").holds is True
    assert speed.finding_slow_models_more_ood(t5).holds is True
    assert speed.finding_auroc_bar(t_auroc, "bar").holds is True
    assert speed.finding_euclidean_relu_best(t_auroc).holds is True
    # one combination at chance, the best elsewhere, the fast models more OOD: each rule says so
    au_fast[("cosine", "dense")] = 0.5
    au_fast[("cosine", "batchnorm")] = 0.95
    for k, r in enumerate(ood_results(1.0, 3.0, au_fast)):
        results[f"ood/fast/fold-{k}"] = r
    t5, t_auroc, _ = speed.ood_tables(results, speed.SPEEDS, lambda s: f"ood/{s}")
    bar = speed.finding_auroc_bar(t_auroc, "bar")
    assert bar.holds is False and "1 at or below 0.7" in bar.detail and "fast/cosine/dense" in bar.detail
    assert speed.finding_euclidean_relu_best(t_auroc).holds is False
    assert speed.finding_slow_models_more_ood(t5).holds is False
    # novel no farther than same
    for k, r in enumerate(ood_results(1.0, 0.9, au_fast)):
        results[f"ood/fast/fold-{k}"] = r
    t5, _, _ = speed.ood_tables(results, speed.SPEEDS, lambda s: f"ood/{s}")
    assert speed.finding_novel_farther(t5, "farther").holds is False
    assert (
        speed.finding_novel_farther(speed.ood_tables({}, speed.SPEEDS, lambda s: f"ood/{s}")[0], "x").holds
        is None
    )


def test_steering_shift_and_interframe_rules() -> None:
    shift = {
        "turns": [
            {
                "turn": 1,
                "direction": "left",
                "peak_slow": 0.4,
                "peak_fast": 0.6,
                "peak_slow_deg": 10.4,
                "peak_fast_deg": 15.6,
                "earlier_cm": 7.0,
            },
            {
                "turn": 2,
                "direction": "right",
                "peak_slow": 0.5,
                "peak_fast": 0.45,
                "peak_slow_deg": 13.0,
                "peak_fast_deg": 11.7,
                "earlier_cm": -1.0,
            },
        ]
    }
    t = speed.turn_shift_table(shift)
    steeper, earlier = speed.finding_steeper_when_fast(t), speed.finding_earlier_when_fast(t)
    assert steeper.holds is False and "1 of 2 turns" in steeper.detail
    assert earlier.holds is False and "turn 2 -1.0 cm" in earlier.detail
    shift["turns"][1].update(peak_fast=0.7, earlier_cm=3.0)
    t = speed.turn_shift_table(shift)
    assert speed.finding_steeper_when_fast(t).holds and speed.finding_earlier_when_fast(t).holds
    assert speed.finding_steeper_when_fast(speed.turn_shift_table(None)).holds is None
    cfg = tiny()
    results = {
        f"collect/{s}": {"laps": 3, "lap_time_mean_s": 20.0, "lap_time_sd_s": 1.0} for s in speed.SPEEDS
    } | {f"clean/{s}": {"frames": 600, "erased": 100, "kept": 500, "infractions": 1} for s in speed.SPEEDS}
    data = speed.datasets_table(cfg, results, {"slow": 20.0, "fast": 35.0})
    assert [r["kept / target"] for r in data.rows] == [1.0, 1.0]
    assert speed.finding_interframe(data).holds is True
    assert (
        speed.finding_interframe(speed.datasets_table(cfg, results, {"slow": 20.0, "fast": 19.0})).holds
        is False
    )


def test_the_all_data_model_trains_as_long_as_the_folds_that_learnt() -> None:
    assert all_data_epochs([(27, True), (6, False), (15, True), (2, False), (30, True)]) == 27
    assert all_data_epochs([(6, False), (2, False), (3, False)]) == 3  # none learnt: all of them
    results = {
        speed.train_key("slow", "linear", k): {
            "metrics": {"best_epoch": e, "epochs_run": e + 5, "val_mae": v, "val_mae_mean_baseline": 0.3}
        }
        for k, (e, v) in enumerate([(27, 0.02), (6, 0.29)])  # 0.29: below the mean's, but still at it
    }
    results[speed.train_key("slow", "linear", None)] = {
        "metrics": {"epochs_run": 27},
        "fold_best_epochs": [27, 6],
    }
    t = speed.training_table(["linear"], 2, results)
    assert [r["learnt"] for r in t.rows] == [True, False, None]
    assert t.rows[2]["model"] == "all data" and t.rows[2]["fold best epochs"] == [27, 6]


# ---- measures on the real track ----------------------------------------------------------------------------


def test_hits_are_classified_by_the_side_of_their_turn() -> None:
    from drivelab.sim.tracks import get_track

    track = get_track("tartu17")
    for i, t in enumerate(track.turns(), start=1):
        mid = (t.start_s + t.end_s) / 2
        towards = 1.0 if t.direction == "left" else -1.0  # lateral > 0 is left of the centreline
        assert classify_hit(track, mid, 0.3 * towards) == {
            "turn": i,
            "direction": t.direction,
            "side": "inside",
        }
        assert classify_hit(track, mid, -0.3 * towards)["side"] == "outside"


def test_steering_profile_is_the_mean_per_bin_along_the_centreline() -> None:
    from drivelab.sim.tracks import get_track

    track = get_track("tartu17")
    s = np.array([1.005, 1.012, 3.01])  # two in the bin [1.00, 1.02), one in [3.00, 3.02)
    xy = np.array([track.pose_at(v)[:2] for v in s])
    prof = steering_profile(track, xy[:, 0], xy[:, 1], np.array([0.2, 0.4, -0.5]))
    assert prof.shape == (2, 2)
    assert prof[0, 1] == pytest.approx(0.3) and prof[1, 1] == pytest.approx(-0.5)
    assert prof[0, 0] == pytest.approx(1.01) and prof[1, 0] == pytest.approx(3.01)


# ---- end to end --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_tiny_speed_study_end_to_end(tmp_path: Path) -> None:
    from study.executors import LocalExecutor
    from study.run import run_study

    cfg = tiny()
    executor = LocalExecutor(2)
    try:
        run = run_study(cfg, tmp_path / "study", executor, bars=False)
    finally:
        executor.close()
    report = tmp_path / "study" / "report"
    for stem in (
        "datasets",
        "datasets.paper",
        "datasets-turn-shift",
        "datasets-throttle",
        "table3-offpolicy-mae",
        "table3-offpolicy-mae.paper",
        "table3-training",
        "table4-onpolicy",
        "table4-onpolicy.paper",
        "table4-onpolicy-turns",
        "figure3-failures",
        "table5-ood-distances",
        "table5-ood-distances.paper",
        "table5-ood-auroc",
        "table5-ood-per-fold",
        "skip-control",
        "skip-control-distances",
    ):
        for ext in ("md", "csv", "json"):
            assert (report / "tables" / f"{stem}.{ext}").is_file(), f"{stem}.{ext}"
    for plot in ("figure3_failures_linear.png", "figure3_failures_conv3d.png", "ood_distances.png"):
        assert (report / "plots" / plot).stat().st_size > 1000
    findings = json.loads((report / "findings.json").read_text())
    assert len(findings) >= 12
    assert all(f["verdict"] in ("holds", "does not hold", "undecided") and f["detail"] for f in findings)
    # the tables' numbers are the steps' own results
    out = run.outputs
    t3 = json.loads((report / "tables" / "table3-offpolicy-mae.json").read_text())
    row = next(
        r
        for r in t3["rows"]
        if r["model type"] == "slow multi-frame" and r["validation data speed"] == "fast"
    )
    novel = [out[f"offpolicy/slow/conv3d/fold-{k}"].result["novel_mae"] for k in range(2)]
    assert row["mean absolute error"] == pytest.approx(float(np.mean(novel)))
    # the known-speed MAE rebuilt from the deps is the one training measured on the same fold
    for k in range(2):
        r = out[f"offpolicy/fast/linear/fold-{k}"].result
        assert r["known_mae"] == pytest.approx(r["card_val_mae"], rel=1e-3)
    t4 = json.loads((report / "tables" / "table4-onpolicy.json").read_text())
    for r in t4["rows"]:
        key = speed.onpolicy_key(r["trained on"], r["architecture"], r["deployment speed"])
        assert r["infractions per 10 laps"] == out[key].result["run"]["infractions_per_10_laps"]
        assert r["throttle"] == out[f"tune/{r['deployment speed']}"].result["throttle"]
        hits = json.loads((out[key].path / "hits.json").read_text())
        assert out[key].result["hits"]["all"] == out[key].result["run"]["infractions"]  # the counted laps'
        assert (
            len(hits)
            == out[key].result["run"]["infractions"] + out[key].result["run"]["uncounted_infractions"]
        )
    data = json.loads((report / "tables" / "datasets.json").read_text())
    for r in data["rows"]:
        assert r["kept"] == out[f"clean/{r['data']}"].result["kept"]
    assert "slow:" in run.report.summary and "compute seconds per stage" in run.report.summary.lower()
