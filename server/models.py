"""REST models: one per role (Create for request bodies, Public for responses); CarPublic is the viewer's."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal, Union, get_args

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PlainValidator,
    StrictFloat,
    StrictInt,
    StrictStr,
    TypeAdapter,
    model_validator,
)
from pydantic import Tag as UnionTag
from pydantic_core import PydanticCustomError
from typing_extensions import TypeAliasType

from drivelab.core import recording as rec
from drivelab.core import wire
from drivelab.core.events import StoredEvent
from drivelab.core.recording import FrameRecord, StoredFrame
from drivelab.core.runs import RunResult, SearchResult
from drivelab.core.viewer import CarPublic, RecordingPublic
from drivelab.core.wire import Ident
from server.commands import CommandRecord
from server.db import SessionRow
from server.replay_models import ReplayJobCreate, ReplayJobProgress, ReplayJobResult
from server.run_models import RunJobParams, RunProgress, SearchProgress
from server.study_models import StudyCreate, StudyProgress, StudyResult

if TYPE_CHECKING:
    from server.hub import CarHub, CarLink


class ErrorPublic(BaseModel):
    """The one shape of every error answer: what is wrong, in words (and, for 422, each fault; for a car
    command the car refused or did not acknowledge, its id)."""

    detail: str
    errors: list[dict[str, Any]] | None = None
    command_id: str | None = None


# Declared on every router, so that OpenAPI says what each route can answer besides success.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorPublic, "description": text}
    for code, text in (
        (401, "missing or wrong operator token (checked before the body is read)"),
        (404, "no such session, car or job"),
        (409, "the state does not allow it now (not connected, already recording, ...)"),
        (413, "request body over the route's limit"),
        (422, "a body or parameter that does not validate"),
        (500, "an unexpected server error (logged with its traceback)"),
    )
}


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str


def car_public(hub: CarHub, link: CarLink) -> CarPublic:
    """The public view of one car link."""
    st = link.state
    active = hub.recorder.active.get(link.car_id)
    return CarPublic(
        car_id=link.car_id,
        connected=link.connected,
        backend=link.backend,
        mode=st.mode if st else None,
        model_id=link.model_id,
        throttle=st.throttle if st else None,
        steering_trim=st.steering_trim if st else None,
        artificial_delay_ms=st.artificial_delay_ms if st else None,
        teacher_speed_m_s=st.teacher_speed_m_s if st else None,
        pipelined=st.pipelined if st else None,
        max_throttle=st.max_throttle if st else None,
        teacher_throttle=st.teacher_throttle if st else None,
        throttle_source=st.throttle_source if st else None,
        target=link.target,
        model_push=link.model_push,
        track=link.track,
        armed=st.armed if st else None,
        estopped=st.estopped if st else None,
        stop_reason=st.stop_reason if st else None,
        recording=RecordingPublic(session_id=active.session_id, frames=active.frames) if active else None,
        last_seq=link.last_seq,
        fps=round(link.fps, 2),
        latency_ms=link.latency_ms,
        last_seen=link.last_seen,
    )


# The command bodies REST takes: every car command but `record` (recording goes through /api/sessions),
# derived from wire.AnyCommand so a new kind appears here (and in OpenAPI) by itself. A named alias keeps
# the discriminator inside, so the plain validator below can wrap it.
REST_COMMANDS: tuple[type[BaseModel], ...] = tuple(
    c for c in get_args(wire.AnyCommand) if c is not wire.Record
)
RestCommand = TypeAliasType(
    "RestCommand",
    Annotated[Union[REST_COMMANDS], Field(discriminator="kind")],  # type: ignore[valid-type]  # noqa: UP007
)
_rest_command_adapter: TypeAdapter[Any] = TypeAdapter(RestCommand)


def _strict_command(value: Any) -> wire.AnyCommand:
    """Validate a command body with the car's own rules: strict ("0.3" and true are not numbers)."""
    if isinstance(value, dict) and value.get("kind") == "record":
        raise PydanticCustomError("record_command", "start and stop recording with POST /api/sessions")
    return _rest_command_adapter.validate_python(value, strict=True)  # type: ignore[no-any-return]


