"""`drivelab study delay`: label shifting against computational delay (the paper's Tables 6-7 and appendix).

The steps (``build_steps``), each cut from the config so a changed field recomputes only what reads it:

``collect/train``, ``collect/test``   the simulator's expert at its expert regime (8.33 s laps), two
        seeds: the training data (`train_frames`) and the separate test set (`test_frames`); steps.collect.
``clean/train``, ``clean/test``       Donkey's cleaning: the 5 s before each wall hit erased (steps.clean).
``teacher/turns``                     the expert's per-turn peak steering and turn-in point against the fast
        regime's (``study.delay_eval.teacher_turns``): the task, per turn, beside the data.
``train/shift=+50``                   one single-frame model per label shift (``steps.train``: the paper's
        "linear" Donkey net on a random 80/20 split; labels recorded `shift` ms after the frame).
``offpolicy/shift=+50``               its MAE on the test set, labels shifted the same way, and on its
        validation split (``delay_eval.offpolicy``).
``search/shift=+50/compute=74/one-frame``   the fastest-safe-lap search of that model at that computation time
        (nominal compute `compute_ms` plus an artificial delay of the rest) and decision mode
        (``delay_eval.search_cell``: ``steps.search``, and, when it gives ∞, probes at faster starts and at
        slower paces down to a slow floor, so a ∞ is never an artifact of where the search started).

The report (``build_report``): the data and the threshold of "the task" (the training data's measured flying
laps, mean + 2 sd, beside the paper's 8.33 + 2·0.41 s), the off-policy MAE per shift, Table 6 (task
performed), Table 7 and the appendix (fastest safe lap, ∞ where no clean lap), the same for pipelined
decisions (the paper's future work), every search's steps, choice and per-turn wall margins, a plot of lap
time against computation time per shift, and one Finding per claim of the paper, judged by the rule written
beside it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from study.config import DelayStudyConfig
from study.errors import StudyConfigError, StudyError
from study.graph import Step, StepOutput
from study.report import Finding, Report, Section
from trainer.reports import Table

# ---- the paper's numbers, as data -------------------------------------------------------------------------

PAPER_COMPUTE_MS: tuple[float, ...] = (24.0, 49.0, 74.0, 99.0, 124.0)
PAPER_SHIFTS_MS: tuple[int, ...] = (-100, -50, 0, 50, 100, 150, 200)
INF = math.inf
# The appendix table (Table 7 is its columns 0..200 ms): fastest safe lap in s, ∞ = no clean lap at any speed.
PAPER_FASTEST_LAP_S: dict[float, tuple[float, ...]] = {
    24.0: (10.3, 9.3, 8.5, 7.4, INF, INF, INF),
    49.0: (11.9, 9.7, 8.6, 7.8, 8.0, INF, INF),
    74.0: (13.2, 11.8, 10.1, 9.1, 8.5, INF, INF),
    99.0: (16.2, 13.8, 11.5, 10.5, 9.4, 8.1, INF),
    124.0: (17.5, 13.7, 12.5, 11.3, 10.6, 9.1, INF),
}
# Table 6: the label shifts (ms) performing the task (a fastest safe lap within mean + 2 sd) per compute time.
PAPER_TASK_PERFORMED: dict[float, tuple[int, ...]] = {
    24.0: (0, 50),
    49.0: (0, 50, 100),
    74.0: (50, 100),
    99.0: (150,),
    124.0: (150,),
}
PAPER_TABLE6_SHIFTS: tuple[int, ...] = (0, 50, 100, 150, 200)
PAPER_DATA = {
    "lap_time_s": 8.33,
    "lap_time_sd_s": 0.414,
    "train_frames": 46620,
    "val_frames": 11655,
    "test_frames": 46000,
}
PAPER_THRESHOLD_S = 8.33 + 2 * 0.41  # the paper's "8.33 + 2 · 0.41 seconds"

# ---- method constants (not fitted to any table) ------------------------------------------------------------

ERASE_BEFORE_S = 5.0  # Donkey's default: the frames of the 5 s before a wall hit are erased
HOLD_S = 1.0  # and those of the second after it (steps.clean's default)
TEACHER_REFERENCE = "fast"  # the per-turn steering of the expert regime is shown against the fast regime's
ARCHITECTURE = "linear"  # the paper's single-frame Donkey net: "the only model type in the study of delays"
MODES = {False: "one-frame", True: "pipelined"}
SIGNIFICANCE_SE = 2.0  # two lap-time means differ when they are this many standard errors apart


def _probe_floor() -> float:
    """The slowest throttle of the measured throttle/lap-time table (0.15: ~70 s laps on tartu17)."""
    from drivelab.sim.run import THROTTLE_LAP_TIMES

    return min(t for t, _ in THROTTLE_LAP_TIMES)


def _resolution_text(step: float, threshold_s: float | None) -> str:
    """How much lap time one throttle step is near the task's pace, from the measured throttle table."""
    import numpy as np

    from drivelab.sim.run import THROTTLE_LAP_TIMES

    if threshold_s is None:
        return "(no task threshold to place it)."
    table = sorted(THROTTLE_LAP_TIMES)
    throttles = np.array([t for t, _ in table])
    logs = np.log([lap for _, lap in table])  # falls with throttle
    at = float(np.interp(math.log(threshold_s), logs[::-1], throttles[::-1]))  # the task's throttle

    def lap_at(t: float) -> float:
        return math.exp(float(np.interp(t, throttles, logs)))

    ratio = lap_at(at - step / 2) / lap_at(at + step / 2)
    return (
        f"near the task's {threshold_s:.2f} s (teacher throttle {at:.2f}), one step of {step:g} changes the "
        f"teacher's constant-throttle lap by about {100 * (ratio - 1):.0f} % "
        "(drivelab.sim.run.THROTTLE_LAP_TIMES)."
    )


# ---- keys --------------------------------------------------------------------------------------------------


def shift_key(shift_ms: int) -> str:
    return "0" if shift_ms == 0 else f"{shift_ms:+d}"


def compute_key(compute_ms: float) -> str:
    return f"{compute_ms:g}"


def shift_column(shift_ms: int) -> str:
    """A table column of a label shift, as the paper heads it ("no shift", "+50 ms", "-100 ms")."""
    return "no shift" if shift_ms == 0 else f"{shift_ms:+d} ms"


def train_key(shift_ms: int) -> str:
    return f"train/shift={shift_key(shift_ms)}"


def offpolicy_key(shift_ms: int) -> str:
    return f"offpolicy/shift={shift_key(shift_ms)}"


def search_key(shift_ms: int, compute_ms: float, pipelined: bool) -> str:
    return f"search/shift={shift_key(shift_ms)}/compute={compute_key(compute_ms)}/{MODES[pipelined]}"


