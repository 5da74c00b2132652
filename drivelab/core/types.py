"""The small types every part shares: observations, commands, backends, pilots, clocks, and capabilities.

A backend or a pilot may offer optional capabilities, each a one-method runtime-checkable Protocol: the car
agent asks `isinstance(backend, Resettable)` and so on, and knows nothing else about what drives it (the
simulator offers all of them; the Donkey hardware none).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from drivelab.core.events import Event

if TYPE_CHECKING:
    from drivelab.core.wire import TrackOutline


def _finite(x: float, default: float = 0.0) -> float:
    return x if math.isfinite(x) else default


@dataclass(frozen=True)
class Command:
    """Steering and throttle in [-1, 1]; steering > 0 turns left, throttle < 0 brakes or reverses."""

    steering: float = 0.0
    throttle: float = 0.0

    def clamped(self) -> Command:
        """The same command with NaN/inf replaced by 0 and both channels clipped to [-1, 1]."""
        s = min(1.0, max(-1.0, _finite(float(self.steering))))
        t = min(1.0, max(-1.0, _finite(float(self.throttle))))
        return Command(s, t)

    def with_throttle(self, throttle: float) -> Command:
        return replace(self, throttle=throttle)


STOP = Command(0.0, 0.0)


@dataclass(frozen=True)
class Observation:
    """One camera frame as a pilot may see it: no ground truth here, ever.

    image: (H, W, 3) uint8, RGB. capture_time: seconds on the car's monotonic clock (virtual time in the
    simulator's batch mode). seq: frame sequence number, strictly increasing within one boot.
    """

    image: np.ndarray
    capture_time: float
    seq: int
    speed: float | None = None  # m/s, only where the car measures it (the simulated car does)
    battery_v: float | None = None  # V at the motor battery, only where the car measures it (the sim does)
    extras: dict[str, float] = field(default_factory=dict)


class CarBackend(Protocol):
    """What the drive loop needs from a car, simulated or real."""

    def read(self) -> Observation: ...

    def apply(self, command: Command) -> Command:
        """Send a command to the actuators; returns what was really applied (after clipping/calibration)."""
        ...

    def stop(self) -> None:
        """Throttle 0 and steering centred. Safe at any time, any number of times."""
        ...

    def close(self) -> None: ...


class Pilot(Protocol):
    """Maps an observation to a command. `name` identifies it in telemetry (e.g. 'teacher', 'onnx:<id>')."""

    name: str

    def __call__(self, obs: Observation) -> Command: ...


class Clock(Protocol):
    """Time source of the drive loop. Real time sleeps; virtual time advances the simulation instead."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None:
        """Return once now() >= t (immediately if t is in the past)."""
        ...


class RealClock:
    """Wall-clock time on the monotonic clock."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            time.sleep(dt)


# ---- optional capabilities -------------------------------------------------------------------------------


@runtime_checkable
class Resettable(Protocol):
    """A backend that can put the car back (the simulator: at rest on the centreline, no infraction)."""

    def reset(self) -> None: ...


@runtime_checkable
class GroundTruthEvents(Protocol):
    """A backend that knows laps and infractions itself (the simulator), as events on its capture clock."""

    def drain_events(self) -> Sequence[Event]:
        """The events since the last call (each once)."""
        ...


@runtime_checkable
class PoseSource(Protocol):
    """A backend that knows the car's pose on the track (x m, y m, yaw rad), for the frame header."""

    def pose(self) -> tuple[float, float, float] | None: ...


@runtime_checkable
class TrackSource(Protocol):
    """A backend that knows the track it drives (the simulator): its outline goes to the server in hello."""

    def track_outline(self) -> TrackOutline: ...


@runtime_checkable
class SpeedSettable(Protocol):
    """A pilot (the simulator's teacher) whose target speed, or speed cap, the operator may change live."""

    def set_target_speed(self, speed_m_s: float) -> None: ...

    def target_speed_m_s(self) -> float | None:
        """The speed (m/s) of its plan: what it drives to unless told to steer at a constant throttle."""
        ...


@runtime_checkable
class ConstantThrottle(Protocol):
    """A pilot (the simulator's teacher) that can steer at the operator's constant throttle instead of its
    own speed plan; told the throttle (None: back to the plan) so that its predictions use what is applied."""

    def set_constant_throttle(self, throttle: float | None) -> None: ...


@runtime_checkable
class LatencyAware(Protocol):
    """A pilot that plans for the capture -> actuation time (the predictive teacher); told when it changes."""

    def set_latency(self, latency_s: float) -> None: ...