# The body of POST /api/cars/{id}/commands: OpenAPI shows each kind's schema (a oneOf discriminated by
# `kind`); validation is strict, as wire.parse_command_body and the car are.
CommandRequest = Annotated[RestCommand, PlainValidator(_strict_command, json_schema_input_type=RestCommand)]


class CommandPublic(BaseModel):
    """A command and its outcome: pending (a long command, e.g. a model load, not settled yet), acked by
    the car, failed (the car said why), or timeout (no ack in time)."""

    command_id: str
    car_id: str
    kind: str
    status: Literal["pending", "acked", "failed", "timeout"]
    detail: str | None = None
    sent_at: float  # unix seconds
    finished_at: float | None = None

    @classmethod
    def from_record(cls, record: CommandRecord) -> CommandPublic:
        return cls(
            command_id=record.command_id,
            car_id=record.car_id,
            kind=record.kind,
            status=record.status.value,  # type: ignore[arg-type]
            detail=record.detail,
            sent_at=record.sent_at,
            finished_at=record.finished_at,
        )


# What a command route can answer besides ERROR_RESPONSES, declared for OpenAPI.
COMMAND_RESPONSES: dict[int | str, dict[str, Any]] = {
    202: {
        "model": CommandPublic,
        "description": "a long command (load_model) sent: pending, see its Location",
    },
    409: {
        "model": ErrorPublic,
        "description": "the car refused the command (its reason; command_id set), or it is not connected",
    },
    504: {"model": ErrorPublic, "description": "the car did not acknowledge in time (command_id set)"},
}


class CarTokenPublic(BaseModel):
    car_id: str
    token: str


# The operator's session metadata, checked by the recording format's own rules (drivelab.core.recording).
Tag = Annotated[
    StrictStr,
    Field(pattern=rec.TAG_PATTERN, description="1-32 characters: lowercase letters, digits, - _ . :"),
]
SpeedLabel = Annotated[
    StrictStr,
    Field(
        pattern=rec.TAG_PATTERN,
        description=f"the data's speed, e.g. {', '.join(rec.SPEED_LABELS)} (or any label written like a tag)",
        examples=list(rec.SPEED_LABELS),
    ),
]
Tags = Annotated[
    list[Tag],
    Field(max_length=rec.MAX_TAGS, description=f"at most {rec.MAX_TAGS} distinct tags"),
    AfterValidator(lambda v: list(rec.check_tags(v))),
]
SessionName = Annotated[
    StrictStr,
    Field(max_length=rec.MAX_NAME_CHARS),
    AfterValidator(lambda v: rec.check_text(v, "name", rec.MAX_NAME_CHARS, one_line=True)),
]
SessionNotes = Annotated[
    StrictStr,
    Field(max_length=rec.MAX_NOTES_CHARS),
    AfterValidator(lambda v: rec.check_text(v, "notes", rec.MAX_NOTES_CHARS)),
]


class SessionCreate(BaseModel):
    """Start recording a car, optionally with the operator's metadata (editable later with PATCH)."""

    model_config = ConfigDict(extra="forbid")
    car_id: Ident
    name: SessionName | None = None
    notes: SessionNotes = ""
    tags: Tags = []
    speed_label: SpeedLabel | None = None


class SessionUpdate(BaseModel):
    """PATCH body: the operator's metadata of a session; a field left out keeps its value, and null
    clears name or speed label."""

    model_config = ConfigDict(extra="forbid")
    name: SessionName | None = None
    notes: SessionNotes | None = None
    tags: Tags | None = None
    speed_label: SpeedLabel | None = None

    @model_validator(mode="after")
    def _something(self) -> SessionUpdate:
        if not self.model_fields_set:
            raise ValueError(f"give at least one of {', '.join(rec.EDITABLE_META_FIELDS)}")
        for f in ("notes", "tags"):
            if f in self.model_fields_set and getattr(self, f) is None:
                empty = '""' if f == "notes" else "[]"
                raise ValueError(f"{f} cannot be null (clear it with {empty})")
        return self

    def changes(self) -> dict[str, Any]:
        """The fields the body named, as rec.update_meta takes them."""
        return {f: getattr(self, f) for f in self.model_fields_set}


