"""The fastest-safe-lap search, end to end, finds the known limit of a pilot built to fail above a known
speed.

The pilot is the simulator's teacher with one rule added: while the car's measured speed (`Observation.speed`,
which the simulated car reports) is at most V_STAR it sends the teacher's command unchanged; above V_STAR it
steers hard right, into the outer wall (the track turns left), at the teacher's throttle. So its limit is
known by construction, not measured. Everything else is real: `run_headless` drives each step in virtual time
through the car's DriveLoop and ModePilot (teacher mode, the teacher's speed plan at the step's m/s) and the
simulator, records each step as a session, and `fastest_safe_lap` decides from those results.

The seam: `record_session` builds its `Teacher` by the module name `drivelab.sim.record.Teacher`; the test
puts the speed-limited subclass there (monkeypatch), so no production code knows about it. If that name ever
goes, `monkeypatch.setattr` fails; if it stops being used, the assertion that every run built one fails.

Why the expected answer is unambiguous (tartu17, seed 0, nominal 24 ms compute, no delay, measured
2026-12-16): the teacher on a constant speed plan of m m/s peaks at most ~1.3 % above m (1.2 -> 1.2098,
1.4 -> 1.4132, 1.6 -> 1.6167 m/s) and laps clean. With V_STAR = 1.5 and steps 1.2, 1.4, 1.6 m/s the steps at
1.2 and 1.4 never exceed it (0.087 m/s margin) and the step at 1.6 must pass it (0.1 m/s below its target):
clean, clean, regular, then one step back (the documented rule) to 1.4 m/s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from drivelab.core.recording import SessionReader
from drivelab.core.runs import SearchSpec, fastest_safe_lap
from drivelab.core.types import Command, Observation
from drivelab.sim import record
from drivelab.sim.run import run_headless
from drivelab.sim.teacher import Teacher

V_STAR = 1.5  # m/s: the pilot's known limit
HARD_INTO_THE_WALL = -1.0  # full right lock (positive steering turns left)


class SpeedLimitedTeacher(Teacher):
    """The teacher while the measured speed is <= `v_star`; above it, hard into the wall (teacher's throttle).

    The teacher decides every frame, so its state (throttle integral) is what the plain teacher's would be.
    Keeps the peak measured speed and the frames it steered into the wall, as evidence of the construction."""

    v_star: ClassVar[float] = V_STAR
    built: ClassVar[list[SpeedLimitedTeacher]] = []

    def __init__(self, *args: object, **kw: object) -> None:
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self.peak_speed = 0.0
        self.hard_frames = 0
        SpeedLimitedTeacher.built.append(self)

    def __call__(self, obs: Observation) -> Command:
        cmd = super().__call__(obs)
        assert obs.speed is not None, "the simulated car reports its speed"
        self.peak_speed = max(self.peak_speed, obs.speed)
        if obs.speed <= self.v_star:
            return cmd
        self.hard_frames += 1
        return Command(HARD_INTO_THE_WALL, cmd.throttle)


@pytest.fixture
def limited(monkeypatch: pytest.MonkeyPatch) -> list[SpeedLimitedTeacher]:
    """record_session drives the speed-limited teacher; the instances built, one per run, in order."""
    built: list[SpeedLimitedTeacher] = []
    monkeypatch.setattr(SpeedLimitedTeacher, "built", built)
    monkeypatch.setattr(record, "Teacher", SpeedLimitedTeacher)
    return built


def search_spec(v_star: float, monkeypatch: pytest.MonkeyPatch) -> SearchSpec:
    monkeypatch.setattr(SpeedLimitedTeacher, "v_star", v_star)
    return SearchSpec.model_validate(
        {
            "pilot": {"kind": "teacher"},
            "variable": "teacher_speed",
            "start": 1.2,
            "step": 0.2,
            "limit": 2.0,
            "laps_per_step": 1,
            "final_laps": 2,
            "variance": "none",  # the operator's wandering pace would cross v_star below it
        }
    )


def test_search_finds_the_known_limit_of_a_pilot_built_to_fail_above_it(
    tmp_path: Path, limited: list[SpeedLimitedTeacher], monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = search_spec(V_STAR, monkeypatch)
    values = spec.values()
    first_above = next(i for i, v in enumerate(values) if v > V_STAR)
    expected_choice = values[first_above - spec.step_back]  # the documented rule: one step back
    assert (first_above, expected_choice) == (2, 1.4)

    result = fastest_safe_lap(spec, lambda s: run_headless(s, tmp_path))

    assert [s.value for s in result.steps] == [1.2, 1.4, 1.6]
    assert [s.verdict for s in result.steps] == ["clean", "clean", "regular"]
    assert result.chosen_value == expected_choice == 1.4
    assert result.stop_reason.endswith("stepped back 1 to 1.4"), result.stop_reason
    assert result.final is not None and result.final.completed and len(result.final.laps) == 2
    assert result.final.infractions == result.final.uncounted_infractions == 0
    assert result.fastest_safe_lap_s is not None and math.isfinite(result.fastest_safe_lap_s)
    assert result.fastest_safe_lap_s == result.final.mean_clean_lap_s
    # 17.0 m of centreline at ~1.4 m/s; the teacher's line through the turns is a little shorter (measured)
    assert result.fastest_safe_lap_s == pytest.approx(11.87, abs=0.05)
    # the final run is the chosen step again with more laps (same spec and seed): its first lap is that step's
    assert result.final.laps[0].lap_time_s == result.steps[1].lap_times_s[0]

    # the construction did what it says: one pilot per run (3 steps + the final), the clean paces stayed at or
    # below V_STAR and never steered into the wall, the failing pace went above it and did
    assert len(limited) == 4
    peaks = [round(t.peak_speed, 3) for t in limited]
    assert all(p <= V_STAR for p in peaks[:2] + peaks[3:]) and peaks[2] > V_STAR, peaks
    assert [t.hard_frames > 0 for t in limited] == [False, False, True, False]
    regular = result.steps[2]
    assert regular.infractions + regular.uncounted_infractions == spec.regular_hits  # ended at the 2nd hit

    # and the recordings say it: the failing step's frames above V_STAR steered hard, the final run's never
    tele = SessionReader(tmp_path / regular.session_id).telemetry()
    above = tele["speed"] > V_STAR
    assert above.any() and np.all(tele["steering"][above] == HARD_INTO_THE_WALL)
    assert result.final.session_id is not None
    final = SessionReader(tmp_path / result.final.session_id).telemetry()
    assert np.nanmax(final["speed"]) <= V_STAR


def test_a_limit_below_the_first_step_is_infinity(
    tmp_path: Path, limited: list[SpeedLimitedTeacher], monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = search_spec(1.1, monkeypatch)  # below the start (1.2 m/s): no pace in the range is safe

    result = fastest_safe_lap(spec, lambda s: run_headless(s, tmp_path))

    assert [(s.value, s.verdict) for s in result.steps] == [(1.2, "regular")]
    assert result.steps[0].laps == [] and result.steps[0].mean_clean_lap_s is None  # never lapped clean
    assert result.steps[0].uncounted_infractions == spec.regular_hits  # both hits in the out lap
    assert (result.chosen_value, result.final, result.fastest_safe_lap_s) == (None, None, None)  # ∞
    assert "no safe pace" in result.stop_reason
    assert len(limited) == 1 and limited[0].peak_speed > 1.1 and limited[0].hard_frames > 0
