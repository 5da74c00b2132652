"""The car process: backend + pilots + drive loop + link, and the server's commands.

    camera -> ModePilot (user | teacher | pilot_steering | pilot) -> GuardedBackend -> actuators
                                   \\-> frame sink -> FrameStreamer -> Spool -> Link -> server

Every command from the server is answered with an ack carrying the car's state. E-stop acts at once from
the link thread (it does not wait for the drive loop); the watchdog in `GuardedBackend` stops the car when
the server's heartbeat goes missing or the drive loop stalls, and the car stays stopped until re-armed.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from car_agent import __version__
from car_agent.backends.guard import GuardedBackend, GuardError
from car_agent.detector import LapDetector
from car_agent.drive import DelayConfig, DriveLoop, LoopStats, StepRecord
from car_agent.frames import frame_header
from car_agent.link import Link, LinkConfig
from car_agent.pilots.modes import ModePilot, ModePilotError
from car_agent.pilots.onnx import ModelLoadError, OnnxPilot, load_model_from_url
from car_agent.pilots.remote import RemoteUserPilot
from car_agent.spool import FrameStreamer, OutgoingFrame, Spool
from drivelab.core import wire
from drivelab.core.errors import DrivelabError
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.types import (
    CarBackend,
    Clock,
    ConstantThrottle,
    GroundTruthEvents,
    LatencyAware,
    Observation,
    Pilot,
    PoseSource,
    RealClock,
    Resettable,
    SpeedSettable,
    TrackSource,
)

log = logging.getLogger(__name__)


class CommandRefused(DrivelabError, ValueError):
    """A command this car cannot carry out; the ack says why."""


@dataclass(frozen=True)
class AgentConfig:
    """Everything the car process is started with (the CLI builds it from flags)."""

    car_id: str
    backend: str  # "sim" | "donkey" | a test backend's name
    hz: float = 20.0
    mode: wire.Mode = "user"
    throttle: float = 0.3  # the operator's constant throttle (pilot_steering; teacher at "constant")
    max_throttle: float = 1.0  # the car's cap on |throttle| at actuation, every mode (docs/speed.md)
    teacher_throttle: wire.TeacherThrottle = "speed_plan"  # teacher mode: its speed plan, or `throttle`
    armed_at_start: bool = False  # arm as soon as the first heartbeat arrives (the simulated car)
    heartbeat_timeout_s: float = 0.5
    stall_timeout_s: float = 0.5
    user_timeout_s: float = 0.5
    jpeg_quality: int = 90
    spool_frames: int = 2400  # two minutes at 20 Hz
    spool_bytes: int = 64 * 1024 * 1024
    frame_queue: int = 64
    track: str | None = None  # the track it drives (the simulator's, or the operator's name for a real one)

    def __post_init__(self) -> None:
        if self.mode not in wire.MODES:
            raise ValueError(f"mode must be one of {wire.MODES}, got {self.mode!r}")
        if not -1.0 <= self.throttle <= 1.0:
            raise ValueError(f"throttle must be in [-1, 1], got {self.throttle}")
        if not 0.0 <= self.max_throttle <= 1.0:
            raise ValueError(f"max_throttle must be in [0, 1], got {self.max_throttle}")
        if self.teacher_throttle not in ("speed_plan", "constant"):
            raise ValueError(f"teacher_throttle must be speed_plan or constant: {self.teacher_throttle!r}")
        for name in ("heartbeat_timeout_s", "stall_timeout_s", "user_timeout_s"):
            value = getattr(self, name)
            if not 0.05 <= value <= 10.0:
                raise ValueError(f"{name} must be in [0.05, 10] s, got {value}")
        if min(self.spool_frames, self.spool_bytes, self.frame_queue) < 1:
            raise ValueError("spool_frames, spool_bytes and frame_queue must be positive")


class CarAgent:
    """One car: run() drives until stopped; the link thread calls handle() for each server message."""

    def __init__(
        self,
        config: AgentConfig,
        backend: CarBackend,
        link: LinkConfig,
        *,
        teacher: Pilot | None = None,
        label_from_teacher: bool = False,
        clock: Clock | None = None,
        model_loader: Callable[[wire.LoadModel], OnnxPilot] | None = None,
        lap_detector: LapDetector | None = None,
    ) -> None:
        self.config = config
        self.boot_id = uuid.uuid4().hex[:16]
        self.clock = clock or RealClock()
        self.remote = RemoteUserPilot(config.user_timeout_s)
        pose = backend.pose if isinstance(backend, PoseSource) else None
        self.pilot = ModePilot(
            self.remote, teacher=teacher, label_from_teacher=label_from_teacher, mode=config.mode, pose=pose
        )
        self.pilot.throttle = config.throttle
        self.pilot.teacher_throttle = config.teacher_throttle
        self.spool = Spool(config.spool_frames, config.spool_bytes)
        self.link = Link(
            link,
            self.spool,
            car_id=config.car_id,
            boot_id=self.boot_id,
            hello=self._hello,
            on_message=self.handle,
            on_state=self._on_link_state,
        )
        self.guard = GuardedBackend(
            backend,
            heartbeat=lambda: self.link.last_heartbeat,
            heartbeat_timeout_s=config.heartbeat_timeout_s,
            stall_timeout_s=config.stall_timeout_s,
            expected_cycle_s=self._expected_cycle_s,
            on_trip=self._on_trip,
        )
        self.guard.set_max_throttle(config.max_throttle)
        self._tell_teacher_throttle()
        self.streamer = FrameStreamer(
            self.spool,
            on_spooled=self.link.notify_frames,
            jpeg_quality=config.jpeg_quality,
            max_queued=config.frame_queue,
        )
        self.loop = DriveLoop(
            self.guard, self.pilot, self.clock, hz=config.hz, sinks=[self._sink], gate=self.guard.allowed
        )
        self.recording = False
        self.session_id: str | None = None
        self._events = backend.drain_events if isinstance(backend, GroundTruthEvents) else None
        self._outline = backend.track_outline() if isinstance(backend, TrackSource) else None
        self._model_loader = model_loader or (lambda cmd: load_model_from_url(cmd, link.server, link.token))
        self._loading = threading.Lock()
        self._arm_on_link = config.armed_at_start
        self.lap_detector = lap_detector  # start tape on the frames -> lap events, source detector

    # ---- state ------------------------------------------------------------------------------------------

    def state(self) -> wire.CarState:
        """The car's control state as the server sees it."""
        model = self.pilot.model
        return wire.CarState(
            mode=self.pilot.mode,
            armed=self.guard.armed,
            estopped=self.guard.estopped,
            throttle=self.pilot.throttle,
            steering_trim=self.guard.steering_trim,
            artificial_delay_ms=self.loop.delay.artificial_delay_s * 1000.0,
            recording=self.recording,
            model_id=model.model_id if model is not None else None,
            link_ok=self.guard.link_ok(),
            stop_reason=None if self.guard.allowed() else (self.guard.stop_reason or "no link"),
            teacher_speed_m_s=self._teacher_speed(),
            pipelined=self.loop.delay.pipelined,
            max_throttle=self.guard.max_throttle,
            teacher_throttle=self.pilot.teacher_throttle if self.pilot.teacher is not None else None,
            throttle_source=self.pilot.throttle_source(),
        )

    def _teacher_speed(self) -> float | None:
        teacher = self.pilot.teacher
        return teacher.target_speed_m_s() if isinstance(teacher, SpeedSettable) else None

    def _hello(self, offset: float, rtt: float | None) -> wire.Hello:
        caps = ["user", "onnx", "artificial_delay", "shadow"] + (["teacher"] if self.pilot.teacher else [])
        model = self.pilot.model
        return wire.Hello(
            protocol_version=wire.PROTOCOL_VERSION,
            car_id=self.config.car_id,
            boot_id=self.boot_id,
            backend=self.config.backend,
            capabilities=tuple(caps),
            model_id=model.model_id if model is not None else None,
            clock_offset_s=offset,
            clock_rtt_s=rtt,
            agent_version=__version__,
            track=self.config.track,
            track_outline=self._outline,
            state=self.state(),
        )

    def _expected_cycle_s(self) -> float:
        d = self.loop.delay
        compute = d.nominal_compute_s if d.compute == "nominal" else 0.0
        return self.loop.period + d.artificial_delay_s + compute

    def _on_link_state(self, connected: bool) -> None:
        """A socket known to be closed stops the car at once (the watchdog would only ~0.5 s later)."""
        log.debug("link %s", "connected" if connected else "lost")
        if not connected:
            self.guard.trip("link lost: connection to the server closed")

    def send_event(self, kind: EventKind, source: EventSource = EventSource.CAR, **fields: Any) -> None:
        """Hand an event to the link, which numbers it (`eseq`) and keeps it until the server acks it."""
        fields.setdefault("time", self.clock.now())
        self.link.send_event(Event(kind=kind, source=source, **fields))

    def _on_trip(self, reason: str) -> None:
        self.send_event(EventKind.WATCHDOG, detail=reason)
        self.link.send(wire.StateReport(state=self.state()))

    # ---- server messages (called on the link thread) ----------------------------------------------------

    def handle(self, msg: wire.ServerMessage) -> None:
        """React to a server message; commands are acked (load_model acks when the model is in or refused)."""
        if isinstance(msg, wire.Drive):
            self.remote.update(msg.steering, msg.throttle)
        elif isinstance(msg, wire.CommandMessage):
            if isinstance(msg.command, wire.LoadModel):
                self._start_model_load(msg.id, msg.command)
                return
            try:
                self.execute(msg.command)
            except (GuardError, ModePilotError, ValueError) as exc:
                self.link.send(
                    wire.Ack(command_id=msg.id, ok=False, error=str(exc)[:1000], state=self.state())
                )
                return
            except Exception as exc:  # a bug must still answer the operator, and never kill the link
                log.exception("command %s (%s) failed", msg.id, msg.command.kind)
                error = f"internal error: {type(exc).__name__}: {exc}"[:1000]
                self.link.send(wire.Ack(command_id=msg.id, ok=False, error=error, state=self.state()))
                return
            self.link.send(wire.Ack(command_id=msg.id, ok=True, state=self.state()))

    def execute(self, cmd: wire.AnyCommand) -> None:
        """Apply one command (not load_model); raises GuardError/ModePilotError/ValueError to refuse it."""
        if isinstance(cmd, wire.EStop):
            self.guard.estop()
        elif isinstance(cmd, wire.Arm):
            self.guard.arm()
        elif isinstance(cmd, wire.SetMode):
            self.pilot.set_mode(cmd.mode)
        elif isinstance(cmd, wire.SetThrottle):
            self.pilot.throttle = cmd.throttle
            self._tell_teacher_throttle()
        elif isinstance(cmd, wire.SetMaxThrottle):
            self.guard.set_max_throttle(cmd.max_throttle)
        elif isinstance(cmd, wire.SetTrim):
            self.guard.steering_trim = cmd.steering_trim
        elif isinstance(cmd, wire.SetDelay):
            self.loop.delay = dataclasses.replace(
                self.loop.delay, artificial_delay_s=cmd.artificial_delay_ms / 1e3
            )
            self._tell_teacher_latency()
        elif isinstance(cmd, wire.SetPilotOptions):
            self._set_options(cmd)
        elif isinstance(cmd, wire.Reset):
            self.reset_car()
        elif isinstance(cmd, wire.Record):
            self.recording = cmd.on
            self.session_id = cmd.session_id if cmd.on else None
        else:
            raise ValueError(f"command {cmd.kind} is not handled here")

    def reset_car(self) -> None:
        """Forget the model's frame history and put the car back; CommandRefused if the backend cannot."""
        self.pilot.reset()
        backend = self.guard.backend
        if not isinstance(backend, Resettable):
            raise CommandRefused(
                f"backend {self.config.backend!r} cannot reset the car: put it back on the track by hand "
                "(the model's frame history was cleared)"
            )
        backend.reset()
        self.send_event(EventKind.RESET, EventSource.OPERATOR)

    def set_teacher_speed(self, speed_m_s: float) -> None:
        """Set the teacher's target speed (m/s), or its cap on a curvature profile; refused if it cannot."""
        teacher = self.pilot.teacher
        if teacher is None:
            raise ModePilotError("teacher_speed_m_s needs the simulator's teacher; this car has none")
        if not isinstance(teacher, SpeedSettable):  # a capability of the pilot, not knowledge of it
            raise ModePilotError(f"teacher {teacher.name!r} has no target speed to set")
        teacher.set_target_speed(speed_m_s)  # all or nothing; a ValueError when out of range

    def _set_options(self, cmd: wire.SetPilotOptions) -> None:
        """Apply set_pilot_options all or nothing: every field is checked before any is applied."""
        changes: dict[str, Any] = {}
        if cmd.pipelined is not None:
            changes["pipelined"] = cmd.pipelined
        if cmd.compute is not None:
            changes["compute"] = cmd.compute
        if cmd.nominal_compute_ms is not None:
            changes["nominal_compute_s"] = cmd.nominal_compute_ms / 1e3
        delay = dataclasses.replace(self.loop.delay, **changes) if changes else None  # checks the values
        if cmd.shadow is not None:
            self.pilot.check_shadow(cmd.shadow)
        if cmd.teacher_throttle is not None and self.pilot.teacher is None:
            raise ModePilotError("teacher_throttle needs the simulator's teacher; this car has none")
        if cmd.teacher_speed_m_s is not None:
            # the last check and the first change: it refuses before changing anything, and what follows
            # was checked above (commands run one at a time on the link thread)
            self.set_teacher_speed(cmd.teacher_speed_m_s)
        if cmd.shadow is not None:
            self.pilot.set_shadow(cmd.shadow)
        if cmd.teacher_throttle is not None:
            self.pilot.teacher_throttle = cmd.teacher_throttle
        if cmd.teacher_speed_m_s is not None or cmd.teacher_throttle is not None:
            self._tell_teacher_throttle()
        if delay is not None:
            self.loop.delay = delay
            self._tell_teacher_latency()

    def _tell_teacher_throttle(self) -> None:
        """A teacher at "constant" steers at the operator's throttle: tell it (ConstantThrottle), so that a
        predictive teacher plans with the throttle that is applied; at "speed_plan" it drives its plan."""
        teacher = self.pilot.teacher
        if isinstance(teacher, ConstantThrottle):
            constant = self.pilot.teacher_throttle == "constant"
            teacher.set_constant_throttle(self.pilot.throttle if constant else None)

    def _tell_teacher_latency(self) -> None:
        """A predictive teacher plans for the capture -> apply time; keep it in step with the delay."""
        teacher = self.pilot.teacher
        if isinstance(teacher, LatencyAware):
            d = self.loop.delay
            teacher.set_latency(
                d.artificial_delay_s + (d.nominal_compute_s if d.compute == "nominal" else 0.0)
            )

    def _start_model_load(self, command_id: str, cmd: wire.LoadModel) -> None:
        if not self._loading.acquire(blocking=False):
            self.link.send(wire.Ack(command_id=command_id, ok=False, error="a model is already loading"))
            return
        threading.Thread(
            target=self._load_model, args=(command_id, cmd), name="car-model-load", daemon=True
        ).start()

    def _load_model(self, command_id: str, cmd: wire.LoadModel) -> None:
        error: str | None = None
        try:
            self.pilot.swap_model(self._model_loader(cmd))
        except (ModelLoadError, ModePilotError) as exc:
            error = str(exc)[:1000]
            log.error("model %s refused: %s (keeping %s)", cmd.model_id, exc, self.pilot.model_name())
        except Exception as exc:  # whatever went wrong, the old model stays and the operator hears why
            error = f"internal error: {type(exc).__name__}: {exc}"[:1000]
            log.exception("model %s failed to load (keeping %s)", cmd.model_id, self.pilot.model_name())
        finally:
            self._loading.release()  # before the ack, so a push right after it is not refused as busy
        self.link.send(wire.Ack(command_id=command_id, ok=error is None, error=error, state=self.state()))
        if error is None:
            log.info("model %s loaded", cmd.model_id)
            self.send_event(EventKind.MODEL, detail=cmd.model_id)

    # ---- the drive loop's sink --------------------------------------------------------------------------

    def _sink(self, record: StepRecord) -> None:
        if self._arm_on_link and self.guard.link_ok():
            self._arm_on_link = False
            try:
                self.guard.arm()
            except GuardError as exc:  # the link went away between the check and the arming
                log.warning("not armed at start: %s", exc)
            self.link.send(wire.StateReport(state=self.state()))
        header = frame_header(record, self.pilot.decision_for(record.obs.seq), self.pilot.mode)
        self.streamer.offer(OutgoingFrame(record.obs.image, header))
        self._forward_events()
        self._detect_lap(record.obs)

    def _forward_events(self) -> None:
        if self._events is None:
            return
        for ev in self._events():  # the backend's ground truth: numbered and kept by the link until acked
            self.link.send_event(ev)

    def _detect_lap(self, obs: Observation) -> None:
        """Give the frame to the start-line detector; a crossing becomes a lap event (source detector)."""
        lap = self.lap_detector.update(obs.image, obs.capture_time, obs.seq) if self.lap_detector else None
        if lap is not None:
            self.send_event(
                EventKind.LAP,
                EventSource.DETECTOR,
                time=lap.time,
                seq=lap.seq,
                lap=lap.lap,
                lap_time_s=lap.lap_time_s,
                data={"speed_m_s": round(lap.speed_m_s, 3)},
            )

    # ---- lifecycle --------------------------------------------------------------------------------------

    def run(self, stop: threading.Event | None = None, *, max_frames: int | None = None) -> LoopStats:
        """Connect, drive until `stop` is set (or max_frames), then stop the car and close everything."""
        self.streamer.start()
        self.link.start()
        self.guard.start_watchdog()
        try:
            return self.loop.run(stop, max_frames=max_frames)
        finally:
            self.guard.close_watchdog()
            self.guard.stop()
            self.streamer.close()
            if not self.link.flush(1.0):
                log.warning("%d frame(s) not acknowledged at exit", len(self.spool))
            self.link.close()
            self.guard.backend.close()

    @property
    def delay(self) -> DelayConfig:
        return self.loop.delay
