"""REST bodies of the paper's studies as server jobs (`POST /api/studies`, server/api/routes/studies.py): the
request, the study's progress and result as `GET /api/studies/{id}` and `GET /api/jobs/{id}` show them (job
kind `study`), and its report (`GET /api/studies/{id}/report`, the report folder's report.json)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, model_validator

StudyKind = Literal["speed", "delay"]
# the study's own state: `stopping` once cancelled while its running steps end; `stopped` when cancelled
# (what finished is cached: starting the same study again resumes it)
StudyState = Literal["queued", "running", "stopping", "succeeded", "stopped", "failed"]


class StudyCreate(BaseModel):
    """Run one of the paper's studies (`drivelab study KIND`) as a job: the paper's config, `quick`, or a full
    config of your own (`drivelab study config KIND` prints one to start from), optionally scaled."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "5" or true are not numbers

    kind: StudyKind
    quick: bool = False  # the small config of `--quick`: every table of the study, on tiny data
    # a whole study config (study/config.py; validated here, 422 naming the field); its `kind`, when given,
    # must be this one
    config: dict[str, Any] | None = None
    # multiplies every dataset size and lap count (the config's `scale`, overridden)
    scale: Annotated[StrictFloat | StrictInt, Field(gt=0.0, le=10.0)] | None = None
    # local worker processes (the command's --workers); default: all cores
    workers: Annotated[StrictInt, Field(ge=1, le=256)] | None = None

    @model_validator(mode="after")
    def _one_config(self) -> StudyCreate:
        if self.quick and self.config is not None:
            raise ValueError("give config or quick, not both")
        return self


class StudyStage(BaseModel):
    """One stage of a study (collect, train, drive, ...): its steps, done (cached or computed) of total."""

    name: str
    total: int
    done: int  # cached + computed
    cached: int  # found done in the study folder's cache when this run started
    computed: int
    failed: int
    skipped: int  # below a failed step: not run
    mean_step_s: float | None  # compute seconds per computed step of this stage
    eta_s: float | None  # its remaining steps at that rate, over the run's measured parallelism


class StudyProgress(BaseModel):
    """Where a study is, from its progress JSONL (study/runner.py's lines); figures null until it started."""

    phase: Literal["queued", "starting", "running", "stopping", "finished"]
    executor: str | None = None
    stages: list[StudyStage] = []
    steps_total: int | None = None
    steps_done: int | None = None
    steps_cached: int | None = None
    steps_computed: int | None = None
    steps_failed: int | None = None
    last_step: str | None = None  # the key of the step that finished last
    elapsed_s: float | None = None
    # the remaining steps at each stage's rate over the measured parallelism: null until every stage with
    # steps left has finished one
    eta_s: float | None = None


class StudyFinding(BaseModel):
    """One finding of the paper, checked: `holds` null when the data cannot say."""

    claim: str
    holds: bool | None
    verdict: Literal["holds", "does not hold", "undecided"]
    detail: str


class StudyResult(BaseModel):
    """A finished study: its report (GET /api/studies/{id}/report, README.md in `report_dir`), the findings
    and what this run computed."""

    folder: str  # the study folder: cache/ and report/
    report_dir: str
    report_url: str
    findings: list[StudyFinding]
    steps_cached: int
    steps_computed: int
    wall_s: float


class StudyPublic(BaseModel):
    """A study job as the REST API and the dashboard see it."""

    job_id: str
    kind: StudyKind
    # the job's (GET /api/jobs/{id}); server.models.JobStatus, which imports this module
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    state: StudyState
    name: str  # the study folder's name under <data dir>/studies/: the same study resumes there
    params: StudyCreate
    config: dict[str, Any]  # the config it runs (what --config gets), `quick` and `scale` applied
    created_at: float
    started_at: float | None
    finished_at: float | None
    queue_position: int | None
    progress: StudyProgress
    result: StudyResult | None
    error: str | None
    exit_code: int | None


class StudyTable(BaseModel):
    """A table of a report: its columns and rows (cells are numbers, text, lists or null)."""

    title: str
    columns: list[str]
    rows: list[dict[str, Any]]


class StudyDetailTable(StudyTable):
    """A detail table of a section (per cell, per fold, ...), by its file stem under tables/."""

    name: str


class StudySection(BaseModel):
    """One of the paper's tables or figures reproduced: ours beside the paper's, its plots, how it was
    measured (Markdown) and its detail tables (reports written before these two fields have neither)."""

    name: str
    title: str
    ours: StudyTable | None
    paper: StudyTable | None
    plots: list[str]  # GET /api/studies/{id}/plots/{name}
    text: str = ""
    extra: list[StudyDetailTable] = []


class StudyReport(BaseModel):
    """A finished study's report.json (study/report.py)."""

    kind: str
    title: str
    summary: str
    findings: list[StudyFinding]
    sections: list[StudySection]
    data: dict[str, Any]
