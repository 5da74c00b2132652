"""The simulated car behind the CarBackend interface, its clocks, and `make_sim` for a car process.

Virtual time (`VirtualClock`): `now()` is sim time and `sleep_until(t)` steps the physics to t, so the drive
loop runs as fast as the CPU allows. Real time (`SimBackend(..., realtime=True)`): every read/apply first
advances the physics to the wall clock, and capture times are on that clock (RealClock), as on a real car.

The camera runs free (drivelab/sim/camera.py): `read()` takes the newest frame it has not returned before,
captured 0 to one frame period (plus half the exposure) earlier, and renders only that one.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.types import Clock, Command, Observation, RealClock
from drivelab.sim.config import SimConfig
from drivelab.sim.errors import SimError
from drivelab.sim.events import LapEvent, SimEvent, TurnEvent
from drivelab.sim.teacher import SpeedPlan, Teacher
from drivelab.sim.world import Simulator

log = logging.getLogger(__name__)

OUTLINE_STEP_M = 0.05  # spacing of the centreline points sent for maps
MAX_CATCH_UP_S = 2.0  # real time: a larger lag behind the wall clock pauses the world instead
MAX_FRAME_WAITS = 8  # read(): waits for a new frame before giving up (one is enough unless the clock stalls)


class SimClosedError(SimError):
    """The simulated car was closed; it reads no more frames."""


class VirtualClock:
    """Clock whose time is the simulator's: sleeping steps the physics instead of waiting."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim

    def now(self) -> float:
        return self.sim.time

    def sleep_until(self, t: float) -> None:
        self.sim.step_to(t)


