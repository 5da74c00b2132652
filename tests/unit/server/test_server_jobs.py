"""Training-job parts: the trainer command line, progress parsing, request validation, crash recovery."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.db import Database, JobRow
from server.jobs import FAILED, RESTARTED, JobManager, JobNotActive, JobNotFound
from server.models import TrainJobCreate
from server.training_job import last_error_line, read_progress, tail_text, train_argv
from trainer import cli as trainer_cli

REPO = Path(__file__).resolve().parents[3]


def test_train_argv_is_what_the_trainer_cli_parses(tmp_path: Path) -> None:
    params = TrainJobCreate(
        session_ids=["s1", "s2"], architecture="conv3d", label_shift_ms=-50, frames=3, crop_top=60,
        split="interleaved", n_folds=4, fold=3, epochs=7, patience=2, seed=9, label_field="label",
        speed="slow",
    )  # fmt: skip
    argv = train_argv(params, ["/d/s1", "/d/s2"], tmp_path / "runs", "job-1", tmp_path / "p.jsonl", threads=2)
    assert argv[:4] == [sys.executable, "-m", "drivelab", "train"]
    parser = argparse.ArgumentParser()
    trainer_cli.add_commands(parser.add_subparsers(dest="command"))
    a = parser.parse_args(argv[3:])
    assert a.func is trainer_cli._train and a.data == ["/d/s1", "/d/s2"]
    assert (a.arch, a.label_shift_ms, a.frames, a.crop_top, a.label_field) == (
        "conv3d",
        -50.0,
        3,
        60,
        "label",
    )
    assert (a.split, a.n_folds, a.fold, a.epochs, a.patience, a.seed) == ("interleaved", 4, "3", 7, 2, 9)
    assert (a.out, a.name, a.progress_jsonl, a.threads) == (
        str(tmp_path / "runs"),
        "job-1",
        str(tmp_path / "p.jsonl"),
        2,
    )
    assert a.no_progress and a.json and a.speed == "slow" and a.tag == [] and a.speed_label is None
    defaults = parser.parse_args(
        train_argv(TrainJobCreate(session_ids=["s"]), ["/s"], tmp_path, "j", tmp_path)[3:]
    )
    assert defaults.frames is None and defaults.split is None and defaults.threads is None
    assert defaults.speed is None


@pytest.mark.parametrize(
    "bad",
    [
        {"label_shift_ms": 75},
        {"label_shift_ms": -150},
        {"architecture": "3d-resnet"},
        {"frames": 2},
        {"crop_top": -1},
        {"epochs": 0},
        {"fold": 5},
        {"split": "all", "fold": 1},
        {"session_ids": ["a", "a"]},
        {"session_ids": ["../etc"]},
        {"kind": "evaluate"},
        {"data": ["/tmp"]},
        {"tags": ["Slow"]},
        {"tags": "slow"},
        {"speed_label": "very fast"},
        {"speed": True},
        {"session_ids": [], "tags": []},
    ],
)
def test_train_job_body_is_validated(bad: dict[str, object]) -> None:
    with pytest.raises(ValidationError):
        TrainJobCreate.model_validate({"session_ids": ["a"], **bad})


def test_a_train_job_may_name_its_sessions_by_tags_or_speed_label_alone() -> None:
    assert TrainJobCreate.model_validate({"tags": ["slow"]}).session_ids == []
    assert TrainJobCreate.model_validate({"speed_label": "fast"}).tags == []


def test_progress_is_read_from_the_trainer_jsonl(tmp_path: Path) -> None:
    path = tmp_path / "progress.jsonl"
    assert read_progress(path).progress.phase == "loading"
    assert read_progress(path, queued=True).progress.phase == "queued"
    lines = [
        {"event": "start", "time": 1, "train_samples": 80, "val_samples": 20, "max_epochs": 3},
        {"event": "epoch", "time": 2, "epoch": 1, "max_epochs": 3, "train_loss": 0.5, "val_loss": 0.4,
         "val_mae": 0.3, "best_val_loss": 0.4, "best_epoch": 1, "samples_per_s": 400.0, "elapsed_s": 1.0,
         "eta_s": 2.0, "eta_if_no_improvement_s": 5.0},
    ]  # fmt: skip
    path.write_text("\n".join(json.dumps(x) for x in lines) + '\n{"event": "epo')  # torn last line
    p = read_progress(path).progress
    assert (p.phase, p.epoch, p.max_epochs, p.train_samples, p.val_loss, p.eta_s) == (
        "training",
        1,
        3,
        80,
        0.4,
        2.0,
    )
    path.write_text(json.dumps({**lines[1], "val_loss": float("nan")}) + "\n")
    assert read_progress(path).progress.val_loss is None  # JSON has no NaN
    with path.open("a") as f:
        f.write(json.dumps({"event": "error", "time": 3, "message": "no frames"}) + "\n")
    state = read_progress(path)
    assert state.progress.phase == "finished" and state.error == "no frames" and state.done is None


def test_log_tail_and_error_line(tmp_path: Path) -> None:
    path = tmp_path / "stderr.log"
    assert tail_text(path, 10) == ("", False)
    path.write_text("warning: x\nerror: session s has no frames\n")
    assert tail_text(path, 5) == ("ames\n", True)
    assert last_error_line(path.read_text()) == "session s has no frames"
    assert last_error_line("Traceback...\n  File x\nValueError: boom\n") == "ValueError: boom"
    assert last_error_line("") is None


def test_start_marks_jobs_a_crash_left_running_as_failed_and_kills_them(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    job_dir = tmp_path / "jobs" / "job-a"
    job_dir.mkdir(parents=True)
    # The orphan trainer of the crashed server (its command line names the job's progress file).
    orphan = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(60)", str(job_dir / "progress.jsonl")],
        start_new_session=True,
    )
    # Until it has exec'd, the child's cmdline is still pytest's: a loaded machine can take a while.
    deadline = time.monotonic() + 10
    while str(job_dir).encode() not in Path(f"/proc/{orphan.pid}/cmdline").read_bytes():
        assert time.monotonic() < deadline, "the orphan process never started"
        time.sleep(0.01)
    params = json.dumps({"request": TrainJobCreate(session_ids=["s"]).model_dump(), "session_paths": ["/s"]})
    db.add_job(
        JobRow(
            id="job-a", kind="train", status="running", params=params, created_at=time.time(), pid=orphan.pid,
            job_dir=str(job_dir), run_dir=str(tmp_path / "runs" / "job-a"),
        )
    )  # fmt: skip
    jobs = JobManager(db, tmp_path / "runs", tmp_path / "jobs")
    jobs.start()
    try:
        assert orphan.wait(timeout=10) < 0
        row = db.get_job("job-a")
        assert row is not None and row.status == FAILED and row.error == RESTARTED and row.finished_at
        public = jobs.public(row)
        assert public.status == "failed" and public.params.session_ids == ["s"] and public.result is None
        with pytest.raises(JobNotActive):
            jobs.cancel("job-a")
        with pytest.raises(JobNotFound):
            jobs.get("job-b")
    finally:
        jobs.close()
        db.close()
        if orphan.poll() is None:
            orphan.kill()


def test_the_server_with_jobs_does_not_import_torch_or_the_trainer(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from fastapi.testclient import TestClient\n"
        "from server.app import create_app\n"
        "from server.settings import ServerSettings\n"
        f"app = create_app(ServerSettings(data_dir={str(tmp_path)!r}))\n"
        "with TestClient(app) as c:\n"
        "    h = {'Authorization': 'Bearer ' + app.state.tokens.operator_token}\n"
        "    assert c.get('/api/jobs', headers=h).json() == []\n"
        "    assert c.post('/api/jobs', headers=h, json={'session_ids': ['x']}).status_code == 422\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'trainer', 'onnx'))\n"
        "assert not bad, bad\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_a_failing_trainer_makes_the_job_failed_with_its_error(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    jobs = JobManager(db, tmp_path / "runs", tmp_path / "jobs")
    jobs.start()
    try:
        row = jobs.submit(TrainJobCreate(session_ids=["gone"], epochs=1), [str(tmp_path / "no-such-session")])
        jobs.wait(row.id, timeout_s=120)
        public = jobs.public(jobs.get(row.id))
        assert public.status == "failed" and public.exit_code == 1 and public.result is None
        assert public.error and "no-such-session" in public.error, public.error
        assert "no-such-session" in jobs.log_tail(row.id, 4096).text
    finally:
        jobs.close()
        db.close()
