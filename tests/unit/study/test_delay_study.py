"""The delay study (study/delay.py, study/delay_eval.py): its graph, its table and finding rules on synthetic
cells (the paper's own numbers, and grids where a claim does not hold), and one tiny study end to end."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import pytest

from study import delay
from study.config import DelayStudyConfig, SearchSettings, TrainSettings, parse_config
from study.delay import Cell, Grid, cell_of, compare, findings, lap_table, task_table
from study.errors import StudyConfigError
from study.graph import hashes

PAPER_SD_S = 0.414  # the paper gives no per-cell spread: its data's lap sd stands in for each final run's


def paper_grid(sd: float | None = PAPER_SD_S, laps: int = 25) -> Grid:
    """The paper's appendix table as cells (∞ as no lap)."""
    grid: Grid = {}
    for c, row in delay.PAPER_FASTEST_LAP_S.items():
        for s, v in zip(delay.PAPER_SHIFTS_MS, row, strict=True):
            grid[(s, c)] = _cell(s, c, None if math.isinf(v) else v, sd=sd, laps=laps)
    return grid


def _cell(s: int, c: float, lap: float | None, *, sd: float | None = 0.0, laps: int = 25) -> Cell:
    return Cell(
        shift_ms=s,
        compute_ms=c,
        mode="one-frame",
        lap_s=lap,
        lap_sd_s=sd if lap is not None else None,
        clean_laps=laps if lap is not None else 0,
        laps=laps,
        hits=0,
        chosen=0.5 if lap is not None else None,
        start=0.3,
        probed="",
    )


def verdicts(grid: Grid, thr: float = delay.PAPER_THRESHOLD_S, mean: float = 8.33) -> dict[str, bool | None]:
    keys = list(delay.CLAIMS)
    return {k: f.holds for k, f in zip(keys, findings(grid, thr, mean), strict=True)}


# ---- the rules ---------------------------------------------------------------------------------------------


def test_compare_orders_infinity_and_needs_a_significant_difference() -> None:
    inf, a, b = _cell(0, 24.0, None), _cell(0, 24.0, 8.0, sd=0.4), _cell(0, 24.0, 8.1, sd=0.4)
    assert compare(inf, inf) == 0
    assert compare(a, inf) == -1 and compare(inf, a) == 1
    assert compare(a, b) == 0  # 0.1 s apart, 2 se of the difference = 0.23 s
    assert compare(_cell(0, 24.0, 8.0, sd=0.0), _cell(0, 24.0, 8.1, sd=0.0)) == -1  # no spread: any gap
    assert compare(_cell(0, 24.0, 9.0, sd=0.4), a) == 1


def test_the_papers_own_numbers_satisfy_every_claim() -> None:
    assert all(verdicts(paper_grid()).values()), verdicts(paper_grid())


def test_without_spread_the_papers_minus_50_column_is_faster_at_124_than_at_99() -> None:
    """13.7 s at 124 ms after 13.8 s at 99 ms: with no spread every difference counts; the rule says so."""
    got = findings(paper_grid(sd=0.0), delay.PAPER_THRESHOLD_S, 8.33)
    slow = got[list(delay.CLAIMS).index("slow_down_with_delay")]
    assert slow.holds is False
    assert "-50 ms faster at 124 ms" in slow.detail


def test_claims_that_do_not_hold_are_reported_as_such() -> None:
    grid = paper_grid()
    grid[(0, 74.0)] = _cell(0, 74.0, 9.0, sd=0.4)  # the unshifted model now performs at 74 ms
    grid[(50, 99.0)] = _cell(50, 99.0, None)  # and the 50 ms model has no clean lap at 99 ms
    grid[(50, 24.0)] = _cell(50, 24.0, 8.6, sd=0.4)  # slower than the training mean
    grid[(150, 124.0)] = _cell(150, 124.0, 12.0, sd=0.4)  # 150 ms no longer performs at 124 ms
    v = verdicts(grid)
    assert v["unshifted_fails_74"] is False
    assert v["shift50_never_worse"] is False  # ∞ at 99 ms against 11.5 s
    assert v["shift50_24_fastest"] is False
    assert v["larger_shifts_extend"] is True  # 0: 74, 50: 74, 100: 74, 150: 99 — still never shrinks
    grid[(150, 99.0)] = _cell(150, 99.0, 10.0, sd=0.4)
    assert verdicts(grid)["larger_shifts_extend"] is False  # 150 ms now performs at none: it shrinks
    grid[(-50, 49.0)] = _cell(-50, 49.0, 8.0, sd=0.1)
    assert verdicts(grid)["past_labels_slower"] is False
    grid[(200, 24.0)] = _cell(200, 24.0, 8.0)
    assert verdicts(grid)["shift200_never"] is False