COLLECT_TRAIN, COLLECT_TEST = "collect/train", "collect/test"
CLEAN_TRAIN, CLEAN_TEST = "clean/train", "clean/test"
TEACHER_TURNS = "teacher/turns"


# ---- the steps ---------------------------------------------------------------------------------------------


def dataset_params(shift_ms: int) -> dict[str, Any]:
    """The trainer's DatasetConfig of a label shift, single-frame, no crop (the paper's 120-row input)."""
    from trainer.datasets import DatasetConfig
    from trainer.errors import DatasetError

    try:
        return asdict(DatasetConfig.with_shift_ms(float(shift_ms), frames=1))
    except DatasetError as exc:
        raise StudyConfigError(f"shifts_ms: {exc}") from None


def build_steps(cfg: DelayStudyConfig) -> list[Step]:
    """Every step of the study (module docstring), slow independent ones first."""
    bad = [c for c in cfg.compute_ms_list if c < cfg.compute_ms]
    if bad:
        raise StudyConfigError(
            f"compute_ms_list: {bad} is below the nominal compute time compute_ms = {cfg.compute_ms:g} ms "
            "(a computation time is the compute plus an artificial delay of at least 0)"
        )
    if len(set(cfg.compute_ms_list)) != len(cfg.compute_ms_list):
        raise StudyConfigError("compute_ms_list: computation times repeat")
    world = {"track": cfg.track, "variance": cfg.variance, "compute_ms": cfg.compute_ms}
    collect = {"driver": "expert", "speed": "expert", "speed_label": "expert", **world}
    steps: list[Step] = [
        Step(
            COLLECT_TRAIN,
            "collect",
            "study.steps:collect",
            {**collect, "seed": cfg.seed, "frames": cfg.frames(cfg.train_frames), "name": "delay train"},
            weight=cfg.train_frames / max(cfg.test_frames, 1),
        ),
        Step(
            COLLECT_TEST,
            "collect",
            "study.steps:collect",
            {
                **collect,
                "seed": (cfg.seed + 1) % 2**31,  # another seed: another drive, another world's draws
                "frames": cfg.frames(cfg.test_frames),
                "name": "delay test",
            },
        ),
        Step(
            CLEAN_TRAIN,
            "collect",
            "study.steps:clean",
            {"erase_before_s": ERASE_BEFORE_S, "hold_s": HOLD_S},
            {"data": COLLECT_TRAIN},
            weight=0.05,
        ),
        Step(
            CLEAN_TEST,
            "collect",
            "study.steps:clean",
            {"erase_before_s": ERASE_BEFORE_S, "hold_s": HOLD_S},
            {"data": COLLECT_TEST},
            weight=0.05,
        ),
    ]
    train_settings = {**cfg.train.model_dump(mode="json"), "threads": cfg.threads, "seed": cfg.seed}
    for s in cfg.shifts_ms:
        steps.append(
            Step(
                train_key(s),
                "train",
                "study.steps:train",
                {
                    "architecture": ARCHITECTURE,
                    "dataset": dataset_params(s),
                    "split": {"kind": "random", "val_fraction": cfg.val_fraction, "seed": cfg.seed},
                    "train": train_settings,
                    "speed_label": "expert",
                    "name": f"delay-shift{s}ms",  # a model id: no "+"
                },
                {"data0": COLLECT_TRAIN, "clean0": CLEAN_TRAIN},
            )
        )
    steps.append(
        Step(
            TEACHER_TURNS,
            "collect",
            "study.delay_eval:teacher_turns",
            {
                "reference": TEACHER_REFERENCE,
                "speed": "expert",
                "track": cfg.track,
                "seed": cfg.seed,
                "compute_ms": cfg.compute_ms,
            },
            weight=0.05,
        )
    )
    for s in cfg.shifts_ms:
        steps.append(
            Step(
                offpolicy_key(s),
                "offpolicy",
                "study.delay_eval:offpolicy",
                {"dataset": dataset_params(s), "threads": cfg.threads},
                {"model": train_key(s), "test": COLLECT_TEST, "test_clean": CLEAN_TEST},
            )
        )
    floor = _probe_floor()
    for s in cfg.shifts_ms:
        for p in cfg.pipelined:
            for c in cfg.compute_ms_list:
                steps.append(
                    Step(
                        search_key(s, c, p),
                        "search",
                        "study.delay_eval:search_cell",
                        {"spec": search_spec(cfg, s, c, p), "floor": floor},
                        {"model": train_key(s)},
                    )
                )
    return steps


def search_spec(cfg: DelayStudyConfig, shift_ms: int, compute_ms: float, pipelined: bool) -> dict[str, Any]:
    """The SearchSpec (without its pilot: the model dependency's) of one cell."""
    return {
        "variable": "throttle",
        "start": cfg.search.start,
        "step": cfg.search.step,
        "limit": cfg.search.limit,
        "laps_per_step": cfg.laps(cfg.search.laps_per_step),
        "regular_hits": cfg.search.regular_hits,
        "final_laps": cfg.laps(cfg.search.final_laps),
        "delay_ms": round(compute_ms - cfg.compute_ms, 6),
        "compute_ms": cfg.compute_ms,
        "pipelined": pipelined,
        "track": cfg.track,
        "seed": cfg.seed,
        "variance": cfg.variance,
        "name": f"delay shift {shift_key(shift_ms)} ms, {compute_key(compute_ms)} ms, {MODES[pipelined]}",
    }


# ---- a cell of the tables ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One model × computation time × mode: what its search found."""

    shift_ms: int
    compute_ms: float
    mode: str
    lap_s: float | None  # the fastest safe lap; None = ∞ (no clean lap)
    lap_sd_s: float | None  # sd of the final run's clean laps
    clean_laps: int  # in the final run
    laps: int  # counted laps of the final run
    hits: int  # wall hits in the final run's counted laps
    chosen: float | None  # the throttle of the final run; None: no safe pace
    start: float  # the first search's start throttle
    probed: str  # "" (no probe needed), "above" / "below" (a safe pace found there), "none" (∞ in the range)
    steps: list[tuple[float, str]] = field(default_factory=list)  # (throttle, verdict) of every step tried
    turns: list[dict[str, Any]] = field(default_factory=list)  # TurnSummary dicts (final run, else the steps)
    stop_reason: str = ""

    @property
    def se_s(self) -> float:
        """Standard error of the mean lap (0 with fewer than two clean laps)."""
        if self.lap_sd_s is None or self.clean_laps < 2:
            return 0.0
        return self.lap_sd_s / math.sqrt(self.clean_laps)


