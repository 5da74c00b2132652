"""A typed Python client for the drivelab REST API (httpx + pydantic; no fastapi, torch or rerun).

    from drivelab.client import Client
    from drivelab.core import wire

    with Client("http://127.0.0.1:8000", token) as lab:
        lab.command("sim-1", wire.SetMode(mode="teacher"))
        session = lab.start_session("sim-1", tags=["fast"])
        lab.wait_laps("sim-1", 10, timeout=300)
        lab.stop_session(session.session_id)
        job = lab.wait_job(lab.start_training(session_ids=[session.session_id], epochs=5).job_id)

Every method answers a typed model (the wire's own types where the server serves them: `CarPublic`,
`TargetPublic`, `TrackOutline`, the runs contract of `drivelab.core.runs`; otherwise a model of this module
that `tests/unit/test_client_openapi.py` checks against the server's OpenAPI document), or raises one of:

    ClientError                        anything this client raises
    ├── TransportError                 no answer: the connection failed or broke (wraps httpx.TransportError)
    │   └── RequestTimeout             the server did not answer within the client's timeout
    ├── UnexpectedResponse             an answer that does not fit this client's models (another version?)
    ├── TimeoutError                   a wait_* helper's deadline passed (also builtins.TimeoutError); .last
    ├── JobFailed                      a waited job ended failed or cancelled; .job
    ├── RunFailed                      a waited run or search ended failed or cancelled; .run
    ├── StudyFailed                    a waited study ended failed or stopped; .study
    └── ApiError                       an error answer: .status, .detail, .errors, .command_id (ErrorPublic)
        ├── InvalidRequest             400, 413, 422 (.errors: each fault of a 422)
        ├── Unauthorized               401: no or a wrong operator token
        ├── NotFound                   404
        ├── Conflict                   409: not now (car not connected, still recording, the car refused)
        └── ServerError                5xx
            └── CommandTimeout         504, or a long command the server gave up on: no ack from the car

The operator token is `token`, else $DRIVELAB_OPERATOR_TOKEN. Waiting helpers poll with a bounded
deadline and call `on_poll` with each state they see (progress for long work). How-to: docs/client.md.
"""

from __future__ import annotations

import builtins
import os
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol, TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel, ConfigDict, TypeAdapter, ValidationError, model_validator

from drivelab.core import wire
from drivelab.core.artifact import zip_artifact
from drivelab.core.events import EventKind, EventSource, StoredEvent
from drivelab.core.recording import StoredFrame
from drivelab.core.runs import RunResult, RunSpec, SearchResult, SearchSpec, SearchStep
from drivelab.core.viewer import CarPublic, TargetPublic
from drivelab.core.wire import TrackOutline

T = TypeVar("T")
TOKEN_ENV = "DRIVELAB_OPERATOR_TOKEN"

# ---- exceptions ---------------------------------------------------------------------------------------


class ClientError(Exception):
    """Base of everything this client raises."""


class TransportError(ClientError):
    """The request got no answer: connection refused or broken (the httpx error is the __cause__)."""


class RequestTimeout(TransportError):
    """The server did not answer within the client's timeout."""


class UnexpectedResponse(ClientError):
    """The server answered, but not in a shape this client knows (a different drivelab version?)."""


class TimeoutError(ClientError, builtins.TimeoutError):  # the client's own, as httpx has its own
    """A wait_* helper's deadline passed; `last` is the last state it saw (None: none yet)."""

    def __init__(self, message: str, last: Any = None) -> None:
        super().__init__(message)
        self.last = last


class ApiError(ClientError):
    """An error answer in the server's one error shape (ErrorPublic: detail, errors, command_id)."""

    def __init__(
        self,
        status: int,
        detail: str,
        errors: list[dict[str, Any]] | None = None,
        command_id: str | None = None,
    ) -> None:
        super().__init__(f"{status}: {detail}")
        self.status = status
        self.detail = detail
        self.errors = errors
        self.command_id = command_id


class InvalidRequest(ApiError):
    """400, 413 or 422: the request as sent is refused (a 422 lists each fault in `errors`)."""


class Unauthorized(ApiError):
    """401: no operator token, or a wrong one."""


class NotFound(ApiError):
    """404: no such session, car, job, command, model or run."""


class Conflict(ApiError):
    """409: the state does not allow it now (car not connected, still recording, the car refused it)."""


class ServerError(ApiError):
    """5xx: the server failed (logged there with its traceback)."""


class CommandTimeout(ServerError):
    """504 (or a long command settled as timeout): the car did not acknowledge the command in time."""


class JobFailed(ClientError):
    """A waited job ended failed or cancelled; `job` is its final JobPublic."""

    def __init__(self, job: JobPublic) -> None:
        super().__init__(f"job {job.job_id} {job.status}: {job.error}")
        self.job = job


class RunFailed(ClientError):
    """A waited run ended failed or cancelled; `run` is its final state."""

    def __init__(self, run: Any, message: str) -> None:
        super().__init__(message)
        self.run = run


class StudyFailed(ClientError):
    """A waited study ended failed or stopped (cancelled: what finished is cached); `study` is its state."""

    def __init__(self, study: StudyPublic) -> None:
        super().__init__(f"study {study.job_id} {study.state}: {study.error}")
        self.study = study


# Status codes to exceptions; the most specific match wins (5xx without an entry: ServerError, else ApiError).
STATUS_ERRORS: dict[int, type[ApiError]] = {
    400: InvalidRequest,
    401: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: InvalidRequest,
    422: InvalidRequest,
    504: CommandTimeout,
}
# httpx's errors to ours, most specific first (as httpx maps httpcore's): no answer, or one it cannot read.
TRANSPORT_ERRORS: tuple[tuple[type[httpx.HTTPError], type[ClientError]], ...] = (
    (httpx.TimeoutException, RequestTimeout),
    (httpx.TransportError, TransportError),
    (httpx.DecodingError, UnexpectedResponse),
    (httpx.HTTPError, TransportError),  # too many redirects, ...
)


