"""SimBackend and clocks through the car agent's DriveLoop: the delay pipeline as the paper's car has it."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from car_agent.drive import DelayConfig, DriveLoop, StepRecord
from drivelab.core.types import STOP, Command, Observation
from drivelab.sim import SimBackend, SimClosedError, SimConfig, Simulator, VirtualClock, make_sim
from drivelab.sim.backend import sim_event_to_event
from drivelab.sim.events import LapEvent
from drivelab.sim.physics import CarPhysics

NO_EFFECTS = SimConfig().with_effects(False)


def _constant(cmd: Command):  # type: ignore[no-untyped-def]
    return lambda obs: cmd


def test_backend_contract() -> None:
    sim = Simulator(NO_EFFECTS)
    backend = SimBackend(sim)
    assert backend.apply(Command(3.0, float("inf"))) == Command(1.0, 0.0)
    backend.stop()
    backend.stop()  # safe any number of times
    assert sim.actuator == STOP and sim.pending() == []
    backend.close()
    with pytest.raises(SimClosedError):
        backend.read()


def test_virtual_clock_steps_the_physics() -> None:
    sim = Simulator(NO_EFFECTS)
    clock = VirtualClock(sim)
    clock.sleep_until(0.5)
    assert clock.now() == 0.5 and sim.physics_time == pytest.approx(0.5)
    clock.sleep_until(0.2)  # the past: no-op
    assert clock.now() == 0.5


@pytest.mark.parametrize(
    ("delay_ms", "hz"), [(0, 20.0), (26, 20.0), (50, 1 / 0.074), (100, 1 / 0.124), (200, 1 / 0.224)]
)
def test_one_frame_at_a_time_decision_rate_falls_with_delay(delay_ms: float, hz: float) -> None:
    """Donkey's loop: the next frame is taken when the pilot is free: 1 / max(50 ms, 24 ms + delay).

    Capture -> actuation is the frame's age (the camera runs free) plus compute plus the artificial delay."""
    car = make_sim(NO_EFFECTS)
    delay = DelayConfig(artificial_delay_s=delay_ms / 1000, compute="nominal")
    records: list[StepRecord] = []
    loop = DriveLoop(
        car.backend, _constant(Command(0.0, 0.0)), car.clock, delay=delay, sinks=[records.append]
    )
    summary = loop.run(until=6.0).summary()
    assert summary["decision_hz"] == pytest.approx(hz, rel=0.03)
    lag, period = car.sim.captures.clock.lag, car.sim.captures.clock.period
    for r in records:
        assert r.latency_s - r.frame_age_s == pytest.approx(0.024 + delay_ms / 1000, abs=1e-9)
        assert lag - 1e-9 <= r.frame_age_s <= lag + period + 1e-9


def test_pipelined_keeps_20_hz_and_only_latency_grows() -> None:
    car = make_sim(NO_EFFECTS)
    delay = DelayConfig(artificial_delay_s=0.2, compute="nominal", pipelined=True)
    records: list[StepRecord] = []
    loop = DriveLoop(car.backend, _constant(STOP), car.clock, delay=delay, sinks=[records.append])
    summary = loop.run(until=6.0).summary()
    assert summary["decision_hz"] == pytest.approx(20.0, rel=0.05)
    clock = car.sim.captures.clock
    assert all(r.latency_s - r.frame_age_s == pytest.approx(0.224, abs=1e-9) for r in records)
    assert all(clock.lag - 1e-9 <= r.frame_age_s <= clock.lag + clock.period + 1e-9 for r in records)


def test_command_reaches_the_actuators_after_compute_delay_and_transport() -> None:
    """A frame taken at T (captured its frame age earlier): its command is at the servo at T + compute +
    artificial + actuator delay."""
    car = make_sim(NO_EFFECTS)
    sim = car.sim
    seen: list[tuple[float, Command]] = []
    last = [STOP]

    class WatchedCar(CarPhysics):  # each physics step: the command it runs under
        __slots__ = ()

        def step(self, *args: Any, **kwargs: Any) -> None:
            if sim.actuator != last[0]:
                last[0] = sim.actuator
                seen.append((sim.physics_time, sim.actuator))  # active from this step's start
            super().step(*args, **kwargs)

    sim.car.__class__ = WatchedCar
    taken: list[float] = []

    def pilot(obs: Observation) -> Command:
        taken.append(sim.time)  # virtual time: when the loop took the frame
        assert obs.capture_time < sim.time  # the newest frame, captured before
        return Command(0.1 * len(taken), 0.0)

    delay = DelayConfig(artificial_delay_s=0.05, compute="nominal", nominal_compute_s=0.024)
    DriveLoop(car.backend, pilot, car.clock, delay=delay).run(max_frames=4)  # the 4th is cut by stop()
    expected = [t + 0.024 + 0.05 + sim.params.actuator_delay for t in taken[:3]]
    got = [t for t, c in seen if c.steering > 0]
    assert len(got) == 3
    for want, t in zip(expected, got, strict=True):
        assert t == pytest.approx(want, abs=1e-9)  # the world ends a step where a command is due


