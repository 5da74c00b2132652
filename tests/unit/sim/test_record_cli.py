"""`drivelab sim record`: the command a person runs and the server's record job starts (same flags)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from drivelab import cli
from drivelab.core import recording
from drivelab.core.events import EventKind
from drivelab.sim import cli as sim_cli
from drivelab.sim import record_cli
from server.models import RecordJobCreate
from server.recording_job import read_record_progress, record_argv, record_result

REPO = Path(__file__).resolve().parents[3]


def test_the_command_records_a_session_with_progress_and_a_summary(tmp_path: Path) -> None:
    progress = tmp_path / "progress.jsonl"
    argv = [sys.executable, "-m", "drivelab", "sim", "record", "--laps", "1", "--speed", "expert"]
    argv += ["--data-dir", str(tmp_path / "data"), "--session-id", "cli-1", "--tag", "fast"]
    argv += ["--speed-label", "fast", "--name", "one lap", "--progress-jsonl", str(progress), "--json"]
    argv += ["--variance", "servo,battery"]
    out = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert "1 laps / 1 laps" in out.stderr and "frames/s" in out.stderr  # progress on stderr
    assert summary["session_id"] == "cli-1" and summary["laps"] == 1 and summary["completed"] is True
    assert summary["frames_per_s"] > 0 and summary["realtime_factor"] > 1
    with recording.SessionReader(tmp_path / "data" / "sessions" / "cli-1") as r:
        assert len(r) == summary["frames"] > 150
        assert [e.lap for e in r.events() if e.kind == EventKind.LAP] == [1]
        assert (r.meta.tags, r.meta.speed_label, r.meta.name) == (("fast",), "fast", "one lap")
        assert r.meta.provenance["settings"]["speed"] == "expert"
        assert r.meta.provenance["settings"]["variance"] == "servo,battery"  # the flag, and what it drew:
        lab = r.meta.provenance["lab"]
        assert lab["variance"] == "servo,battery" and lab["servo"] and lab["battery"] and not lab["friction"]
    # the progress file is what the server's record job reads
    state = read_record_progress(progress)
    assert state.progress.phase == "finished" and state.progress.frames == summary["frames"]
    assert state.done is not None and state.error is None
    (tmp_path / "stdout.json").write_text(out.stdout)
    assert record_result(tmp_path / "stdout.json").frames == summary["frames"]


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--laps", "0"], "laps must be"),
        (["--laps", "1", "--mode", "pilot"], "needs --model"),
        (["--laps", "1", "--model", "m.zip"], "--model drives only"),
        (["--laps", "1", "--speed", "warp"], "speed must be"),
        (["--laps", "1", "--tag", "Bad Tag"], "tag"),
        (["--laps", "1", "--jpeg-quality", "0"], "jpeg_quality"),
        (["--laps", "1", "--track", "nowhere"], "nowhere"),
        (["--seconds", "-1"], "seconds must be"),
        (["--laps", "1", "--mode", "pilot_steering", "--model", "missing.zip"], "missing.zip"),
    ],
)
def test_bad_flags_exit_2_with_a_clear_error(
    flags: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["sim", "record", "--data-dir", str(tmp_path), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert not (tmp_path / "sessions").exists() or not any((tmp_path / "sessions").iterdir())


def test_laps_and_seconds_together_or_neither_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    for flags in (["--laps", "1", "--seconds", "2"], []):
        with pytest.raises(SystemExit) as exc:
            cli.main(["sim", "record", *flags])
        assert exc.value.code == 2
    assert "--laps" in capsys.readouterr().err


def test_the_record_job_argv_is_what_the_command_parses(tmp_path: Path) -> None:
    params = RecordJobCreate(
        kind="record", seconds=12.5, mode="pilot_steering", model_job_id="job-1", throttle=0.35,
        speed=1.4, track="tartu17", seed=7, delay_ms=50, compute_ms=10, pipelined=True, predictive=True,
        effects=False, penalty_s=2, jpeg_quality=80, car_id="sim-9", name="n", notes="a\nb",
        tags=["slow", "x"], speed_label="slow",
    )  # fmt: skip
    argv = record_argv(params, tmp_path / "data", "s-1", tmp_path / "p.jsonl", model_dir="/runs/job-1")
    assert argv[:5] == [sys.executable, "-m", "drivelab", "sim", "record"]
    parser = argparse.ArgumentParser()
    sim_cli.add_commands(parser.add_subparsers(dest="command"))
    a = parser.parse_args(argv[3:])
    assert a.func is record_cli.run_record
    assert (a.laps, a.seconds, a.mode, a.model, a.throttle) == (
        None,
        12.5,
        "pilot_steering",
        "/runs/job-1",
        0.35,
    )
    assert (a.speed, a.track, a.seed, a.delay_ms, a.compute_ms) == ("1.4", "tartu17", 7, 50.0, 10.0)
    assert (a.pipelined, a.predictive, a.no_effects, a.penalty_s, a.jpeg_quality) == (
        True,
        True,
        True,
        2.0,
        80,
    )
    assert (a.car_id, a.name, a.notes, a.tag, a.speed_label) == ("sim-9", "n", "a\nb", ["slow", "x"], "slow")
    assert (a.data_dir, a.session_id, a.progress_jsonl) == (
        str(tmp_path / "data"),
        "s-1",
        str(tmp_path / "p.jsonl"),
    )
    assert a.json and a.quiet and not a.measured
    teacher = parser.parse_args(
        record_argv(RecordJobCreate(kind="record", laps=3), tmp_path, "s", tmp_path)[3:]
    )
    assert (teacher.laps, teacher.mode, teacher.model, teacher.speed, teacher.tag) == (
        3,
        "teacher",
        None,
        "fast",
        [],
    )


def test_the_server_and_the_recorder_agree_on_the_unfinished_folder_prefix() -> None:
    from drivelab.sim.record import STAGING_PREFIX as written
    from server.adoption import STAGING_PREFIX as skipped

    assert written == skipped == ".rec-"


@pytest.mark.parametrize("where", ["sessions/taken", "sessions/.rec-taken", "trash/taken", "dangling"])
def test_a_taken_session_id_is_a_bad_flag(
    where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A deleted session keeps its id in the server's trash: a new recording under it would be hidden from
    adoption and block the old one's restore."""
    if where == "dangling":
        where = "sessions/taken"
        (tmp_path / "sessions").mkdir()
        (tmp_path / where).symlink_to(tmp_path / "nowhere")  # exists() says no: the name is still taken
    else:
        (tmp_path / where).mkdir(parents=True)
    argv = ["sim", "record", "--data-dir", str(tmp_path), "--laps", "1", "--session-id", "taken"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "already exists" in err and where in err
