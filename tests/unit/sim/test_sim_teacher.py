"""The expert teacher in the paper's three regimes, and spatial belatedness (speed x delay)."""

from __future__ import annotations

import numpy as np
import pytest

from car_agent.drive import DelayConfig
from drivelab.sim import REGIMES, SimConfig, SimConfigError, SpeedPlan, parse_speed
from drivelab.sim.session import drive_laps

NO_EFFECTS = SimConfig().with_effects(False)  # physics is the same; frames are cheaper


@pytest.mark.slow
@pytest.mark.parametrize(
    ("regime", "low", "high"),
    [("slow", 23.0, 25.5), ("fast", 14.2, 15.5), ("expert", 8.0, 8.7)],  # the paper: 24.25, 14.85, 8.33 s
)
def test_teacher_drives_ten_clean_laps_in_each_regime(regime: str, low: float, high: float) -> None:
    result = drive_laps(10, config=NO_EFFECTS, plan=regime)
    assert result.completed and len(result.laps) == 10
    assert result.infractions == []
    flying = result.lap_times[1:]
    assert all(low < t < high for t in flying), flying
    assert max(flying) - min(flying) < 0.3  # a steady expert


def test_speed_parsing() -> None:
    assert parse_speed("expert") is REGIMES["expert"] and REGIMES["expert"].profile
    assert parse_speed("1.5") == SpeedPlan(1.5)
    with pytest.raises(SimConfigError, match="slow, fast, expert"):
        parse_speed("warp")
    with pytest.raises(SimConfigError, match="within"):
        parse_speed("-1")


DELAY_100MS = DelayConfig(artificial_delay_s=0.1, compute="nominal")


@pytest.mark.slow
def test_spatial_belatedness_speed_times_delay() -> None:
    """Clean at slow speed with 100 ms delay; hits walls at fast speed with it; predictive stays clean."""
    slow = drive_laps(3, config=NO_EFFECTS, plan="slow", delay=DELAY_100MS)
    assert slow.completed and slow.infractions == []
    fast_plain = drive_laps(5, config=NO_EFFECTS, plan="fast", delay=DELAY_100MS)
    assert len(fast_plain.infractions) >= 1  # 2-3 in 5 laps over seeds 0-3; clean without the delay (above)
    fast_predictive = drive_laps(5, config=NO_EFFECTS, plan="fast", delay=DELAY_100MS, predictive=True)
    assert fast_predictive.completed and fast_predictive.infractions == []


def test_predictive_teacher_turns_earlier_than_the_plain_one() -> None:
    """Preemptive action: with delay, the predictive teacher starts steering into a turn earlier."""
    from car_agent.drive import StepRecord

    def first_turn_onset(predictive: bool) -> float:
        onset: list[float] = []

        def watch(record: StepRecord) -> None:
            if not onset and record.pilot_command.steering > 0.3 and record.obs.capture_time > 0.5:
                onset.append(record.obs.capture_time)

        drive_laps(
            1, config=NO_EFFECTS, plan="fast", delay=DELAY_100MS, predictive=predictive, on_frame=watch
        )
        return onset[0]

    plain, predictive = first_turn_onset(False), first_turn_onset(True)
    assert predictive < plain - 0.05  # seconds earlier at ~1.1 m/s: several centimetres of track


def test_task_shift_the_same_place_needs_earlier_and_steeper_steering_when_fast() -> None:
    """The paper's first finding, in the expert's labels: near and in turn 1, faster means more steering."""
    from drivelab.core.types import Observation
    from drivelab.sim import Simulator, Teacher

    def lap_2_steering(plan: str) -> np.ndarray:
        sim = Simulator(NO_EFFECTS)
        teacher = Teacher(sim, plan)
        blank = np.zeros((1, 1, 3), np.uint8)
        rows, seq = [], 0
        while len(sim.laps) < 2 and sim.time < 80:
            seq += 1
            cmd = teacher(Observation(blank, sim.time, seq))
            sim.actuate(cmd)
            if sim.truth().lap == 2:
                rows.append((sim.progress, cmd.steering))
            sim.step(0.05)
        return np.array(rows)

    def mean_in(rows: np.ndarray, lo: float, hi: float) -> float:
        sel = (rows[:, 0] > lo) & (rows[:, 0] < hi)
        return float(rows[sel, 1].mean())

    slow, fast, expert = (lap_2_steering(p) for p in ("slow", "fast", "expert"))
    # Straight before turn 1 (it starts at 1.775 m): the faster teacher already turns in.
    approach = [mean_in(r, 1.3, 1.5) for r in (slow, fast, expert)]
    assert approach[0] < approach[1] < approach[2] and approach[2] > approach[0] + 0.08
    # In the turn: steeper at speed (understeer and slip).
    assert mean_in(expert, 2.2, 2.6) > mean_in(slow, 2.2, 2.6) + 0.05


def test_a_new_speed_cap_replans_the_curvature_profile_live() -> None:
    import dataclasses
    import time

    from drivelab.sim import Simulator, Teacher

    sim = Simulator(NO_EFFECTS)
    teacher = Teacher(sim, "expert", fixed_throttle=0.3)
    along = np.arange(0.0, sim.track.length, 0.05)

    def profile(t: Teacher) -> list[float]:
        return [t.target_speed(float(s), 0.0) for s in along]

    before = profile(teacher)
    with pytest.raises(SimConfigError, match="within"):
        teacher.set_target_speed(9.0)
    assert profile(teacher) == before and teacher.fixed_throttle == 0.3  # refused: nothing changed
    start = time.perf_counter()
    teacher.set_target_speed(2.0)
    elapsed = time.perf_counter() - start
    assert elapsed < 0.1  # cheap enough for an operator's command (a few ms here)
    assert teacher.plan == dataclasses.replace(REGIMES["expert"], speed=2.0)
    assert teacher.fixed_throttle is None
    after = profile(teacher)
    assert profile(Teacher(Simulator(NO_EFFECTS), teacher.plan)) == after  # as if started with that cap
    assert max(before) == pytest.approx(2.2) and max(after) == pytest.approx(2.0)  # the straights
    assert min(before) < 1.95 and min(after) == pytest.approx(min(before))  # the tightest corner
