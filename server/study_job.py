"""A study job's process contract: the `drivelab study` command line, its progress JSONL, outcome and report.

Pure functions but `start_study` (which queues the job), like server/run_job.py for run jobs. The command's
flags and progress lines are study/cli.py's and study/runner.py's; this module is the server's only reader of
them. The server never imports the trainer or the simulator: the study runs as its own process (and its
steps in that process's workers). Of the study package it imports `study.config` alone (pydantic and
drivelab.core), to validate a config before a job is queued and to name the study folder.

A job of kind `study` stores {"request": StudyCreate, "config": the config it runs, "name": its folder's
name}; its run_dir is the study folder, <data dir>/studies/<name>. The name is the kind for the paper's
config, `<kind>-quick` for the quick one, else `<kind>-<12 hex digits of the config's hash>`, so starting
the same study again resumes from what the folder's cache holds.

Exceptions (DrivelabErrors: the app answers their http_status):
    StudyJobError
    ├── StudyBusy              409  a study job is queued or running already (a study uses every core)
    ├── StudyRequestInvalid    422  the config does not validate (the message names the field)
    └── StudyNotReady          409  no report (the study has not succeeded) or no such plot (404)
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from drivelab.core.errors import ConflictError, DrivelabError, NotFoundError
from server.db import JobRow
from server.models import ACTIVE_JOB_STATUSES
from server.study_models import (
    StudyCreate,
    StudyFinding,
    StudyProgress,
    StudyPublic,
    StudyResult,
    StudyStage,
    StudyState,
)
from server.training_job import (
    PROGRESS_FILE,
    STDERR_FILE,
    STDOUT_FILE,
    last_error_line,
    read_events,
    tail_text,
)
from study.config import default_config, parse_config, quick_config

if TYPE_CHECKING:
    from server.jobs import JobManager

STUDY = "study"  # the job kind
STUDIES_DIR = "studies"  # under the data dir: one folder per study (cache/ and report/)
CONFIG_FILE = "config.json"  # in the job's folder: what --config reads
REPORT_DIR, REPORT_JSON, REPORT_MD, PLOTS_DIR = "report", "report.json", "README.md", "plots"
PLOT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,120}\.png$")
SERVER_STOPPED = "server stopped while the job was running"  # server.jobs.STOPPED, which imports this module
RESUME = "what finished is cached: start the same study again to resume"

_submit_lock = threading.Lock()  # the one-study check and the queueing, as one step


class StudyJobError(DrivelabError):
    """A study request that cannot be served."""


class StudyBusy(StudyJobError, ConflictError):
    """A study job is queued or running already."""


class StudyRequestInvalid(StudyJobError):
    """The study's config does not validate."""

    http_status = 422


class StudyNotReady(StudyJobError, ConflictError):
    """The study has no report (yet): it has not succeeded."""


class StudyFileNotFound(StudyJobError, NotFoundError):
    """No such plot in the study's report."""


# --- the config and the folder ------------------------------------------------------------------------


def resolve_config(body: StudyCreate) -> dict[str, Any]:
    """The config the study runs, as JSON: `config` (its kind defaulting to the body's), else the quick or
    the paper's config of the kind, with `scale` applied; StudyRequestInvalid naming the field."""
    try:
        if body.config is not None:
            data = {"kind": body.kind, **body.config}
            if data["kind"] != body.kind:
                raise StudyRequestInvalid(
                    f"config.kind: {data['kind']!r} is not this study's kind {body.kind!r}"
                )
            cfg = parse_config(data)
        else:
            cfg = quick_config(body.kind) if body.quick else default_config(body.kind)
        if body.scale is not None:
            cfg = parse_config({**cfg.model_dump(mode="json"), "scale": float(body.scale)})
    except ValueError as exc:  # study.errors.StudyConfigError (a ValueError), naming each field
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        if len(lines) > 1 and lines[0].endswith(":"):  # "invalid study config:" then one line per field
            raise StudyRequestInvalid(
                f"{lines[0]} " + "; ".join(f"config.{ln}" for ln in lines[1:])
            ) from None
        raise StudyRequestInvalid(f"config: {' '.join(lines)}") from None
    return cfg.model_dump(mode="json")


def _canonical(config: dict[str, Any]) -> str:
    return json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)


