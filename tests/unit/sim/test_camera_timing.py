"""The free-running camera: capture instants, the frame age the drive loop sees, lazy rendering, and the age
recorded in every frame's header."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from car_agent.drive import DelayConfig, DriveLoop, StepRecord
from drivelab.core import recording
from drivelab.core.types import Command, Observation
from drivelab.sim import SimBackend, SimConfig, Simulator, make_sim
from drivelab.sim.camera import CameraClock, CameraParams
from drivelab.sim.record import RecordPlan, record_session

QUIET = SimConfig().with_effects(False)
FIXTURES = Path(__file__).resolve().parents[2] / "fixtures"


def _drive(
    config: SimConfig, delay: DelayConfig, seconds: float
) -> tuple[list[StepRecord], SimBackend, Simulator]:
    car = make_sim(config)
    records: list[StepRecord] = []
    DriveLoop(car.backend, lambda obs: Command(0.0, 0.3), car.clock, delay=delay, sinks=[records.append]).run(
        until=seconds
    )
    return records, car.backend, car.sim


def test_camera_clocks_differ_by_seed_within_their_bounds() -> None:
    cam = CameraParams()
    clocks = [CameraClock.draw(cam, seed) for seed in range(400)]
    assert CameraClock.draw(cam, 7) == clocks[7]  # a function of the seed
    rate_ppm = np.array([(1.0 / (c.period * cam.fps) - 1.0) * 1e6 for c in clocks])
    assert np.abs(rate_ppm).max() <= cam.clock_ppm + 1e-6 and np.std(rate_ppm) > cam.clock_ppm / 3
    phase = np.array([c.phase / c.period for c in clocks])
    assert phase.min() >= 0.0 and phase.max() < 1.0
    # uniform over the period: every tenth of it holds about a tenth of the seeds
    counts = np.histogram(phase, bins=10, range=(0.0, 1.0))[0]
    assert counts.min() >= 20 and counts.max() <= 62
    assert all(c.lag == pytest.approx(cam.exposure_s / 2 + cam.readout_s) for c in clocks[:3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frame_age_at_20_hz_is_the_phase_of_the_camera_against_the_loop(seed: int) -> None:
    """One frame at a time at 20 Hz against a 20 fps camera: each seed's frames are a fixed age, somewhere in
    [lag, lag + one period), walking only by the clocks' rate difference."""
    records, _, sim = _drive(replace(QUIET, seed=seed), DelayConfig(compute="nominal"), 4.0)
    clock = sim.captures.clock
    ages = np.array([r.frame_age_s for r in records])
    ready = np.array([r.obs.capture_time + r.frame_age_s for r in records])
    # the newest frame readable when the loop reads: its age is where the read falls in the camera's cycle
    want = (ready - clock.lag - clock.phase) % clock.period + clock.lag
    np.testing.assert_allclose(ages, want, atol=1e-9)
    assert clock.lag - 1e-9 <= ages.min() and ages.max() <= clock.lag + clock.period + 1e-9
    assert np.ptp(ages) < 80 * abs(clock.period - 0.05) + 1e-6  # 80 frames: the drift, no jitter


def test_a_faster_camera_gives_ages_spread_evenly_over_its_period() -> None:
    """A camera slightly faster than the loop (21 fps against 20 Hz): the age sweeps its whole period."""
    config = replace(QUIET, camera=replace(QUIET.camera, fps=21.0, clock_ppm=0.0))
    records, _, sim = _drive(config, DelayConfig(compute="nominal"), 10.0)
    clock = sim.captures.clock
    ages = np.array([r.frame_age_s for r in records])
    counts = np.histogram(ages, bins=5, range=(clock.lag, clock.lag + clock.period))[0]
    assert counts.sum() == len(ages) == 200
    assert counts.min() >= 30 and counts.max() <= 50  # 40 each for a uniform age
    assert np.mean(ages) == pytest.approx(clock.lag + clock.period / 2, abs=0.004)


def test_a_slower_camera_makes_the_loop_wait_and_never_repeats_a_frame() -> None:
    config = replace(QUIET, camera=replace(QUIET.camera, fps=19.0, clock_ppm=0.0))
    car = make_sim(config)
    records: list[StepRecord] = []
    loop = DriveLoop(car.backend, lambda obs: Command(0.0, 0.3), car.clock, sinks=[records.append])
    stats = loop.run(until=6.0)
    period = car.sim.captures.clock.period
    gaps = np.diff([r.obs.capture_time for r in records])
    np.testing.assert_allclose(gaps, period, atol=1e-9)  # every frame once, each the next capture
    assert [r.obs.seq for r in records] == list(range(1, len(records) + 1))
    assert stats.summary()["decision_hz"] == pytest.approx(19.0, rel=0.02)  # the camera sets the pace
    # the age shrinks by the rate difference each frame until the loop waits for every frame: then it takes
    # each as soon as it can be read
    ages = np.array([r.frame_age_s for r in records])
    assert (np.diff(ages) <= 1e-9).all()
    np.testing.assert_allclose(ages[-40:], car.sim.captures.clock.lag, atol=car.sim.params.dt)