def error_for(status: int, body: Any) -> ApiError:
    """The exception for an error answer (its JSON body, or its text when it is not the error shape)."""
    cls = STATUS_ERRORS.get(status) or (ServerError if status >= 500 else ApiError)
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        errors = body.get("errors")
        command_id = body.get("command_id")
        return cls(
            status,
            body["detail"],
            errors if isinstance(errors, list) else None,
            command_id if isinstance(command_id, str) else None,
        )
    if isinstance(body, dict) and isinstance(body.get("detail"), list):  # FastAPI's own 422 shape
        return cls(status, "invalid request", body["detail"])
    return cls(status, str(body)[:2000] or f"HTTP {status}")


@contextmanager
def _transport_errors() -> Iterator[None]:
    try:
        yield
    except httpx.HTTPError as exc:
        target = next(
            ours for theirs, ours in TRANSPORT_ERRORS if isinstance(exc, theirs)
        )  # ends with the base
        raise target(f"{type(exc).__name__}: {exc}") from exc


# ---- response models (those the server does not share through drivelab.core) ----------------------------


class _Public(BaseModel):
    # A newer server may add fields: they are ignored here (the OpenAPI test keeps this module in step).
    model_config = ConfigDict(extra="ignore", frozen=True)


class Health(_Public):
    status: Literal["ok"] = "ok"
    version: str


class ErrorPublic(_Public):
    detail: str
    errors: list[dict[str, Any]] | None = None
    command_id: str | None = None


class CommandPublic(_Public):
    """A command and its outcome: pending (a long command not settled yet), acked, failed or timeout."""

    command_id: str
    car_id: str
    kind: str
    status: Literal["pending", "acked", "failed", "timeout"]
    detail: str | None = None
    sent_at: float
    finished_at: float | None = None


class CarTokenPublic(_Public):
    car_id: str
    token: str


class SessionPublic(_Public):
    """A recording session: the settings in force when it started and the operator's metadata."""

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
    live_frames: int
    deleted_frames: int
    duration_s: float
    started_at: float
    stopped_at: float | None
    deleted_at: float | None


class FramePublic(StoredFrame):
    """A stored frame's telemetry (the recording format's own record) and its index."""

    index: int
    deleted: bool


class FramePage(_Public):
    session_id: str
    total: int
    offset: int
    frames: list[FramePublic]


class EventPublic(StoredEvent):
    """A stored event (the recording format's own record) and its position in the session's stream."""

    index: int


class EventPage(_Public):
    session_id: str
    total: int
    offset: int
    events: list[EventPublic]


class LapRecord(_Public):
    """One lap of a lap table (server/laps.py)."""

    lap: int
    source: EventSource
    source_lap: int | None
    start_time: float | None
    end_time: float | None
    start_seq: int | None
    end_seq: int | None
    lap_time_s: float | None
    infractions: int
    infraction_events: list[int]
    valid: bool
    clean: bool
    reason: str | None
    split: bool
    event_index: int
    mode: str | None
    model_id: str | None
    throttle: float | None
    teacher_speed_m_s: float | None
    artificial_delay_ms: float | None
    battery_v: float | None


class InfractionRecord(_Public):
    event_index: int
    source: EventSource
    time: float | None
    seq: int | None
    lap: int | None
    position: tuple[float, float] | None
    detail: str


class LapStats(_Public):
    laps: int
    valid_laps: int
    clean_laps: int
    infractions: int
    mean_s: float | None
    sd_s: float | None
    best_s: float | None
    best_lap: int | None
    best_consecutive_s: float | None
    best_consecutive_laps: list[int]


class LapTable(_Public):
    """A session's or a live car's laps, infractions and statistics."""

    source: EventSource | None
    crossings: dict[str, int]
    current_lap: int
    first_lap: int
    laps: list[LapRecord]
    infractions: list[InfractionRecord]
    stats: LapStats


class JobProgress(_Public):
    """A training job's progress (null until the trainer reports a field)."""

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
    eta_s: float | None = None
    eta_if_no_improvement_s: float | None = None


class JobResult(_Public):
    """A succeeded training job: its run folder, model id and the card's metrics."""

    run_dir: str
    model_id: str
    metrics: dict[str, Any]


class RecordJobProgress(_Public):
    phase: Literal["queued", "starting", "recording", "finished"]
    frames: int | None = None
    laps: int | None = None
    infractions: int | None = None
    sim_time_s: float | None = None
    wall_time_s: float | None = None
    frames_per_s: float | None = None


class RecordJobResult(_Public):
    """A succeeded record job: its registered session and the run's figures."""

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


class ReplayJobProgress(_Public):
    phase: Literal["queued", "starting", "replaying", "finished"]
    step: str | None = None
    done: int | None = None
    total: int | None = None
    elapsed_s: float | None = None
    eta_s: float | None = None


class ReplayModelResult(_Public):
    """One replayed model: the label it is scored against and its off-policy MAE."""

    model_id: str
    label_field: str
    label_shift_ms: float
    frames: int
    frame_step: int
    crop_top: int
    samples: int
    mae: float


class ReplayJobResult(_Public):
    """A succeeded replay: the .rrd to download and each model's MAE."""

    recording_id: str
    rrd_url: str
    rrd_bytes: int
    frames: int
    label_field: str
    label_shifts_ms: list[float]
    models: list[ReplayModelResult]
    wall_s: float


class JobLog(_Public):
    job_id: str
    text: str
    truncated: bool


class ModelInputPublic(_Public):
    """What a model takes: `frames` camera frames, each cropped and resized to height x width."""

    height: int
    width: int
    frames: int


