"""The start-line detector against the simulator's ground truth: every lap, within one frame, no false laps.

The detector sees only the frames and their capture times (camera noise, motion blur and lighting drift
on); the simulator's own lap events (the car's body centre crossing the line, interpolated within the
200 Hz physics step, stamped with the last frame captured before) are the ground truth it is scored on.
"""

from __future__ import annotations

import itertools

import pytest

from car_agent.detector import DetectedLap, LapDetector
from car_agent.drive import StepRecord
from drivelab.sim import SimConfig
from drivelab.sim.session import drive_laps

LAPS = 10


def detected_and_true(
    plan: str, seed: int, laps: int = LAPS
) -> tuple[list[DetectedLap], list[tuple[int, float]]]:
    """Drive `laps` + 1 laps (the detector reports a lap on the frame after it), compare the first `laps`."""
    detector = LapDetector()
    found: list[DetectedLap] = []

    def on_frame(record: StepRecord) -> None:
        lap = detector.update(record.obs.image, record.obs.capture_time, record.obs.seq)
        if lap is not None:
            found.append(lap)

    config = SimConfig(seed=seed).with_effects(True)
    assert config.camera.noise and config.camera.lighting and config.camera.motion_blur
    result = drive_laps(laps + 1, config=config, plan=plan, on_frame=on_frame)
    assert result.completed and not result.infractions
    truth = [(lap.seq, lap.time) for lap in result.laps]
    assert all(seq is not None for seq, _ in truth)
    return found, [(int(seq), t) for seq, t in truth if seq is not None]


@pytest.mark.parametrize(
    ("plan", "seed"),
    # 1.14 m/s (the done-when), 0.70 m/s (4,900 frames), the expert's profile capped at 2.2 m/s
    [("fast", 0), pytest.param("slow", 1, marks=pytest.mark.slow), ("expert", 2)],
)
def test_every_lap_within_one_frame_of_the_ground_truth(plan: str, seed: int) -> None:
    found, truth = detected_and_true(plan, seed)
    # No false laps: the detections pair off with the true crossings in order (a false or a missed lap
    # would shift every later pair by a whole lap, thousands of frames).
    assert LAPS <= len(found) <= len(truth)
    for i, (lap, (seq, t)) in enumerate(zip(found, truth, strict=False)):
        assert lap.lap == i + 1
        assert abs(lap.seq - seq) <= 1, (i, lap, seq)
        assert abs(lap.time - t) < 0.02, (i, lap.time, t)  # measured: within 2 ms
    lap_times = [lap.lap_time_s for lap in found[1:]]
    true_times = [b[1] - a[1] for a, b in itertools.pairwise(truth)]
    assert all(lt is not None and abs(lt - tt) < 0.02 for lt, tt in zip(lap_times, true_times, strict=False))
