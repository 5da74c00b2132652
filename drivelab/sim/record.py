"""Headless recording in virtual time: the simulated car drives N laps or T seconds into an ordinary session.

This is `drivelab sim record` (and the server's record job, which runs that command). The loop is the car's
own: `car_agent.drive.DriveLoop` under the simulator's `VirtualClock`, the car's `ModePilot` (teacher, or an
ONNX model with the teacher's steering as the label), its frame header (`car_agent.frames.frame_header`) and
its JPEG encoder (`car_agent.frames.encode_jpeg`). So every frame is stored exactly as a live car would have
sent it, and the simulator's laps and wall hits become the session's events (`SimBackend.drain_events`,
numbered with `eseq` as the car's link numbers them).

The session is written with `SessionWriter` into ``<sessions_dir>/.rec-<id>/`` and synced every
`sync_every` frames (one fdatasync per batch: durability at a cost of ~10 µs a frame); at the end the writer
is closed (the last sync) and the folder renamed to ``<sessions_dir>/<id>/`` (then the parent directory is
fsynced). A session folder therefore appears only once it is whole and durable; a killed run leaves its
``.rec-`` folder, which the server reports and never registers.

Times: capture times are sim seconds from 0, and `wall_time` is the run's start (unix s) plus sim time, as if
the session had been driven in real time from that moment (a frame's wall time never comes from its index).
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from car_agent.drive import DelayConfig, DriveLoop, StepRecord
from car_agent.frames import FrameEncodeError, encode_jpeg, frame_header
from car_agent.pilots.modes import ModePilot, ModePilotError
from car_agent.pilots.onnx import ModelLoadError, OnnxPilot, load_model_dir
from car_agent.pilots.remote import RemoteUserPilot
from drivelab.core import recording
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.recording import SessionLabels
from drivelab.sim.backend import SimBackend, VirtualClock
from drivelab.sim.config import SimConfig
from drivelab.sim.errors import RecordError
from drivelab.sim.session import SECONDS_PER_LAP_LIMIT
from drivelab.sim.teacher import SpeedPlan, Teacher
from drivelab.sim.variance import lab_delay
from drivelab.sim.world import Simulator

RecordMode = Literal["teacher", "pilot_steering", "pilot"]
RECORD_MODES: tuple[RecordMode, ...] = ("teacher", "pilot_steering", "pilot")
STAGING_PREFIX = ".rec-"  # a session being recorded (or left by a killed run); never a session folder
MAX_LAPS = 10_000
MAX_SECONDS = 7 * 86_400.0
_SESSION_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$")  # the wire's Ident: a valid REST path part


def load_model(path: str | Path) -> OnnxPilot:
    """The ONNX pilot of a model artifact folder or .zip (checked as a car checks it), or RecordError."""
    try:
        return load_model_dir(path)
    except ModelLoadError as exc:
        raise RecordError(str(exc)) from None


def new_session_id() -> str:
    """Sortable and unique, in the server's shape: s20250101-120000-1a2b3c."""
    return time.strftime("s%Y%m%d-%H%M%S-", time.gmtime()) + secrets.token_hex(3)


@dataclass(frozen=True)
class RecordPlan:
    """What to record: how long (exactly one of `laps`, `seconds`), who drives, and how frames are stored."""

    laps: int | None = None
    seconds: float | None = None  # sim seconds
    mode: RecordMode = "teacher"
    throttle: float = 0.3  # the constant throttle of pilot_steering (the paper's setup)
    jpeg_quality: int = 90  # what the live car sends (AgentConfig.jpeg_quality)
    car_id: str = "sim-record"
    sync_every: int = 500  # frames per durable batch (bounded memory: ~3 MB of JPEGs at quality 90)

    def __post_init__(self) -> None:
        if (self.laps is None) == (self.seconds is None):
            raise RecordError("give exactly one of laps or seconds")
        if self.laps is not None and not (
            isinstance(self.laps, int) and not isinstance(self.laps, bool) and 1 <= self.laps <= MAX_LAPS
        ):
            raise RecordError(f"laps must be an integer in [1, {MAX_LAPS}], got {self.laps!r}")
        if self.seconds is not None and not (0.05 <= self.seconds <= MAX_SECONDS):  # False for NaN too
            raise RecordError(
                f"seconds must be in [0.05, {MAX_SECONDS:g}] s of sim time, got {self.seconds!r}"
            )
        if self.mode not in RECORD_MODES:
            raise RecordError(f"mode must be one of {', '.join(RECORD_MODES)}, got {self.mode!r}")
        if not -1.0 <= self.throttle <= 1.0:
            raise RecordError(f"throttle must be in [-1, 1], got {self.throttle!r}")
        if not (isinstance(self.jpeg_quality, int) and 1 <= self.jpeg_quality <= 100):
            raise RecordError(f"jpeg_quality must be an integer in [1, 100], got {self.jpeg_quality!r}")
        if not _SESSION_ID.match(self.car_id):
            raise RecordError(f"car id {self.car_id!r}: 1-64 letters, digits, '_', '.', ':' or '-'")
        if not (isinstance(self.sync_every, int) and 1 <= self.sync_every <= 100_000):
            raise RecordError(f"sync_every must be an integer in [1, 100000], got {self.sync_every!r}")