def study_name(kind: str, config: dict[str, Any]) -> str:
    """The study folder's name (module docstring)."""
    text = _canonical(config)
    if text == _canonical(default_config(kind).model_dump(mode="json")):
        return kind
    if text == _canonical(quick_config(kind).model_dump(mode="json")):
        return f"{kind}-quick"
    return f"{kind}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def start_study(jobs: JobManager, body: StudyCreate) -> JobRow:
    """Validate the study's config and queue its job; StudyBusy while another study job is queued or running,
    StudyRequestInvalid for a config that does not validate."""
    config = resolve_config(body)
    name = study_name(body.kind, config)
    stored = {"request": body.model_dump(mode="json"), "config": config, "name": name}
    with _submit_lock:
        busy = [r for r in jobs.db.list_jobs(statuses=ACTIVE_JOB_STATUSES) if r.kind == STUDY]
        if busy:
            raise StudyBusy(
                f"study job {busy[0].id} is {busy[0].status}: one study at a time (a study uses every core); "
                "cancel it or wait for it"
            )
        return jobs.submit_study(stored, jobs.data_dir / STUDIES_DIR / name)


def study_argv(job_dir: Path, stored: dict[str, Any], folder: Path, progress_path: Path) -> list[str]:
    """argv of `python -m drivelab study KIND --config <job dir>/config.json --out <study folder>` (writes
    the config file the command reads)."""
    config_path = job_dir / CONFIG_FILE
    config_path.write_text(json.dumps(stored["config"], indent=1, allow_nan=False) + "\n", encoding="utf-8")
    folder.mkdir(parents=True, exist_ok=True)
    request = StudyCreate.model_validate(stored["request"])
    argv = [sys.executable, "-m", "drivelab", "study", request.kind, "--config", str(config_path)]
    argv += ["--out", str(folder)]
    if request.workers is not None:
        argv += ["--workers", str(request.workers)]
    return [*argv, "--progress", str(progress_path), "--no-bars", "--json"]


# --- progress ------------------------------------------------------------------------------------------


@dataclass
class _Stage:
    total: int
    cached: int
    computed: int = 0
    failed: int = 0
    skipped: int = 0
    compute_s: float = 0.0


@dataclass(frozen=True)
class StudyRunState:
    """What the progress file says so far: progress, and the `done`, `stopped` and `error` events."""

    progress: StudyProgress
    done: dict[str, Any] | None
    stopped: dict[str, Any] | None
    error: str | None


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and v == v and v >= 0 else None


