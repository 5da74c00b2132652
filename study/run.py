"""One study end to end: config -> steps -> cached outputs -> report folder.

`run_study(config, out_dir, executor)` is `drivelab study` (and the server's study job, which runs that
command). The study folder holds::

    cache/    every finished step (study.graph: resumable, shared by every config run in this folder)
    report/   the report of the last finished run (study.report)
    study.lock   held while a run is going on, so two runs never write one folder

Each kind is a module with ``build_steps(config) -> list[Step]`` and
``build_report(config, outputs, plots_dir) -> Report``: `study.speed` and `study.delay`.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import os
import shutil
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from study.config import StudyConfig
from study.errors import StudyConfigError, StudyError
from study.executors import Executor
from study.graph import Cache, StepOutput
from study.report import REPORT_FILE, Report, write_report
from study.runner import ProgressLog, RunStats, run_steps

STUDY_MODULES = {"speed": "study.speed", "delay": "study.delay"}
LOCK_FILE = "study.lock"
REPORT_NEW = ".report-new"  # the report being written


@dataclass
class StudyRun:
    """A finished study: its report, where it is, and what this run computed."""

    config: StudyConfig
    report: Report
    report_path: Path
    stats: RunStats
    outputs: dict[str, StepOutput]

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": self.config.kind,
            "report": str(self.report_path),
            "findings": [f.to_json() for f in self.report.findings],
            "steps": {"cached": self.stats.cached, "computed": self.stats.computed},
            "wall_s": round(self.stats.wall_s, 1),
            "stage_compute_s": {k: round(v, 1) for k, v in self.stats.per_stage_s.items()},
        }


def study_module(kind: str) -> Any:
    if kind not in STUDY_MODULES:
        raise StudyError(f"unknown study kind {kind!r}")
    return importlib.import_module(STUDY_MODULES[kind])


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        f = open(folder / LOCK_FILE, "a+", encoding="utf-8")  # noqa: SIM115
    except OSError as exc:
        raise StudyConfigError(f"{folder}: cannot use it as a study folder: {exc.strerror or exc}") from None
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StudyError(f"{folder}: another study run is using this folder") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def run_study(
    config: StudyConfig,
    out_dir: str | os.PathLike[str],
    executor: Executor,
    *,
    log: ProgressLog | None = None,
    bars: bool = True,
    stop: threading.Event | None = None,
) -> StudyRun:
    """Run (or resume) `config` in `out_dir` on `executor` and write its report (module docstring).
    Raises StudyIncomplete (a step failed or `stop` was set: what finished stays cached) or StudyError."""
    module = study_module(config.kind)
    out = Path(out_dir)
    with _locked(out):
        steps = module.build_steps(config)
        started = time.perf_counter()
        outputs, stats = run_steps(
            steps, Cache(out / "cache"), executor, log=log, bars=bars, stop=stop, threads=config.threads
        )
        # A fresh folder, then put in place of the last report: no table or plot of an earlier config's
        # report stays beside this one's.
        report_dir, fresh = out / "report", out / REPORT_NEW
        shutil.rmtree(fresh, ignore_errors=True)
        (fresh / "plots").mkdir(parents=True)
        report = module.build_report(config, outputs, fresh / "plots")
        report.data.setdefault("executor", executor.describe())
        report.data.setdefault("run", {"cached_steps": stats.cached, "computed_steps": stats.computed})
        report.data.setdefault("stage_compute_s", {k: round(v, 1) for k, v in stats.per_stage_s.items()})
        stats.wall_s = time.perf_counter() - started
        write_report(report, fresh, config.model_dump(mode="json"))
        shutil.rmtree(report_dir, ignore_errors=True)
        os.replace(fresh, report_dir)
        path = report_dir / REPORT_FILE
    return StudyRun(config, report, path, stats, outputs)
