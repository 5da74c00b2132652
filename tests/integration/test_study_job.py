"""The paper's studies as server jobs, on a real server (uvicorn on 127.0.0.1) running `drivelab study` as a
real subprocess: a tiny delay study is started over REST, watched stage by stage to the end, and its report,
a plot and the Markdown read back; a running one is stopped (state `stopped`, its finished steps cached) and
started again (the second run's progress counts them cached); a config that does not validate is a 422 naming
the field, a second study while one is active a 409, a failing step fails the job with the step's error. The
progress reader is also checked on the progress file of a real `run_steps` (the runner's own test steps)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.study_job import read_study_progress
from tests.integration.conftest import REPO, LiveServer

# A delay study small enough for a test: two label shifts, one computation time, one decision mode, one lap
# per search step (the brief's tiny config).
TINY_DELAY: dict[str, Any] = {
    "kind": "delay",
    "train_frames": 200,
    "test_frames": 100,
    "shifts_ms": [0, 50],
    "compute_ms_list": [24],
    "pipelined": [False],
    "search": {"start": 0.4, "step": 0.2, "laps_per_step": 1, "final_laps": 1},
    "train": {"max_epochs": 1, "patience": 1},
}
ENDED = ("succeeded", "stopped", "failed")
STUDY_TIMEOUT_S = float(os.environ.get("DRIVELAB_STUDY_TEST_TIMEOUT_S", "600"))


@pytest.fixture
def client(live_server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=30) as c:
        yield c


def _wait(
    client: httpx.Client, job_id: str, until: Any, timeout_s: float = STUDY_TIMEOUT_S
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Poll the study until `until(study)`; returns it and every state seen on the way."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while True:
        r = client.get(f"/api/studies/{job_id}")
        assert r.status_code == 200, r.text
        study: dict[str, Any] = r.json()
        seen.append(study)
        if until(study):
            return study, seen
        assert time.monotonic() < deadline, f"study {job_id} still {study['state']}: {study['progress']}"
        time.sleep(0.25)


def _log(client: httpx.Client, job_id: str) -> str:
    return str(client.get(f"/api/jobs/{job_id}/log").json()["text"])


# --- no subprocess needed --------------------------------------------------------------------------------


def test_a_config_that_does_not_validate_is_a_422_naming_the_field(
    client: httpx.Client, live_server: LiveServer
) -> None:
    slow = {"lap_time_s": 1, "lap_time_sd_s": 0, "frames": 100}
    cases: list[tuple[dict[str, Any], str]] = [
        ({"kind": "delay", "config": {"train_frames": 5}}, "config.train_frames"),
        ({"kind": "delay", "config": {"shifts_ms": [0, 30]}}, "config.shifts_ms"),
        ({"kind": "delay", "config": {"nonsense": 1}}, "config.nonsense"),
        ({"kind": "speed", "config": {"speeds": {"slow": slow}}}, "config.speeds"),
        ({"kind": "delay", "config": {"kind": "speed"}}, "config.kind"),
        ({"kind": "delay", "config": {"train": {"max_epochs": 0}}}, "config.train.max_epochs"),
        ({"kind": "delay", "scale": 0}, "scale"),
        ({"kind": "delay", "workers": "2"}, "workers"),
        ({"kind": "delay", "quick": True, "config": {}}, "config or quick"),
        ({"kind": "walk"}, "kind"),
        ({"kind": "delay", "frames": 10}, "frames"),
    ]  # fmt: skip
    for body, named in cases:
        r = client.post("/api/studies", json=body)
        assert r.status_code == 422, (body, r.text)
        assert named in r.json()["detail"], (body, r.json())
    assert client.get("/api/studies").json() == []  # nothing was queued
    assert not (live_server.data_dir / "studies").exists()


def test_unknown_studies_and_other_jobs_are_404(client: httpx.Client) -> None:
    for path in (
        "/api/studies/job-nope",
        "/api/studies/job-nope/report",
        "/api/studies/job-nope/plots/a.png",
        "/api/studies/job-nope/report.md",
    ):
        r = client.get(path)
        assert r.status_code == 404, (path, r.text)
    assert client.post("/api/studies/job-nope/cancel").status_code == 404
    # a job of another kind is no study
    r = client.post("/api/jobs", json={"kind": "record", "laps": 1, "speed": "fast"})
    assert r.status_code == 201, r.text
    job_id = r.json()["job_id"]
    r = client.get(f"/api/studies/{job_id}")
    assert r.status_code == 404 and "not a study" in r.json()["detail"]
    client.post(f"/api/jobs/{job_id}/cancel")


def test_the_server_imports_of_the_study_package_only_its_config() -> None:
    """The server validates configs with study.config (pydantic, drivelab.core) and runs the study as a
    process: after serving study requests it has neither torch, the trainer, the simulator nor the steps."""
    code = (
        "import sys, tempfile\n"
        "from fastapi.testclient import TestClient\n"
        "from server.app import create_app\n"
        "from server.settings import ServerSettings\n"
        "app = create_app(ServerSettings(data_dir=tempfile.mkdtemp()))\n"
        "with TestClient(app) as c:\n"
        "    h = {'Authorization': 'Bearer ' + app.state.tokens.operator_token}\n"
        "    r = c.post('/api/studies', headers=h, json={'kind': 'delay', 'config': {'train_frames': 5}})\n"
        "    assert r.status_code == 422, r.text\n"
        "    assert c.get('/api/studies', headers=h).json() == []\n"
        "heavy = ('torch', 'trainer', 'onnx', 'car_agent')\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in heavy or m.startswith('drivelab.sim')\n"
        "             or (m.split('.')[0] == 'study' and m not in ('study', 'study.config',\n"
        "                                                           'study.errors')))\n"
        "assert not bad, bad\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_progress_of_a_real_run_counts_each_stage(tmp_path: Path) -> None:
    """The reader on the progress lines `study.runner.run_steps` really writes: per stage done of total,
    failed and skipped steps, cached ones on a second run, and an ETA once each stage left has a sample."""
    from study.executors import LocalExecutor
    from study.graph import Cache, Step
    from study.runner import ProgressLog, StudyIncomplete, run_steps

    ledger = str(tmp_path / "ledger.txt")
    fn = "tests.unit.study.core_steps:number"

    def steps(fail: bool) -> list[Step]:
        p = {"ledger": ledger, "sleep": 0.3}
        return [
            Step("a/1", "a", fn, {**p, "name": "a1", "value": 1}),
            Step("a/2", "a", fn, {**p, "name": "a2", "value": 2}),
            Step("b/1", "b", fn, {**p, "name": "b1", "value": 3, "fail": fail}, {"x": "a/1"}),
            Step("c/1", "c", fn, {**p, "name": "c1", "value": 4}, {"y": "b/1"}),
            Step("c/2", "c", fn, {**p, "name": "c2", "value": 5}),
        ]

    cache = Cache(tmp_path / "cache")
    first, second = tmp_path / "first.jsonl", tmp_path / "second.jsonl"
    executor = LocalExecutor(1)
    try:
        with pytest.raises(StudyIncomplete):
            run_steps(steps(True), cache, executor, bars=False, log=ProgressLog(first))
        run_steps(steps(False), cache, executor, bars=False, log=ProgressLog(second))
    finally:
        executor.close()

    state = read_study_progress(first)
    p = state.progress
    by = {s.name: s for s in p.stages}
    assert p.phase == "running"  # run_steps writes no `done` or `error`: the command does, with its summary
    assert (by["a"].total, by["a"].done, by["a"].computed, by["a"].cached) == (2, 2, 2, 0)
    assert (by["b"].failed, by["b"].done) == (1, 0)
    assert (by["c"].total, by["c"].computed, by["c"].skipped) == (2, 1, 1)
    assert (p.steps_total, p.steps_done, p.steps_failed) == (5, 3, 1)
    assert all(s.mean_step_s is not None and s.mean_step_s >= 0.3 for s in (by["a"], by["c"]))
    assert p.eta_s == 0.0  # nothing is left to run (the failed and skipped steps are not waited for)

    again = read_study_progress(second).progress
    by2 = {s.name: s for s in again.stages}
    assert (by2["a"].cached, by2["a"].computed, by2["c"].cached) == (2, 0, 1)  # c/2 finished in the first run
    assert (by2["b"].computed, by2["c"].computed) == (1, 1)
    assert (again.steps_cached, again.steps_computed, again.steps_done) == (3, 2, 5)

    # The first run cut after its first computed step (a/1; one worker runs them in turn): stage a has a
    # rate, so its ETA is its step left at that rate over the parallelism measured so far (here: the time so
    # far); b and c have none yet, so the study's ETA is not computable.
    lines = first.read_text().splitlines()
    cut_at = next(i for i, ln in enumerate(lines) if '"status": "done"' in ln)
    partial = tmp_path / "partial.jsonl"
    partial.write_text("\n".join(lines[: cut_at + 1]) + "\n")
    now = json.loads(lines[cut_at])["time"] + 0.5
    early = read_study_progress(partial, now=now).progress
    stages = {s.name: s for s in early.stages}
    assert early.phase == "running" and early.steps_computed == 1 and early.eta_s is None
    assert stages["b"].eta_s is None and stages["c"].eta_s is None
    assert early.elapsed_s is not None and stages["a"].eta_s is not None
    assert abs(stages["a"].eta_s - early.elapsed_s) <= 0.2, (stages["a"], early.elapsed_s)


# --- the study as a process ---------------------------------------------------------------------------


@pytest.mark.slow
def test_a_tiny_delay_study_runs_to_its_report(client: httpx.Client, live_server: LiveServer) -> None:
    t0 = time.monotonic()
    r = client.post("/api/studies", json={"kind": "delay", "config": TINY_DELAY, "workers": 2})
    assert r.status_code == 201, r.text
    created = r.json()
    job_id, name = created["job_id"], created["name"]
    assert created["kind"] == "delay" and created["state"] in ("queued", "running")
    assert (
        created["config"]["train_frames"] == 200 and created["config"]["shifts_ms"] == TINY_DELAY["shifts_ms"]
    )
    assert name.startswith("delay-") and created["progress"]["phase"] in ("queued", "starting", "running")

    # one study at a time
    r = client.post("/api/studies", json={"kind": "speed", "quick": True})
    assert r.status_code == 409 and job_id in r.json()["detail"], r.text

    study, seen = _wait(client, job_id, lambda s: s["state"] in ENDED)
    wall = time.monotonic() - t0
    assert study["state"] == "succeeded", (study["error"], _log(client, job_id)[-3000:])
    assert study["status"] == "succeeded" and study["exit_code"] == 0 and study["error"] is None
    p = study["progress"]
    assert p["phase"] == "finished" and p["steps_done"] == p["steps_total"] > 0
    assert p["steps_cached"] == 0 and p["steps_computed"] == p["steps_total"]
    assert [s["done"] for s in p["stages"]] == [s["total"] for s in p["stages"]]
    # it was watched stage by stage: some state showed a stage part done
    partial = [s for s in seen if any(0 < st["done"] < st["total"] for st in s["progress"]["stages"])]
    assert partial, [s["progress"] for s in seen]
    res = study["result"]
    assert res["folder"] == str(live_server.data_dir.resolve() / "studies" / name)
    assert res["steps_computed"] == p["steps_total"] and res["steps_cached"] == 0
    assert res["findings"] and all(
        f["verdict"] in ("holds", "does not hold", "undecided") for f in res["findings"]
    )

    report = client.get(res["report_url"]).json()
    assert report["kind"] == "delay" and report["title"]
    assert [f["claim"] for f in report["findings"]] == [f["claim"] for f in res["findings"]]
    tables = [s for s in report["sections"] if s["ours"] is not None]
    assert tables, report["sections"]
    for s in tables:
        assert s["ours"]["columns"] and isinstance(s["ours"]["rows"], list)
    assert any(s["paper"] is not None for s in report["sections"])  # the paper's table beside ours
    on_disk = json.loads((Path(res["report_dir"]) / "report.json").read_text())
    assert report == on_disk
    plots = [p for s in report["sections"] for p in s["plots"]]
    assert plots, "the delay report has plots"
    png = client.get(f"/api/studies/{job_id}/plots/{plots[0]}")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert (
        png.content.startswith(b"\x89PNG")
        and png.content == (Path(res["report_dir"]) / "plots" / plots[0]).read_bytes()
    )
    for bad in ("..%2Freport.json", "..%2F..%2Fconfig.json", "nope.png", "report.json", ".hidden.png"):
        assert client.get(f"/api/studies/{job_id}/plots/{bad}").status_code == 404, bad
    md = client.get(f"/api/studies/{job_id}/report.md")
    assert md.status_code == 200 and md.text.startswith(f"# {report['title']}")

    # the job is one of the server's jobs too
    job = client.get(f"/api/jobs/{job_id}").json()
    assert (
        job["kind"] == "study"
        and job["status"] == "succeeded"
        and job["result"]["report_url"] == res["report_url"]
    )
    assert [s["job_id"] for s in client.get("/api/studies").json()] == [job_id]
    print(f"tiny delay study: {p['steps_total']} steps in {wall:.1f} s (study's own wall {res['wall_s']} s)")

    # The same study again: everything is cached, the report is written again from the cache.
    r = client.post("/api/studies", json={"kind": "delay", "config": TINY_DELAY, "workers": 2})
    assert r.status_code == 201, r.text
    again, _ = _wait(client, r.json()["job_id"], lambda s: s["state"] in ENDED)
    assert again["state"] == "succeeded" and again["name"] == name, again["error"]
    q = again["progress"]
    assert q["steps_cached"] == q["steps_total"] == p["steps_total"] and q["steps_computed"] == 0
    assert again["result"]["steps_cached"] == p["steps_total"]
    assert [f["verdict"] for f in again["result"]["findings"]] == [f["verdict"] for f in res["findings"]]


@pytest.mark.slow
def test_a_stopped_study_resumes_from_its_cache(client: httpx.Client, live_server: LiveServer) -> None:
    # More shifts and computation times than the tiny one, so that it is still running when stopped.
    config = {**TINY_DELAY, "shifts_ms": [0, 50, 100], "compute_ms_list": [24, 74]}
    r = client.post("/api/studies", json={"kind": "delay", "config": config, "workers": 1})
    assert r.status_code == 201, r.text
    job_id = r.json()["job_id"]
    running, _ = _wait(
        client, job_id, lambda s: s["state"] in ENDED or (s["progress"]["steps_computed"] or 0) >= 2
    )
    assert running["state"] == "running", (running["error"], _log(client, job_id)[-3000:])
    r = client.post(f"/api/studies/{job_id}/cancel")
    t_cancel = time.monotonic()
    assert r.status_code == 200, r.text
    assert r.json()["state"] in ("stopping", "stopped")
    stopped, _ = _wait(client, job_id, lambda s: s["state"] in ENDED, timeout_s=60)
    print(f"stopped {time.monotonic() - t_cancel:.1f} s after the cancel")
    assert stopped["state"] == "stopped" and stopped["status"] == "cancelled", stopped
    assert stopped["exit_code"] == 1  # the command stopped itself (SIGTERM), it was not killed
    assert "steps are done and cached" in stopped["error"] and "again to resume" in stopped["error"]
    done = stopped["progress"]["steps_done"]
    assert 2 <= done < stopped["progress"]["steps_total"]
    assert stopped["progress"]["steps_failed"] == 0  # the steps running when it stopped are not failures
    assert client.post(f"/api/studies/{job_id}/cancel").status_code == 409  # already ended
    assert client.get(f"/api/studies/{job_id}/report").status_code == 409  # a stopped study has no report

    # Started again, it counts what the first run finished as cached, and goes on from there.
    r = client.post("/api/studies", json={"kind": "delay", "config": config, "workers": 1})
    assert r.status_code == 201, r.text
    second = r.json()["job_id"]
    assert r.json()["name"] == stopped["name"]
    resumed, _ = _wait(
        client, second, lambda s: s["state"] in ENDED or s["progress"]["steps_total"] is not None
    )
    assert (resumed["progress"]["steps_cached"] or 0) >= done, resumed["progress"]
    r = client.post(f"/api/studies/{second}/cancel")
    assert r.status_code in (200, 409), r.text
    _wait(client, second, lambda s: s["state"] in ENDED, timeout_s=60)


@pytest.mark.slow
def test_a_failing_step_fails_the_job_with_its_error(client: httpx.Client) -> None:
    """A track that does not exist passes the config (any name) and fails the first collection step: the job
    fails with the step's error, and the steps below it are not run."""
    config = {**TINY_DELAY, "track": "no-such-track"}
    r = client.post("/api/studies", json={"kind": "delay", "config": config, "workers": 1})
    assert r.status_code == 201, r.text
    job_id = r.json()["job_id"]
    study, _ = _wait(client, job_id, lambda s: s["state"] in ENDED, timeout_s=180)
    assert study["state"] == "failed" and study["status"] == "failed" and study["exit_code"] == 1
    assert "failed" in study["error"] and "no-such-track" in study["error"], study["error"]
    p = study["progress"]
    assert p["steps_failed"] >= 1 and p["steps_done"] < p["steps_total"]
    assert any(s["skipped"] for s in p["stages"])
    assert client.get(f"/api/studies/{job_id}/report").status_code == 409