class SessionPublic(BaseModel):
    """A recording session's metadata: the settings in force when it started, the operator's fields."""

    session_id: str
    car_id: str
    status: Literal["recording", "interrupted", "stopped", "deleted"]
    source: str
    name: str | None
    notes: str
    tags: list[str]
    speed_label: str | None
    mode: str | None
    model_id: str | None
    throttle: float | None
    teacher_speed_m_s: float | None
    artificial_delay_ms: float | None
    pipelined: bool | None
    track: str | None
    frame_count: int
    live_frames: int  # frame_count less the frames marked deleted (what training uses)
    deleted_frames: int  # frames marked deleted (restorable), replayed from the session's marks
    duration_s: float
    started_at: float
    stopped_at: float | None
    deleted_at: float | None

    @classmethod
    def from_row(
        cls, row: SessionRow, frame_count: int | None = None, deleted_frames: int = 0
    ) -> SessionPublic:
        frames = row.frame_count if frame_count is None else frame_count
        return cls(
            session_id=row.id,
            car_id=row.car_id,
            status=row.status,  # type: ignore[arg-type]
            source=row.source,
            name=row.name,
            notes=row.notes or "",
            tags=row.tag_list,
            speed_label=row.speed_label,
            mode=row.mode,
            model_id=row.model_id,
            throttle=row.throttle,
            teacher_speed_m_s=row.teacher_speed_m_s,
            artificial_delay_ms=row.artificial_delay_ms,
            pipelined=row.pipelined,
            track=row.track,
            frame_count=frames,
            live_frames=frames - deleted_frames,
            deleted_frames=deleted_frames,
            duration_s=row.duration_s,
            started_at=row.started_at,
            stopped_at=row.stopped_at,
            deleted_at=row.deleted_at,
        )


class TrashPurge(BaseModel):
    """Which trashed sessions to delete for good: all (session_ids null) or those named, if old enough."""

    model_config = ConfigDict(extra="forbid")
    confirm: Literal["purge"]  # purging cannot be undone: say so
    session_ids: Annotated[list[Ident], Field(max_length=10_000)] | None = None
    older_than_s: Annotated[StrictFloat | StrictInt, Field(ge=0)] = 0.0  # "5" or true are not seconds


class TrashPurged(BaseModel):
    purged: list[str]


class FramePublic(StoredFrame):
    """A stored frame's telemetry exactly as stored (the JPEG is at /api/sessions/{id}/frames/{index}.jpg)."""

    index: int
    deleted: bool


class FramePage(BaseModel):
    session_id: str
    total: int
    offset: int
    frames: list[FramePublic]


CaptureTime = Annotated[StrictFloat | StrictInt, Field(ge=-1e12, le=1e12)]  # car clock s; "5" or true are not


class FrameMarks(BaseModel):
    """Frames to mark deleted or restore: indexes, [start, stop) index ranges, [start, stop) capture-time
    ranges (car clock s, of `segment` only when given), or any of them together."""

    model_config = ConfigDict(extra="forbid")
    # strict: [true], ["3"] or 4.0 are not frame indexes
    indexes: Annotated[list[Annotated[StrictInt, Field(ge=0)]], Field(max_length=100_000)] = []
    ranges: Annotated[list[tuple[StrictInt, StrictInt]], Field(max_length=100_000)] = []
    time_ranges: Annotated[list[tuple[CaptureTime, CaptureTime]], Field(max_length=10_000)] = []
    segment: Annotated[str, Field(min_length=1, max_length=128)] | None = None  # a car boot id

    @model_validator(mode="after")
    def _not_empty(self) -> FrameMarks:
        if not self.indexes and not self.ranges and not self.time_ranges:
            raise ValueError("give indexes, ranges or time_ranges")
        if any(b <= a for a, b in self.ranges):
            raise ValueError("a range is [start, stop) with stop > start")
        if any(b <= a for a, b in self.time_ranges):
            raise ValueError("a time range is [start, stop) with stop > start")
        return self


class FrameMarksPublic(BaseModel):
    session_id: str
    deleted: list[int]


class EventPublic(StoredEvent):
    """A stored event and its position in the session's event stream."""

    index: int


class EventPage(BaseModel):
    session_id: str
    total: int  # events matching the filter
    offset: int
    events: list[EventPublic]