def read_study_progress(path: Path, *, queued: bool = False, now: float | None = None) -> StudyRunState:
    """A study's progress from its JSONL file (absent or empty: starting, or queued). `now` is the time while
    its process runs (elapsed and ETA up to now); None once it ended (up to its last line)."""
    if queued:
        return StudyRunState(StudyProgress(phase="queued"), None, None, None)
    stages: dict[str, _Stage] = {}
    phase = "starting"
    executor: str | None = None
    started: float | None = None
    last_time: float | None = None
    last_step: str | None = None
    done: dict[str, Any] | None = None
    stopped: dict[str, Any] | None = None
    error: str | None = None
    for ev in read_events(path):
        kind = ev["event"]
        t = _number(ev.get("time"))
        last_time = t if t is not None else last_time
        if kind == "start" and isinstance(ev.get("stages"), dict):
            phase, started = "running", t
            executor = str(ev["executor"]) if isinstance(ev.get("executor"), str) else None
            stages = {}
            for name, st in ev["stages"].items():
                if isinstance(st, dict):
                    stages[str(name)] = _Stage(
                        int(_number(st.get("total")) or 0), int(_number(st.get("cached")) or 0)
                    )
        elif kind == "step":
            st = stages.get(str(ev.get("stage")))
            status = ev.get("status")
            if st is None or status == "cached":  # cached steps are counted by `start`
                continue
            if status == "done":
                st.computed += 1
                st.compute_s += _number(ev.get("wall_s")) or 0.0
                last_step = str(ev.get("key"))
            elif status == "failed":
                st.failed += 1
            elif status == "skipped":
                st.skipped += 1
        elif kind == "done":
            phase, done = "finished", ev
        elif kind == "stopped":
            phase, stopped = "finished", ev
        elif kind == "error":
            phase, error = "finished", str(ev.get("error", "the study failed"))
    if not stages:
        return StudyRunState(StudyProgress(phase=phase, executor=executor), done, stopped, error)  # type: ignore[arg-type]
    until = now if now is not None else last_time
    elapsed = max(0.0, until - started) if until is not None and started is not None else None
    compute = sum(st.compute_s for st in stages.values())
    # Steps run side by side: the compute seconds done per second of the run is its parallelism so far.
    parallel = compute / elapsed if elapsed and compute > 0 else None
    out: list[StudyStage] = []
    eta: float | None = 0.0
    for name, st in stages.items():
        left = max(0, st.total - st.cached - st.computed - st.failed - st.skipped)
        mean = st.compute_s / st.computed if st.computed else None
        stage_eta = left * mean / parallel if mean is not None and parallel else (0.0 if left == 0 else None)
        if left and stage_eta is None:
            eta = None
        elif eta is not None and stage_eta is not None:
            eta += stage_eta
        out.append(
            StudyStage(
                name=name,
                total=st.total,
                done=st.cached + st.computed,
                cached=st.cached,
                computed=st.computed,
                failed=st.failed,
                skipped=st.skipped,
                mean_step_s=round(mean, 3) if mean is not None else None,
                eta_s=round(stage_eta, 1) if stage_eta is not None else None,
            )
        )
    progress = StudyProgress(
        phase=phase,  # type: ignore[arg-type]
        executor=executor,
        stages=out,
        steps_total=sum(s.total for s in out),
        steps_done=sum(s.done for s in out),
        steps_cached=sum(s.cached for s in out),
        steps_computed=sum(s.computed for s in out),
        steps_failed=sum(s.failed for s in out),
        last_step=last_step,
        elapsed_s=round(elapsed, 1) if elapsed is not None else None,
        eta_s=round(eta, 1) if eta is not None and phase == "running" else None,
    )
    return StudyRunState(progress, done, stopped, error)


# --- the job's end -------------------------------------------------------------------------------------


def _summary(job_dir: Path, state: StudyRunState) -> dict[str, Any]:
    """The run's summary: the progress file's `done` line, else the command's last stdout line (--json)."""
    if state.done is not None:
        return state.done
    try:
        lines = [ln for ln in (job_dir / STDOUT_FILE).read_text(encoding="utf-8").splitlines() if ln.strip()]
        data = json.loads(lines[-1]) if lines else None
    except (OSError, ValueError):
        data = None
    if not isinstance(data, dict):
        raise ValueError("the study wrote no summary (no `done` progress line, no JSON last stdout line)")
    return data


def study_result(row: JobRow, state: StudyRunState) -> StudyResult:
    """A succeeded study's result; ValueError when its summary or its report.json is missing."""
    summary = _summary(Path(row.job_dir), state)
    report_dir = Path(row.run_dir) / REPORT_DIR
    if not (report_dir / REPORT_JSON).is_file():
        raise ValueError(f"the study ended without a report: no {report_dir / REPORT_JSON}")
    raw_steps = summary.get("steps")
    steps: dict[str, Any] = raw_steps if isinstance(raw_steps, dict) else {}
    try:
        return StudyResult(
            folder=row.run_dir,
            report_dir=str(report_dir),
            report_url=f"/api/studies/{row.id}/report",
            findings=[StudyFinding.model_validate(f) for f in summary.get("findings") or []],
            steps_cached=int(steps.get("cached", 0)),
            steps_computed=int(steps.get("computed", 0)),
            wall_s=float(summary.get("wall_s", 0.0)),
        )
    except (ValidationError, TypeError) as exc:
        raise ValueError(f"the study's summary is not one: {exc}") from None


