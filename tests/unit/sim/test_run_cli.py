"""`drivelab run` and `drivelab search`: flags, --spec, the JSON last line, progress lines and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drivelab.cli import main
from drivelab.core.recording import SessionReader
from drivelab.core.runs import RunResult, RunSpec, SearchResult, results_from_events


def test_run_json_is_the_last_line_and_matches_the_session(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    progress = tmp_path / "p.jsonl"
    argv = ["run", "--throttle", "0.5", "--laps", "2", "--seed", "3", "--tag", "t1", "--delay-ms", "25"]
    code = main([*argv, "--sessions-dir", str(tmp_path), "--progress", str(progress), "--json"])
    out = capsys.readouterr()
    assert code == 0
    result = RunResult.model_validate_json(out.out.strip().splitlines()[-1])
    assert result.completed and len(result.laps) == 2 and result.spec.seed == 3 and result.spec.tags == ["t1"]
    assert result.spec.delay_ms == 25.0 and result.spec.speed.kind == "throttle"
    assert results_from_events(SessionReader(tmp_path / result.session_id).events()).laps == result.laps
    lines = [json.loads(x) for x in progress.read_text().splitlines()]
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "done"
    assert RunResult.model_validate(lines[-1]["result"]) == result
    last = [x for x in lines if x["event"] == "progress"][-1]
    assert (last["laps"], last["laps_total"], last["fraction"]) == (2, 2, 1.0)
    assert last["lap_times_s"] == [round(x.lap_time_s, 3) for x in result.laps]
    assert "laps" in out.err  # the progress bar


def test_run_spec_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = {"pilot": {"kind": "teacher"}, "speed": {"kind": "teacher_speed", "m_s": 1.2}, "laps": 1}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    assert main(["run", "--spec", str(path), "--sessions-dir", str(tmp_path), "--json", "--quiet"]) == 0
    result = RunResult.model_validate_json(capsys.readouterr().out.strip().splitlines()[-1])
    assert result.spec == RunSpec.model_validate(spec) and len(result.laps) == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["run"], "give the pace"),
        (["run", "--throttle", "0"], "greater than 0"),
        (["run", "--teacher-speed", "1", "--start", "1"], "--start is the first pace"),
        (["run", "--throttle", "0.4", "--model", "/no/such/model"], "no such artifact"),
        (["run", "--throttle", "0.4", "--track", "moon"], "unknown track 'moon'"),
        (["run", "--throttle", "0.4", "--compute-ms", "fast"], "'measured'"),
        (["run", "--throttle", "0.4", "--variance", "rain"], "variance must be all, none or"),
        (["search", "--variable", "throttle"], "give --start, --step"),
        (
            ["search", "--variable", "throttle", "--start", "0.5", "--step", "0.1", "--limit", "0.2"],
            "at least",
        ),
    ],
)
def test_bad_flags_exit_2(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*argv, "--sessions-dir", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.glob("s*"))


def test_spec_file_with_spec_flags_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "spec.json"
    path.write_text("{}")
    assert main(["run", "--spec", str(path), "--laps", "3", "--sessions-dir", str(tmp_path)]) == 2
    assert "drop --laps" in capsys.readouterr().err
    assert main(["run", "--spec", str(path), "--variance", "none", "--sessions-dir", str(tmp_path)]) == 2
    assert "drop --variance" in capsys.readouterr().err


def test_run_variance_flag_reaches_the_spec_and_the_world(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [
        "run",
        "--teacher-speed",
        "2.0",
        "--laps",
        "1",
        "--variance",
        "pace, compute",
        "--json",
        "--quiet",
    ]
    assert main([*argv, "--sessions-dir", str(tmp_path)]) == 0
    result = RunResult.model_validate_json(capsys.readouterr().out.strip().splitlines()[-1])
    assert result.spec.variance == "compute,pace"  # the canonical text
    meta = SessionReader(tmp_path / result.session_id).meta
    assert meta.provenance["lab"]["variance"] == "compute,pace" and meta.provenance["lab"]["servo"] is None


def test_search_prints_steps_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    progress = tmp_path / "p.jsonl"
    argv = ["search", "--variable", "throttle", "--start", "0.7", "--step", "0.1", "--final-laps", "1"]
    code = main([*argv, "--sessions-dir", str(tmp_path / "s"), "--progress", str(progress), "--json"])
    out = capsys.readouterr()
    assert code == 0
    result = SearchResult.model_validate_json(out.out.strip().splitlines()[-1])
    assert [s.verdict for s in result.steps] == ["clean", "regular"] and result.chosen_value == 0.7
    assert "fastest safe lap:" in out.out and "regular" in out.err
    steps = [json.loads(x)["step"] for x in progress.read_text().splitlines() if '"event": "step"' in x]
    assert [s["value"] for s in steps] == [0.7, 0.8]
    assert len(list((tmp_path / "s").iterdir())) == 3  # one session per step and the final run
