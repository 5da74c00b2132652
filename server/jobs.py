"""Background jobs: a FIFO queue of subprocesses, N at a time (default one), of six kinds.

- `train`: `drivelab train` on recorded sessions (server/training_job.py); the result is the run folder,
  checked with `drivelab.core.artifact.read_artifact` (standard library only) and registered as a model
  (server/registry.py).
- `record`: `drivelab sim record` into a new session of this server (server/recording_job.py); the session
  is registered (server/adoption.py) when the process ends and its folder is there, whatever the outcome.
- `replay`: `drivelab replay` of registered models over sessions into `<job dir>/replay.rrd`
  (server/replay_job.py); the result is the command's JSON (each model's MAE) and the .rrd to download.
- `run` / `search`: `drivelab run` / `drivelab search`, a headless evaluation run or fastest-safe-lap search
  (server/run_job.py) of a row of the runs table; its sessions are registered and its result stored in
  that row when the process ends, whatever the outcome (docs/runs-api.md).
- `study`: `drivelab study speed|delay` into its study folder (server/study_job.py); the result is the
  report's findings, the report itself served from the folder (GET /api/studies/{id}/report). Cancel sends
  SIGTERM to the study's own process only, which stops its workers and exits (what finished stays cached).

Each job runs as its own process group (`start_new_session`), so cancel terminates it and any child it
started; a waiter thread per running job records the outcome in the jobs table. The server never imports
the trainer or the simulator: progress comes from each command's `--progress-jsonl` file.

Exceptions:
    JobError
    ├── JobNotFound      no job with that id
    └── JobNotActive     cancel of a job that already finished
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import subprocess
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from drivelab.core.artifact import ArtifactError, read_artifact
from drivelab.core.errors import ConflictError, DrivelabError, NotFoundError
from drivelab.core.runs import RunResult, RunSpec, SearchResult
from server.adoption import AdoptionError, AlreadyRegistered, register_session
from server.db import Database, JobRow
from server.models import JobLog, JobPublic, JobResult, RecordJobCreate, RecordJobResult, TrainJobCreate
from server.recorder import new_session_id
from server.recording_job import read_record_progress, record_argv, record_result
from server.registry import ModelRegistry, RegistryError, Source
from server.replay_job import RRD_FILE, read_replay_progress, replay_argv, replay_result
from server.replay_models import ReplayJobCreate, ReplayJobResult
from server.run_job import (
    RUN,
    SEARCH,
    finish_run_job,
    read_run_progress,
    read_search_progress,
    run_argv,
    write_spec,
)
from server.run_models import RunJobParams
from server.study_job import STUDY, study_argv, study_outcome, study_parts
from server.study_models import StudyCreate, StudyResult
from server.training_job import (
    PROGRESS_FILE,
    STDERR_FILE,
    STDOUT_FILE,
    last_error_line,
    read_events,
    read_progress,
    tail_text,
    train_argv,
)

log = logging.getLogger(__name__)

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "running", "succeeded", "failed", "cancelled"
TRAIN, RECORD = "train", "record"  # job kinds
REPLAY = "replay"
RESTARTED = "server restarted while the job was running"
STOPPED = "server stopped while the job was running"


class JobError(DrivelabError):
    """A job request that cannot be served."""


class JobNotFound(JobError, NotFoundError):
    """No job with that id."""


class JobNotActive(JobError, ConflictError):
    """The job has already finished."""


class JobManager:
    """Owns the queue and the running trainer processes; every state change goes to the database."""

    def __init__(
        self,
        db: Database,
        runs_dir: Path,
        jobs_dir: Path,
        *,
        concurrency: int = 1,
        threads: int | None = None,
        cancel_grace_s: float = 5.0,
        data_dir: Path | None = None,
    ) -> None:
        self.db = db
        self.runs_dir = runs_dir
        self.jobs_dir = jobs_dir
        self.data_dir = data_dir or runs_dir.parent  # record jobs write into <data dir>/sessions/
        self.concurrency = concurrency
        self.threads = threads
        self.cancel_grace_s = cancel_grace_s
        self._lock = threading.Lock()
        self._queue: deque[str] = deque()
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._waiters: dict[str, threading.Thread] = {}
        self._cancelling: set[str] = set()
        self._closing = False
        self.registry: ModelRegistry | None = None  # set by the app: registers a training job's model

    def start(self) -> None:
        """Mark jobs a crash left running as failed, queue the queued ones again (oldest first), run."""
        for row in self.db.list_jobs(statuses=(RUNNING,)):
            _kill_stale(row)
            self.db.update_job(row.id, status=FAILED, error=RESTARTED, finished_at=time.time())
            log.warning("job %s: %s", row.id, RESTARTED)
        with self._lock:
            self._queue.extend(r.id for r in self.db.list_jobs(statuses=(QUEUED,), oldest_first=True))
            self._pump()

    def submit(self, params: TrainJobCreate, session_paths: list[str]) -> JobRow:
        """Queue a training run on these session folders; it starts when a slot is free."""
        job_id = _job_id()
        stored = {"request": params.model_dump(mode="json"), "session_paths": session_paths}
        return self._queue_job(job_id, params.kind, stored, str(self.runs_dir / job_id))

    def submit_record(self, params: RecordJobCreate, model_dir: str | None = None) -> JobRow:
        """Queue a headless recording into a new session (its id chosen now; the job's run_dir is its
        folder); `model_dir` is the artifact that drives in the pilot modes."""
        session_id = new_session_id()
        stored = {"request": params.model_dump(mode="json"), "session_id": session_id, "model_dir": model_dir}
        return self._queue_job(_job_id(), params.kind, stored, str(self.data_dir / "sessions" / session_id))

    def submit_replay(
        self, params: ReplayJobCreate, session_paths: list[str], model_dirs: list[str]
    ) -> JobRow:
        """Queue a replay of these artifact folders over these session folders; its run_dir is the .rrd."""
        job_id = _job_id()
        stored = {
            "request": params.model_dump(mode="json"),
            "session_paths": session_paths,
            "model_dirs": model_dirs,
        }
        return self._queue_job(job_id, REPLAY, stored, str(self.jobs_dir / job_id / RRD_FILE))

    def submit_run(self, kind: str, run_id: str, spec: dict[str, Any], model_dir: str | None) -> JobRow:
        """Queue the headless run (kind run: into a session whose id is chosen now, the job's run_dir) or
        search (kind search: one session per step) of runs-table row `run_id`; `model_dir` the artifact."""
        job_id = _job_id()
        request = {"kind": kind, "run_id": run_id, "spec": spec}
        stored: dict[str, Any] = {"request": request, "model_dir": model_dir}
        run_dir = str(self.data_dir / "sessions")
        if kind == RUN:
            stored["session_id"] = new_session_id()
            run_dir = str(self.data_dir / "sessions" / stored["session_id"])
        return self._queue_job(job_id, kind, stored, run_dir)

    def submit_study(self, stored: dict[str, Any], folder: Path) -> JobRow:
        """Queue a study (server/study_job.py:start_study checks one at a time); its run_dir is the study
        folder."""
        return self._queue_job(_job_id(), STUDY, stored, str(folder))

    def is_cancelling(self, job_id: str) -> bool:
        """Cancel was asked and the job's process has not ended yet."""
        with self._lock:
            return job_id in self._cancelling

    def progress_path(self, row: JobRow) -> Path:
        """The job's progress JSONL file."""
        return Path(row.job_dir) / PROGRESS_FILE

    def _queue_job(self, job_id: str, kind: str, stored: dict[str, Any], run_dir: str) -> JobRow:
        row = JobRow(
            id=job_id,
            kind=kind,
            status=QUEUED,
            params=json.dumps(stored),
            created_at=time.time(),
            job_dir=str(self.jobs_dir / job_id),
            run_dir=run_dir,
        )
        Path(row.job_dir).mkdir(parents=True)
        self.db.add_job(row)
        with self._lock:
            self._queue.append(job_id)
            self._pump()
        return self.db.get_job(job_id) or row

    def cancel(self, job_id: str) -> JobRow:
        """Drop a queued job, or terminate a running one's process group (SIGKILL after the grace time)."""
        with self._lock:
            row = self._row(job_id)
            if row.status == QUEUED and job_id in self._queue:
                self._queue.remove(job_id)
                return self._set(job_id, status=CANCELLED, error="cancelled before it started")
            proc = self._procs.get(job_id)
            if proc is None:
                raise JobNotActive(f"job {job_id} is already {row.status}")
            self._cancelling.add(job_id)
            _terminate(proc, row.kind)
        killer = threading.Timer(self.cancel_grace_s, _signal_group, (proc, signal.SIGKILL))
        killer.daemon = True  # a pending SIGKILL must not hold the server's exit (close() kills anyway)
        killer.start()
        return row

    def wait(self, job_id: str, timeout_s: float) -> None:
        """Until the job's process has ended and its outcome is recorded (tests and shutdown)."""
        waiter = self._waiters.get(job_id)
        if waiter is not None:
            waiter.join(timeout_s)

    def close(self) -> None:
        """Stop every running job (they are marked failed: the server stopped); queued ones stay queued."""
        with self._lock:
            self._closing = True
            running = list(self._procs.items())
            waiters = list(self._waiters.values())
        procs = [proc for _, proc in running]
        for job_id, proc in running:
            row = self.db.get_job(job_id)
            _terminate(proc, row.kind if row is not None else "")
        deadline = time.monotonic() + self.cancel_grace_s
        for proc, waiter in zip(procs, waiters, strict=True):
            waiter.join(max(0.0, deadline - time.monotonic()))
            if waiter.is_alive():
                _signal_group(proc, signal.SIGKILL)
                waiter.join(5.0)

    # --- views -----------------------------------------------------------------------------------------
    def public(self, row: JobRow) -> JobPublic:
        """The REST view of a job: its state, progress from the JSONL file, result or error."""
        stored = json.loads(row.params)
        progress_path, queued = Path(row.job_dir) / PROGRESS_FILE, row.status == QUEUED
        with self._lock:
            position = self._queue.index(row.id) if row.id in self._queue else None
        params: TrainJobCreate | RecordJobCreate | ReplayJobCreate | RunJobParams | StudyCreate
        result: JobResult | RecordJobResult | ReplayJobResult | RunResult | SearchResult | StudyResult | None
        result = None
        if row.kind == STUDY:
            with self._lock:
                cancelling = row.id in self._cancelling
            params, study_progress, result = study_parts(row, queued=queued, cancelling=cancelling)
            progress: Any = study_progress
        elif row.kind in (RUN, SEARCH):
            run_params = RunJobParams.model_validate(stored["request"])
            params, spec, run = run_params, run_params.spec, self.db.get_run(run_params.run_id)
            if isinstance(spec, RunSpec):
                progress = read_run_progress(progress_path, spec.laps, queued=queued)
            else:
                progress = read_search_progress(progress_path, spec, queued=queued).progress
            if row.status == SUCCEEDED and run is not None and run.result is not None:
                result = (RunResult if row.kind == RUN else SearchResult).model_validate_json(run.result)
        elif row.kind == REPLAY:
            params = ReplayJobCreate.model_validate(stored["request"])
            progress = read_replay_progress(progress_path, queued=queued).progress
            if row.status == SUCCEEDED and row.metrics is not None:
                result = ReplayJobResult.model_validate_json(row.metrics)
        elif row.kind == RECORD:
            params = RecordJobCreate.model_validate(stored["request"])
            progress = read_record_progress(progress_path, queued=queued).progress
            if row.status == SUCCEEDED and row.metrics is not None:
                result = RecordJobResult.model_validate_json(row.metrics)
        else:
            params = TrainJobCreate.model_validate(stored["request"])
            progress = read_progress(progress_path, queued=queued).progress
            if row.status == SUCCEEDED and row.model_id is not None:
                result = JobResult(
                    run_dir=row.run_dir, model_id=row.model_id, metrics=json.loads(row.metrics or "{}")
                )
        return JobPublic(
            job_id=row.id,
            kind=row.kind,  # type: ignore[arg-type]
            status=row.status,  # type: ignore[arg-type]
            params=params,
            created_at=row.created_at,
            started_at=row.started_at,
            finished_at=row.finished_at,
            queue_position=position,
            progress=progress,
            result=result,
            error=row.error,
            exit_code=row.exit_code,
        )

    def get(self, job_id: str) -> JobRow:
        return self._row(job_id)

    def log_tail(self, job_id: str, max_bytes: int) -> JobLog:
        row = self._row(job_id)
        text, truncated = tail_text(Path(row.job_dir) / STDERR_FILE, max_bytes)
        return JobLog(job_id=job_id, text=text, truncated=truncated)

    # --- internals -------------------------------------------------------------------------------------
    def _row(self, job_id: str) -> JobRow:
        row = self.db.get_job(job_id)
        if row is None:
            raise JobNotFound(f"no job {job_id}")
        return row

    def _set(self, job_id: str, **fields: object) -> JobRow:
        row = self.db.update_job(job_id, **fields)
        if row is None:
            raise JobNotFound(f"no job {job_id}")
        return row

    def _pump(self) -> None:
        """Start queued jobs while slots are free (caller holds the lock)."""
        while not self._closing and self._queue and len(self._procs) < self.concurrency:
            self._spawn(self._queue.popleft())

    def _argv(self, row: JobRow) -> list[str]:
        """The job's command line, from its stored request."""
        stored = json.loads(row.params)
        progress = Path(row.job_dir) / PROGRESS_FILE
        if row.kind in (RUN, SEARCH):
            spec_path = write_spec(Path(row.job_dir), stored["request"]["spec"])
            sessions = self.data_dir / "sessions"
            sessions.mkdir(parents=True, exist_ok=True)
            return run_argv(
                row.kind, spec_path, sessions, progress, session_id=stored.get("session_id"),
                model_dir=stored["model_dir"],
            )  # fmt: skip
        if row.kind == STUDY:
            return study_argv(Path(row.job_dir), stored, Path(row.run_dir), progress)
        if row.kind == REPLAY:
            replay = ReplayJobCreate.model_validate(stored["request"])
            return replay_argv(
                replay, stored["session_paths"], stored["model_dirs"], Path(row.run_dir), progress,
                threads=self.threads,
            )  # fmt: skip
        if row.kind == RECORD:
            request = RecordJobCreate.model_validate(stored["request"])
            return record_argv(
                request, self.data_dir, stored["session_id"], progress, model_dir=stored["model_dir"]
            )
        params = TrainJobCreate.model_validate(stored["request"])
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        return train_argv(
            params, stored["session_paths"], self.runs_dir, row.id, progress, threads=self.threads
        )

    def _spawn(self, job_id: str) -> None:
        row = self._row(job_id)
        job_dir = Path(row.job_dir)
        argv = self._argv(row)
        try:
            with open(job_dir / STDOUT_FILE, "wb") as out, open(job_dir / STDERR_FILE, "wb") as err:
                proc = subprocess.Popen(
                    argv,
                    stdin=subprocess.DEVNULL,
                    stdout=out,
                    stderr=err,
                    env={**os.environ, "PYTHONUNBUFFERED": "1"},
                    start_new_session=True,  # its own process group: cancel reaches the whole job
                )
        except OSError as exc:
            self._set(job_id, status=FAILED, error=f"could not start the job: {exc}", finished_at=time.time())
            return
        self._procs[job_id] = proc
        self._set(job_id, status=RUNNING, started_at=time.time(), pid=proc.pid)
        waiter = threading.Thread(target=self._wait, args=(job_id, proc), name=f"job-{job_id}", daemon=True)
        self._waiters[job_id] = waiter
        waiter.start()
        log.info("job %s started (pid %d)", job_id, proc.pid)

    def _wait(self, job_id: str, proc: subprocess.Popen[bytes]) -> None:
        rc = proc.wait()
        try:
            self._record_outcome(job_id, rc)
        except Exception:  # the waiter thread must always free the slot
            log.exception("job %s: recording its outcome failed", job_id)
            self.db.update_job(job_id, status=FAILED, error="recording the outcome failed", exit_code=rc)
        finally:
            with self._lock:
                self._procs.pop(job_id, None)
                self._waiters.pop(job_id, None)
                self._cancelling.discard(job_id)
                self._pump()

    def _record_outcome(self, job_id: str, rc: int) -> None:
        row = self._row(job_id)
        now = time.time()
        with self._lock:
            cancelled, closing = job_id in self._cancelling, self._closing
        if row.kind == RECORD:
            self._record_job_outcome(row, rc, cancelled=cancelled, closing=closing)
            return
        if row.kind == REPLAY:
            self._replay_job_outcome(row, rc, cancelled=cancelled, closing=closing)
            return
        if row.kind in (RUN, SEARCH):
            self._run_job_outcome(row, rc, cancelled=cancelled, closing=closing)
            return
        if row.kind == STUDY:
            self._set(job_id, **study_outcome(row, rc, cancelled=cancelled, closing=closing))
            log.info("job %s (study) finished with exit code %d", job_id, rc)
            return
        if cancelled:
            self._set(
                job_id, status=CANCELLED, error="cancelled by the operator", exit_code=rc, finished_at=now
            )
        elif rc == 0:
            try:
                card = read_artifact(row.run_dir).card
            except ArtifactError as exc:
                self._set(
                    job_id,
                    status=FAILED,
                    error=f"no valid model artifact: {exc}",
                    exit_code=rc,
                    finished_at=now,
                )
                return
            if self.registry is not None:
                # The trained model goes into the registry (pushable); one it refuses fails the job, the run
                # folder kept for a look (docs/models.md).
                try:
                    self.registry.add_folder(Path(row.run_dir), Source.TRAINING_JOB, row.id, check_root=False)
                except (RegistryError, OSError) as exc:
                    self._set(
                        job_id,
                        status=FAILED,
                        error=f"trained, but the model was not registered: {exc} (run folder {row.run_dir})",
                        model_id=card.model_id,
                        exit_code=rc,
                        finished_at=now,
                    )
                    return
            self._set(
                job_id,
                status=SUCCEEDED,
                model_id=card.model_id,
                metrics=json.dumps(_json_safe(card.metrics), allow_nan=False),
                exit_code=rc,
                finished_at=now,
            )
        else:
            state = read_progress(Path(row.job_dir) / PROGRESS_FILE)
            error = _failure(Path(row.job_dir), rc, state.error, closing=closing)
            self._set(job_id, status=FAILED, error=error, exit_code=rc, finished_at=now)
        log.info("job %s finished with exit code %d", job_id, rc)

    def _record_job_outcome(self, row: JobRow, rc: int, *, cancelled: bool, closing: bool) -> None:
        """A record job's end: its session registered when its folder is there (a cancelled or cut-short
        recording keeps the frames it has: they are durable and valid), then the job's status."""
        now, folder = time.time(), Path(row.run_dir)
        session: str | None = None
        if folder.is_dir():
            try:
                session = register_session(self.db, folder).id
            except AlreadyRegistered:
                session = folder.name
            except AdoptionError as exc:
                self._set(
                    row.id,
                    status=FAILED,
                    error=f"session not registered: {exc}",
                    exit_code=rc,
                    finished_at=now,
                )
                return
        kept = f"; the frames recorded so far are session {session}" if session else ""
        state = read_record_progress(Path(row.job_dir) / PROGRESS_FILE)
        if cancelled:
            self._set(
                row.id,
                status=CANCELLED,
                error=f"cancelled by the operator{kept}",
                exit_code=rc,
                finished_at=now,
            )
        elif rc == 0 and session is not None:
            if not self._succeed(row, rc, now, lambda: record_result(Path(row.job_dir) / STDOUT_FILE)):
                return
        else:
            error = _failure(Path(row.job_dir), rc, state.error, closing=closing)
            self._set(row.id, status=FAILED, error=f"{error}{kept}", exit_code=rc, finished_at=now)
        log.info("job %s (record) finished with exit code %d", row.id, rc)

    def _succeed(self, row: JobRow, rc: int, now: float, read: Callable[[], BaseModel]) -> bool:
        """SUCCEEDED with read()'s result as its metrics; False (and FAILED, saying why) without one."""
        try:
            result = read()
        except ValueError as exc:
            self._set(row.id, status=FAILED, error=str(exc), exit_code=rc, finished_at=now)
            return False
        self._set(row.id, status=SUCCEEDED, metrics=result.model_dump_json(), exit_code=rc, finished_at=now)
        return True

    def _replay_job_outcome(self, row: JobRow, rc: int, *, cancelled: bool, closing: bool) -> None:
        """A replay job's end: its result (each model's MAE) and .rrd when it succeeded, else why not."""
        now, job_dir = time.time(), Path(row.job_dir)
        if cancelled:
            self._set(
                row.id, status=CANCELLED, error="cancelled by the operator", exit_code=rc, finished_at=now
            )
        elif rc == 0:
            stdout, rrd, url = job_dir / STDOUT_FILE, Path(row.run_dir), f"/api/replays/{row.id}/rrd"
            if not self._succeed(row, rc, now, lambda: replay_result(stdout, rrd, url)):
                return
        else:
            state = read_replay_progress(job_dir / PROGRESS_FILE)
            error = _failure(job_dir, rc, state.error, closing=closing)
            self._set(row.id, status=FAILED, error=error, exit_code=rc, finished_at=now)
        log.info("job %s (replay) finished with exit code %d", row.id, rc)

    def _run_job_outcome(self, row: JobRow, rc: int, *, cancelled: bool, closing: bool) -> None:
        """A run or search job's end: sessions registered, the runs-table row final (server/run_job.py), then
        the job's own status, the same."""
        job_dir = Path(row.job_dir)
        error: str | None = None
        if rc != 0 and not cancelled:
            state = read_events(job_dir / PROGRESS_FILE)
            said = next((str(e.get("message")) for e in reversed(state) if e.get("event") == "error"), None)
            error = _failure(job_dir, rc, said, closing=closing)
        outcome = finish_run_job(
            self.db, row, rc=rc, cancelled=cancelled, error=error, sessions_dir=self.data_dir / "sessions",
            stdout=job_dir / STDOUT_FILE, progress=job_dir / PROGRESS_FILE,
        )  # fmt: skip
        self._set(row.id, status=outcome.status, error=outcome.error, exit_code=rc, finished_at=time.time())
        log.info("job %s (%s) finished with exit code %d: %s", row.id, row.kind, rc, outcome.status)


def _job_id() -> str:
    return f"job-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"


def _failure(job_dir: Path, rc: int, said: str | None, *, closing: bool) -> str:
    """Why a job's process failed: the server stopping, else what the job said (its progress file's error),
    else the last error line of its stderr, else its exit code or the signal that killed it."""
    stderr, _ = tail_text(job_dir / STDERR_FILE, 16 * 1024)
    error = STOPPED if closing else said or last_error_line(stderr)
    if error is None:
        error = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
    return error


def _json_safe(value: Any) -> Any:
    """value with NaN/infinite floats as None and non-JSON leaves as strings (JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int, bool)):
        return value
    return str(value)


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    """Signal the job's process group, if it is still there."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)


def _terminate(proc: subprocess.Popen[bytes], kind: str) -> None:
    """Ask a job's process to stop: SIGTERM to its process group; a study's to its own process only, which
    stops its workers itself (on a signal of their own they would die mid-step, reported as failed steps)."""
    if kind != STUDY:
        _signal_group(proc, signal.SIGTERM)
    elif proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)


def _kill_stale(row: JobRow) -> None:
    """Kill the process group a crashed server left running, only if its command line is this job's."""
    if row.pid is None:
        return
    try:
        cmdline = Path(f"/proc/{row.pid}/cmdline").read_bytes()
    except OSError:
        return  # gone (or no /proc): nothing to stop
    if str(Path(row.job_dir) / PROGRESS_FILE).encode() in cmdline:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(row.pid, signal.SIGKILL)
