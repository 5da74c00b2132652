"""The expert teacher: the paper's three regimes, the operator's pace, spatial belatedness (speed x delay)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from car_agent.drive import DelayConfig
from drivelab.sim import REGIMES, SimConfig, SimConfigError, SpeedPlan, parse_speed
from drivelab.sim.events import InfractionEvent
from drivelab.sim.session import drive_laps
from drivelab.sim.variance import LabVariance

# Physics as always, frames cheaper, and no lab variance: the pace wander is tested on its own below.
NO_EFFECTS = dataclasses.replace(SimConfig().with_effects(False), variance=LabVariance.none())
PACE_ONLY = dataclasses.replace(NO_EFFECTS, variance=dataclasses.replace(LabVariance.none(), pace=True))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("regime", "low", "high"),
    [("slow", 23.5, 25.0), ("fast", 14.4, 15.3), ("expert", 8.1, 8.6)],  # the paper: 24.25, 14.85, 8.33 s
)
def test_teacher_drives_ten_clean_laps_in_each_regime(regime: str, low: float, high: float) -> None:
    result = drive_laps(10, config=NO_EFFECTS, plan=regime)
    assert result.completed and len(result.laps) == 10
    assert result.infractions == []
    flying = result.lap_times[1:]
    assert all(low < t < high for t in flying), flying
    assert max(flying) - min(flying) < 0.3  # a steady expert


def test_expert_with_the_operators_pace_stays_clean_and_spreads_like_the_papers_laps() -> None:
    """At a fixed target the paper's expert lapped in 8.33 +- 0.41 s; a constant-speed teacher's sd: ~5 ms."""
    steady = drive_laps(8, config=NO_EFFECTS, plan="expert").lap_times[1:]
    result = drive_laps(25, config=PACE_ONLY, plan="expert")
    assert result.completed and not [e for e in result.infractions if isinstance(e, InfractionEvent)]
    flying = np.array(result.lap_times[1:])
    assert abs(flying.mean() - 8.33) < 0.4  # measured 8.30 (seed 0)
    assert 0.2 < flying.std(ddof=1) < 0.83  # the paper's 0.41 s within a factor of 2; measured 0.43
    assert np.std(steady) < 0.02


def test_pace_wander_is_a_seeded_slow_process_of_sim_time() -> None:
    from drivelab.sim.teacher import PaceWander

    wander = PaceWander(5)
    t = np.arange(0.0, 20_000.0, 0.5)
    values = np.array([wander.factor(float(x)) for x in t])
    assert values.std() == pytest.approx(0.065, rel=0.15) and abs(values.mean() - 1.0) < 0.01
    lag = round(10.0 / 0.5)  # the 10 s correlation time
    assert np.corrcoef(values[:-lag], values[lag:])[0, 1] == pytest.approx(np.exp(-1), abs=0.1)
    # A function of the time alone: asked coarsely or finely, the same values; another seed differs.
    sparse = PaceWander(5)
    assert [sparse.factor(float(x)) for x in t[:4000:37]] == list(values[:4000:37])
    assert PaceWander(6).factor(100.0) != PaceWander(5).factor(100.0)
    with pytest.raises(SimConfigError, match="pace"):
        PaceWander(0, sd=0.5)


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


def test_predictive_teacher_predicts_the_pose_where_its_command_arrives_whatever_the_frame_age() -> None:
    """The free-running camera hands over frames 15-65 ms old; the teacher decides from the state now, so its
    forward model must run from now over compute + delay + transport, not from the frame's capture instant
    (that ran the prediction short by the frame age: 39 ms at seed 0)."""
    from drivelab.sim import make_sim

    quiet = dataclasses.replace(NO_EFFECTS, car=dataclasses.replace(NO_EFFECTS.car, servo_jitter=0.0))
    latency = 0.124
    car = make_sim(quiet, speed="fast", predictive=True, latency_s=latency)
    sim, teacher = car.sim, car.teacher
    act = sim.params.actuator_delay
    predicted: list[tuple[float, float]] = []
    forward = teacher._predict

    def spy(*args: float) -> tuple[float, float, float, float]:
        out = forward(*args)
        predicted.append((out[0], out[1]))
        return out

    teacher._predict = spy  # type: ignore[method-assign]
    errors, ages = [], []
    for _ in range(40):  # one frame at a time, by hand: read, decide, apply after the latency
        obs = car.backend.read()
        now = sim.time
        ages.append(now - obs.capture_time)
        cmd = teacher(obs)
        sim.step_to(now + latency)
        car.backend.apply(cmd)
        sim.step_to(now + latency + act)  # the command reaches the servo and ESC
        px, py = predicted[-1]
        errors.append(math.hypot(sim.car.x - px, sim.car.y - py))
    assert min(ages) > 0.014 and np.mean(ages) > 0.03  # the frames are old (15-65 ms)
    assert max(errors[10:]) < 0.005  # measured < 1 mm; 3-4 cm when the horizon starts at the capture