def test_same_seed_same_run_through_the_loop() -> None:
    def run() -> tuple[list[float], bytes]:
        car = make_sim(SimConfig(seed=5), speed="expert")
        frames: list[bytes] = []

        def sink(record: StepRecord) -> None:
            frames.append(record.obs.image.tobytes())

        DriveLoop(
            car.backend, car.teacher, car.clock, delay=DelayConfig(compute="nominal"), sinks=[sink]
        ).run(until=4.0)
        t = car.sim.truth()
        return [t.x, t.y, t.yaw, t.speed], b"".join(frames)

    (pose_a, frames_a), (pose_b, frames_b) = run(), run()
    assert pose_a == pose_b and frames_a == frames_b


class ManualClock:
    """A real-time clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


def test_realtime_mode_follows_the_wall_clock() -> None:
    clock = ManualClock()
    sim = Simulator(NO_EFFECTS)
    backend = SimBackend(sim, realtime=True, clock=clock)
    cam = sim.captures.clock
    first = backend.read()  # the newest frame at 100.0 on the wall clock: captured up to a frame earlier
    assert 100.0 - cam.period - cam.lag <= first.capture_time <= 100.0 - cam.lag
    again = backend.read()  # read at once again: it waits, on the clock, for the next frame
    assert again.capture_time == pytest.approx(first.capture_time + cam.period)
    assert clock.t == pytest.approx(again.capture_time + cam.lag, abs=sim.params.dt)
    backend.apply(Command(0.0, 0.5))
    clock.t = 100.8
    obs = backend.read()
    assert 100.8 - cam.period - cam.lag <= obs.capture_time <= 100.8 - cam.lag
    assert sim.time == pytest.approx(0.8) and sim.car.v > 0.5
    assert backend.to_sim_time(obs.capture_time) == pytest.approx(obs.capture_time - 100.0)
    backend.stop()
    sim.actuate(Command(1.0, 0.6))  # hard left into the inside edge
    clock.t += 1.0
    backend.read()
    (hit,) = backend.drain_events()
    assert hit.kind == "infraction" and hit.source == "sim" and hit.detail == "wall"
    assert hit.time is not None and 100.8 < hit.time < 101.8  # on the capture clock, like the frames
    assert hit.position == pytest.approx((sim.events[0].x, sim.events[0].y))
    assert sim.events[0].time == pytest.approx(hit.time - 100.0)


def test_teacher_label_does_not_disturb_its_prediction() -> None:
    car = make_sim(NO_EFFECTS, speed="fast", predictive=True, latency_s=0.124)
    obs = car.backend.read()
    label = car.teacher.label(obs)
    cmd = car.teacher(obs)
    assert math.isclose(label, cmd.steering) and len(car.teacher._sent) == 1
    assert np.isfinite(cmd.throttle)


def test_realtime_drive_loop_runs_at_20_hz_on_the_wall_clock() -> None:
    car = make_sim(NO_EFFECTS, realtime=True)
    start = car.clock.now()
    stats = DriveLoop(car.backend, car.teacher, car.clock).run(until=start + 0.5)
    assert 8 <= stats.frames <= 11  # 20 Hz for half a second
    assert car.sim.time == pytest.approx(car.clock.now() - start, abs=0.06)
    assert car.sim.car.v > 0.1  # the teacher drove off in real time


def test_realtime_stall_pauses_the_world_instead_of_replaying_it(caplog: pytest.LogCaptureFixture) -> None:
    clock = ManualClock()
    sim = Simulator(NO_EFFECTS)
    backend = SimBackend(sim, realtime=True, clock=clock)
    backend.read()
    clock.t += 3600.0  # an hour asleep
    obs = backend.read()
    assert clock.t - 0.1 < obs.capture_time < clock.t  # still on the wall clock
    assert sim.time < 0.1  # but the world did not run an hour of physics
    assert "pausing the world" in caplog.text
    before = sim.time
    sim.step_to(float("nan"))
    assert sim.time == before


def test_sim_laps_become_session_events() -> None:
    lap = LapEvent(time=3.0, lap=1, lap_time=14.2, infractions=0, x=0.1, y=0.2, seq=60)
    ev = sim_event_to_event(lap)
    assert (ev.kind, ev.source, ev.lap, ev.lap_time_s, ev.seq) == ("lap", "sim", 1, 14.2, 60)
    assert ev.position == (0.1, 0.2) and ev.data == {"infractions": 0} and ev.eseq is None