class PacedClock:
    """Sim time for a live car that runs up to `time_scale` times faster than the wall clock (`--time-scale`).

    Like the virtual clock, its time moves only when the drive loop sleeps, so every decision is taken at
    its sim time (20 Hz of sim time) however busy the CPU is; `sleep_until` also waits on the wall clock
    until that sim time is due at K x speed. A slow CPU therefore slows the world, never skips decisions; a
    lag beyond `max_lag_s` of wall time is forgiven rather than caught up in a burst. Only the sim runs
    faster: heartbeats, the watchdog and the remote user's timeout stay on the wall clock.
    """

    def __init__(
        self,
        time_scale: float,
        *,
        wall: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        max_lag_s: float = 0.25,
    ) -> None:
        if not (math.isfinite(time_scale) and 0.01 <= time_scale <= 1000.0):
            raise SimError(f"time scale must be within [0.01, 1000], got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._wall, self._sleep, self._max_lag_s = wall, sleep, max_lag_s
        self._wall0 = wall()
        self._t0 = self._t = self._wall0  # starts at the monotonic clock, so capture times look like one

    def now(self) -> float:
        return self._t

    def sleep_until(self, t: float) -> None:
        if t <= self._t:
            return
        due = self._wall0 + (t - self._t0) / self.time_scale
        late = self._wall() - due
        if late > self._max_lag_s:
            self._wall0 += late  # behind the pace: restart it from now instead of racing to catch up
        elif late < 0:
            self._sleep(-late)
        self._t = t


class SimBackend:
    """CarBackend of the simulated car: renders frames, queues commands into the actuator delay."""

    def __init__(self, sim: Simulator, *, realtime: bool = False, clock: Clock | None = None) -> None:
        self.sim = sim
        self.realtime = realtime
        if realtime:
            self.clock: Clock = clock or RealClock()
            self._origin = self.clock.now() - sim.time  # capture time = origin + sim time
        else:
            self.clock = clock or VirtualClock(sim)
            self._origin = 0.0
        self._seq = 0
        self._last_frame = -(2**62)  # index of the last camera capture returned
        self._last_pose: tuple[float, float, float] | None = None  # where it was captured
        self._closed = False
        self._lock = threading.Lock()  # real time: the link thread may stop() while the loop reads

    def _sync(self) -> None:
        if not self.realtime:
            return
        target = self.clock.now() - self._origin
        lag = target - self.sim.time
        if lag > MAX_CATCH_UP_S:
            # A stall (a suspended laptop, a debugger): the world pauses instead of replaying it in one go.
            log.warning("simulator %.1f s behind the wall clock: pausing the world over the gap", lag)
            self._origin += lag - self.sim.params.dt
            target = self.clock.now() - self._origin
        self.sim.step_to(target)

    def read(self) -> Observation:
        """The newest frame of the free-running camera that this backend has not returned before.

        Like the car's `ThreadedCamera` it never returns a frame twice: when the newest one was taken
        already, it waits for the next (virtual time: steps the world to when that frame can be read; real
        time: sleeps on the clock). Donkey's own camera part would hand the same frame over again; here seq
        and capture_time both increase strictly. capture_time is the frame's capture instant (mid-exposure)
        on this backend's clock; `speed` and `battery_v` are read now. Only the frames taken are rendered.
        """
        for _ in range(MAX_FRAME_WAITS):
            with self._lock:
                if self._closed:
                    raise SimClosedError("the simulated car is closed")
                self._sync()
                sim = self.sim
                cap = sim.captures.newest_readable(sim.time)
                if cap is not None and cap.frame > self._last_frame:
                    if sim.physics_time == 0.0:  # not stepped yet: the car is where it was (last) put down
                        car = sim.car
                        cap = cap._replace(x=car.x, y=car.y, yaw=car.yaw, speed=car.v, yaw_rate=0.0)
                    image = sim.renderer.render(
                        cap.x, cap.y, cap.yaw, cap.speed, cap.yaw_rate, cap.time, cap.frame
                    )
                    self._last_frame = cap.frame
                    self._last_pose = (cap.x, cap.y, cap.yaw)
                    self._seq += 1
                    sim.frame_seq = self._seq
                    car = sim.car
                    t = self._origin + cap.time
                    return Observation(image, t, self._seq, speed=car.v, battery_v=car.battery_voltage())
                wake = self._next_frame_time(cap.frame if cap is not None else None)
                if not self.realtime:
                    sim.step_to(wake)
                    continue
            self.clock.sleep_until(self._origin + wake)
        raise SimError(f"the simulated camera gave no new frame after {MAX_FRAME_WAITS} waits")

    def _next_frame_time(self, newest: int | None) -> float:
        """Sim time at which the next frame not yet returned can be read (its capture recorded too)."""
        sim = self.sim
        log = sim.captures
        k = max(self._last_frame + 1, newest + 1 if newest is not None else log.oldest_index)
        # the world's steps land on the time asked for, so stepping to the capture instant records it
        return max(log.readable_at(k), log.clock.time_of(k), sim.time)

    def apply(self, command: Command) -> Command:
        """Queue the clamped command into the actuator transport delay; returns it."""
        with self._lock:
            self._sync()
            return self.sim.actuate(command)

    def stop(self) -> None:
        """Throttle 0 and steering centred at once, bypassing the transport delay."""
        with self._lock:
            self.sim.stop_now()

    def reset(self, progress: float | None = None) -> None:
        """Operator reset: the car at rest on the centreline (at `progress` m, or the nearest point)."""
        with self._lock:
            self.sim.reset(progress)

    def close(self) -> None:
        with self._lock:
            self.sim.stop_now()
            self._closed = True

    def to_sim_time(self, t: float) -> float:
        """Sim time of a capture/clock time of this backend."""
        return t - self._origin

    def drain_events(self) -> list[Event]:
        """Lap and infraction events since the last call (source sim), on this backend's capture clock."""
        with self._lock:
            events = self.sim.drain_events()
        return [sim_event_to_event(replace(e, time=e.time + self._origin)) for e in events]

    def track_outline(self) -> wire.TrackOutline:
        """The track's centreline every ~5 cm from the start line, for the server's maps (TrackSource)."""
        track = self.sim.track
        step = max(1, round(OUTLINE_STEP_M / track.step))
        idx = range(0, len(track.x), step)
        if len(idx) > wire.MAX_OUTLINE_POINTS:
            idx = range(0, len(track.x), -(-len(track.x) // wire.MAX_OUTLINE_POINTS))
        points = tuple((round(float(track.x[i]), 4), round(float(track.y[i]), 4)) for i in idx)
        return wire.TrackOutline(name=track.name, width_m=track.width, centreline=points)

    def pose(self) -> tuple[float, float, float]:
        """Ground-truth pose (x m, y m, yaw rad) where the last frame read was captured (the car's pose now
        before the first), for the frame header (a pilot never sees it)."""
        if self._last_pose is not None:
            return self._last_pose
        car = self.sim.car
        return (car.x, car.y, car.yaw)


def sim_event_to_event(ev: SimEvent) -> Event:
    """A simulator lap, infraction or turn as the shared session event (source sim, ground truth)."""
    if isinstance(ev, TurnEvent):  # time: when the car entered the turn's window (drivelab/sim/margins.py)
        return Event(
            kind=EventKind.TURN,
            source=EventSource.SIM,
            time=ev.time,
            seq=ev.seq,
            lap=ev.lap,
            data={
                "turn": ev.turn,
                "direction": ev.direction,
                "inside_cm": ev.inside_cm,
                "outside_cm": ev.outside_cm,
                "margin_cm": ev.margin_cm,
                "hit": ev.hit,
                "duration_s": round(ev.duration, 4),
            },
        )
    if isinstance(ev, LapEvent):
        return Event(
            kind=EventKind.LAP,
            source=EventSource.SIM,
            time=ev.time,
            seq=ev.seq,
            lap=ev.lap,
            lap_time_s=ev.lap_time,
            position=(ev.x, ev.y),
            data={"infractions": ev.infractions},
        )
    return Event(
        kind=EventKind.INFRACTION,
        source=EventSource.SIM,
        time=ev.time,
        seq=ev.seq,
        lap=ev.lap,
        position=(ev.x, ev.y),
        detail=ev.kind,
        data={"progress": ev.progress, "lateral": ev.lateral},
    )


@dataclass
class SimCar:
    """What a car process needs to run the simulated car: world, backend, the clock to drive with, teacher."""

    sim: Simulator
    backend: SimBackend
    clock: Clock
    teacher: Teacher

    def drain_events(self) -> list[Event]:
        return self.backend.drain_events()


def make_sim(
    config: SimConfig | None = None,
    *,
    realtime: bool = False,
    speed: SpeedPlan | str = "fast",
    predictive: bool = False,
    latency_s: float = 0.024,
    time_scale: float = 1.0,
) -> SimCar:
    """A simulated car: virtual time by default, real time (wall clock) with `realtime=True`.

    `time_scale` K != 1 (real time only) runs the live world up to K times faster than the wall clock on a
    `PacedClock`: 30 laps of a lap-time test in a fraction of their sim time, through the same agent.

    `latency_s` is the teacher's expected capture -> apply time (compute + artificial delay), for its
    predictive option; `teacher.set_latency()` again when the delay changes.
    """
    sim = Simulator(config or SimConfig())
    if realtime:  # build the textures now, or the first live frame is late by their build (~0.2 s)
        sim.renderer  # noqa: B018
    if time_scale != 1.0 and not realtime:
        raise SimError("time_scale is for a live (realtime) simulated car; virtual time runs flat out")
    paced = PacedClock(time_scale) if realtime and time_scale != 1.0 else None
    backend = SimBackend(sim, realtime=realtime, clock=paced)
    teacher = Teacher(sim, speed, predictive=predictive, latency_s=latency_s)
    return SimCar(sim, backend, backend.clock, teacher)