class ModelPublic(_Public):
    """A registered model: its card's facts and where it came from (GET /api/models)."""

    model_id: str
    architecture: str
    input: ModelInputPublic
    outputs: list[Literal["steering", "throttle"]]
    label_shift_ms: float
    training_data_ids: list[str]
    metrics: dict[str, Any]
    created_at: str
    registered_at: float
    sha256: str
    size_bytes: int
    source: Literal["upload", "run_folder", "training_job"]
    source_detail: str | None
    artifact_url: str


class ModelDetailPublic(ModelPublic):
    """A registered model with its whole card.json."""

    card: dict[str, Any]


RunStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
RUN_DONE = ("succeeded", "failed", "cancelled")


class RunProgress(_Public):
    """Where a run is: flying laps counted so far (the out lap is not one) and their times."""

    phase: Literal["queued", "preparing", "driving", "finishing", "finished"]
    laps_done: int = 0
    laps_total: int
    lap_times_s: list[float] = []
    infractions: int = 0
    sim_time_s: float | None = None
    detail: str | None = None


class RunPublic(_Public):
    """An evaluation run: its spec (core RunSpec), state, progress, and result (core RunResult)."""

    run_id: str
    executor: Literal["headless", "live"]
    status: RunStatus
    spec: RunSpec
    name: str | None
    tags: list[str]
    car_id: str | None
    model_id: str | None
    job_id: str | None
    session_id: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: RunProgress
    result: RunResult | None
    error: str | None

    @property
    def done(self) -> bool:
        return self.status in RUN_DONE


class CompareRun(_Public):
    """One run's figures in a comparison (mean_clean_lap_s None means infinity: no clean lap)."""

    run_id: str
    name: str | None
    status: RunStatus
    executor: Literal["headless", "live"]
    pilot: str
    speed: str
    delay_ms: float
    pipelined: bool
    session_id: str | None
    laps: int
    lap_times_s: list[float]
    infractions: int
    infractions_per_10_laps: float | None
    mean_clean_lap_s: float | None
    clean_laps: int
    completed: bool


class RunComparePublic(_Public):
    """Runs side by side; lap_table[i][j] is lap i+1's time of runs[j] (None: that run has fewer laps)."""

    runs: list[CompareRun]
    lap_table: list[list[float | None]]
    fastest_clean_run_id: str | None
    fewest_infractions_run_id: str | None


class RunDeleted(_Public):
    run_id: str
    kept_sessions: list[str]


class SearchProgress(_Public):
    phase: Literal["queued", "starting", "searching", "final", "finished"]
    steps_done: int = 0
    current_value: float | None = None
    final_laps_done: int = 0
    detail: str | None = None


class SearchPublic(_Public):
    """A fastest-safe-lap search: spec, state, the steps so far, and the result (the core's models)."""

    search_id: str
    status: RunStatus
    spec: SearchSpec
    name: str | None
    tags: list[str]
    job_id: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: SearchProgress
    steps: list[SearchStep]
    result: SearchResult | None
    error: str | None

    @property
    def done(self) -> bool:
        return self.status in RUN_DONE


class StudyStage(_Public):
    """One stage of a study: its steps done (cached or computed) of total."""

    name: str
    total: int
    done: int
    cached: int
    computed: int
    failed: int
    skipped: int
    mean_step_s: float | None
    eta_s: float | None


class StudyProgress(_Public):
    phase: Literal["queued", "starting", "running", "stopping", "finished"]
    executor: str | None = None
    stages: list[StudyStage] = []
    steps_total: int | None = None
    steps_done: int | None = None
    steps_cached: int | None = None
    steps_computed: int | None = None
    steps_failed: int | None = None
    last_step: str | None = None
    elapsed_s: float | None = None
    eta_s: float | None = None


class StudyFinding(_Public):
    """A finding of the paper, checked here: `holds` None when the data cannot say."""

    claim: str
    holds: bool | None
    verdict: Literal["holds", "does not hold", "undecided"]
    detail: str


class StudyResult(_Public):
    """A finished study: where its report is, the findings, and what this run computed."""

    folder: str
    report_dir: str
    report_url: str
    findings: list[StudyFinding]
    steps_cached: int
    steps_computed: int
    wall_s: float


STUDY_DONE = ("succeeded", "stopped", "failed")


class StudyPublic(_Public):
    """A study job (`drivelab study` on the server): state, per-stage progress, and its findings once done."""

    job_id: str
    kind: Literal["speed", "delay"]
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    state: Literal["queued", "running", "stopping", "succeeded", "stopped", "failed"]
    name: str
    params: dict[str, Any]
    config: dict[str, Any]
    created_at: float
    started_at: float | None
    finished_at: float | None
    queue_position: int | None
    progress: StudyProgress
    result: StudyResult | None
    error: str | None
    exit_code: int | None

    @property
    def done(self) -> bool:
        return self.state in STUDY_DONE


class StudyTable(_Public):
    title: str
    columns: list[str]
    rows: list[dict[str, Any]]


class StudyDetailTable(StudyTable):
    name: str


class StudySection(_Public):
    """One of the paper's tables reproduced: ours beside the paper's, its plots (Client.study_plot), how it
    was measured (Markdown) and its detail tables."""

    name: str
    title: str
    ours: StudyTable | None
    paper: StudyTable | None
    plots: list[str]
    text: str = ""
    extra: list[StudyDetailTable] = []


class StudyReport(_Public):
    """A finished study's report (its report.json)."""

    kind: str
    title: str
    summary: str
    findings: list[StudyFinding]
    sections: list[StudySection]
    data: dict[str, Any]


JOB_DONE = ("succeeded", "failed", "cancelled")
# A job's progress and result by its kind (their fields overlap, so a union alone would guess).
JOB_KINDS: dict[str, tuple[type[BaseModel], type[BaseModel]]] = {
    "train": (JobProgress, JobResult),
    "record": (RecordJobProgress, RecordJobResult),
    "replay": (ReplayJobProgress, ReplayJobResult),
    "run": (RunProgress, RunResult),
    "search": (SearchProgress, SearchResult),
    "study": (StudyProgress, StudyResult),
}


