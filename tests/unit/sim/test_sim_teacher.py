"""The expert teacher in the paper's three regimes, and spatial belatedness (speed x delay)."""

from __future__ import annotations

import pytest

from car_agent.drive import DelayConfig
from car_agent.sim import REGIMES, SimConfig, SimConfigError, SpeedPlan, parse_speed
from car_agent.sim.session import drive_laps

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
