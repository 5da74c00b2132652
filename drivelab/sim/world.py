"""The simulated world: track + car physics + actuator transport delay + wall hits + laps + the camera.

`Simulator.step_to(t)` advances the fixed-step physics to sim time t. Commands enter a transport-delay queue
(`actuate`) and reach the servo/ESC `actuator_delay` later. When the car's body crosses a track edge an
InfractionEvent is recorded and the car is put back on the centreline at the nearest point, heading along the
track, at rest, and held there for the penalty time (the paper's procedure). Every forward crossing of the
start/finish line records a LapEvent. `truth()` is ground truth for the teacher, events and tests: never for
learned pilots, which only see `render()`'s frames.

A real lab's variance (`SimConfig.variance`, drivelab/sim/variance.py) is drawn at construction into
`Simulator.lab`: the car is put down off the line by the drawn start offset, `params` is `config.car` with the
drawn servo trim, backlash and start charge, and the floor's friction patches scale the tyres' grip at each
physics step. Resets (a wall hit's penalty, the operator's) put the car exactly on the centreline.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from drivelab.core.types import STOP, Command
from drivelab.sim.camera import CameraClock, CaptureLog
from drivelab.sim.config import SimConfig
from drivelab.sim.events import InfractionEvent, LapEvent, SimEvent
from drivelab.sim.margins import MarginMonitor
from drivelab.sim.physics import CarPhysics
from drivelab.sim.render import Renderer
from drivelab.sim.track import Track
from drivelab.sim.tracks import get_track
from drivelab.sim.variance import LabDraw, draw_lab


@dataclass(frozen=True)
class Truth:
    """Ground truth at one instant (sim time)."""

    time: float
    x: float
    y: float
    yaw: float
    speed: float  # m/s
    yaw_rate: float  # rad/s
    wheel_angle: float  # rad, > 0 left
    progress: float  # m along the centreline in [0, track length)
    lateral: float  # m off the centreline, > 0 left
    heading_error: float  # rad, car yaw minus track heading
    lap: int  # the lap being driven, 1 = the first
    lap_elapsed: float  # s into the current lap
    odometer: float  # m of progress since the start (unwrapped, negative when reversing past the start)
    battery_voltage: float  # V, open circuit
    state_of_charge: float
    motor_temp_rise: float  # K above ambient
    infractions: int  # total so far
    held: bool  # True while the car is held after a wall hit

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class Simulator:
    """One simulated car on one track; deterministic for its SimConfig (seed included)."""

    def __init__(self, config: SimConfig | None = None, *, track: Track | None = None) -> None:
        self.config = cfg = config or SimConfig()
        self.track = track if track is not None else get_track(cfg.track)
        self.lab: LabDraw = draw_lab(cfg, self.track.room)  # the lab's variance drawn for this world
        self.params = self.lab.car(cfg.car)  # the car as drawn (config.car is the nominal one)
        self.car = CarPhysics(self.params, seed=cfg.seed)
        friction = self.lab.friction
        # the floor's grip reaches the tyres where the physics takes a grip multiplier
        self._mu_at = friction.mu_scale if friction is not None else None
        self._now_frames = 0  # frames rendered "now" (render()), for their sensor noise
        self._renderer: Renderer | None = None
        self.time = 0.0  # s, sim time (what the virtual clock reads)
        self._phys_time = 0.0  # s, time of the physics state (equals `time` after step_to)
        self._queue: deque[tuple[float, Command]] = deque()  # (due time, command) in transport delay
        self.actuator = STOP  # the command at the servo/ESC now
        self._events: list[SimEvent] = []
        self._undrained = 0
        self.infractions = 0
        self._lap_infractions = 0
        self._laps_done = 0
        self._lap_start = 0.0
        self._yaw_rate = 0.0
        self._held_until = -1.0
        self.frame_seq: int | None = None  # the last camera frame's seq, stamped on events
        start = self.lab.start
        along = start.along_m if start is not None else 0.0
        x, y, h = self.track.pose_at(cfg.start_progress + along)
        if start is not None:  # put down by hand: off the centreline and turned a little
            x, y = x - start.across_m * math.sin(h), y + start.across_m * math.cos(h)
            h = math.remainder(h + math.radians(start.yaw_deg), 2 * math.pi)
        self.car.place(x, y, h)
        self._progress, self._lateral, self._track_heading = self.track.locate(x, y)
        # Progress since the line: the first lap event comes at the first crossing, wherever the car starts;
        # a car put down a few cm behind the line drives a whole out lap, one just past it too.
        self._odometer = cfg.start_progress % self.track.length + along
        if self._odometer >= self.track.length:
            self._odometer -= self.track.length
        half_w, half_l = cfg.car.body_width / 2, cfg.car.body_length / 2
        self._half_body = (half_w, half_l)
        self._edge = self.track.width / 2
        self._margins = MarginMonitor(self.track)  # per-turn excursions and wall margins (TurnEvent)
        # the free-running camera: the car's state at each capture instant (drivelab/sim/camera.py)
        car = self.car
        self.captures = CaptureLog(CameraClock.draw(cfg.camera, cfg.seed), (car.x, car.y, car.yaw))

    # --- control --------------------------------------------------------------------------------------------
    def actuate(self, command: Command) -> Command:
        """Queue a command; it reaches the actuators after the transport delay. Returns it clamped."""
        cmd = command.clamped()
        self._queue.append((self.time + self.params.actuator_delay, cmd))
        return cmd

    def stop_now(self) -> None:
        """Cut the actuators at once (e-stop): queue cleared, throttle 0, steering centred."""
        self._queue.clear()
        self.actuator = STOP

    def reset(self, progress: float | None = None) -> None:
        """Put the car at rest on the centreline (at `progress` or the nearest point), heading along it.

        The operator's reset: no infraction is recorded and no new penalty is held (the hold of a wall hit
        still runs out: the paper's penalty is time, not place); laps and timers go on.
        """
        s = self._progress if progress is None else progress % self.track.length
        x, y, h = self.track.pose_at(s)
        self.car.place(x, y, h)
        self.stop_now()
        self._yaw_rate = 0.0
        prev = self._progress
        self._progress, self._lateral, self._track_heading = self.track.locate(x, y)
        length = self.track.length
        if progress is None:  # a small move to the nearest point
            self._odometer += math.remainder(self._progress - prev, length)
        else:  # moved by hand: the lap being driven stays the same
            self._odometer = math.floor(self._odometer / length) * length + self._progress

    def pending(self) -> list[tuple[float, Command]]:
        """Commands still in the transport delay, as (due time, command), oldest first."""
        return list(self._queue)

    # --- time -----------------------------------------------------------------------------------------------
    def step_to(self, t: float) -> None:
        """Advance the physics up to sim time t (no-op when t is not ahead).

        Steps are `CarParams.dt` long, shortened where a command reaches the actuators or t comes first, so
        a command acts from its due time exactly and the state is that of time t: a grid-only update would
        add up to one step of delay, and make results depend on the step size (tested at 5 and 1 ms)."""
        if not t > self.time:  # also refuses NaN
            return
        dt = self.params.dt
        car = self.car
        queue = self._queue
        mu_at = self._mu_at
        captures = self.captures
        while self._phys_time < t - 1e-9:
            now = self._phys_time
            while queue and queue[0][0] <= now + 1e-9:
                self.actuator = queue.popleft()[1]
            end = min(now + dt, t)
            if queue and queue[0][0] < end - 1e-9:
                end = queue[0][0]  # the next command is due within this step: end the step there
            if now < self._held_until < end - 1e-9:
                end = self._held_until  # the penalty hold ends within this step
            h = end - now
            before = self._camera_state() if captures.due(end) else None  # a capture in this step
            if now < self._held_until - 1e-9:
                self._phys_time = end
                if before is not None:
                    captures.record(now, h, before, before, False)
                continue
            hits = self.infractions
            if mu_at is None:
                car.step(self.actuator.steering, self.actuator.throttle, dt=h)
            else:
                car.step(self.actuator.steering, self.actuator.throttle, mu_scale=mu_at(car.x, car.y), dt=h)
            self._phys_time = end
            self._yaw_rate = car.yaw_rate  # the dynamic model's state, not a difference of yaws
            self._after_step(end, h)
            if before is not None:
                captures.record(now, h, before, self._camera_state(), self.infractions != hits)
        self.time = t

    def _camera_state(self) -> tuple[float, float, float, float, float]:
        """What a camera capture records: x, y, yaw, speed, yaw rate."""
        car = self.car
        return (car.x, car.y, car.yaw, car.v, self._yaw_rate)

    def step(self, seconds: float) -> None:
        """Advance sim time by `seconds`."""
        self.step_to(self.time + seconds)

    def _after_step(self, t: float, h: float) -> None:
        car = self.car
        prev = self._progress
        s, lat, th = self.track.locate(car.x, car.y)
        self._progress, self._lateral, self._track_heading = s, lat, th
        length = self.track.length
        odo_prev = self._odometer
        self._odometer = odo_prev + math.remainder(s - prev, length)
        rel = car.yaw - th
        half_w, half_l = self._half_body
        reach = half_w * abs(math.cos(rel)) + half_l * abs(math.sin(rel))
        # a turn's window may end on the start line: its margins come before the lap they belong to
        if (turn := self._margins.step(t, self._odometer, lat, reach, self.frame_seq)) is not None:
            self._events.append(turn)
        target = (self._laps_done + 1) * length
        if self._odometer >= target:  # also after a reset that moved the car over the line
            frac = min(1.0, max(0.0, (target - odo_prev) / max(self._odometer - odo_prev, 1e-12)))
            t_cross = t - h * (1.0 - frac)
            self._laps_done += 1
            self._events.append(
                LapEvent(
                    time=t_cross,
                    lap=self._laps_done,
                    lap_time=t_cross - self._lap_start,
                    infractions=self._lap_infractions,
                    x=car.x,
                    y=car.y,
                    seq=self.frame_seq,
                )
            )
            self._lap_start = t_cross
            self._lap_infractions = 0
        if abs(lat) + reach > self._edge:
            self._wall_hit(t, s, lat)

    def _wall_hit(self, t: float, s: float, lat: float) -> None:
        car = self.car
        self.infractions += 1
        self._lap_infractions += 1
        self._events.append(
            InfractionEvent(
                time=t, lap=self._laps_done + 1, x=car.x, y=car.y, progress=s, lateral=lat, seq=self.frame_seq
            )
        )
        x, y, h = self.track.pose_at(s)
        car.place(x, y, h)
        self._queue.clear()
        self.actuator = STOP
        self._yaw_rate = 0.0
        self._progress, self._lateral, self._track_heading = self.track.locate(x, y)
        self._held_until = t + self.config.penalty_s

    @property
    def physics_time(self) -> float:
        """Sim time of the physics state (`time` once stepped there; only a held car skips steps)."""
        return self._phys_time

    @property
    def progress(self) -> float:
        """Progress (m) along the centreline of the car's body centre now."""
        return self._progress

    # --- observation ----------------------------------------------------------------------------------------
    @property
    def renderer(self) -> Renderer:
        if self._renderer is None:
            cfg = self.config
            self._renderer = Renderer(self.track, cfg.camera, cfg.seed, room_lighting=cfg.variance.lighting)
        return self._renderer

    def render(self) -> np.ndarray:
        """The frame (H, W, 3) uint8 RGB that a camera exposed right now would show (previews, tests).

        The drive loop's frames come from the free-running camera instead: `captures`, `SimBackend.read`."""
        car = self.car
        self._now_frames -= 1  # negative frame numbers: never a capture's own noise
        return self.renderer.render(car.x, car.y, car.yaw, car.v, self._yaw_rate, self.time, self._now_frames)

    def truth(self) -> Truth:
        """Ground truth now."""
        car = self.car
        return Truth(
            time=self.time,
            x=car.x,
            y=car.y,
            yaw=car.yaw,
            speed=car.v,
            yaw_rate=self._yaw_rate,
            wheel_angle=car.delta,
            progress=self._progress,
            lateral=self._lateral,
            heading_error=math.remainder(car.yaw - self._track_heading, 2 * math.pi),
            lap=self._laps_done + 1,
            lap_elapsed=self.time - self._lap_start,
            odometer=self._odometer,
            battery_voltage=car.battery_voltage(),
            state_of_charge=car.soc,
            motor_temp_rise=car.temp_rise,
            infractions=self.infractions,
            held=self._phys_time < self._held_until,
        )

    # --- events ---------------------------------------------------------------------------------------------
    @property
    def events(self) -> list[SimEvent]:
        """Every event since the start, oldest first."""
        return list(self._events)

    def drain_events(self) -> list[SimEvent]:
        """Events not drained before, oldest first."""
        out = self._events[self._undrained :]
        self._undrained = len(self._events)
        return out

    @property
    def laps(self) -> list[LapEvent]:
        return [e for e in self._events if isinstance(e, LapEvent)]