class JobPublic(_Public):
    """A background job (training, headless recording, replay, headless run, search or study); `params`: its
    request as the server resolved it."""

    job_id: str
    kind: Literal["train", "record", "replay", "run", "search", "study"]
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    params: dict[str, Any]
    created_at: float
    started_at: float | None
    finished_at: float | None
    queue_position: int | None
    progress: (
        JobProgress | RecordJobProgress | ReplayJobProgress | RunProgress | SearchProgress | StudyProgress
    )
    result: JobResult | RecordJobResult | ReplayJobResult | RunResult | SearchResult | StudyResult | None
    error: str | None
    exit_code: int | None

    @model_validator(mode="before")
    @classmethod
    def _by_kind(cls, data: Any) -> Any:
        if not isinstance(data, dict) or data.get("kind") not in JOB_KINDS:
            return data  # the field validation then says what is wrong
        progress, result = JOB_KINDS[data["kind"]]
        out = dict(data)
        if isinstance(out.get("progress"), dict):
            out["progress"] = progress.model_validate(out["progress"])
        if isinstance(out.get("result"), dict):
            out["result"] = result.model_validate(out["result"])
        return out

    @property
    def done(self) -> bool:
        return self.status in JOB_DONE


# ---- the client -----------------------------------------------------------------------------------------

_NO_BODY = object()