def frame_public(record: FrameRecord, deleted: bool) -> FramePublic:
    """The REST view of a stored frame: its stored fields, without the JPEG."""
    return FramePublic(**record.model_dump(exclude={"jpeg"}), deleted=deleted)


JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
MAX_JOB_SESSIONS = 64
ACTIVE_JOB_STATUSES: tuple[str, ...] = ("queued", "running")


class TrainJobCreate(BaseModel):
    """A training run of `drivelab train` on recorded sessions of this server (nothing else)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "5" or true are not numbers

    kind: Literal["train"] = "train"
    # Which sessions: these ids, and every stopped session with frames that carries all `tags` and, when
    # given, `speed_label` (at least one of the three; at most MAX_JOB_SESSIONS in all).
    session_ids: Annotated[list[Ident], Field(max_length=MAX_JOB_SESSIONS)] = []
    tags: Tags = []
    speed_label: SpeedLabel | None = None
    # The run's speed label (its card's `speed`, which `drivelab evaluate` needs): default the one its
    # sessions agree on; given, the sessions' own labels must not contradict it.
    speed: SpeedLabel | None = None
    architecture: Literal["linear", "conv3d"] = "linear"
    # The paper's label shifts: -100..200 ms in 50 ms steps (one record at 20 Hz each).
    label_shift_ms: Annotated[int, Field(ge=-100, le=200, multiple_of=50)] = 0
    frames: Literal[1, 3] | None = None  # default: 1 for linear, 3 for conv3d
    crop_top: Annotated[int, Field(ge=0, le=110)] = 0
    label_field: Literal["steering", "label"] = "steering"
    split: Literal["blocks", "interleaved", "random", "all"] | None = None  # default: by frames
    n_folds: Annotated[int, Field(ge=2, le=10)] = 5
    fold: Annotated[int, Field(ge=0, le=9)] = 0
    epochs: Annotated[int, Field(ge=1, le=100)] = 100
    patience: Annotated[int, Field(ge=1, le=100)] = 5
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0

    @model_validator(mode="after")
    def _fold_fits(self) -> TrainJobCreate:
        if self.fold >= self.n_folds:
            raise ValueError(f"fold {self.fold} does not exist with n_folds={self.n_folds}")
        if self.split == "all" and self.fold != 0:
            raise ValueError("split 'all' has no folds: leave fold at 0")
        if len(set(self.session_ids)) != len(self.session_ids):
            raise ValueError("session_ids lists a session twice")
        if not self.session_ids and not self.tags and self.speed_label is None:
            raise ValueError("name the sessions: session_ids, tags or speed_label (or several)")
        return self


class JobProgress(BaseModel):
    """Where a training run is, from its progress JSONL (fields are null until the trainer reports them)."""

    phase: Literal["queued", "loading", "training", "finished"]
    epoch: int | None = None
    max_epochs: int | None = None
    train_samples: int | None = None
    val_samples: int | None = None
    train_loss: float | None = None
    val_loss: float | None = None
    val_mae: float | None = None
    best_val_loss: float | None = None
    best_epoch: int | None = None
    samples_per_s: float | None = None
    elapsed_s: float | None = None
    eta_s: float | None = None  # to max_epochs
    eta_if_no_improvement_s: float | None = None  # to an early stop


class JobResult(BaseModel):
    """A succeeded training run: its run folder (a model artifact), model id and the card's metrics."""

    run_dir: str
    model_id: str
    metrics: dict[str, Any]


RecordMode = Literal["teacher", "pilot_steering", "pilot"]
SpeedRegime = Literal["slow", "fast", "expert"]
TrackName = Annotated[str, Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,63}$", description="a built-in track")]


