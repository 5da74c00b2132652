"""Defects a hostile review of `drivelab study` found, one test each: bad configs refused before a run
(exit 2, and 422 at the server), `--out` naming a file, Ctrl-C outside the steps' loop, a step whose result
is not JSON, a report folder keeping an earlier config's tables, and findings "holding" on ∞ against ∞."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from study import delay
from study.config import DelayStudyConfig, parse_config
from study.delay import Cell, findings
from study.errors import StudyConfigError
from study.executors import LocalExecutor
from study.graph import Cache, Step, hashes
from study.report import Report, Section
from study.runner import StudyIncomplete, run_steps
from trainer.reports import Table

ROOT = Path(__file__).resolve().parents[3]
NUMBER = "tests.unit.study.core_steps:number"
TINY = (
    '{"kind": "delay", "train_frames": 200, "test_frames": 100, "shifts_ms": [0], "compute_ms_list": [24],'
    ' "pipelined": [false]}'
)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "drivelab", "study", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


# ---- configs refused before anything runs ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "said"),
    [
        ({"compute_ms_list": [10]}, "below the nominal compute time"),
        ({"compute_ms": 30, "compute_ms_list": [24, 49]}, "below the nominal compute time"),
        ({"compute_ms_list": [24, 24.0000001]}, "repeat"),  # one step key "compute=24" for both
    ],
)
def test_computation_times_the_graph_cannot_take_are_a_config_error(data: dict[str, Any], said: str) -> None:
    with pytest.raises(StudyConfigError, match="compute_ms_list") as info:
        parse_config({"kind": "delay", **data})
    assert said in str(info.value)


def test_the_server_refuses_them_with_a_422_naming_the_field() -> None:
    from server.study_job import StudyRequestInvalid, resolve_config
    from server.study_models import StudyCreate

    body = StudyCreate.model_validate({"kind": "delay", "config": {"compute_ms_list": [10, 24]}})
    with pytest.raises(StudyRequestInvalid, match=r"config\.compute_ms_list") as info:
        resolve_config(body)
    assert info.value.http_status == 422


def test_the_cli_exits_2_on_them_and_on_an_out_or_progress_it_cannot_use(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"kind": "delay", "compute_ms_list": [10]}')
    r = _cli("delay", "--config", str(bad), "--out", str(tmp_path / "s"), "--workers", "1", cwd=tmp_path)
    assert r.returncode == 2 and "compute_ms_list" in r.stderr and "Traceback" not in r.stderr, r.stderr
    good = tmp_path / "tiny.json"
    good.write_text(TINY)
    afile = tmp_path / "a file"
    afile.write_text("")
    for out in (afile, afile / "sub"):
        r = _cli(
            "delay", "--config", str(good), "--out", str(out), "--workers", "1", "--no-bars", cwd=tmp_path
        )
        assert r.returncode == 2, (out, r.returncode, r.stderr)
        assert "Traceback" not in r.stderr and str(out) in r.stderr, r.stderr
    r = _cli(
        "delay",
        "--config",
        str(good),
        "--out",
        str(tmp_path / "s"),
        "--progress",
        str(tmp_path),
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "--progress" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_ctrl_c_outside_the_steps_loop_is_a_clean_stop(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import study.run
    from study.cli import cmd_study

    def interrupted(*_: Any, **__: Any) -> None:  # as Ctrl-C while the report is built
        raise KeyboardInterrupt

    monkeypatch.setattr(study.run, "run_study", interrupted)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(TINY)
    progress = tmp_path / "progress.jsonl"
    args = argparse.Namespace(
        kind="delay", quick=False, config=str(cfg), scale=None, out=str(tmp_path / "s"), workers=1,
        threads=None, ray=None, progress=str(progress), no_bars=True, json=False,
    )  # fmt: skip
    assert cmd_study(args) == 1
    assert '"event": "error"' in progress.read_text()


# ---- the runner --------------------------------------------------------------------------------------------


def not_json(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """A step function (run in a worker) whose result JSON cannot write."""
    return {"values": {1, 2, 3}}


def test_a_step_whose_result_is_not_json_fails_alone(tmp_path: Path) -> None:
    ledger = tmp_path / "ledger.txt"
    steps = [
        Step("bad", "s", f"{__name__}:not_json"),
        Step("below", "s", NUMBER, {"name": "below", "value": 1, "ledger": str(ledger)}, {"prev": "bad"}),
        Step("other", "s", NUMBER, {"name": "other", "value": 2, "ledger": str(ledger)}),
    ]
    cache = Cache(tmp_path / "cache")
    ex = LocalExecutor(1)
    try:
        with pytest.raises(StudyIncomplete) as info:
            run_steps(steps, cache, ex, bars=False)
    finally:
        ex.close()
    assert [f.key for f in info.value.failed] == ["bad"] and "not JSON" in str(info.value)
    assert set(info.value.outputs) == {"other"}
    assert cache.done_keys(steps, hashes(steps)) == {"other"}


# ---- the report folder -------------------------------------------------------------------------------------


TOY_LEDGER = {"path": ""}  # set by the test: build_steps runs in the test's process


def build_steps(cfg: DelayStudyConfig) -> list[Step]:  # a toy study kind for run_study (below)
    return [Step("one", "s", NUMBER, {"name": "one", "value": 1, "ledger": TOY_LEDGER["path"]})]


def build_report(cfg: DelayStudyConfig, outputs: dict[str, Any], plots_dir: Path) -> Report:
    sections = [Section("main", "main", ours=Table("main", ["v"], [{"v": outputs["one"].result["value"]}]))]
    if True in cfg.pipelined:
        sections.append(Section("pipelined", "pipelined", ours=Table("p", ["v"], [{"v": 2}])))
        (plots_dir / "pipelined.png").write_bytes(b"png")
    return Report("delay", "toy", sections, [])


def test_a_report_holds_only_the_last_configs_tables_and_plots(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import study.run

    monkeypatch.setitem(study.run.STUDY_MODULES, "delay", __name__)
    monkeypatch.setitem(TOY_LEDGER, "path", str(tmp_path / "ledger.txt"))
    ex = LocalExecutor(1)
    try:
        both = DelayStudyConfig(pipelined=[False, True])
        study.run.run_study(both, tmp_path / "s", ex, bars=False)
        rep = tmp_path / "s" / "report"
        assert (rep / "tables" / "pipelined.md").is_file() and (rep / "plots" / "pipelined.png").is_file()
        run = study.run.run_study(DelayStudyConfig(pipelined=[False]), tmp_path / "s", ex, bars=False)
    finally:
        ex.close()
    assert run.report_path == rep / "README.md" and run.report_path.is_file()
    assert (rep / "tables" / "main.md").is_file()
    assert not (rep / "tables" / "pipelined.md").exists() and not (rep / "plots" / "pipelined.png").exists()
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == ["cache", "report", "study.lock"]


# ---- findings ----------------------------------------------------------------------------------------------


def _cell(s: int, c: float, lap: float | None) -> Cell:
    return Cell(s, c, "one-frame", lap, 0.1 if lap else None, 10 if lap else 0, 10, 0, None, 0.3, "")


def test_infinity_against_infinity_everywhere_decides_no_comparison() -> None:
    grid = {(s, c): _cell(s, c, None) for s in (-50, 0, 50) for c in (24.0, 49.0)}
    by = dict(zip(delay.CLAIMS, findings(grid, 9.0, 8.3), strict=True))
    assert by["shift50_never_worse"].holds is None, by["shift50_never_worse"]
    assert by["past_labels_slower"].holds is None, by["past_labels_slower"]
    grid[(0, 24.0)] = _cell(0, 24.0, 8.5)  # one real lap: now the comparisons say something
    by = dict(zip(delay.CLAIMS, findings(grid, 9.0, 8.3), strict=True))
    assert by["shift50_never_worse"].holds is False  # ∞ against 8.5 s
    assert by["past_labels_slower"].holds is False  # ∞ against ∞ at 49 ms is not slower