@pytest.mark.slow
def test_a_study_cut_short_by_a_server_stop_resumes_on_the_next_server(
    server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    """The server stopping mid-study stops the study as a cancel does (its finished steps cached, none
    reported failed); the job is failed with that reason, and the next server on the same data dir runs the
    same study on from the cache."""
    data_dir = tmp_path / "data"
    first = server_factory(data_dir=data_dir)
    config = {**TINY_DELAY, "shifts_ms": [0, 50, 100]}
    with httpx.Client(base_url=first.base_url, headers=first.headers, timeout=30) as c:
        r = c.post("/api/studies", json={"kind": "delay", "config": config, "workers": 1})
        assert r.status_code == 201, r.text
        job_id = r.json()["job_id"]
        running, _ = _wait(
            c, job_id, lambda s: s["state"] in ENDED or (s["progress"]["steps_computed"] or 0) >= 1
        )
        assert running["state"] == "running", running["error"]
    first.stop()
    second = server_factory(data_dir=data_dir)
    with httpx.Client(base_url=second.base_url, headers=second.headers, timeout=30) as c:
        cut = c.get(f"/api/studies/{job_id}").json()
        assert cut["state"] == "failed" and "server stopped" in cut["error"], cut
        assert "again to resume" in cut["error"] and cut["progress"]["steps_failed"] == 0, cut
        kept = cut["progress"]["steps_done"]
        assert kept >= 1
        r = c.post("/api/studies", json={"kind": "delay", "config": config, "workers": 1})
        assert r.status_code == 201, r.text
        again = r.json()["job_id"]
        seen, _ = _wait(c, again, lambda s: s["state"] in ENDED or s["progress"]["steps_total"] is not None)
        assert (seen["progress"]["steps_cached"] or 0) >= kept, seen["progress"]
        c.post(f"/api/studies/{again}/cancel")
        _wait(c, again, lambda s: s["state"] in ENDED, timeout_s=60)