class RecordJobCreate(BaseModel):
    """A headless recording (`drivelab sim record`): the simulated car drives laps or sim seconds in virtual
    time into a new session of this server, registered when the job succeeds."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "5" or true are not numbers

    kind: Literal["record"]
    laps: Annotated[StrictInt, Field(ge=1, le=10_000)] | None = None
    seconds: Annotated[StrictFloat | StrictInt, Field(ge=0.05, le=7 * 86_400)] | None = None  # sim time
    mode: RecordMode = "teacher"
    # the model of a succeeded training job of this server (pilot modes only)
    model_job_id: Ident | None = None
    # pilot_steering's constant throttle (default 0.3); refused in the other modes, which ignore it
    throttle: Annotated[float, Field(ge=-1.0, le=1.0)] | None = None
    speed: SpeedRegime | Annotated[StrictFloat | StrictInt, Field(ge=0.05, le=6.0)] = "fast"  # teacher
    track: TrackName = "tartu17"
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0
    delay_ms: Annotated[float, Field(ge=0.0, le=2000.0)] = 0.0
    compute_ms: Annotated[float, Field(ge=0.0, le=1000.0)] = 24.0  # nominal compute (the paper's Pi 4)
    pipelined: bool = False
    predictive: bool = False
    effects: bool = True  # camera noise, motion blur, lighting drift
    penalty_s: Annotated[float, Field(ge=0.0, le=60.0)] = 1.0
    jpeg_quality: Annotated[int, Field(ge=1, le=100)] = 90
    car_id: Ident = "sim-record"
    name: SessionName | None = None
    notes: SessionNotes = ""
    tags: Tags = []
    speed_label: SpeedLabel | None = None

    @model_validator(mode="after")
    def _consistent(self) -> RecordJobCreate:
        if (self.laps is None) == (self.seconds is None):
            raise ValueError("give exactly one of laps or seconds")
        if self.mode == "teacher" and self.model_job_id is not None:
            raise ValueError("mode 'teacher' drives without a model: leave model_job_id out")
        if self.mode != "teacher" and self.model_job_id is None:
            raise ValueError(f"mode {self.mode!r} needs model_job_id (a succeeded training job)")
        if self.throttle is not None and self.mode != "pilot_steering":
            raise ValueError(f"throttle is pilot_steering's constant throttle: mode {self.mode!r} ignores it")
        return self


def _job_kind(body: Any) -> str:
    """A job body's kind; `train` when left out (bodies before record jobs had no kind)."""
    kind = body.get("kind", "train") if isinstance(body, dict) else getattr(body, "kind", "train")
    return kind if isinstance(kind, str) else "train"


JobCreate = Annotated[
    Annotated[TrainJobCreate, UnionTag("train")] | Annotated[RecordJobCreate, UnionTag("record")],
    Discriminator(_job_kind),
]


class RecordJobProgress(BaseModel):
    """Where a recording is, from its progress JSONL (null until reported)."""

    phase: Literal["queued", "starting", "recording", "finished"]
    frames: int | None = None
    laps: int | None = None
    infractions: int | None = None
    sim_time_s: float | None = None
    wall_time_s: float | None = None
    frames_per_s: float | None = None


class RecordJobResult(BaseModel):
    """A succeeded recording: its registered session and the run's figures."""

    session_id: str
    frames: int
    events: int
    laps: int
    infractions: int
    sim_time_s: float
    wall_time_s: float
    frames_per_s: float
    realtime_factor: float
    completed: bool


class AdoptProblemPublic(BaseModel):
    """A folder of the sessions folder that could not be registered, and why."""

    folder: str
    detail: str


class AdoptPublic(BaseModel):
    """What `POST /api/sessions/adopt` did: the sessions it registered and the folders it could not."""

    adopted: list[SessionPublic]
    problems: list[AdoptProblemPublic]


class JobPublic(BaseModel):
    """A background job as the REST API and the dashboard see it."""

    job_id: str
    kind: Literal["train", "record", "replay", "run", "search", "study"]
    status: JobStatus
    params: TrainJobCreate | RecordJobCreate | ReplayJobCreate | RunJobParams | StudyCreate
    created_at: float
    started_at: float | None
    finished_at: float | None
    queue_position: int | None  # 0 = next to start; null unless queued
    progress: (
        JobProgress | RecordJobProgress | ReplayJobProgress | RunProgress | SearchProgress | StudyProgress
    )
    result: JobResult | RecordJobResult | ReplayJobResult | RunResult | SearchResult | StudyResult | None
    error: str | None
    exit_code: int | None


class JobLog(BaseModel):
    """The tail of a job's stderr."""

    job_id: str
    text: str
    truncated: bool  # True when earlier output was left out