@dataclass(frozen=True)
class RecordProgress:
    """Where a recording is: reported after each lap and every `progress_every` frames."""

    frames: int
    laps: int
    infractions: int
    sim_time_s: float
    wall_time_s: float


@dataclass
class RecordResult:
    """A finished recording: its session and the run's figures."""

    session_id: str
    path: Path
    frames: int
    events: int
    lap_times_s: list[float]
    infractions: int
    sim_time_s: float
    wall_time_s: float
    jpeg_bytes: int
    completed: bool  # False when stopped early (a signal) or the sim-time limit ran out before the laps
    loop: dict[str, float | int] = field(default_factory=dict)

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.wall_time_s, 1e-9)

    @property
    def realtime_factor(self) -> float:
        return self.sim_time_s / max(self.wall_time_s, 1e-9)

    def to_dict(self) -> dict[str, Any]:
        return {
            "session_id": self.session_id,
            "path": str(self.path),
            "frames": self.frames,
            "events": self.events,
            "laps": len(self.lap_times_s),
            "lap_times_s": [round(t, 3) for t in self.lap_times_s],
            "infractions": self.infractions,
            "sim_time_s": round(self.sim_time_s, 3),
            "wall_time_s": round(self.wall_time_s, 3),
            "frames_per_s": round(self.frames_per_s, 1),
            "realtime_factor": round(self.realtime_factor, 1),
            "jpeg_bytes": self.jpeg_bytes,
            "completed": self.completed,
            "loop": self.loop,
        }


class DriveControl:
    """What an `on_event` hook may change between two frames: the throttle, the teacher's speed, or stop.

    Each change is stored as a session event (source server, as the server's tuner commands are), so the
    recording alone says at what pace every lap was driven."""

    def __init__(self, sink: _SessionSink, pilot: ModePilot, teacher: Teacher, stop: threading.Event) -> None:
        self._sink, self._pilot, self._teacher, self._stop = sink, pilot, teacher, stop
        self.stop_reason: str | None = None

    @property
    def throttle(self) -> float:
        return self._pilot.throttle

    @property
    def teacher_speed_m_s(self) -> float | None:
        return self._teacher.target_speed_m_s()

    def set_throttle(self, throttle: float, detail: str = "") -> None:
        """The constant throttle from the next frame on (pilot_steering, and teacher mode at "constant")."""
        if not -1.0 <= throttle <= 1.0:
            raise RecordError(f"throttle must be in [-1, 1], got {throttle!r}")
        self._pilot.throttle = throttle
        if self._pilot.teacher_throttle == "constant":
            self._teacher.set_constant_throttle(throttle)
        self._sink.server_event(EventKind.THROTTLE, detail, throttle=round(throttle, 6))

    def set_teacher_speed(self, speed_m_s: float, detail: str = "") -> None:
        """The teacher's speed plan target from the next decision on."""
        self._teacher.set_target_speed(speed_m_s)
        self._sink.server_event(EventKind.PILOT_OPTIONS, detail, teacher_speed_m_s=round(speed_m_s, 6))

    def stop(self, reason: str) -> None:
        """End the run after this frame (the frames so far are kept); `reason` is kept for the caller."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()


class _SessionSink:
    """The drive loop's sink: each decided frame (header + JPEG) and the events since, into the writer."""

    def __init__(
        self,
        writer: recording.SessionWriter,
        pilot: ModePilot,
        backend: SimBackend,
        *,
        jpeg_quality: int,
        sync_every: int,
        wall_origin: float,
    ) -> None:
        self.writer = writer
        self.pilot = pilot
        self.backend = backend
        self.quality = jpeg_quality
        self.sync_every = sync_every
        self.wall_origin = wall_origin
        self.segment = uuid.uuid4().hex[:16]  # what a car's boot id is to a live session
        self.frames = 0
        self.jpeg_bytes = 0
        self.eseq = 0
        self.lap_times: list[float] = []
        self.infractions = 0
        self.error: BaseException | None = None
        self.on_event: Callable[[Event], None] | None = None
        self.now = 0.0  # capture time of the frame being stored (server-made events' time)

    def __call__(self, record: StepRecord) -> None:
        try:
            self.now = record.obs.capture_time
            header = frame_header(record, self.pilot.decision_for(record.obs.seq), self.pilot.mode)
            jpeg = encode_jpeg(record.obs.image, self.quality)
            self.writer.append(
                header, jpeg, segment=self.segment, wall_time=self.wall_origin + record.obs.capture_time
            )
            self.frames += 1
            self.jpeg_bytes += len(jpeg)
            self.drain_events()
            if self.frames % self.sync_every == 0:
                self.writer.sync()
        except Exception as exc:  # kept, and the run stops with it (after_frame) and raises it: reported once
            self.error = exc

    def drain_events(self) -> None:
        for event in self.backend.drain_events():
            self.eseq += 1
            stored = event.model_copy(update={"eseq": self.eseq})
            self.writer.append_event(
                stored, wall_time=self.wall_origin + (event.time or 0.0), segment=self.segment
            )
            if event.kind == EventKind.LAP and event.lap_time_s is not None:
                self.lap_times.append(event.lap_time_s)
            elif event.kind == EventKind.INFRACTION:
                self.infractions += 1
            if self.on_event is not None:
                self.on_event(stored)

    def server_event(self, kind: EventKind, detail: str, **data: float) -> None:
        """An event the run makes itself (a pace change), at the current frame's capture time."""
        event = Event(kind=kind, source=EventSource.SERVER, time=self.now, detail=detail, data=dict(data))
        self.writer.append_event(event, wall_time=self.wall_origin + self.now)