def _clean_lap_sd(final: Mapping[str, Any] | None) -> float | None:
    if not final:
        return None
    times = [float(lap["lap_time_s"]) for lap in final.get("laps", []) if lap.get("clean")]
    if len(times) < 2:
        return None
    mean = math.fsum(times) / len(times)
    return math.sqrt(math.fsum((t - mean) ** 2 for t in times) / (len(times) - 1))


def _turns_of(search: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Per-turn margins: the final run's summary, else summed over the search steps' counted laps."""
    final = search.get("final")
    if final and final.get("turns"):
        return list(final["turns"])
    from drivelab.core.runs import LapResult, turn_summary

    laps = [LapResult.model_validate(lap) for st in search.get("steps", []) for lap in st.get("laps", [])]
    return [t.model_dump(mode="json") for t in turn_summary(laps)]


def cell_of(result: Mapping[str, Any], shift_ms: int, compute_ms: float, mode: str) -> Cell:
    """A Cell from a search_cell step's result: its search, or, when it has probes, its last probe (the first
    that found a safe pace, else the slowest)."""
    first = result["search"]
    probes = list(result.get("probes") or [])
    used = probes[-1] if probes else first
    final = used.get("final")
    steps = [(float(st["value"]), str(st["verdict"])) for r in [first, *probes] for st in r.get("steps", [])]
    lap = used.get("fastest_safe_lap_s")
    probed = ""
    if probes:
        found = used.get("fastest_safe_lap_s") is not None
        above = float(used["spec"]["start"]) > float(first["spec"]["start"])
        probed = "none" if not found else ("above" if above else "below")
    reason = str(first.get("stop_reason", ""))
    if probes:
        reason += f"; probed {len(probes)} other start(s), the last {used['spec']['start']:g}: "
        reason += str(used.get("stop_reason", ""))
    return Cell(
        shift_ms=shift_ms,
        compute_ms=compute_ms,
        mode=mode,
        lap_s=float(lap) if lap is not None and math.isfinite(float(lap)) else None,
        lap_sd_s=_clean_lap_sd(final),
        clean_laps=int(final["clean_laps"]) if final else 0,
        laps=len(final["laps"]) if final else 0,
        hits=int(final["infractions"]) if final else 0,
        chosen=used.get("chosen_value"),
        start=float(first["spec"]["start"]),
        probed=probed,
        steps=steps,
        turns=_turns_of(used),
        stop_reason=reason,
    )


Grid = dict[tuple[int, float], Cell]  # (shift, compute) -> cell, one mode


def grids_of(cfg: DelayStudyConfig, outputs: Mapping[str, StepOutput]) -> dict[str, Grid]:
    """Every cell found in the outputs, by mode name."""
    out: dict[str, Grid] = {}
    for p in cfg.pipelined:
        grid: Grid = {}
        for s in cfg.shifts_ms:
            for c in cfg.compute_ms_list:
                o = outputs.get(search_key(s, c, p))
                if o is not None:
                    grid[(s, c)] = cell_of(o.result, s, c, MODES[p])
        out[MODES[p]] = grid
    return out


# ---- comparisons and the task ------------------------------------------------------------------------------


def compare(a: Cell, b: Cell) -> int:
    """-1 when a is faster than b, +1 when slower, 0 when they cannot be told apart: ∞ is slower than any lap,
    two ∞ are equal, and two lap times differ when they are more than SIGNIFICANCE_SE standard errors of
    their difference apart (the final runs' clean-lap spreads)."""
    if a.lap_s is None or b.lap_s is None:
        return (a.lap_s is None) - (b.lap_s is None)
    tol = SIGNIFICANCE_SE * math.hypot(a.se_s, b.se_s)
    if a.lap_s < b.lap_s - tol:
        return -1
    if a.lap_s > b.lap_s + tol:
        return 1
    return 0


def performed(cell: Cell | None, threshold_s: float) -> bool | None:
    """Whether the cell performs the task: a fastest safe lap no slower than the threshold (None: no cell)."""
    if cell is None:
        return None
    return cell.lap_s is not None and cell.lap_s <= threshold_s


def lap_text(lap: float | None) -> str:
    return "∞" if lap is None or not math.isfinite(lap) else f"{lap:.2f} s"


def _lap_value(cell: Cell | None) -> float | str:
    if cell is None:
        return "n/a"
    return "∞" if cell.lap_s is None else round(cell.lap_s, 3)


# ---- the findings ------------------------------------------------------------------------------------------

CLAIMS = {
    "unshifted_24_49": "the unshifted model performs the task at 24 and 49 ms",
    "unshifted_fails_74": "the unshifted model fails from 74 ms",
    "shift50_never_worse": "a 50 ms shift is never worse than none",
    "larger_shifts_extend": "larger shifts extend the tolerable delay",
    "slow_down_with_delay": "every model must slow down as the delay grows",
    "past_labels_slower": "past-label models are slower than the unshifted one",
    "shift50_24_fastest": "the 50 ms model at 24 ms is the fastest of all and faster than the training mean",
    "shift200_never": "the 200 ms model never performs the task",
}


def _computes(grid: Grid) -> list[float]:
    return sorted({c for _, c in grid})


def _shifts(grid: Grid) -> list[int]:
    return sorted({s for s, _ in grid})


def tolerable_compute(grid: Grid, shift_ms: int, threshold_s: float) -> float | None:
    """The largest computation time at which the model of `shift_ms` performs the task (None: at none)."""
    ok = [c for (s, c), cell in grid.items() if s == shift_ms and performed(cell, threshold_s)]
    return max(ok) if ok else None


def _f_unshifted_24_49(grid: Grid, thr: float) -> Finding:
    claim = CLAIMS["unshifted_24_49"]
    cells = [grid.get((0, c)) for c in (24.0, 49.0)]
    if any(c is None for c in cells):
        return Finding(claim, None, "the grid has no unshifted model at 24 and 49 ms")
    got = [performed(c, thr) for c in cells]
    detail = ", ".join(
        f"{c.compute_ms:g} ms: {lap_text(c.lap_s)} ({'within' if ok else 'over'} {thr:.2f} s)"
        for c, ok in zip(cells, got, strict=True)
        if c is not None
    )
    return Finding(claim, all(got), detail)


def _f_unshifted_fails_74(grid: Grid, thr: float) -> Finding:
    claim = CLAIMS["unshifted_fails_74"]
    cells = [grid[(0, c)] for c in _computes(grid) if c >= 74.0 and (0, c) in grid]
    if not cells:
        return Finding(claim, None, "the grid has no unshifted model at 74 ms or more")
    fails = [not performed(c, thr) for c in cells]
    detail = ", ".join(f"{c.compute_ms:g} ms: {lap_text(c.lap_s)}" for c in cells)
    return Finding(claim, all(fails), f"{detail} against the task's {thr:.2f} s")


def _f_shift50_never_worse(grid: Grid) -> Finding:
    claim = CLAIMS["shift50_never_worse"]
    pairs = [(grid[(50, c)], grid[(0, c)]) for c in _computes(grid) if (50, c) in grid and (0, c) in grid]
    if not pairs:
        return Finding(claim, None, "the grid has no 0 and 50 ms models at one computation time")
    if all(a.lap_s is None and b.lap_s is None for a, b in pairs):  # ∞ against ∞ everywhere says nothing
        return Finding(claim, None, "neither model drives a clean lap at any computation time (∞ vs ∞)")
    worse = [a for a, b in pairs if compare(a, b) > 0]
    parts = [f"{a.compute_ms:g} ms: {lap_text(a.lap_s)} vs {lap_text(b.lap_s)}" for a, b in pairs]
    head = f"worse at {len(worse)} of {len(pairs)} computation times" if worse else "never worse"
    return Finding(claim, not worse, f"{head} (50 ms vs no shift: {'; '.join(parts)})")


def _f_larger_shifts_extend(grid: Grid, thr: float) -> Finding:
    claim = CLAIMS["larger_shifts_extend"]
    shifts = [s for s in _shifts(grid) if 0 <= s <= 150]
    if 0 not in shifts or len(shifts) < 2:
        return Finding(claim, None, "the grid needs the unshifted model and a future shift up to 150 ms")
    tol = [tolerable_compute(grid, s, thr) for s in shifts]
    rank = [-math.inf if t is None else t for t in tol]
    monotone = all(b >= a for a, b in itertools.pairwise(rank))
    grows = rank[-1] > rank[0]
    text = ", ".join(
        f"{shift_column(s)}: {'none' if t is None else f'{t:g} ms'}" for s, t in zip(shifts, tol, strict=True)
    )
    why = (
        "never shrinks and grows"
        if monotone and grows
        else ("does not grow overall" if monotone else "shrinks between neighbouring shifts")
    )
    return Finding(claim, monotone and grows, f"largest computation time performing the task: {text} ({why})")


def _f_slow_down(grid: Grid) -> Finding:
    claim = CLAIMS["slow_down_with_delay"]
    informative = 0
    bad: list[str] = []
    for s in _shifts(grid):
        cells = [grid[(s, c)] for c in _computes(grid) if (s, c) in grid]
        first = next((i for i, c in enumerate(cells) if c.lap_s is not None), None)
        if first is None or first == len(cells) - 1:
            continue  # never drives, or only at its longest computation time: nothing to compare
        informative += 1
        run = cells[first:]
        faster = [(a, b) for a, b in itertools.pairwise(run) if compare(b, a) < 0]
        if faster:
            bad.extend(
                f"{shift_column(s)} faster at {b.compute_ms:g} ms ({lap_text(b.lap_s)}) than at "
                f"{a.compute_ms:g} ms ({lap_text(a.lap_s)})"
                for a, b in faster
            )
        elif compare(run[-1], run[0]) <= 0:
            bad.append(
                f"{shift_column(s)} no slower at {run[-1].compute_ms:g} ms ({lap_text(run[-1].lap_s)}) "
                f"than at {run[0].compute_ms:g} ms ({lap_text(run[0].lap_s)})"
            )
    if not informative:
        return Finding(claim, None, "no model drives at two computation times")
    if bad:
        return Finding(claim, False, f"{len(bad)} exception(s) among {informative} models: " + "; ".join(bad))
    return Finding(
        claim, True, f"all {informative} models that drive at two or more computation times slow down"
    )


def _f_past_slower(grid: Grid) -> Finding:
    claim = CLAIMS["past_labels_slower"]
    pairs = [
        (grid[(s, c)], grid[(0, c)])
        for s in _shifts(grid)
        if s < 0
        for c in _computes(grid)
        if (s, c) in grid and (0, c) in grid
    ]
    if not pairs:
        return Finding(claim, None, "the grid has no past-label model beside the unshifted one")
    if all(a.lap_s is None and b.lap_s is None for a, b in pairs):  # ∞ against ∞ everywhere says nothing
        return Finding(claim, None, "no past-label model nor the unshifted one drives a clean lap (∞ vs ∞)")
    slower = [compare(a, b) > 0 for a, b in pairs]
    bad = [
        f"{shift_column(a.shift_ms)} at {a.compute_ms:g} ms: {lap_text(a.lap_s)} vs {lap_text(b.lap_s)}"
        for (a, b), ok in zip(pairs, slower, strict=True)
        if not ok
    ]
    detail = f"slower in {sum(slower)} of {len(pairs)} cells"
    if bad:
        detail += " (not slower: " + "; ".join(bad) + ")"
    return Finding(claim, all(slower), detail)


def _f_shift50_fastest(grid: Grid, train_mean_s: float | None) -> Finding:
    claim = CLAIMS["shift50_24_fastest"]
    cell = grid.get((50, 24.0))
    if cell is None:
        return Finding(claim, None, "the grid has no 50 ms model at 24 ms")
    if train_mean_s is None:
        return Finding(claim, None, "the training data has no flying-lap mean")
    others = [c for k, c in grid.items() if k != (50, 24.0)]
    faster = sorted((c for c in others if compare(c, cell) < 0), key=lambda c: c.lap_s or 0.0)
    best = min((c for c in others if c.lap_s is not None), key=lambda c: c.lap_s or 0.0, default=None)
    under = cell.lap_s is not None and cell.lap_s < train_mean_s
    parts = [f"{lap_text(cell.lap_s)} vs the training mean {train_mean_s:.2f} s"]
    if faster:
        f = faster[0]
        parts.append(
            f"{len(faster)} cell(s) faster, the fastest {shift_column(f.shift_ms)} at {f.compute_ms:g} ms "
            f"({lap_text(f.lap_s)})"
        )
    elif best is not None:
        parts.append(
            f"no cell is faster (the next best: {shift_column(best.shift_ms)} at {best.compute_ms:g} ms, "
            f"{lap_text(best.lap_s)})"
        )
    else:
        parts.append("no other cell drives a clean lap")
    return Finding(claim, under and not faster, "; ".join(parts))


def _f_shift200_never(grid: Grid, thr: float) -> Finding:
    claim = CLAIMS["shift200_never"]
    cells = [grid[(200, c)] for c in _computes(grid) if (200, c) in grid]
    if not cells:
        return Finding(claim, None, "the grid has no 200 ms model")
    ok = [c for c in cells if performed(c, thr)]
    detail = ", ".join(f"{c.compute_ms:g} ms: {lap_text(c.lap_s)}" for c in cells)
    return Finding(claim, not ok, f"{detail} against the task's {thr:.2f} s")


def findings(grid: Grid, threshold_s: float | None, train_mean_s: float | None) -> list[Finding]:
    """Every claim of the paper judged on one mode's grid by its rule (the functions above); the claims about
    the task are undecided without a task threshold (training data without a flying-lap mean and sd)."""
    no = "the training data has no flying-lap mean and sd: no task threshold"

    def task(key: str, rule: Any) -> Finding:
        return rule(grid, threshold_s) if threshold_s is not None else Finding(CLAIMS[key], None, no)

    return [
        task("unshifted_24_49", _f_unshifted_24_49),
        task("unshifted_fails_74", _f_unshifted_fails_74),
        _f_shift50_never_worse(grid),
        task("larger_shifts_extend", _f_larger_shifts_extend),
        _f_slow_down(grid),
        _f_past_slower(grid),
        _f_shift50_fastest(grid, train_mean_s),
        task("shift200_never", _f_shift200_never),
    ]


# ---- tables ------------------------------------------------------------------------------------------------

COMPUTE_COL = "computation time"


def _row_head(c: float) -> str:
    return f"{c:g} ms"


def task_table(
    grid: Grid, shifts: Sequence[int], computes: Sequence[float], threshold_s: float | None, title: str
) -> Table:
    """Table 6's layout: "+" where the cell performs the task, "" where not, "n/a" where there is no cell."""
    cols = [COMPUTE_COL, *[shift_column(s) for s in shifts]]
    rows = []
    for c in computes:
        row: dict[str, Any] = {COMPUTE_COL: _row_head(c)}
        for s in shifts:
            cell = grid.get((s, c))
            if cell is None or threshold_s is None:
                row[shift_column(s)] = "n/a"
            else:
                row[shift_column(s)] = "+" if performed(cell, threshold_s) else ""
        rows.append(row)
    return Table(title, cols, rows)


def lap_table(grid: Grid, shifts: Sequence[int], computes: Sequence[float], title: str) -> Table:
    """Table 7's layout: the fastest safe lap in s, "∞" where no clean lap, "n/a" where there is no cell."""
    cols = [COMPUTE_COL, *[shift_column(s) for s in shifts]]
    rows = []
    for c in computes:
        row: dict[str, Any] = {COMPUTE_COL: _row_head(c)}
        for s in shifts:
            row[shift_column(s)] = _lap_value(grid.get((s, c)))
        rows.append(row)
    return Table(title, cols, rows)


def paper_task_table() -> Table:
    cols = [COMPUTE_COL, *[shift_column(s) for s in PAPER_TABLE6_SHIFTS]]
    rows = [
        {COMPUTE_COL: _row_head(c), **{shift_column(s): "+" if s in ok else "" for s in PAPER_TABLE6_SHIFTS}}
        for c, ok in PAPER_TASK_PERFORMED.items()
    ]
    return Table("The paper's Table 6: task performed (+)", cols, rows)


def paper_lap_table(shifts: Sequence[int], title: str) -> Table:
    cols = [COMPUTE_COL, *[shift_column(s) for s in shifts]]
    rows = []
    for c, laps in PAPER_FASTEST_LAP_S.items():
        by = dict(zip(PAPER_SHIFTS_MS, laps, strict=True))
        rows.append({COMPUTE_COL: _row_head(c), **{shift_column(s): _paper_lap(by[s]) for s in shifts}})
    return Table(title, cols, rows)


def _paper_lap(v: float) -> float | str:
    return "∞" if math.isinf(v) else v


def detail_table(grid: Grid, title: str) -> Table:
    """Every cell's search: steps and verdicts, chosen throttle, final run, per-turn minimum margins."""
    cols = [
        "label shift",
        COMPUTE_COL,
        "mode",
        "start",
        "steps (throttle verdict)",
        "probed",
        "chosen throttle",
        "final laps",
        "clean laps",
        "wall hits",
        "fastest safe lap s",
        "lap sd s",
        "min margin cm per turn",
        "turn hits",
        "stop reason",
    ]
    rows = []
    for (s, c), cell in sorted(grid.items()):
        rows.append(
            {
                "label shift": shift_column(s),
                COMPUTE_COL: _row_head(c),
                "mode": cell.mode,
                "start": cell.start,
                "steps (throttle verdict)": " ".join(f"{v:g}:{verdict}" for v, verdict in cell.steps),
                "probed": {
                    "": "no",
                    "above": "safe pace above the start",
                    "below": "safe pace below the start",
                    "none": "no safe pace in the range",
                }[cell.probed],
                "chosen throttle": cell.chosen if cell.chosen is not None else "none",
                "final laps": cell.laps,
                "clean laps": cell.clean_laps,
                "wall hits": cell.hits,
                "fastest safe lap s": _lap_value(cell),
                "lap sd s": round(cell.lap_sd_s, 4) if cell.lap_sd_s is not None else "",
                "min margin cm per turn": " ".join(
                    f"{t['turn']}{t['direction'][0].upper()}:{float(t['min_margin_cm']):.1f}"
                    for t in cell.turns
                ),
                "turn hits": " ".join(f"{t['turn']}:{int(t['hits'])}" for t in cell.turns),
                "stop reason": cell.stop_reason,
            }
        )
    return Table(title, cols, rows)


def turns_table(grids: Mapping[str, Grid]) -> Table:
    """Long form: one row per cell and turn, the wall margins beside the hits."""
    cols = [
        "mode",
        "label shift",
        COMPUTE_COL,
        "turn",
        "direction",
        "laps",
        "hits",
        "min margin cm",
        "mean margin cm",
        "max inside cm",
        "max outside cm",
    ]
    rows = []
    for mode, grid in grids.items():
        for (s, c), cell in sorted(grid.items()):
            for t in cell.turns:
                rows.append(
                    {
                        "mode": mode,
                        "label shift": shift_column(s),
                        COMPUTE_COL: _row_head(c),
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
    return Table("Per-turn wall margins of every cell's final run (else its search steps)", cols, rows)


def offpolicy_table(cfg: DelayStudyConfig, outputs: Mapping[str, StepOutput]) -> Table:
    cols = [
        "label shift",
        "train samples",
        "val samples",
        "val MAE",
        "val MAE of the mean",
        "test samples",
        "test MAE",
        "test MAE of the mean",
        "test MAE of the present steering",
        "learnt",
        "best epoch",
        "epochs run",
    ]
    rows = []
    for s in cfg.shifts_ms:
        o = outputs.get(offpolicy_key(s))
        if o is None:
            continue
        r = o.result
        rows.append(
            {
                "label shift": shift_column(s),
                "train samples": r.get("train_samples"),
                "val samples": r.get("val_samples"),
                "val MAE": r.get("val_mae"),
                "val MAE of the mean": r.get("val_mae_mean_baseline"),
                "test samples": r.get("test_samples"),
                "test MAE": r.get("test_mae"),
                "test MAE of the mean": r.get("test_mae_mean_baseline"),
                "test MAE of the present steering": r.get("test_mae_present_steering"),
                "learnt": _learnt(r),
                "best epoch": r.get("best_epoch"),
                "epochs run": r.get("epochs_run"),
            }
        )
    return Table("Off-policy MAE of each label-shifted model (labels shifted as it was trained)", cols, rows)


LEARNT_RATIO = 0.9  # a validation MAE within 10 % of always answering the mean is reported as "barely"


def _learnt(r: Mapping[str, Any]) -> str:
    """The validation MAE against always answering the training mean: "no" when it does not beat it (the
    trainer's own check), "barely" within 10 % of it (a net still on the predict-the-mean plateau), "yes"."""
    val, base = r.get("val_mae"), r.get("val_mae_mean_baseline")
    if val is None or base is None or not base:
        return "n/a"
    ratio = float(val) / float(base)
    return "no" if ratio >= 1.0 else ("barely" if ratio >= LEARNT_RATIO else "yes")


def not_learnt(cfg: DelayStudyConfig, outputs: Mapping[str, StepOutput]) -> list[int]:
    """The shifts whose model's validation MAE is no better (or barely better) than the training mean's."""
    out = []
    for s in cfg.shifts_ms:
        o = outputs.get(offpolicy_key(s))
        if o is not None and _learnt(o.result) in ("no", "barely"):
            out.append(s)
    return out


@dataclass(frozen=True)
class TaskThreshold:
    """The task: a fastest safe lap within the training data's mean flying lap + 2 sd."""

    mean_s: float | None
    sd_s: float | None

    @property
    def threshold_s(self) -> float | None:
        if self.mean_s is None or self.sd_s is None:
            return None
        return self.mean_s + 2.0 * self.sd_s


def task_threshold(outputs: Mapping[str, StepOutput]) -> TaskThreshold:
    o = outputs.get(COLLECT_TRAIN)
    if o is None:
        return TaskThreshold(None, None)
    mean, sd = o.result.get("lap_time_mean_s"), o.result.get("lap_time_sd_s")
    return TaskThreshold(float(mean) if mean is not None else None, float(sd) if sd is not None else None)


def data_table(outputs: Mapping[str, StepOutput]) -> Table:
    cols = [
        "set",
        "frames",
        "erased",
        "kept",
        "flying laps",
        "lap mean s",
        "lap sd s",
        "wall hits",
    ]
    rows = []
    for name, ck, kk in (("training", COLLECT_TRAIN, CLEAN_TRAIN), ("test", COLLECT_TEST, CLEAN_TEST)):
        c, k = outputs.get(ck), outputs.get(kk)
        if c is None:
            continue
        laps = c.result.get("lap_times_s") or []
        rows.append(
            {
                "set": name,
                "frames": c.result.get("frames"),
                "erased": k.result.get("erased") if k else None,
                "kept": k.result.get("kept") if k else None,
                "flying laps": max(0, len(laps) - 1),
                "lap mean s": c.result.get("lap_time_mean_s"),
                "lap sd s": c.result.get("lap_time_sd_s"),
                "wall hits": c.result.get("infractions"),
            }
        )
    return Table("The expert's data (the simulator's expert regime)", cols, rows)


def paper_data_table() -> Table:
    cols = ["set", "frames", "lap mean s", "lap sd s"]
    rows = [
        {
            "set": "training (80 %)",
            "frames": PAPER_DATA["train_frames"],
            "lap mean s": PAPER_DATA["lap_time_s"],
            "lap sd s": PAPER_DATA["lap_time_sd_s"],
        },
        {
            "set": "validation (20 %)",
            "frames": PAPER_DATA["val_frames"],
            "lap mean s": None,
            "lap sd s": None,
        },
        {"set": "test", "frames": PAPER_DATA["test_frames"], "lap mean s": None, "lap sd s": None},
    ]
    return Table("The paper's data (a human expert)", cols, rows)


def teacher_table(outputs: Mapping[str, StepOutput]) -> Table | None:
    o = outputs.get(TEACHER_TURNS)
    if o is None:
        return None
    ref = o.result.get("reference", TEACHER_REFERENCE)
    cols = [
        "turn",
        "direction",
        "arc starts m",
        f"peak steering {ref} deg",
        "peak steering expert deg",
        f"turn-in {ref} m",
        "turn-in expert m",
        "expert turns in earlier cm",
    ]
    rows = [
        {
            "turn": t["turn"],
            "direction": t["direction"],
            "arc starts m": t["start_s"],
            f"peak steering {ref} deg": t["peak_reference_deg"],
            "peak steering expert deg": t["peak_deg"],
            f"turn-in {ref} m": t["onset_reference_s"],
            "turn-in expert m": t["onset_s"],
            "expert turns in earlier cm": t["earlier_cm"],
        }
        for t in o.result.get("turns", [])
    ]
    return Table(
        f"The expert's task per turn: peak steering and turn-in (half the {ref} peak), expert vs {ref}",
        cols,
        rows,
    )


# ---- plots -------------------------------------------------------------------------------------------------


def plot_laps(path: Path, grids: Mapping[str, Grid], threshold_s: float | None) -> Path:
    """Fastest safe lap against computation time, one line per shift, one panel per mode (+ the paper's)."""
    from trainer.reports import _pyplot

    plt = _pyplot()
    panels: list[tuple[str, dict[int, list[tuple[float, float | None]]]]] = []
    for mode, grid in grids.items():
        lines: dict[int, list[tuple[float, float | None]]] = {}
        for (s, c), cell in sorted(grid.items()):
            lines.setdefault(s, []).append((c, cell.lap_s))
        panels.append((f"here: {mode}", lines))
    paper: dict[int, list[tuple[float, float | None]]] = {}
    for c, laps in PAPER_FASTEST_LAP_S.items():
        for s, v in zip(PAPER_SHIFTS_MS, laps, strict=True):
            paper.setdefault(s, []).append((c, None if math.isinf(v) else v))
    panels.append(("the paper (one frame at a time)", paper))
    finite = [v for _, lines in panels for pts in lines.values() for _, v in pts if v is not None]
    marks = [*finite, PAPER_THRESHOLD_S, *([threshold_s] if threshold_s is not None else [])]
    top, bottom = max(marks) * 1.08, min(marks) * 0.9
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.8), dpi=100, sharey=True)
    axes = list(axes) if len(panels) > 1 else [axes]
    cmap = plt.get_cmap("viridis")
    all_shifts = sorted({s for _, lines in panels for s in lines})
    for ax, (title, lines) in zip(axes, panels, strict=True):
        for s, pts in sorted(lines.items()):
            k = all_shifts.index(s)
            color = cmap(k / max(1, len(all_shifts) - 1))
            xs = [c for c, _ in pts]
            ys = [v if v is not None else math.nan for _, v in pts]
            ax.plot(xs, ys, marker="o", color=color, label=shift_column(s))
            inf_x = [c for c, v in pts if v is None]
            if inf_x:  # ∞ as crosses above the finite laps, one row per shift
                row = top * (1.0 + 0.012 * k)
                ax.scatter(inf_x, [row] * len(inf_x), marker="x", color=color, s=18)
        paper_panel = title.startswith("the paper")
        line = PAPER_THRESHOLD_S if paper_panel else threshold_s
        if line is not None:
            ax.axhline(line, color="grey", linestyle="--", linewidth=1)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("computation time ms")
        ax.set_ylim(bottom, top * (1.02 + 0.012 * len(all_shifts)))
    axes[0].set_ylabel("fastest safe lap s (x: ∞, dashed: the task)")
    axes[-1].legend(fontsize=7, title="label shift", title_fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_offpolicy(path: Path, table: Table) -> Path:
    from trainer.reports import _pyplot

    plt = _pyplot()
    rows = [r for r in table.rows if isinstance(r.get("test MAE"), float)]
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=100)
    xs = list(range(len(rows)))
    for col, marker in (
        ("test MAE", "o"),
        ("val MAE", "s"),
        ("test MAE of the present steering", "^"),
        ("test MAE of the mean", "v"),
    ):
        ys = [r.get(col) if isinstance(r.get(col), float) else math.nan for r in rows]
        ax.plot(xs, ys, marker=marker, label=col)
    ax.set_xticks(xs, [r["label shift"] for r in rows], fontsize=8)
    ax.set_xlabel("label shift")
    ax.set_ylabel("MAE (steering, [-1, 1])")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# ---- the report --------------------------------------------------------------------------------------------


def _findings_text(items: Sequence[Finding]) -> str:
    return "\n".join(f"- **{f.verdict}** — {f.claim}: {f.detail}" for f in items)


def build_report(cfg: DelayStudyConfig, outputs: Mapping[str, StepOutput], plots_dir: Path) -> Report:
    """The delay study's report (module docstring) from its steps' outputs."""
    plots_dir = Path(plots_dir)
    plots_dir.mkdir(parents=True, exist_ok=True)
    task = task_threshold(outputs)
    thr = task.threshold_s
    grids = grids_of(cfg, outputs)
    if not any(grids.values()):
        raise StudyError("the delay study's report needs its search steps' results: none is there")
    computes = sorted(cfg.compute_ms_list)
    future = [s for s in cfg.shifts_ms if s >= 0]
    main = grids.get(MODES[False])
    judged = (
        findings(main, thr, task.mean_s)
        if main is not None
        else [
            Finding(claim, None, "the config drives no one-frame-at-a-time searches (pipelined only)")
            for claim in CLAIMS.values()
        ]
    )
    thr_text = (
        f"the training data's flying laps: {task.mean_s:.3f} ± {task.sd_s:.3f} s, so the task is a fastest "
        f"safe lap ≤ {thr:.3f} s (the paper: 8.33 + 2·0.41 = {PAPER_THRESHOLD_S:.2f} s)"
        if thr is not None and task.mean_s is not None and task.sd_s is not None
        else "the training data has no flying-lap mean and sd: no task threshold"
    )
    sections: list[Section] = []
    teacher = teacher_table(outputs)
    sections.append(
        Section(
            "data",
            "Data: the expert's laps and the task",
            ours=data_table(outputs),
            paper=paper_data_table(),
            text=(
                "The simulator's expert (regime `expert`: 2.2 m/s cap, a lateral-acceleration profile) "
                f"drives {cfg.frames(cfg.train_frames)} training frames (seed {cfg.seed}) and a separate "
                f"test set of {cfg.frames(cfg.test_frames)} frames (seed {(cfg.seed + 1) % 2**31}), 20 Hz, "
                f"{cfg.compute_ms:g} ms nominal compute, lab variance `{cfg.variance}`. Cleaning erases the "
                f"{ERASE_BEFORE_S:g} s before (and {HOLD_S:g} s after) each wall hit. Lap 1 is a standing "
                f"start and is left out of the lap statistics. The task: {thr_text}. The paper's training "
                f"set is its kept frames split 80/20 ({PAPER_DATA['train_frames']} + "
                f"{PAPER_DATA['val_frames']}); here the split is the trainer's random "
                f"{1 - cfg.val_fraction:.0%}/{cfg.val_fraction:.0%} of the kept samples (off-policy "
                "table). Beside the data, the expert's task per turn: its peak steering and where it "
                f"turns in, against the {TEACHER_REFERENCE} regime's "
                "(drivelab.sim.characterize.turn_shift, noise and lab variance off)."
            ),
            extra=[("data-teacher-turns", teacher)] if teacher is not None else [],
        )
    )
    off = offpolicy_table(cfg, outputs)
    off_plots = []
    if off.rows:
        plot_offpolicy(plots_dir / "offpolicy-mae.png", off)
        off_plots.append("offpolicy-mae.png")
    sections.append(
        Section(
            "offpolicy-mae",
            "Off-policy: each label-shifted model's MAE",
            ours=off,
            text=(
                "Each model's mean absolute steering error on its own validation split (the random "
                f"{cfg.val_fraction:.0%}: neighbouring frames 50 ms apart fall on both sides, as in the "
                "paper) and on the separate test set, whose labels are shifted as the model's were. Two "
                "reference predictors on the same test samples: the training labels' mean, and the "
                "present steering (the label recorded with the frame: the unshifted target). A shifted "
                "model below the "
                "present-steering column predicts the future better than copying the present would. The "
                "paper reports no off-policy numbers for this study."
            ),
            plots=off_plots,
        )
    )
    if main is not None:
        sections.append(
            Section(
                "table6-task-performed",
                "Table 6: which models perform the task at which computation time",
                ours=task_table(
                    main, cfg.shifts_ms, computes, thr, "Task performed (+), one frame at a time"
                ),
                paper=paper_task_table(),
                text=(
                    f"+ where the fastest safe lap is within the task ({thr_text}). Computation time = "
                    f"{cfg.compute_ms:g} ms nominal compute + an artificial delay of the rest, one frame at "
                    "a time (the next frame is taken when the command is out: a longer delay is also a lower "
                    "decision rate). The paper's Table 6 has no past-label columns; it equals its Table 7 "
                    f"read against {PAPER_THRESHOLD_S:.2f} s."
                ),
            )
        )
        sections.append(
            Section(
                "table7-fastest-lap",
                "Table 7: fastest safe lap (s), future labels",
                ours=lap_table(
                    main, future, computes, "Fastest safe lap s (∞: no clean lap), one frame at a time"
                ),
                paper=paper_lap_table(
                    [s for s in PAPER_SHIFTS_MS if s >= 0], "The paper's Table 7: fastest safe lap s"
                ),
                text=(
                    "The mean clean-lap time of the final run at the fastest safe throttle the search found "
                    f"(raised from {cfg.search.start:g} in steps of {cfg.search.step:g} until "
                    f"{cfg.search.regular_hits} wall hits in a step of {cfg.laps(cfg.search.laps_per_step)} "
                    f"lap(s), one step back, {cfg.laps(cfg.search.final_laps)} final laps); ∞ where no clean "
                    f"lap was possible at any pace of the range, the floor throttle {_probe_floor():g} to "
                    f"the limit {cfg.search.limit:g} (see the search detail). The throttle step is the "
                    "resolution: " + _resolution_text(cfg.search.step, thr)
                ),
            )
        )
        plot = plot_laps(plots_dir / "lap-time-vs-delay.png", grids, thr)
        sections.append(
            Section(
                "appendix-fastest-lap",
                "Appendix: fastest safe lap (s), past and future labels",
                ours=lap_table(
                    main, cfg.shifts_ms, computes, "Fastest safe lap s, all label shifts, one frame at a time"
                ),
                paper=paper_lap_table(PAPER_SHIFTS_MS, "The paper's appendix table: fastest safe lap s"),
                text=(
                    "The past-label models (−100, −50 ms) beside the others. In the paper's appendix table "
                    '9.3 s (−50 ms at 24 ms) and 9.4 s (100 ms at 99 ms) are bold ("within mean ± 2 sd") '
                    f"though above {PAPER_THRESHOLD_S:.2f} s; its Table 6 does not count them."
                ),
                plots=[plot.name],
            )
        )
    if MODES[True] in grids:
        pipe = grids[MODES[True]]
        sections.append(
            Section(
                "pipelined-task-performed",
                "Pipelined decisions: task performed (the paper's future work)",
                ours=task_table(
                    pipe, cfg.shifts_ms, computes, thr, "Task performed (+), pipelined decisions"
                ),
                text=(
                    "Pipelined: a frame is taken every camera frame whatever the delay, so the decision rate "
                    'stays 20 Hz and only the latency grows (the paper: "processing of multiple frames '
                    'simultaneously ... decision frequency could be maintained"). No table of the paper. '
                    "The paper's rules on this grid:\n\n" + _findings_text(findings(pipe, thr, task.mean_s))
                ),
            )
        )
        sections.append(
            Section(
                "pipelined-fastest-lap",
                "Pipelined decisions: fastest safe lap (s)",
                ours=lap_table(pipe, cfg.shifts_ms, computes, "Fastest safe lap s, pipelined decisions"),
                plots=[]
                if main is not None
                else [plot_laps(plots_dir / "lap-time-vs-delay.png", grids, thr).name],
            )
        )
    detail_extra = [
        (f"search-detail-{mode}", detail_table(grid, f"Every search, {mode}")) for mode, grid in grids.items()
    ]
    detail_extra.append(("search-turn-margins", turns_table(grids)))
    sections.append(
        Section(
            "search-detail",
            "Every search: steps, choice, final run and per-turn wall margins",
            text=(
                "Per cell: the throttles tried and their verdicts (clean: no wall hit; hits: fewer than "
                f"{cfg.search.regular_hits}; regular: {cfg.search.regular_hits} or more, or no lap done), "
                "the chosen throttle, the final run's laps, clean laps and wall hits, and beside the hits "
                "the smallest wall margin per turn (cm; 0 = hit; turn number and L/R). Where the first "
                "search gave ∞ (its start already regular with no clean lap, or a final run with none), "
                "the cell was probed: first each faster start up to the limit (a search from there, which "
                "ends at once when that pace is regular too and otherwise raises the pace to its own "
                "fastest safe one), then each slower pace, fastest first, down to the floor throttle "
                f"{_probe_floor():g} (one-value searches: the step laps, then a final run). The first probe "
                "with a safe pace gives the cell's lap (`probed`: above / below the start); \"no safe pace "
                'in the range" is a real ∞. A future-label model turns in early by a distance whatever '
                "its pace, so it may crash at slow paces and drive at fast ones: probing upward finds that. "
                "Margins are the final "
                "run's; a cell with no final run shows its search steps' laps."
            ),
            extra=detail_extra,
        )
    )
    summary = (
        f"Label shifts {', '.join(shift_column(s) for s in cfg.shifts_ms)}; computation times "
        f"{', '.join(f'{c:g}' for c in computes)} ms; decisions "
        f"{', '.join(MODES[p] for p in cfg.pipelined)}; scale {cfg.scale:g}. "
        f"{thr_text[0].upper()}{thr_text[1:]}. "
        "Findings are judged on the one-frame-at-a-time grid (the paper's setup); two lap times differ when "
        f"they are more than {SIGNIFICANCE_SE:g} standard errors apart, ∞ is slower than any lap."
    )
    dull = not_learnt(cfg, outputs)
    if dull:
        summary += (
            f" **Warning:** the model(s) of {', '.join(shift_column(s) for s in dull)} did not learn to "
            "steer (validation MAE not 10 % better than always answering the training mean): their cells "
            "measure an untrained net, not its label shift; more data or epochs (or another seed) are needed."
        )
    data = {
        "threshold_s": thr,
        "train_lap_mean_s": task.mean_s,
        "train_lap_sd_s": task.sd_s,
        "paper_threshold_s": PAPER_THRESHOLD_S,
        "probe_floor_throttle": _probe_floor(),
        "cells": {
            mode: [
                {
                    "shift_ms": cell.shift_ms,
                    "compute_ms": cell.compute_ms,
                    "lap_s": cell.lap_s,
                    "lap_sd_s": cell.lap_sd_s,
                    "clean_laps": cell.clean_laps,
                    "chosen_throttle": cell.chosen,
                    "probed": cell.probed,
                    "performed": performed(cell, thr) if thr is not None else None,
                }
                for _, cell in sorted(grid.items())
            ]
            for mode, grid in grids.items()
        },
    }
    return Report(
        kind="delay",
        title="Delay study: label shifting against computational delay",
        sections=sections,
        findings=judged,
        summary=summary,
        data=data,
    )