def test_the_task_threshold_decides_the_binary_claims() -> None:
    assert verdicts(paper_grid(), thr=8.55)["unshifted_24_49"] is False  # 8.6 s at 49 ms is over 8.55 s


def test_missing_cells_leave_claims_undecided() -> None:
    grid = {(s, c): cell for (s, c), cell in paper_grid().items() if s in (0, 50) and c in (74.0, 99.0)}
    v = verdicts(grid)
    assert v["unshifted_24_49"] is None
    assert v["past_labels_slower"] is None
    assert v["shift50_24_fastest"] is None
    assert v["shift200_never"] is None
    assert v["unshifted_fails_74"] is True
    no_task = dict(zip(delay.CLAIMS, (f.holds for f in findings(grid, None, None)), strict=True))
    assert no_task["unshifted_fails_74"] is None and no_task["shift50_24_fastest"] is None  # no threshold
    assert no_task["shift50_never_worse"] is True  # comparisons need no threshold


def test_tables_lay_out_the_grid_like_the_papers() -> None:
    grid = paper_grid()
    t6 = task_table(grid, [0, 50, 100], [24.0, 74.0], delay.PAPER_THRESHOLD_S, "t6")
    assert t6.columns == ["computation time", "no shift", "+50 ms", "+100 ms"]
    assert t6.rows[0] == {"computation time": "24 ms", "no shift": "+", "+50 ms": "+", "+100 ms": ""}
    assert t6.rows[1] == {"computation time": "74 ms", "no shift": "", "+50 ms": "+", "+100 ms": "+"}
    t7 = lap_table(grid, [-100, 150], [24.0, 99.0, 49.5], "t7")
    assert t7.rows[0] == {"computation time": "24 ms", "-100 ms": 10.3, "+150 ms": "∞"}
    assert t7.rows[1]["+150 ms"] == 8.1
    assert t7.rows[2] == {"computation time": "49.5 ms", "-100 ms": "n/a", "+150 ms": "n/a"}
    # the paper's Table 6 is its Table 7 read against 8.33 + 2·0.41 s
    ours = task_table(grid, list(delay.PAPER_TABLE6_SHIFTS), list(delay.PAPER_COMPUTE_MS), 8.33 + 0.82, "x")
    assert ours.rows == delay.paper_task_table().rows