def record_session(
    sessions_dir: str | os.PathLike[str],
    plan: RecordPlan,
    *,
    config: SimConfig | None = None,
    speed: SpeedPlan | str = "fast",
    delay: DelayConfig | None = None,
    predictive: bool = False,
    model: OnnxPilot | None = None,
    session_id: str | None = None,
    labels: SessionLabels | None = None,
    settings: dict[str, Any] | None = None,
    stop: threading.Event | None = None,
    on_progress: Callable[[RecordProgress], None] | None = None,
    progress_every: int = 200,
    teacher_throttle: Literal["speed_plan", "constant"] = "speed_plan",
    on_event: Callable[[Event, DriveControl], None] | None = None,
    finalize: Callable[[Path, RecordResult], dict[str, Any]] | None = None,
    recorded_by: str = "drivelab sim record",
) -> RecordResult:
    """Drive and record one session into `sessions_dir`/<session_id>; durable when it returns.

    `model` drives in the pilot modes (the teacher still labels every frame); `labels` are the operator's
    name, notes, tags and speed label; `settings` (the command's flags) are stored in the metadata's
    provenance, and the world's variance switches and draws under "lab" (`LabDraw.to_dict`); `stop` ends the
    run early (the frames so far are kept). `teacher_throttle` "constant": the teacher steers at
    `plan.throttle` (the paper's setup). `on_event` sees every stored simulator event with a `DriveControl`
    (pace changes, stop) — what `drivelab run` holds a lap time and stops on infractions with.
    `finalize(staging, result)` runs once the session is closed and before it appears: the dict it returns
    is merged into the metadata's provenance (a run's results travel with its session).
    Raises RecordError (folder exists, write failed, a mode without its model) or SimError (bad world).
    """
    config = config or SimConfig()
    delay = lab_delay(delay or DelayConfig(compute="nominal"), config)  # the compute spread of the world
    labels = labels or SessionLabels()
    if plan.mode != "teacher" and model is None:
        raise RecordError(f"mode {plan.mode!r} needs a model (an ONNX model artifact)")
    if plan.mode == "teacher" and model is not None:
        raise RecordError("mode 'teacher' drives without a model: choose pilot_steering or pilot")
    session_id = session_id or new_session_id()
    if not _SESSION_ID.match(session_id):
        raise RecordError(f"session id {session_id!r}: 1-64 letters, digits, '_', '.', ':' or '-'")
    root = Path(sessions_dir)
    final, staging = root / session_id, root / f"{STAGING_PREFIX}{session_id}"
    for p in (final, staging):
        if p.exists():
            raise RecordError(f"{p} already exists: choose another session id")

    sim = Simulator(config)
    backend = SimBackend(sim)
    clock = VirtualClock(sim)
    latency = (delay.nominal_compute_s if delay.compute == "nominal" else 0.0) + delay.artificial_delay_s
    teacher = Teacher(sim, speed, predictive=predictive, latency_s=latency)
    pilot = ModePilot(RemoteUserPilot(), teacher=teacher, label_from_teacher=True, pose=backend.pose)
    pilot.throttle = plan.throttle
    if teacher_throttle not in ("speed_plan", "constant"):
        raise RecordError(f"teacher_throttle must be speed_plan or constant, got {teacher_throttle!r}")
    pilot.teacher_throttle = teacher_throttle
    if teacher_throttle == "constant":
        teacher.set_constant_throttle(plan.throttle)
    try:
        if model is not None:
            pilot.swap_model(model)
        pilot.set_mode(plan.mode)
    except ModePilotError as exc:
        raise RecordError(str(exc)) from None

    created = time.time()
    cfg = sim.config
    try:
        meta = recording.SessionMeta(
            session_id=session_id,
            car_id=plan.car_id,
            created_at=created,
            source="sim",
            mode=plan.mode,
            model_id=model.model_id if model is not None else None,
            throttle=plan.throttle if pilot.throttle_source() == "constant" else None,
            artificial_delay_ms=delay.artificial_delay_s * 1000.0,
            teacher_speed_m_s=teacher.target_speed_m_s() if pilot.throttle_source() == "speed_plan" else None,
            pipelined=delay.pipelined,
            track=cfg.track,
            name=labels.name,
            notes=labels.notes,
            tags=labels.tags,
            speed_label=labels.speed_label,
            provenance={
                "recorded_by": recorded_by,
                "settings": dict(settings or {}),
                "lab": sim.lab.to_dict(),  # the variance switches and what this world drew
            },
        )
    except ValueError as exc:  # what SessionMeta refuses that SessionLabels did not check
        raise RecordError(str(exc)) from None
    root.mkdir(parents=True, exist_ok=True)
    try:
        writer = recording.SessionWriter.create(staging, meta)
    except (OSError, recording.RecordingError) as exc:
        raise RecordError(f"cannot create {staging}: {exc}") from exc
    sink = _SessionSink(
        writer,
        pilot,
        backend,
        jpeg_quality=plan.jpeg_quality,
        sync_every=plan.sync_every,
        wall_origin=created,
    )
    stop = stop or threading.Event()
    halt = threading.Event()  # what ends the loop: the caller's stop, the laps done, an error, a hook's stop
    if on_event is not None:
        control = DriveControl(sink, pilot, teacher, halt)
        hook = on_event
        sink.on_event = lambda event: hook(event, control)
    t0 = time.perf_counter()
    laps_reported = 0

    def after_frame(_: StepRecord) -> None:
        nonlocal laps_reported
        laps = len(sink.lap_times)
        if sink.error is not None or stop.is_set() or (plan.laps is not None and laps >= plan.laps):
            halt.set()
        if on_progress is not None and (sink.frames % progress_every == 0 or laps != laps_reported):
            on_progress(
                RecordProgress(sink.frames, laps, sink.infractions, sim.time, time.perf_counter() - t0)
            )
        laps_reported = laps

    loop = DriveLoop(backend, pilot, clock, delay=delay, sinks=[sink, after_frame])
    # T seconds: frames captured in [0, T), T * hz of them (the loop's capture times are sums of periods,
    # so 10 x 0.05 s lands a hair below 0.5 s: a microsecond's margin keeps that frame out)
    until = plan.seconds - 1e-6 if plan.seconds is not None else (plan.laps or 0) * SECONDS_PER_LAP_LIMIT
    try:
        stats = loop.run(halt, until=until)
        if sink.error is not None:
            raise sink.error
        sink.drain_events()  # what happened after the last frame (the final stop)
        writer.close()  # the last batch, fdatasync'd
    except Exception as exc:
        with contextlib.suppress(Exception):
            writer.close()
        if isinstance(exc, (OSError, recording.RecordingError, FrameEncodeError)):
            kept = writer.durable  # what reached the disk: a batch not yet synced is lost with the write
            raise RecordError(
                f"recording failed after {sink.frames} frames: {exc}; the {kept} frames made durable before "
                f"it are in {staging} (`drivelab check` / `drivelab repair` it)"
            ) from exc
        raise
    finally:
        backend.close()
    # a lap plan is done when its laps are; a time plan when it ran to its sim time (not stopped first)
    completed = len(sink.lap_times) >= plan.laps if plan.laps is not None else not halt.is_set()
    result = RecordResult(
        session_id=session_id,
        path=final,
        frames=sink.frames,
        events=sink.eseq,
        lap_times_s=list(sink.lap_times),
        infractions=sink.infractions,
        sim_time_s=sim.time,
        wall_time_s=time.perf_counter() - t0,
        jpeg_bytes=sink.jpeg_bytes,
        completed=completed,
        loop=stats.summary(),
    )
    if finalize is not None:
        extra = finalize(staging, result)
        try:
            recording.write_meta(staging, replace(meta, provenance={**meta.provenance, **extra}))
        except (OSError, ValueError, recording.RecordingError) as exc:
            raise RecordError(f"cannot write the results into {staging}: {exc}") from exc
    try:
        os.rename(staging, final)
        recording.fsync_dir(root)
    except OSError as exc:
        raise RecordError(f"cannot move {staging} to {final}: {exc}") from exc
    return result