class Client:
    """The drivelab REST API. `Client(base_url, token, timeout=10.0)`; a context manager (closes its pool).

    `transport` is httpx's: pass `httpx.MockTransport(handler)` to test code that uses the client."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        token = token if token is not None else os.environ.get(TOKEN_ENV)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url.rstrip("/")
        self.timeout = float(timeout)
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=self.timeout, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # ---- plumbing ----

    def request(
        self,
        method: str,
        path: str,
        *,
        json: Any = _NO_BODY,
        params: Mapping[str, Any] | Sequence[tuple[str, Any]] | None = None,
        content: bytes | None = None,
        headers: Mapping[str, str] | None = None,
        timeout: float | None = None,
    ) -> httpx.Response:
        """One request; an error answer raises its ApiError, no answer a TransportError."""
        kwargs: dict[str, Any] = {}
        if json is not _NO_BODY:
            kwargs["json"] = json
        if params is not None:
            kwargs["params"] = params
        if content is not None:
            kwargs["content"] = content
        if headers is not None:
            kwargs["headers"] = headers
        if timeout is not None:
            kwargs["timeout"] = timeout
        with _transport_errors():
            response = self._http.request(method, path, **kwargs)
        if response.status_code >= 400:
            try:
                body: Any = response.json()
            except ValueError:
                body = response.text
            raise error_for(response.status_code, body)
        return response

    def _get(self, path: str, model: Any, **kwargs: Any) -> Any:
        return _parse(self.request("GET", path, **kwargs), model)

    def _post(self, path: str, model: Any, body: Any = _NO_BODY, **kwargs: Any) -> Any:
        return _parse(self.request("POST", path, json=body, **kwargs), model)

    # ---- health ----

    def health(self) -> Health:
        """The server is up (needs no token)."""
        return self._get("/api/health", Health)

    # ---- cars and commands ----

    def cars(self) -> list[CarPublic]:
        """Every car the server has seen since it started, connected or not."""
        return self._get("/api/cars", list[CarPublic])

    def car(self, car_id: str) -> CarPublic:
        return self._get(f"/api/cars/{_q(car_id)}", CarPublic)

    def track(self, car_id: str) -> TrackOutline:
        """The outline of the track the car drives (404 for a car whose backend has none)."""
        return self._get(f"/api/cars/{_q(car_id)}/track", TrackOutline)

    def car_token(self, car_id: str) -> str:
        """The car's websocket token for `drivelab car --token` (made on first request)."""
        return self._post(f"/api/cars/{_q(car_id)}/token", CarTokenPublic).token

    def command(
        self, car_id: str, cmd: wire.AnyCommand, *, wait: bool = True, timeout: float = 180.0
    ) -> CommandPublic:
        """Send a car command (a `drivelab.core.wire` command: SetMode, SetThrottle, ..., LoadModel) and
        answer its outcome once the car acked it (~2 s at most; Conflict when the car refused it or is not
        connected, CommandTimeout without an ack). A long command (load_model) is pending at first: with
        `wait` this waits up to `timeout` s for it to settle."""
        record: CommandPublic = self._post(
            f"/api/cars/{_q(car_id)}/commands", CommandPublic, cmd.model_dump(mode="json")
        )
        if wait and record.status == "pending":
            return self.wait_command(car_id, record.command_id, timeout=timeout)
        return record

    def estop(self, car_id: str) -> CommandPublic:
        """Emergency stop: throttle 0, steering centred, disarmed until an `arm` command."""
        return self._post(f"/api/cars/{_q(car_id)}/estop", CommandPublic)

    def commands(self, car_id: str) -> list[CommandPublic]:
        """The car's recent commands, newest first."""
        return self._get(f"/api/cars/{_q(car_id)}/commands", list[CommandPublic])

    def command_status(self, car_id: str, command_id: str, *, wait: float = 0.0) -> CommandPublic:
        """One recent command; with `wait` (<= 60 s) the server answers once it settles or after that long."""
        return self._get(
            f"/api/cars/{_q(car_id)}/commands/{_q(command_id)}",
            CommandPublic,
            params={"wait": wait},
            timeout=self.timeout + wait,
        )

    def wait_command(self, car_id: str, command_id: str, *, timeout: float = 180.0) -> CommandPublic:
        """Wait for a pending command to settle: acked answers it, failed raises Conflict (the car's reason),
        timeout raises CommandTimeout, and a pending one after `timeout` s raises TimeoutError."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            record = self.command_status(car_id, command_id, wait=max(0.0, min(60.0, left)))
            if record.status == "acked":
                return record
            if record.status == "failed":
                raise Conflict(409, f"{record.kind} refused by {car_id}: {record.detail}", None, command_id)
            if record.status == "timeout":
                raise CommandTimeout(504, f"{record.kind}: {record.detail}", None, command_id)
            if time.monotonic() >= deadline:
                raise TimeoutError(f"command {command_id} still pending after {timeout:g} s", record)

    def wait_car(
        self, car_id: str, *, timeout: float = 60.0, poll: float = 0.2, streaming: bool = True
    ) -> CarPublic:
        """Wait until the car is connected (and, with `streaming`, has sent a frame)."""

        def fetch() -> CarPublic | None:
            try:
                return self.car(car_id)
            except NotFound:
                return None

        def ready(car: CarPublic | None) -> bool:
            return car is not None and car.connected and (not streaming or car.last_seq is not None)

        car = _poll(fetch, ready, timeout, poll, f"car {car_id} connected")
        assert car is not None  # ready() said so
        return car

    # ---- speed target and laps ----

    def target(self, car_id: str) -> TargetPublic | None:
        """The car's target lap time (or speed) and what the tuner does about it; None without one."""
        return self._get(f"/api/cars/{_q(car_id)}/target", TargetPublic | None)

    def set_target(
        self, car_id: str, *, lap_time_s: float | None = None, speed_m_s: float | None = None
    ) -> TargetPublic | None:
        """Hold a target lap time or mean speed (one of them; neither clears the target)."""
        return _parse(
            self.request(
                "PUT",
                f"/api/cars/{_q(car_id)}/target",
                json={"lap_time_s": lap_time_s, "speed_m_s": speed_m_s},
            ),
            TargetPublic | None,
        )

    def clear_target(self, car_id: str) -> None:
        self.request("DELETE", f"/api/cars/{_q(car_id)}/target")

    def wait_target(
        self,
        car_id: str,
        *,
        timeout: float = 600.0,
        poll: float = 0.25,
        on_poll: Callable[[TargetPublic | None], None] | None = None,
    ) -> TargetPublic:
        """Wait until the tuner holds the car's target: its last judged lap within its tolerance."""

        def held(t: TargetPublic | None) -> bool:
            return t is not None and t.last_error is not None and abs(t.last_error) <= t.tolerance

        target = _poll(lambda: self.target(car_id), held, timeout, poll, f"car {car_id} on target", on_poll)
        assert target is not None  # held() said so
        return target

    def car_laps(self, car_id: str, *, source: str | None = None, limit: int | None = None) -> LapTable:
        """The car's live lap table (its recording session's laps while it records)."""
        return self._get(
            f"/api/cars/{_q(car_id)}/laps", LapTable, params=_drop_none(source=source, limit=limit)
        )

    def session_laps(
        self, session_id: str, *, source: str | None = None, limit: int | None = None
    ) -> LapTable:
        """A session's lap table, from its stored events."""
        return self._get(
            f"/api/sessions/{_q(session_id)}/laps", LapTable, params=_drop_none(source=source, limit=limit)
        )

    def wait_laps(
        self,
        car_id: str,
        n: int,
        *,
        timeout: float = 300.0,
        poll: float = 0.5,
        on_poll: Callable[[LapTable], None] | None = None,
    ) -> LapTable:
        """Wait until the car's live table has `n` completed laps (all of them, valid or not)."""
        return _poll(
            lambda: self.car_laps(car_id),
            lambda t: t is not None and t.stats.laps >= n,
            timeout,
            poll,
            f"{n} laps of car {car_id}",
            on_poll,
        )

    # ---- sessions and events ----

    def sessions(
        self,
        *,
        car_id: str | None = None,
        tags: Sequence[str] = (),
        speed_label: str | None = None,
        include_deleted: bool = False,
    ) -> list[SessionPublic]:
        """Sessions, newest first; filtered by car, tags (all of them) and speed label."""
        params: list[tuple[str, Any]] = [("tag", t) for t in tags]
        params += list(_drop_none(car_id=car_id, speed_label=speed_label).items())
        if include_deleted:
            params.append(("include_deleted", "true"))
        return self._get("/api/sessions", list[SessionPublic], params=params)

    def session(self, session_id: str) -> SessionPublic:
        return self._get(f"/api/sessions/{_q(session_id)}", SessionPublic)

    def start_session(
        self,
        car_id: str,
        *,
        name: str | None = None,
        notes: str = "",
        tags: Sequence[str] = (),
        speed_label: str | None = None,
    ) -> SessionPublic:
        """Start recording a connected car (Conflict when it is not connected or records already)."""
        body = {
            "car_id": car_id,
            "name": name,
            "notes": notes,
            "tags": list(tags),
            "speed_label": speed_label,
        }
        return self._post("/api/sessions", SessionPublic, body)

    def stop_session(self, session_id: str) -> SessionPublic:
        return self._post(f"/api/sessions/{_q(session_id)}/stop", SessionPublic)

    def update_session(self, session_id: str, **changes: Any) -> SessionPublic:
        """Edit name, notes, tags or speed_label (those given; None clears name or speed_label)."""
        return _parse(self.request("PATCH", f"/api/sessions/{_q(session_id)}", json=changes), SessionPublic)

    def delete_session(self, session_id: str) -> SessionPublic:
        """Move a session to the trash (restorable with restore_session)."""
        return _parse(
            self.request("DELETE", f"/api/sessions/{_q(session_id)}", params={"confirm": session_id}),
            SessionPublic,
        )

    def restore_session(self, session_id: str) -> SessionPublic:
        return self._post(f"/api/sessions/{_q(session_id)}/restore", SessionPublic)

    def event_page(
        self,
        session_id: str,
        *,
        kinds: Sequence[EventKind | str] = (),
        sources: Sequence[EventSource | str] = (),
        seq_from: int | None = None,
        seq_to: int | None = None,
        offset: int = 0,
        limit: int = 1000,
    ) -> EventPage:
        """One page of a session's stored events, filtered (kinds and sources: any of them)."""
        params: list[tuple[str, Any]] = [("kind", str(k)) for k in kinds] + [
            ("source", str(s)) for s in sources
        ]
        params += list(_drop_none(seq_from=seq_from, seq_to=seq_to, offset=offset, limit=limit).items())
        return self._get(f"/api/sessions/{_q(session_id)}/events", EventPage, params=params)

    def events(
        self,
        session_id: str,
        *,
        kinds: Sequence[EventKind | str] = (),
        sources: Sequence[EventSource | str] = (),
        seq_from: int | None = None,
        seq_to: int | None = None,
        page_size: int = 1000,
    ) -> Iterator[EventPublic]:
        """Every matching event of the session in stored order, fetched a page at a time."""
        offset = 0
        while True:
            page = self.event_page(
                session_id,
                kinds=kinds,
                sources=sources,
                seq_from=seq_from,
                seq_to=seq_to,
                offset=offset,
                limit=page_size,
            )
            yield from page.events
            offset += len(page.events)
            if not page.events or offset >= page.total:
                return

    def frames(self, session_id: str, *, page_size: int = 500) -> Iterator[FramePublic]:
        """Every stored frame's telemetry (no JPEGs), fetched a page at a time."""
        offset = 0
        while True:
            page: FramePage = self._get(
                f"/api/sessions/{_q(session_id)}/frames",
                FramePage,
                params={"offset": offset, "limit": page_size},
            )
            yield from page.frames
            offset += len(page.frames)
            if not page.frames or offset >= page.total:
                return

    def frame_jpeg(self, session_id: str, index: int) -> bytes:
        """One stored frame's JPEG, as the car sent it."""
        return self.request("GET", f"/api/sessions/{_q(session_id)}/frames/{index}.jpg").content

    # ---- models: registry and push ----

    def models(self) -> list[ModelPublic]:
        """Every registered model, newest registration first."""
        return self._get("/api/models", list[ModelPublic])

    def model(self, model_id: str) -> ModelDetailPublic:
        """One registered model with its whole card."""
        return self._get(f"/api/models/{_q(model_id)}", ModelDetailPublic)

    def upload_model(self, path: str | Path, *, timeout: float = 120.0) -> ModelDetailPublic:
        """Upload an artifact: a .zip of card.json + model.onnx, or an artifact folder (zipped here after
        `drivelab.core.artifact` checked it). Registering the same model again answers it as registered."""
        path = Path(path)
        if path.is_dir():
            with tempfile.TemporaryDirectory(prefix="drivelab-upload-") as tmp:
                data = zip_artifact(path, Path(tmp) / "model.zip").read_bytes()
        else:
            data = path.read_bytes()
        response = self.request(
            "POST",
            "/api/models",
            content=data,
            headers={"Content-Type": "application/zip"},
            timeout=timeout,
        )
        return _parse(response, ModelDetailPublic)

    def register_model(self, run_dir: str | Path, *, timeout: float = 120.0) -> ModelDetailPublic:
        """Register an artifact folder on the server's disk (a trainer run folder, e.g. a job's run_dir)."""
        return self._post("/api/models/register", ModelDetailPublic, {"path": str(run_dir)}, timeout=timeout)

    def delete_model(self, model_id: str) -> ModelPublic:
        """Unregister a model (Conflict while a connected car has it loaded)."""
        return _parse(self.request("DELETE", f"/api/models/{_q(model_id)}"), ModelPublic)

    def model_artifact(self, model_id: str) -> bytes:
        """The registered artifact as a .zip (card.json + model.onnx)."""
        return self.request("GET", f"/api/models/{_q(model_id)}/artifact.zip").content

    def push_model(
        self, car_id: str, model_id: str, *, wait: bool = True, timeout: float = 180.0
    ) -> CommandPublic:
        """Push a registered model to a car: it downloads, checks, warms up and swaps it in (any failure keeps
        its old model). With `wait`, answers once the car loaded it (Conflict with the car's reason when it
        refused, CommandTimeout without an ack, TimeoutError after `timeout` s); else the pending command."""
        server_wait = min(timeout, 600.0) if wait else 0.0
        record: CommandPublic = self._post(
            f"/api/cars/{_q(car_id)}/model",
            CommandPublic,
            {"model_id": model_id},
            params={"wait": server_wait},
            timeout=self.timeout + server_wait,
        )
        if wait and record.status == "pending":
            return self.wait_command(car_id, record.command_id, timeout=max(0.0, timeout - server_wait))
        return record

    # ---- jobs ----

    def start_training(
        self,
        *,
        session_ids: Sequence[str] = (),
        tags: Sequence[str] = (),
        speed_label: str | None = None,
        speed: str | None = None,
        architecture: Literal["linear", "conv3d"] | None = None,
        label_shift_ms: int | None = None,
        frames: Literal[1, 3] | None = None,
        crop_top: int | None = None,
        label_field: Literal["steering", "label"] | None = None,
        split: Literal["blocks", "interleaved", "random", "all"] | None = None,
        n_folds: int | None = None,
        fold: int | None = None,
        epochs: int | None = None,
        patience: int | None = None,
        seed: int | None = None,
    ) -> JobPublic:
        """Queue a training job on recorded sessions (by id, or by tags and speed label); a field left None
        takes the server's default (docs/jobs.md). Answers the job, queued."""
        body: dict[str, Any] = {"kind": "train", "session_ids": list(session_ids), "tags": list(tags)}
        body |= _drop_none(
            speed_label=speed_label,
            speed=speed,
            architecture=architecture,
            label_shift_ms=label_shift_ms,
            frames=frames,
            crop_top=crop_top,
            label_field=label_field,
            split=split,
            n_folds=n_folds,
            fold=fold,
            epochs=epochs,
            patience=patience,
            seed=seed,
        )
        return self._post("/api/jobs", JobPublic, body)

    def start_recording(
        self,
        *,
        laps: int | None = None,
        seconds: float | None = None,
        mode: Literal["teacher", "pilot_steering", "pilot"] | None = None,
        model_job_id: str | None = None,
        throttle: float | None = None,
        speed: str | float | None = None,
        track: str | None = None,
        seed: int | None = None,
        delay_ms: float | None = None,
        compute_ms: float | None = None,
        pipelined: bool | None = None,
        predictive: bool | None = None,
        effects: bool | None = None,
        penalty_s: float | None = None,
        jpeg_quality: int | None = None,
        car_id: str | None = None,
        name: str | None = None,
        notes: str | None = None,
        tags: Sequence[str] = (),
        speed_label: str | None = None,
    ) -> JobPublic:
        """Queue a headless recording of the simulated car in virtual time (exactly one of laps or seconds);
        None takes the server's default (docs/recording.md). Answers the job, queued."""
        body: dict[str, Any] = {"kind": "record", "tags": list(tags)}
        body |= _drop_none(
            laps=laps,
            seconds=seconds,
            mode=mode,
            model_job_id=model_job_id,
            throttle=throttle,
            speed=speed,
            track=track,
            seed=seed,
            delay_ms=delay_ms,
            compute_ms=compute_ms,
            pipelined=pipelined,
            predictive=predictive,
            effects=effects,
            penalty_s=penalty_s,
            jpeg_quality=jpeg_quality,
            car_id=car_id,
            name=name,
            notes=notes,
            speed_label=speed_label,
        )
        return self._post("/api/jobs", JobPublic, body)

    def jobs(self) -> list[JobPublic]:
        """Every job, newest first."""
        return self._get("/api/jobs", list[JobPublic])

    def job(self, job_id: str) -> JobPublic:
        return self._get(f"/api/jobs/{_q(job_id)}", JobPublic)

    def job_log(self, job_id: str, *, max_bytes: int = 65_536) -> JobLog:
        """The tail of the job's stderr."""
        return self._get(f"/api/jobs/{_q(job_id)}/log", JobLog, params={"max_bytes": max_bytes})

    def cancel_job(self, job_id: str) -> JobPublic:
        """Cancel a queued or running job (Conflict once it has finished)."""
        return self._post(f"/api/jobs/{_q(job_id)}/cancel", JobPublic)

    def wait_job(
        self,
        job_id: str,
        *,
        timeout: float = 3600.0,
        poll: float = 0.5,
        check: bool = True,
        on_poll: Callable[[JobPublic], None] | None = None,
    ) -> JobPublic:
        """Wait until the job has finished; JobFailed when it failed or was cancelled (unless not `check`)."""
        job = _poll_done(lambda: self.job(job_id), f"job {job_id}", timeout, poll, on_poll)
        if check and job.status != "succeeded":
            raise JobFailed(job)
        return job

    # ---- evaluation runs and searches ----

    def start_run(
        self,
        spec: RunSpec,
        *,
        executor: Literal["headless", "live"] = "headless",
        car_id: str | None = None,
    ) -> RunPublic:
        """Start an evaluation run (`drivelab.core.runs.RunSpec`): `headless` on the simulated car in virtual
        time (a job of the server), or `live` on the connected car `car_id`. Answers the run, queued."""
        body = {"spec": spec.model_dump(mode="json"), "executor": executor, "car_id": car_id}
        return self._post("/api/runs", RunPublic, body)

    def runs(
        self, *, car_id: str | None = None, tags: Sequence[str] = (), status: RunStatus | None = None
    ) -> list[RunPublic]:
        """Evaluation runs, newest first; filtered by live car, tags (all of them) and status."""
        params: list[tuple[str, Any]] = [("tag", t) for t in tags]
        params += list(_drop_none(car_id=car_id, status=status).items())
        return self._get("/api/runs", list[RunPublic], params=params)

    def run(self, run_id: str) -> RunPublic:
        return self._get(f"/api/runs/{_q(run_id)}", RunPublic)

    def cancel_run(self, run_id: str) -> RunPublic:
        """Cancel a queued or running run (the laps driven so far are kept); Conflict once it has finished."""
        return self._post(f"/api/runs/{_q(run_id)}/cancel", RunPublic)

    def delete_run(self, run_id: str) -> RunDeleted:
        """Forget a finished run; its recorded session stays."""
        return _parse(self.request("DELETE", f"/api/runs/{_q(run_id)}"), RunDeleted)

    def compare_runs(self, run_ids: Sequence[str]) -> RunComparePublic:
        """Runs side by side (2 to 20): figures per run and a lap table with one column per run."""
        return self._get("/api/runs/compare", RunComparePublic, params={"ids": ",".join(run_ids)})

    def wait_run(
        self,
        run_id: str,
        *,
        timeout: float = 3600.0,
        poll: float = 0.5,
        check: bool = True,
        on_poll: Callable[[RunPublic], None] | None = None,
    ) -> RunPublic:
        """Wait until the run has finished; RunFailed when it failed or was cancelled (unless not `check`)."""
        run = _poll_done(lambda: self.run(run_id), f"run {run_id}", timeout, poll, on_poll)
        if check and run.status != "succeeded":
            raise RunFailed(run, f"run {run_id} {run.status}: {run.error}")
        return run

    def start_search(self, spec: SearchSpec, *, executor: Literal["headless"] = "headless") -> SearchPublic:
        """Start a fastest-safe-lap search (`drivelab.core.runs.SearchSpec`); headless is the one executor."""
        body = {"spec": spec.model_dump(mode="json"), "executor": executor}
        return self._post("/api/runs/search", SearchPublic, body)

    def searches(self) -> list[SearchPublic]:
        return self._get("/api/runs/search", list[SearchPublic])

    def search(self, search_id: str) -> SearchPublic:
        return self._get(f"/api/runs/search/{_q(search_id)}", SearchPublic)

    def cancel_search(self, search_id: str) -> SearchPublic:
        return self._post(f"/api/runs/search/{_q(search_id)}/cancel", SearchPublic)

    def delete_search(self, search_id: str) -> RunDeleted:
        return _parse(self.request("DELETE", f"/api/runs/search/{_q(search_id)}"), RunDeleted)

    def wait_search(
        self,
        search_id: str,
        *,
        timeout: float = 3600.0,
        poll: float = 1.0,
        check: bool = True,
        on_poll: Callable[[SearchPublic], None] | None = None,
    ) -> SearchPublic:
        """Wait until the search has finished; RunFailed when it failed or was cancelled (if `check`)."""
        found = _poll_done(lambda: self.search(search_id), f"search {search_id}", timeout, poll, on_poll)
        if check and found.status != "succeeded":
            raise RunFailed(found, f"search {search_id} {found.status}: {found.error}")
        return found

    # ---- the paper's studies (docs/studies.md) ----

    def start_study(
        self,
        kind: Literal["speed", "delay"],
        *,
        quick: bool = False,
        config: Mapping[str, Any] | None = None,
        scale: float | None = None,
        workers: int | None = None,
    ) -> StudyPublic:
        """Start `drivelab study KIND` on the server: the paper's config, the quick one, or `config` (a whole
        study config), `scale`d. The same study started again resumes from its cache. Conflict while another
        study is queued or running; InvalidRequest naming a config field that does not validate."""
        body: dict[str, Any] = {"kind": kind, "quick": quick}
        body |= _drop_none(config=dict(config) if config is not None else None, scale=scale, workers=workers)
        return self._post("/api/studies", StudyPublic, body)

    def studies(self) -> list[StudyPublic]:
        """Every study job, newest first."""
        return self._get("/api/studies", list[StudyPublic])

    def study(self, job_id: str) -> StudyPublic:
        return self._get(f"/api/studies/{_q(job_id)}", StudyPublic)

    def cancel_study(self, job_id: str) -> StudyPublic:
        """Stop a study (it ends `stopped`; what finished stays cached); Conflict once it has ended."""
        return self._post(f"/api/studies/{_q(job_id)}/cancel", StudyPublic)

    def study_report(self, job_id: str) -> StudyReport:
        """A succeeded study's report: findings, and each table beside the paper's (Conflict before)."""
        return self._get(f"/api/studies/{_q(job_id)}/report", StudyReport)

    def study_plot(self, job_id: str, name: str) -> bytes:
        """One plot of a succeeded study's report (PNG bytes), by a name its sections list."""
        return self.request("GET", f"/api/studies/{_q(job_id)}/plots/{_q(name)}").content

    def wait_study(
        self,
        job_id: str,
        *,
        timeout: float = 24 * 3600.0,
        poll: float = 2.0,
        check: bool = True,
        on_poll: Callable[[StudyPublic], None] | None = None,
    ) -> StudyPublic:
        """Wait until the study has ended; StudyFailed when it failed or was stopped (unless not `check`)."""
        found = _poll_done(lambda: self.study(job_id), f"study {job_id}", timeout, poll, on_poll)
        if check and found.state != "succeeded":
            raise StudyFailed(found)
        return found