def _run(laps: list[tuple[float, bool]], turns: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    return {
        "laps": [{"lap_time_s": t, "clean": ok, "infractions": 0 if ok else 1} for t, ok in laps],
        "clean_laps": sum(ok for _, ok in laps),
        "infractions": sum(not ok for _, ok in laps),
        "turns": turns or [],
    }


def _search(start: float, steps: list[tuple[float, str]], chosen: float | None, final: Any) -> dict[str, Any]:
    lap = None
    if final is not None:
        clean = [lap["lap_time_s"] for lap in final["laps"] if lap["clean"]]
        lap = sum(clean) / len(clean) if clean else None
    return {
        "spec": {"start": start},
        "steps": [{"value": v, "verdict": verdict, "laps": []} for v, verdict in steps],
        "stop_reason": "test",
        "chosen_value": chosen,
        "final": final,
        "fastest_safe_lap_s": lap,
    }


def test_cell_of_reads_the_final_run_and_a_probe_below_the_start() -> None:
    turn = {"turn": 1, "direction": "left", "laps": 3, "hits": 1, "min_margin_cm": 0.0, "mean_margin_cm": 2.0}
    final = _run([(9.0, True), (9.2, True), (9.4, False)], [turn])
    cell = cell_of({"search": _search(0.3, [(0.3, "clean"), (0.35, "regular")], 0.3, final)}, 50, 74.0, "x")
    assert cell.lap_s == pytest.approx(9.1) and cell.lap_sd_s == pytest.approx(math.sqrt(0.02))
    assert (cell.clean_laps, cell.laps, cell.hits, cell.chosen, cell.probed) == (2, 3, 1, 0.3, "")
    assert cell.turns == [turn]
    first = _search(0.3, [(0.3, "regular")], None, None)
    regular = _search(0.25, [(0.25, "regular")], None, None)
    found = _search(0.2, [(0.2, "clean")], 0.2, _run([(30.0, True), (31.0, True)]))
    cell = cell_of({"search": first, "probes": [regular, found]}, 0, 124.0, "x")
    assert (cell.lap_s, cell.chosen, cell.probed) == (30.5, 0.2, "below")
    assert cell.steps == [(0.3, "regular"), (0.25, "regular"), (0.2, "clean")]
    cell = cell_of({"search": first, "probes": [regular]}, 0, 124.0, "x")
    assert (cell.lap_s, cell.chosen, cell.probed) == (None, None, "none")
    assert cell_of({"search": first, "probes": []}, 0, 124.0, "x").probed == ""
    fast = _search(0.4, [(0.4, "clean"), (0.5, "regular")], 0.4, _run([(12.0, True)]))
    cell = cell_of({"search": first, "probes": [fast]}, 150, 99.0, "x")
    assert (cell.lap_s, cell.chosen, cell.probed) == (12.0, 0.4, "above")


def test_probes_go_up_to_the_limit_and_down_to_the_floor() -> None:
    from study.delay_eval import probe_values, raise_values

    assert raise_values(0.3, 0.1, 1.0) == [0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    assert raise_values(1.0, 0.05, 1.0) == []
    assert probe_values(0.3, 0.05, 0.15) == [0.25, 0.2, 0.15]
    assert probe_values(0.3, 0.1, 0.15) == [0.2, 0.15]  # the floor itself last
    assert probe_values(0.15, 0.05, 0.15) == []  # the start is the floor: nothing below it


# ---- the graph ---------------------------------------------------------------------------------------------


def small_config(**changes: Any) -> DelayStudyConfig:
    base: dict[str, Any] = {
        "kind": "delay",
        "train_frames": 600,
        "test_frames": 200,
        "shifts_ms": [0, 50],
        "compute_ms_list": [24, 74],
        "pipelined": [False],
        "search": {"start": 0.3, "step": 0.1, "laps_per_step": 1, "final_laps": 2},
        "train": {"max_epochs": 1, "patience": 1},
    }
    cfg = parse_config({**base, **changes})
    assert isinstance(cfg, DelayStudyConfig)
    return cfg


def test_build_steps_cuts_each_steps_params_from_the_config() -> None:
    cfg = small_config(pipelined=[False, True], scale=0.5)
    steps = {s.key: s for s in delay.build_steps(cfg)}
    assert set(steps) == {
        "collect/train",
        "collect/test",
        "clean/train",
        "clean/test",
        "teacher/turns",
        "train/shift=0",
        "train/shift=+50",
        "offpolicy/shift=0",
        "offpolicy/shift=+50",
        *(
            f"search/shift={s}/compute={c}/{m}"
            for s in ("0", "+50")
            for c in (24, 74)
            for m in delay.MODES.values()
        ),
    }
    assert steps["collect/train"].params["frames"] == 300 and steps["collect/test"].params["frames"] == 100
    assert steps["collect/test"].params["seed"] != steps["collect/train"].params["seed"]
    train = steps["train/shift=+50"]
    assert train.params["dataset"]["label_shift"] == 1 and train.params["dataset"]["frames"] == 1
    assert train.params["split"] == {"kind": "random", "val_fraction": 0.2, "seed": 0}
    assert train.params["train"]["threads"] == 1 and train.deps == {
        "data0": "collect/train",
        "clean0": "clean/train",
    }
    spec = steps["search/shift=+50/compute=74/pipelined"].params["spec"]
    assert (spec["delay_ms"], spec["compute_ms"], spec["pipelined"]) == (50.0, 24.0, True)
    assert (spec["laps_per_step"], spec["final_laps"]) == (1, 1)  # scaled by 0.5, at least one
    assert steps["offpolicy/shift=0"].deps == {
        "model": "train/shift=0",
        "test": "collect/test",
        "test_clean": "clean/test",
    }
    order = list(steps)
    assert (
        order.index("train/shift=+50")
        < order.index("offpolicy/shift=0")
        < order.index("search/shift=0/compute=24/one-frame")
    )


def test_a_changed_field_recomputes_only_the_steps_that_read_it() -> None:
    cfg = small_config()
    before = hashes(delay.build_steps(cfg))
    changed = {
        "search": lambda: small_config(
            search={"start": 0.3, "step": 0.1, "laps_per_step": 1, "final_laps": 3}
        ),
        "test": lambda: small_config(test_frames=240),
        "train": lambda: small_config(train={"max_epochs": 2, "patience": 1}),
    }
    for name, make in changed.items():
        after = hashes(delay.build_steps(make()))
        moved = {k for k in before if before[k] != after[k]}
        if name == "search":
            assert moved == {k for k in before if k.startswith("search/")}
        elif name == "test":
            assert moved == {"collect/test", "clean/test", "offpolicy/shift=0", "offpolicy/shift=+50"}
        else:
            assert moved == {k for k in before if k.split("/")[0] in ("train", "offpolicy", "search")}


def test_a_computation_time_below_the_nominal_compute_is_refused() -> None:
    with pytest.raises(StudyConfigError, match="below the nominal compute"):
        delay.build_steps(small_config(compute_ms_list=[10, 24]))


def test_the_quick_config_keeps_every_shift_computation_time_and_mode() -> None:
    from study.config import quick_config

    q = quick_config("delay")
    full = DelayStudyConfig()
    assert isinstance(q, DelayStudyConfig)
    assert (q.shifts_ms, q.compute_ms_list, q.pipelined) == (
        full.shifts_ms,
        full.compute_ms_list,
        full.pipelined,
    )
    assert isinstance(q.search, SearchSettings) and isinstance(q.train, TrainSettings)


# ---- end to end --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_tiny_delay_study_end_to_end(tmp_path: Path) -> None:
    from study.executors import LocalExecutor
    from study.run import run_study

    cfg = small_config()
    ex = LocalExecutor(2)
    try:
        run = run_study(cfg, tmp_path / "study", ex, bars=False)
    finally:
        ex.close()
    rep = tmp_path / "study" / "report"
    stems = [
        "data",
        "data.paper",
        "data-teacher-turns",
        "offpolicy-mae",
        "table6-task-performed",
        "table6-task-performed.paper",
        "table7-fastest-lap",
        "table7-fastest-lap.paper",
        "appendix-fastest-lap",
        "appendix-fastest-lap.paper",
        "search-detail-one-frame",
        "search-turn-margins",
    ]
    for stem in stems:
        for ext in ("md", "csv", "json"):
            assert (rep / "tables" / f"{stem}.{ext}").is_file(), f"{stem}.{ext}"
    for plot in ("lap-time-vs-delay.png", "offpolicy-mae.png"):
        assert (rep / "plots" / plot).stat().st_size > 1000
    found = json.loads((rep / "findings.json").read_text())
    assert [f["claim"] for f in found] == list(delay.CLAIMS.values())
    assert all(f["verdict"] in ("holds", "does not hold", "undecided") and f["detail"] for f in found)
    json.loads((rep / "report.json").read_text())  # strict JSON: no inf or NaN anywhere

    # numbers read back from the step results
    out = run.outputs
    collect = out["collect/train"].result
    data = json.loads((rep / "tables" / "data.json").read_text())["rows"][0]
    assert data["frames"] == collect["frames"] == 600
    assert data["lap mean s"] == collect["lap_time_mean_s"]
    thr = collect["lap_time_mean_s"] + 2 * collect["lap_time_sd_s"]
    assert run.report.data["threshold_s"] == pytest.approx(thr)
    with open(rep / "tables" / "appendix-fastest-lap.csv", encoding="utf-8") as f:
        laps = {r["computation time"]: r for r in csv.DictReader(f)}
    for s, col in ((0, "no shift"), (50, "+50 ms")):
        for c in (24, 74):
            res = out[f"search/shift={delay.shift_key(s)}/compute={c}/one-frame"].result
            used = res["probes"][-1] if res["probes"] else res["search"]
            lap = used["fastest_safe_lap_s"]
            assert laps[f"{c} ms"][col] == ("∞" if lap is None else str(round(lap, 3)))
            if res["search"]["fastest_safe_lap_s"] is None:  # a ∞ is probed above and below the start
                starts = [p["spec"]["start"] for p in res["probes"]]
                assert starts and starts[0] > cfg.search.start
                if lap is None:  # every start up to the limit, then every pace down to the floor
                    assert starts == [0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 0.2, delay._probe_floor()]
    off = json.loads((rep / "tables" / "offpolicy-mae.json").read_text())["rows"]
    for row, s in zip(off, (0, 50), strict=True):
        r = out[f"offpolicy/shift={delay.shift_key(s)}"].result
        assert (
            row["test MAE"] == r["test_mae"]
            and row["val MAE"] == out[f"train/shift={delay.shift_key(s)}"].result["metrics"]["val_mae"]
        )
        assert r["test_samples"] > 0
    assert off[0]["test MAE of the present steering"] == 0.0  # the unshifted label is the present steering
    assert off[1]["test MAE of the present steering"] > 0.0
