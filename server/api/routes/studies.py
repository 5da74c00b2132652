"""The paper's studies as server jobs: start `drivelab study speed|delay` in the background, watch it stage by
stage, cancel it (what finished stays cached: starting the same study again resumes), and read its report and
plots (docs/studies.md). The job itself is also listed, logged and cancelled through /api/jobs (kind
`study`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, status
from fastapi.responses import FileResponse, PlainTextResponse

from server.db import JobRow
from server.deps import DbDep, JobsDep, Operator
from server.jobs import JobManager, JobNotActive, JobNotFound
from server.models import ERROR_RESPONSES
from server.study_job import (
    REPORT_JSON,
    REPORT_MD,
    STUDY,
    plot_path,
    report_dir,
    start_study,
    study_public,
)
from server.study_models import StudyCreate, StudyPublic, StudyReport

router = APIRouter(prefix="/api/studies", tags=["studies"], dependencies=Operator, responses=ERROR_RESPONSES)

_EXAMPLES: dict[str, Any] = {
    "quick": {
        "summary": "the delay study's quick config: every table, on tiny data (minutes)",
        "value": {"kind": "delay", "quick": True},
    },
    "scaled": {
        "summary": "the speed study at a tenth of the paper's data, on 8 worker processes",
        "value": {"kind": "speed", "scale": 0.1, "workers": 8},
    },
    "config": {
        "summary": "a delay study of your own (unnamed fields keep the paper's values)",
        "value": {
            "kind": "delay",
            "config": {
                "train_frames": 2000,
                "test_frames": 500,
                "shifts_ms": [0, 50, 100],
                "compute_ms_list": [24, 74],
                "train": {"max_epochs": 5},
            },
        },
    },
}


def _study_row(jobs: JobManager, job_id: str) -> JobRow:
    try:
        row = jobs.get(job_id)
    except JobNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no study {job_id}") from exc
    if row.kind != STUDY:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id} is a {row.kind} job, not a study")
    return row


@router.post("", response_model=StudyPublic, status_code=status.HTTP_201_CREATED)
def create_study(
    jobs: JobsDep, body: Annotated[StudyCreate, Body(openapi_examples=_EXAMPLES)]
) -> StudyPublic:
    """Queue a study (job kind `study`): `python -m drivelab study KIND --config <its config> --out <data
    dir>/studies/<name>`. The config is the paper's, `quick`'s, or `config` (a whole study config, as
    `drivelab study config KIND` prints; validated now), with `scale` applied. The study folder is named by
    that config, so the same study started again resumes from the steps its cache holds.

    422: a config that does not validate (the field named); 409: a study job is queued or running already
    (a study uses every core: one at a time). Follow it at GET /api/studies/{job_id}."""
    return study_public(start_study(jobs, body), jobs)


@router.get("", response_model=list[StudyPublic])
def list_studies(jobs: JobsDep, db: DbDep) -> list[StudyPublic]:
    """Every study job, newest first."""
    return [study_public(row, jobs) for row in db.list_jobs() if row.kind == STUDY]


@router.get("/{job_id}", response_model=StudyPublic)
def get_study(job_id: str, jobs: JobsDep) -> StudyPublic:
    """One study: its state, per-stage progress (steps done of total, cached ones counted; an ETA once each
    stage with steps left has finished one), the error, and its result (the findings) once it succeeded."""
    return study_public(_study_row(jobs, job_id), jobs)


@router.post("/{job_id}/cancel", response_model=StudyPublic)
def cancel_study(job_id: str, jobs: JobsDep) -> StudyPublic:
    """Drop a queued study, or stop a running one: SIGTERM to the study, which stops its workers (state
    `stopping`, then `stopped`; the steps that finished stay cached). 409 once it has ended."""
    _study_row(jobs, job_id)
    try:
        return study_public(jobs.cancel(job_id), jobs)
    except JobNotActive as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.get("/{job_id}/report", response_model=StudyReport)
def study_report(job_id: str, jobs: JobsDep) -> Any:
    """The report of a succeeded study (its report.json): summary, findings (holds / does not hold /
    undecided), and each section's table beside the paper's with its plots. 409: it has not succeeded."""
    path = report_dir(_study_row(jobs, job_id)) / REPORT_JSON
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"study {job_id}: no readable report: {exc}") from exc


@router.get(
    "/{job_id}/report.md",
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/markdown": {}}, "description": "the report's README.md"}},
)
def study_report_markdown(job_id: str, jobs: JobsDep) -> PlainTextResponse:
    """The report as Markdown (README.md of the report folder; its plots are at plots/NAME)."""
    path: Path = report_dir(_study_row(jobs, job_id)) / REPORT_MD
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, f"study {job_id}: no readable report: {exc}") from exc
    return PlainTextResponse(text, media_type="text/markdown; charset=utf-8")


@router.get(
    "/{job_id}/plots/{name}",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}}, "description": "a plot of the report"}},
)
def study_plot(job_id: str, name: str, jobs: JobsDep) -> FileResponse:
    """One plot of a succeeded study's report, by the name its section lists (NAME.png); 404: no such plot."""
    return FileResponse(plot_path(_study_row(jobs, job_id), name), media_type="image/png")
