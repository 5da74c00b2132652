"""Training jobs: start `drivelab train` on recorded sessions in the background, watch it, cancel it."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Query, status

from server.db import DELETED, RECORDING
from server.deps import DbDep, JobsDep, Operator
from server.jobs import JobNotActive, JobNotFound
from server.models import ERROR_RESPONSES, JobLog, JobPublic, TrainJobCreate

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
    body: Annotated[TrainJobCreate, Body(openapi_examples=_EXAMPLES)],
) -> JobPublic:
    """Queue a training run on stopped recording sessions of this server; returns the queued job.

    Jobs run one at a time by default (DRIVELAB_JOB_CONCURRENCY), first in first out; each run writes a
    model artifact (model.onnx + card.json) into <data dir>/runs/<job id>/.
    """
    paths = []
    for sid in body.session_ids:
        row = db.get_session(sid)
        if row is None or row.status == DELETED:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"no session {sid}")
        if row.status == RECORDING:
            raise HTTPException(status.HTTP_409_CONFLICT, f"session {sid} is still recording: stop it first")
        if row.frame_count == 0:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"session {sid} has no frames")
        paths.append(row.path)
    return jobs.public(jobs.submit(body, paths))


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
