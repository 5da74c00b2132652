"""The drive loop: camera -> pilot -> actuators at a fixed rate, with the paper's compute-delay pipeline.

A frame becomes available at T (after `backend.read()`); the pilot computes for c seconds (its measured wall
time, or a nominal figure such as the paper's 24 ms on a Raspberry Pi 4, constant or drawn per frame with the
paper's spread: `DelayConfig.compute_spread`); the command is held for the
artificial delay d and reaches `backend.apply` at T + c + d (the backend then adds its own actuator delay).

- One frame at a time (the paper's car, and Donkey's vehicle loop): the next frame is taken when the pilot
  is free, at max(T + 1/hz, T + c + d), so the decision rate falls as the delay grows.
- Pipelined (the paper's future-work setup): frames keep coming at `hz`; commands wait in a delay line and
  are applied in order when due, so only latency grows.

The loop takes its clock as an argument: `RealClock` on a car, or the simulator's virtual clock, whose
`sleep_until` steps the physics, so a batch evaluation runs as fast as the CPU allows through this same code.
Safety: a pilot error applies STOP for that frame, a closed `gate` (e-stop, lost link) turns every command
into STOP at the moment of actuation, and `backend.stop()` runs in `finally`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from car_agent.compute_time import ComputeTimes
from drivelab.core.errors import DrivelabError
from drivelab.core.types import STOP, CarBackend, Clock, Command, Observation

log = logging.getLogger(__name__)

PilotFn = Callable[[Observation], Command]


class DriveLoopError(DrivelabError, RuntimeError):
    """The drive loop could not go on (the backend failed repeatedly); the car has been stopped."""


@dataclass(frozen=True)
class DelayConfig:
    """How long a decision takes to reach the actuators, and whether decisions overlap."""

    artificial_delay_s: float = 0.0
    compute: Literal["measured", "nominal"] = "measured"
    nominal_compute_s: float = 0.024  # the paper's mean compute time on a Raspberry Pi 4
    pipelined: bool = False
    # nominal only: each frame's compute time is drawn (car_agent/compute_time.py: mean nominal_compute_s,
    # p99 40/24 of it, the paper's Pi 4) from a generator seeded by `seed`, instead of the constant
    compute_spread: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("artificial_delay_s", "nominal_compute_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 10.0):
                raise ValueError(f"{name} must be a finite number of seconds in [0, 10], got {value!r}")
        if self.compute not in ("measured", "nominal"):
            raise ValueError(f"compute must be 'measured' or 'nominal', got {self.compute!r}")
        if not isinstance(self.compute_spread, bool):
            raise ValueError(f"compute_spread must be true or false, got {self.compute_spread!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**64:
            raise ValueError(f"seed must be an integer in [0, 2**64), got {self.seed!r}")


@dataclass(frozen=True)
class StepRecord:
    """One decision, handed to every sink when its command reaches the actuators."""

    obs: Observation
    pilot_command: Command  # what the pilot asked for
    applied: Command  # what the backend really applied (STOP while the gate is closed)
    compute_s: float  # compute time the pipeline used (measured wall time, or nominal)
    apply_time: float  # clock time when applied
    latency_s: float  # apply_time - obs.capture_time
    gated: bool = False  # True when the gate turned the command into STOP
    frame_age_s: float = 0.0  # how old the frame was when the loop took it: ready - obs.capture_time


Sink = Callable[[StepRecord], None]


@dataclass
class LoopStats:
    """Counters and recent latencies of one run; `summary()` gives the figures a person reads."""

    frames: int = 0
    decisions: int = 0
    overruns: int = 0
    pilot_errors: int = 0
    sink_errors: int = 0
    read_errors: int = 0
    started_at: float = 0.0
    ended_at: float = 0.0
    latencies_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))
    compute_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))
    frame_ages_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))

    def summary(self) -> dict[str, float | int]:
        elapsed = max(self.ended_at - self.started_at, 1e-9)
        lat = np.asarray(self.latencies_s, dtype=np.float64) * 1000.0
        comp = np.asarray(self.compute_s, dtype=np.float64) * 1000.0
        out: dict[str, float | int] = {
            "frames": self.frames,
            "decisions": self.decisions,
            "overruns": self.overruns,
            "pilot_errors": self.pilot_errors,
            "sink_errors": self.sink_errors,
            "read_errors": self.read_errors,
            "duration_s": round(elapsed, 4),
            "decision_hz": round(self.decisions / elapsed, 3),
        }
        if lat.size:
            out["latency_ms_p50"] = round(float(np.median(lat)), 3)
            out["latency_ms_p99"] = round(float(np.percentile(lat, 99)), 3)
        if comp.size:
            out["compute_ms_p50"] = round(float(np.median(comp)), 3)
        age = np.asarray(self.frame_ages_s, dtype=np.float64) * 1000.0
        if age.size:
            out["frame_age_ms_p50"] = round(float(np.median(age)), 3)
        return out


@dataclass
class _Pending:
    due: float
    obs: Observation
    command: Command
    compute_s: float
    ready: float  # clock time when backend.read() returned the frame


class DriveLoop:
    """Runs backend -> pilot -> backend at `hz` under `clock`, with the delay pipeline of `delay`.

    `pilot` and `delay` may be replaced between frames (hot swap). `gate` returns False while the car must
    not move (e-stop, lost link, not armed): commands are then replaced by STOP when they reach the actuators,
    including those already waiting in the delay line.
    """

    def __init__(
        self,
        backend: CarBackend,
        pilot: PilotFn,
        clock: Clock,
        *,
        hz: float = 20.0,
        delay: DelayConfig | None = None,
        sinks: Sequence[Sink] = (),
        gate: Callable[[], bool] | None = None,
        wall: Callable[[], float] = time.perf_counter,
        max_read_errors: int = 20,
    ) -> None:
        if not (math.isfinite(hz) and 0.1 <= hz <= 1000.0):
            raise ValueError(f"hz must be in [0.1, 1000], got {hz!r}")
        self.backend = backend
        self.pilot = pilot
        self.clock = clock
        self.hz = hz
        self.delay = delay or DelayConfig()
        self.sinks = list(sinks)
        self.gate = gate
        self._wall = wall
        self._max_read_errors = max_read_errors
        self._pending: deque[_Pending] = deque()
        self._compute_times: ComputeTimes | None = None  # the drawn compute times (delay.compute_spread)
        self.stats = LoopStats()

    @property
    def period(self) -> float:
        return 1.0 / self.hz

    def run(
        self,
        stop: threading.Event | None = None,
        *,
        max_frames: int | None = None,
        until: float | None = None,
    ) -> LoopStats:
        """Drive until `stop` is set, `max_frames` frames were decided, or the clock reaches `until`."""
        stats = self.stats = LoopStats(started_at=self.clock.now())
        self._pending.clear()
        self._compute_times = None  # each run draws its compute times afresh from delay.seed
        next_capture = self.clock.now()
        consecutive_read_errors = 0
        try:
            while not (stop is not None and stop.is_set()):
                capture_allowed = (max_frames is None or stats.frames < max_frames) and (
                    until is None or next_capture < until
                )
                if self._pending and (not capture_allowed or self._pending[0].due <= next_capture):
                    if until is not None and self._pending[0].due > until:
                        break
                    pending = self._pending.popleft()
                    self.clock.sleep_until(pending.due)
                    self._apply(pending)
                    continue
                if not capture_allowed:
                    break
                self.clock.sleep_until(next_capture)
                try:
                    obs = self.backend.read()
                except Exception:
                    stats.read_errors += 1
                    consecutive_read_errors += 1
                    log.exception("camera read failed (%d in a row); stopping", consecutive_read_errors)
                    self.backend.stop()
                    if consecutive_read_errors >= self._max_read_errors:
                        raise DriveLoopError(
                            f"backend.read failed {consecutive_read_errors} times in a row"
                        ) from None
                    next_capture = self.clock.now() + self.period
                    continue
                consecutive_read_errors = 0
                scheduled = next_capture
                ready = self.clock.now()
                command, compute_s = self._decide(obs)
                # Under a virtual clock this advances the world by the compute time; in real time it waits
                # out the rest of a nominal compute time (or returns at once when measured).
                self.clock.sleep_until(ready + compute_s)
                compute_s = max(compute_s, self.clock.now() - ready)  # a real clock may have run past it
                stats.frames += 1
                stats.compute_s.append(compute_s)
                due = ready + compute_s + self.delay.artificial_delay_s
                self._pending.append(_Pending(due, obs, command, compute_s, ready))
                if self.delay.pipelined:
                    next_capture = scheduled + self.period
                    now = self.clock.now()
                    if next_capture < now:
                        stats.overruns += 1
                        missed = math.ceil((now - next_capture) / self.period)
                        next_capture += missed * self.period
                else:
                    pending = self._pending.popleft()
                    self.clock.sleep_until(pending.due)
                    self._apply(pending)
                    free_at = self.clock.now()
                    next_capture = scheduled + self.period
                    if free_at > next_capture:
                        if free_at - next_capture > 0.1 * self.period:
                            stats.overruns += 1
                        next_capture = free_at
        finally:
            stats.ended_at = self.clock.now()
            self._pending.clear()
            self.backend.stop()
        return stats

    def _decide(self, obs: Observation) -> tuple[Command, float]:
        t0 = self._wall()
        try:
            command = self.pilot(obs).clamped()
        except Exception:
            self.stats.pilot_errors += 1
            if self.stats.pilot_errors <= 3 or self.stats.pilot_errors % 100 == 0:
                log.exception("pilot failed on frame %d (%d errors); STOP", obs.seq, self.stats.pilot_errors)
            command = STOP
        measured = self._wall() - t0
        delay = self.delay
        if delay.compute == "measured":
            compute_s = measured
        elif delay.compute_spread:
            if self._compute_times is None or self._compute_times.seed != delay.seed:
                self._compute_times = ComputeTimes(delay.seed)
            compute_s = self._compute_times.draw(delay.nominal_compute_s)
        else:
            compute_s = delay.nominal_compute_s
        return command, max(compute_s, 0.0)

    def _apply(self, pending: _Pending) -> None:
        gated = self.gate is not None and not self.gate()
        if gated:
            self.backend.stop()
            applied = self.backend.apply(STOP)
        else:
            applied = self.backend.apply(pending.command)
        now = self.clock.now()
        record = StepRecord(
            obs=pending.obs,
            pilot_command=pending.command,
            applied=applied,
            compute_s=pending.compute_s,
            apply_time=now,
            latency_s=now - pending.obs.capture_time,
            gated=gated,
            frame_age_s=pending.ready - pending.obs.capture_time,
        )
        self.stats.decisions += 1
        self.stats.latencies_s.append(record.latency_s)
        self.stats.frame_ages_s.append(record.frame_age_s)
        for sink in self.sinks:
            try:
                sink(record)
            except Exception:
                self.stats.sink_errors += 1
                if self.stats.sink_errors <= 3 or self.stats.sink_errors % 100 == 0:
                    log.exception("sink %r failed (%d errors)", sink, self.stats.sink_errors)