@pytest.mark.parametrize(
    "delay",
    [
        DelayConfig(compute="nominal", artificial_delay_s=0.05),  # one frame at a time, every 74 ms
        DelayConfig(compute="nominal", artificial_delay_s=0.2, pipelined=True),
    ],
)
def test_frame_age_stays_within_one_period_with_delay_and_pipelined(delay: DelayConfig) -> None:
    records, _, sim = _drive(replace(QUIET, seed=4), delay, 5.0)
    clock = sim.captures.clock
    ages = np.array([r.frame_age_s for r in records])
    assert clock.lag - 1e-9 <= ages.min() and ages.max() <= clock.lag + clock.period + 1e-9
    if not delay.pipelined:  # a 74 ms loop against a 50 ms camera: the age moves 24 ms a frame
        assert np.ptp(ages) > 0.6 * clock.period
    lat = np.array([r.latency_s - r.frame_age_s for r in records])
    np.testing.assert_allclose(lat, 0.024 + delay.artificial_delay_s, atol=1e-9)


def test_capture_times_are_the_camera_ticks_and_strictly_increase() -> None:
    records, _, sim = _drive(
        replace(QUIET, seed=5), DelayConfig(compute="nominal", artificial_delay_s=0.1), 4.0
    )
    clock = sim.captures.clock
    times = np.array([r.obs.capture_time for r in records])
    k = (times - clock.phase) / clock.period
    np.testing.assert_allclose(k, np.rint(k), atol=1e-6)
    assert (np.diff(times) > 0).all() and (np.diff([r.obs.seq for r in records]) == 1).all()


def test_only_the_frames_taken_are_rendered() -> None:
    car = make_sim(replace(QUIET, seed=6))
    renderer = car.sim.renderer
    calls: list[int] = []
    render = renderer.render

    def counted(*args: float) -> np.ndarray:
        calls.append(1)
        return render(*args)  # type: ignore[arg-type]

    renderer.render = counted  # type: ignore[method-assign]
    delay = DelayConfig(compute="nominal", artificial_delay_s=0.1)  # a frame every 124 ms
    stats = DriveLoop(car.backend, lambda obs: Command(0.0, 0.3), car.clock, delay=delay).run(until=5.0)
    captured = car.sim.captures.clock.last_before(car.sim.time) - car.sim.captures.clock.last_before(0.0)
    assert len(calls) == stats.frames and captured > 2 * stats.frames


def test_a_frame_is_the_same_whichever_frames_were_taken_before() -> None:
    """A capture's image (its sensor noise included) depends on the seed and the capture, not on the reads."""

    def frames(step: float) -> dict[float, bytes]:
        sim = Simulator(SimConfig(seed=3))
        backend = SimBackend(sim)
        backend.apply(Command(0.3, 0.5))
        out = {}
        for _ in range(int(1.0 / step)):
            sim.step(step)
            obs: Observation = backend.read()
            out[round(obs.capture_time, 9)] = obs.image.tobytes()
        return out

    every, every_other = frames(0.05), frames(0.1)
    common = sorted(set(every) & set(every_other))
    assert len(common) >= 8
    assert all(every[t] == every_other[t] for t in common)
    a, b = frames(0.05), Simulator(SimConfig(seed=4)).captures.clock
    assert a == every and b != Simulator(SimConfig(seed=3)).captures.clock  # per seed


def test_the_frame_age_is_in_every_recorded_header(tmp_path: Path) -> None:
    result = record_session(tmp_path, RecordPlan(seconds=1.0), config=replace(QUIET, seed=2))
    with recording.SessionReader(result.path) as r:
        t = r.telemetry()
    clock = Simulator(replace(QUIET, seed=2)).captures.clock
    age = t["frame_age_ms"]
    assert len(age) == 20 and np.isfinite(age).all()
    assert (age >= clock.lag * 1e3 - 1e-6).all() and (age <= (clock.lag + clock.period) * 1e3 + 1e-6).all()
    np.testing.assert_allclose(t["latency_ms"] - age, t["compute_ms"], atol=1e-3)  # no artificial delay


@pytest.mark.parametrize("fixture", ["recording-v1", "recording-v2"])
def test_recordings_from_before_the_field_still_load(fixture: str) -> None:
    with recording.SessionReader(FIXTURES / fixture) as r:
        assert len(r) > 0
        assert r.record(0, with_jpeg=False).frame_age_ms is None
        assert np.isnan(r.telemetry()["frame_age_ms"]).all()


def test_gaps_between_capture_times_are_one_camera_period_at_20_hz() -> None:
    records, _, sim = _drive(replace(QUIET, seed=8), DelayConfig(compute="nominal"), 3.0)
    gaps = [b.obs.capture_time - a.obs.capture_time for a, b in itertools.pairwise(records)]
    np.testing.assert_allclose(gaps, sim.captures.clock.period, atol=1e-9)


def test_a_car_put_down_by_hand_before_the_start_is_seen_where_it_was_put() -> None:
    sim = Simulator(QUIET)
    sim.car.place(sim.car.x + 0.3, sim.car.y + 0.1, sim.car.yaw + 0.2)  # before any physics step
    obs = SimBackend(sim).read()
    want = Simulator(QUIET).renderer.render(sim.car.x, sim.car.y, sim.car.yaw, 0.0, 0.0, obs.capture_time)
    assert obs.capture_time < 0 and np.abs(obs.image.astype(np.int16) - want).max() <= 1  # noise off