def study_outcome(row: JobRow, rc: int, *, cancelled: bool, closing: bool) -> dict[str, Any]:
    """The job row's fields once the study's process ended with `rc` (0 done, 1 failed or stopped, 2 a bad
    config): status, error, metrics (the StudyResult), exit code, finish time."""
    now, job_dir = time.time(), Path(row.job_dir)
    state = read_study_progress(job_dir / PROGRESS_FILE)
    fields: dict[str, Any] = {"exit_code": rc, "finished_at": now}
    if rc == 0:  # finished, even when a cancel came too late to stop it
        try:
            result = study_result(row, state)
        except ValueError as exc:
            return {**fields, "status": "failed", "error": str(exc)}
        return {**fields, "status": "succeeded", "metrics": result.model_dump_json()}
    stopped = state.stopped
    steps = (
        f"{stopped.get('done')} of {stopped.get('total')} steps are done and cached"
        if stopped is not None
        else None
    )
    if cancelled:
        if steps:
            why = f"{steps}; start the same study again to resume"
        elif rc < 0:
            why = f"killed by signal {-rc}, as it did not stop within the grace time; {RESUME}"
        else:
            why = f"it ended with exit code {rc} before it had started its steps"
        return {**fields, "status": "cancelled", "error": f"cancelled by the operator: {why}"}
    if closing:
        return {**fields, "status": "failed", "error": f"{SERVER_STOPPED}: {steps or 'stopped'}; {RESUME}"}
    said = state.error
    if said is None:
        stderr, _ = tail_text(job_dir / STDERR_FILE, 16 * 1024)
        said = last_error_line(stderr.replace("drivelab study: ", "error: "))
    if said is None:
        said = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
    if rc == 1 and "step(s) failed" in said:
        said = f"{said}\n{RESUME} (a failed step runs again)"
    return {**fields, "status": "failed", "error": said}


# --- views ---------------------------------------------------------------------------------------------


def study_parts(
    row: JobRow, *, queued: bool, cancelling: bool
) -> tuple[StudyCreate, StudyProgress, StudyResult | None]:
    """The request, progress and result of a study job (its JobPublic's params, progress and result)."""
    stored = json.loads(row.params)
    request = StudyCreate.model_validate(stored["request"])
    running = row.status == "running"
    state = read_study_progress(
        Path(row.job_dir) / PROGRESS_FILE, queued=queued, now=time.time() if running else None
    )
    progress = state.progress
    if running and cancelling:
        progress = progress.model_copy(update={"phase": "stopping", "eta_s": None})
    elif row.status not in ("queued", "running") and progress.phase != "finished":
        # ended without its last line (killed, a server restart) or before its first
        progress = progress.model_copy(update={"phase": "finished", "eta_s": None})
    result = None
    if row.status == "succeeded" and row.metrics is not None:
        result = StudyResult.model_validate_json(row.metrics)
    return request, progress, result


_STATES: dict[str, StudyState] = {
    "queued": "queued",
    "running": "running",
    "succeeded": "succeeded",
    "cancelled": "stopped",
    "failed": "failed",
}


def study_public(row: JobRow, jobs: JobManager) -> StudyPublic:
    """The REST view of a study job (its JobPublic's params, progress and result, and the study's state)."""
    job = jobs.public(row)
    if not isinstance(job.params, StudyCreate) or not isinstance(job.progress, StudyProgress):
        raise StudyJobError(f"job {row.id} is a {row.kind} job, not a study")
    result = job.result if isinstance(job.result, StudyResult) else None
    stored = json.loads(row.params)
    state = _STATES[row.status]
    if state == "running" and job.progress.phase == "stopping":
        state = "stopping"
    return StudyPublic(
        job_id=row.id,
        kind=job.params.kind,
        status=job.status,
        state=state,
        name=str(stored["name"]),
        params=job.params,
        config=stored["config"],
        created_at=row.created_at,
        started_at=row.started_at,
        finished_at=row.finished_at,
        queue_position=job.queue_position,
        progress=job.progress,
        result=result,
        error=row.error,
        exit_code=row.exit_code,
    )


def report_dir(row: JobRow) -> Path:
    """The report folder of a succeeded study job; StudyNotReady otherwise."""
    if row.status != "succeeded":
        state = _STATES.get(row.status, row.status)
        raise StudyNotReady(f"study {row.id} is {state}: it has no report")
    return Path(row.run_dir) / REPORT_DIR


def plot_path(row: JobRow, name: str) -> Path:
    """One plot of a succeeded study's report, by file name (no folders: `name` is checked, not joined
    blindly); StudyFileNotFound when there is no such plot."""
    folder = report_dir(row) / PLOTS_DIR
    if not PLOT_NAME.match(name):
        raise StudyFileNotFound(f"{name!r} is not a plot name (NAME.png)")
    path = folder / name
    if path.resolve().parent != folder.resolve() or not path.is_file():
        raise StudyFileNotFound(f"study {row.id} has no plot {name}")
    return path
