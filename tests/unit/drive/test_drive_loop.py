"""The drive loop's delay pipeline, timing and safety rules, under a manual clock (no waiting)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from car_agent.drive import DelayConfig, DriveLoop, DriveLoopError, StepRecord
from drivelab.core.types import STOP, Command, Observation


class ManualClock:
    """A virtual clock: sleeping just moves time forward."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class RecordingBackend:
    """Fake at the hardware seam: frames stamped with the clock, applied commands logged with their time."""

    def __init__(self, clock: ManualClock, fail_reads: int = 0) -> None:
        self.clock = clock
        self.seq = 0
        self.applied: list[tuple[float, Command]] = []
        self.stops = 0
        self.fail_reads = fail_reads

    def read(self) -> Observation:
        if self.fail_reads:
            self.fail_reads -= 1
            raise OSError("camera unplugged")
        self.seq += 1
        return Observation(np.zeros((2, 2, 3), np.uint8), self.clock.now(), self.seq)

    def apply(self, command: Command) -> Command:
        applied = command.clamped()
        self.applied.append((self.clock.now(), applied))
        return applied

    def stop(self) -> None:
        self.stops += 1

    def close(self) -> None:
        pass


def _run(delay: DelayConfig, frames: int = 20, pilot=None, **kw):
    clock = ManualClock()
    backend = RecordingBackend(clock)
    records: list[StepRecord] = []
    loop = DriveLoop(
        backend,
        pilot or (lambda obs: Command(0.1 * (obs.seq % 3), 0.5)),
        clock,
        delay=delay,
        sinks=[records.append],
        **kw,
    )
    stats = loop.run(max_frames=frames)
    return clock, backend, records, stats


def test_command_applied_after_compute_plus_artificial_delay() -> None:
    _, _, records, _ = _run(DelayConfig(artificial_delay_s=0.1, compute="nominal", nominal_compute_s=0.024))
    for r in records:
        assert r.latency_s == pytest.approx(0.124)
        assert r.compute_s == pytest.approx(0.024)


def test_one_frame_at_a_time_lowers_the_decision_rate() -> None:
    # 24 ms + 100 ms delay: the pilot is busy 124 ms per frame, so frames come every 124 ms, not every 50 ms.
    _, _, records, _ = _run(DelayConfig(artificial_delay_s=0.1, compute="nominal", nominal_compute_s=0.024))
    captures = np.diff([r.obs.capture_time for r in records])
    assert captures == pytest.approx(np.full(len(captures), 0.124))
    # With no delay the 20 Hz grid is kept.
    _, _, records, _ = _run(DelayConfig(compute="nominal", nominal_compute_s=0.01))
    assert np.diff([r.obs.capture_time for r in records]) == pytest.approx(np.full(19, 0.05))


def test_pipelined_keeps_the_rate_and_only_adds_latency() -> None:
    delay = DelayConfig(artificial_delay_s=0.2, compute="nominal", nominal_compute_s=0.024, pipelined=True)
    _, _, records, stats = _run(delay, frames=40)
    assert len(records) == 40
    assert np.diff([r.obs.capture_time for r in records]) == pytest.approx(np.full(39, 0.05))
    assert [r.latency_s for r in records] == pytest.approx([0.224] * 40)
    # Commands are applied in capture order.
    assert [r.obs.seq for r in records] == sorted(r.obs.seq for r in records)
    assert stats.overruns == 0


def test_pilot_error_applies_stop_and_the_loop_goes_on() -> None:
    def flaky(obs: Observation) -> Command:
        if obs.seq == 3:
            raise RuntimeError("model blew up")
        return Command(0.5, 0.5)

    _, _, records, stats = _run(DelayConfig(compute="nominal"), frames=6, pilot=flaky)
    assert stats.pilot_errors == 1
    assert [r.applied for r in records][2] == STOP
    assert len(records) == 6


def test_closed_gate_stops_commands_already_in_the_delay_line() -> None:
    clock = ManualClock()
    backend = RecordingBackend(clock)
    armed = {"on": True}
    records: list[StepRecord] = []

    def pilot(obs: Observation) -> Command:
        if obs.seq == 5:
            armed["on"] = False  # e-stop lands while earlier commands are still delayed
        return Command(0.3, 0.8)

    loop = DriveLoop(
        backend,
        pilot,
        clock,
        delay=DelayConfig(artificial_delay_s=0.2, compute="nominal", pipelined=True),
        sinks=[records.append],
        gate=lambda: armed["on"],
    )
    loop.run(max_frames=10)
    after = [r for r in records if r.apply_time >= records[4].obs.capture_time + 0.024]
    assert after and all(r.applied == STOP and r.gated for r in after)
    assert backend.stops >= 1


def test_sink_errors_are_counted_not_raised() -> None:
    def bad_sink(record: StepRecord) -> None:
        raise ValueError("disk full")

    clock = ManualClock()
    loop = DriveLoop(RecordingBackend(clock), lambda o: STOP, clock, sinks=[bad_sink])
    stats = loop.run(max_frames=5)
    assert stats.sink_errors == 5 and stats.decisions == 5


def test_backend_stop_always_runs_and_repeated_read_failures_raise() -> None:
    clock = ManualClock()
    backend = RecordingBackend(clock, fail_reads=100)
    loop = DriveLoop(backend, lambda o: STOP, clock, max_read_errors=5)
    with pytest.raises(DriveLoopError):
        loop.run(max_frames=3)
    assert backend.stops >= 5


def test_stop_event_and_until() -> None:
    clock = ManualClock()
    stop = threading.Event()
    stop.set()
    assert DriveLoop(RecordingBackend(clock), lambda o: STOP, clock).run(stop).frames == 0
    nominal = DelayConfig(compute="nominal")
    stats = DriveLoop(RecordingBackend(clock), lambda o: STOP, clock, delay=nominal).run(until=0.999)
    assert stats.frames == 20  # captures at 0.00, 0.05, ..., 0.95


def test_invalid_configuration_is_refused() -> None:
    with pytest.raises(ValueError, match="artificial_delay_s"):
        DelayConfig(artificial_delay_s=float("nan"))
    with pytest.raises(ValueError, match="hz"):
        DriveLoop(RecordingBackend(ManualClock()), lambda o: STOP, ManualClock(), hz=0)


def test_every_way_out_of_the_loop_stops_the_car() -> None:
    """The stop in `finally` is the one safety rule: a loop that ends normally, or by an exception from
    inside it, leaves the actuators stopped (a mutant without it survived the suite before)."""
    clock = ManualClock()
    backend = RecordingBackend(clock)
    DriveLoop(backend, lambda o: Command(0.3, 0.5), clock).run(max_frames=3)
    assert backend.applied[-1][1] == Command(0.3, 0.5) and backend.stops == 1  # ended: stopped after

    class Interrupted(BaseException):  # what Ctrl-C (KeyboardInterrupt) does to the loop
        pass

    def pilot(obs: Observation) -> Command:
        if obs.seq == 3:
            raise Interrupted
        return Command(0.3, 0.5)

    backend = RecordingBackend(clock)
    with pytest.raises(Interrupted):
        DriveLoop(backend, pilot, clock).run(max_frames=10)
    assert backend.stops == 1
