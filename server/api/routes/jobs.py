"""Training jobs: start `drivelab train` on recorded sessions in the background, watch it, cancel it."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Query, status

from drivelab.core.artifact import ArtifactError, read_artifact
from server.db import DELETED, INTERRUPTED, RECORDING, STOPPED, SessionRow
from server.deps import DbDep, JobsDep, Operator
from server.jobs import JobNotActive, JobNotFound
from server.models import (
    ERROR_RESPONSES,
    MAX_JOB_SESSIONS,
    JobCreate,
    JobLog,
    JobPublic,
    RecordJobCreate,
    TrainJobCreate,
)

router = APIRouter(prefix="/api/jobs", tags=["jobs"], dependencies=Operator, responses=ERROR_RESPONSES)

_EXAMPLES: dict[str, Any] = {
    "linear": {
        "summary": "single-frame Donkey CNN, 50 ms label shift",
        "value": {
            "kind": "train",
            "session_ids": ["SESSION_ID"],
            "architecture": "linear",
            "label_shift_ms": 50,
        },
    },
    "tagged": {
        "summary": "every stopped session tagged slow (the run's card gets their speed label)",
        "value": {"kind": "train", "tags": ["slow"], "architecture": "linear", "label_shift_ms": 0},
    },
    "record": {
        "summary": "record 10 laps of the teacher at the fast regime (virtual time)",
        "value": {"kind": "record", "laps": 10, "speed": "fast", "tags": ["fast"], "speed_label": "fast"},
    },
    "conv3d": {
        "summary": "3-frame 3D CNN, top 60 rows cropped, 20 epochs at most",
        "value": {
            "kind": "train",
            "session_ids": ["SESSION_ID"],
            "architecture": "conv3d",
            "crop_top": 60,
            "epochs": 20,
        },
    },
}


def _not_found(exc: JobNotFound) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, str(exc))


@router.post("", response_model=JobPublic, status_code=status.HTTP_201_CREATED)
def create_job(
    jobs: JobsDep,
    db: DbDep,
    body: Annotated[JobCreate, Body(openapi_examples=_EXAMPLES)],
) -> JobPublic:
    """Queue a job; returns it queued. `train` (the default kind): a training run on stopped recording
    sessions of this server, writing a model artifact (model.onnx + card.json) into <data dir>/runs/<job
    id>/. `record`: a headless recording of the simulated car in virtual time into a new session, registered
    when the job ends (docs/recording.md).

    Jobs run one at a time by default (DRIVELAB_JOB_CONCURRENCY), first in first out.
    """
    if isinstance(body, RecordJobCreate):
        return jobs.public(jobs.submit_record(body, _record_model(db, body)))
    rows = _train_sessions(db, body)
    speed = _run_speed(rows, body.speed)
    body = body.model_copy(update={"session_ids": [r.id for r in rows], "speed": speed})
    return jobs.public(jobs.submit(body, [r.path for r in rows]))


def _record_model(db: DbDep, body: RecordJobCreate) -> str | None:
    """The model artifact folder a record job drives with: that of a succeeded training job (else 422)."""
    if body.model_job_id is None:
        return None
    job = db.get_job(body.model_job_id)
    if job is None or job.kind != "train":
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"model_job_id: no training job {body.model_job_id}"
        )
    if job.status != "succeeded":
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"model_job_id: job {body.model_job_id} is {job.status}, it has no model",
        )
    try:
        read_artifact(job.run_dir)
    except ArtifactError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"model_job_id: job {body.model_job_id}: {exc}"
        ) from exc
    return job.run_dir


def _train_sessions(db: DbDep, body: TrainJobCreate) -> list[SessionRow]:
    """The sessions a training job names: its ids in the order given, then those its tags and speed label
    select (stopped or interrupted, with frames), oldest first."""
    rows = []
    for sid in body.session_ids:
        row = db.get_session(sid)
        if row is None or row.status == DELETED:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"no session {sid}")
        if row.status == RECORDING:
            raise HTTPException(status.HTTP_409_CONFLICT, f"session {sid} is still recording: stop it first")
        if row.frame_count == 0:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"session {sid} has no frames")
        rows.append(row)
    if body.tags or body.speed_label is not None:
        found = db.list_sessions(
            tags=body.tags, speed_label=body.speed_label, statuses=(STOPPED, INTERRUPTED)
        )
        chosen = sorted((r for r in found if r.frame_count > 0), key=lambda r: r.started_at)
        if not chosen:
            wanted = [f"tag {t!r}" for t in body.tags] + (
                [f"speed label {body.speed_label!r}"] if body.speed_label else []
            )
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"no stopped session with frames carries {' and '.join(wanted)}",
            )
        named = {r.id for r in rows}
        rows += [r for r in chosen if r.id not in named]
    if len(rows) > MAX_JOB_SESSIONS:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"{len(rows)} sessions selected; a job trains on at most {MAX_JOB_SESSIONS}",
        )
    return rows


def _run_speed(rows: list[SessionRow], given: str | None) -> str | None:
    """The run's speed label from its sessions' (the trainer checks the same in session.json): the one
    they agree on, or `given` when none contradicts it; 422 rather than a guess."""
    labels = {r.id: r.speed_label for r in rows}
    if given is not None:
        other = {sid: lab for sid, lab in labels.items() if lab is not None and lab != given}
        if other:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"speed {given!r}, but sessions say otherwise: {other}; fix their speed_label or train "
                "them apart",
            )
        return given
    distinct = set(labels.values())
    if len(distinct) > 1:
        listed = ", ".join(f"{sid}: {'none' if lab is None else repr(lab)}" for sid, lab in labels.items())
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"the sessions disagree on their speed label ({listed}); the run's card needs one: select "
            "sessions of one speed (speed_label), label them (PATCH /api/sessions/{id}), or give speed",
        )
    return distinct.pop() if distinct else None


@router.get("", response_model=list[JobPublic])
def list_jobs(jobs: JobsDep, db: DbDep) -> list[JobPublic]:
    """Every job, newest first."""
    return [jobs.public(row) for row in db.list_jobs()]


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job_id: str, jobs: JobsDep) -> JobPublic:
    """One job: status, progress (epoch, losses, samples/s, eta), result or error."""
    try:
        return jobs.public(jobs.get(job_id))
    except JobNotFound as exc:
        raise _not_found(exc) from exc


@router.get("/{job_id}/log", response_model=JobLog)
def job_log(
    job_id: str,
    jobs: JobsDep,
    max_bytes: Annotated[int, Query(ge=1, le=1_048_576, description="tail size")] = 65_536,
) -> JobLog:
    """The tail of the trainer's stderr (errors, warnings)."""
    try:
        return jobs.log_tail(job_id, max_bytes)
    except JobNotFound as exc:
        raise _not_found(exc) from exc


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job_id: str, jobs: JobsDep) -> JobPublic:
    """Cancel a queued job, or terminate a running one (its whole process group); 409 once finished."""
    try:
        return jobs.public(jobs.cancel(job_id))
    except JobNotFound as exc:
        raise _not_found(exc) from exc
    except JobNotActive as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