# ---- helpers --------------------------------------------------------------------------------------------


def _parse(response: httpx.Response, model: Any) -> Any:
    """The answer's JSON as `model` (a model class or any type TypeAdapter takes)."""
    try:
        if isinstance(model, type) and issubclass(model, BaseModel):
            return model.model_validate_json(response.content)
        return _adapter(model).validate_json(response.content)
    except ValidationError as exc:
        where = f"{response.request.method} {response.request.url.path}"
        raise UnexpectedResponse(f"{where}: the answer does not fit {model!r}: {exc}") from exc


_ADAPTERS: dict[Any, TypeAdapter[Any]] = {}


def _adapter(tp: Any) -> TypeAdapter[Any]:
    key = repr(tp)
    if key not in _ADAPTERS:
        _ADAPTERS[key] = TypeAdapter(tp)
    return _ADAPTERS[key]


def _q(segment: str) -> str:
    """An id as one percent-encoded URL path segment (a "?" or "#" in it stays part of the id)."""
    return quote(segment, safe="")


def _drop_none(**values: Any) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


def _poll(
    fetch: Callable[[], T],
    done: Callable[[T], bool],
    timeout: float,
    poll: float,
    what: str,
    on_poll: Callable[[T], None] | None = None,
) -> T:
    """fetch() every `poll` s until done(value); TimeoutError (with the last value) after `timeout` s."""
    if timeout < 0 or poll <= 0:
        raise ValueError(f"timeout must be >= 0 and poll > 0, got {timeout!r} and {poll!r}")
    deadline = time.monotonic() + timeout
    last: T | None = None
    while True:
        last = fetch()
        if on_poll is not None and last is not None:
            on_poll(last)
        if done(last):
            return last
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}", last)
        time.sleep(min(poll, left))


class _Finishing(Protocol):
    @property
    def done(self) -> bool: ...


F = TypeVar("F", bound=_Finishing)


def _poll_done(
    fetch: Callable[[], F], what: str, timeout: float, poll: float, on_poll: Callable[[F], None] | None
) -> F:
    """fetch() a job, run or search every `poll` s until it is done (see _poll)."""
    return _poll(fetch, lambda x: x.done, timeout, poll, what, on_poll)
