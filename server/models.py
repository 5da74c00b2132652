"""REST models: one per role (Create for request bodies, Public for responses); CarPublic is the viewer's."""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

from drivelab.core.events import StoredEvent
from drivelab.core.recording import FrameRecord, StoredFrame
from drivelab.core.viewer import CarPublic, RecordingPublic
from drivelab.core.wire import Ident
from server.db import SessionRow

if TYPE_CHECKING:
    from server.hub import CarHub, CarLink


class ErrorPublic(BaseModel):
    """The one shape of every error answer: what is wrong, in words (and, for 422, each fault)."""

    detail: str
    errors: list[dict[str, Any]] | None = None


# Declared on every router, so that OpenAPI says what each route can answer besides success.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorPublic, "description": text}
    for code, text in (
        (401, "missing or wrong operator token (checked before the body is read)"),
        (404, "no such session, car or job"),
        (409, "the state does not allow it now (not connected, already recording, ...)"),
        (413, "request body over the route's limit"),
        (422, "a body or parameter that does not validate"),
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


class CommandPublic(BaseModel):
    """The outcome of a command: acked by the car, failed (the car said why), or timeout."""

    command_id: str
    status: Literal["acked", "failed", "timeout"]
    detail: str | None = None


class CarTokenPublic(BaseModel):
    car_id: str
    token: str


class SessionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    car_id: Ident


class SessionPublic(BaseModel):
    """A recording session's metadata."""

    session_id: str
    car_id: str
    status: Literal["recording", "interrupted", "stopped", "deleted"]
    source: str
    mode: str | None
    model_id: str | None
    throttle: float | None
    artificial_delay_ms: float | None
    frame_count: int
    duration_s: float
    started_at: float
    stopped_at: float | None
    deleted_at: float | None

    @classmethod
    def from_row(cls, row: SessionRow, frame_count: int | None = None) -> SessionPublic:
        return cls(
            session_id=row.id,
            car_id=row.car_id,
            status=row.status,  # type: ignore[arg-type]
            source=row.source,
            mode=row.mode,
            model_id=row.model_id,
            throttle=row.throttle,
            artificial_delay_ms=row.artificial_delay_ms,
            frame_count=row.frame_count if frame_count is None else frame_count,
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


class FrameMarks(BaseModel):
    """Frames to mark deleted or restore: indexes, [start, stop) index ranges, or both."""

    model_config = ConfigDict(extra="forbid")
    # strict: [true], ["3"] or 4.0 are not frame indexes
    indexes: Annotated[list[Annotated[StrictInt, Field(ge=0)]], Field(max_length=100_000)] = []
    ranges: Annotated[list[tuple[StrictInt, StrictInt]], Field(max_length=100_000)] = []

    @model_validator(mode="after")
    def _not_empty(self) -> FrameMarks:
        if not self.indexes and not self.ranges:
            raise ValueError("give indexes or ranges (or both)")
        if any(b <= a for a, b in self.ranges):
            raise ValueError("a range is [start, stop) with stop > start")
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
ACTIVE_JOB_STATUSES: tuple[str, ...] = ("queued", "running")


class TrainJobCreate(BaseModel):
    """A training run of `drivelab train` on recorded sessions of this server (nothing else)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["train"] = "train"
    session_ids: Annotated[list[Ident], Field(min_length=1, max_length=64)]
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


class JobPublic(BaseModel):
    """A background job as the REST API and the dashboard see it."""

    job_id: str
    kind: Literal["train"]
    status: JobStatus
    params: TrainJobCreate
    created_at: float
    started_at: float | None
    finished_at: float | None
    queue_position: int | None  # 0 = next to start; null unless queued
    progress: JobProgress
    result: JobResult | None
    error: str | None
    exit_code: int | None


class JobLog(BaseModel):
    """The tail of a job's stderr."""

    job_id: str
    text: str
    truncated: bool  # True when earlier output was left out
