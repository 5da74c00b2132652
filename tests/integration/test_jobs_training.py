"""Training jobs against a real server: record a simulated-car session over the wire, train it via REST.

The session's JPEGs are rendered by the simulator (teacher driving, virtual time) and streamed by a
WireCar; the job runs the real `drivelab train` subprocess (2 epochs on 100 frames).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import pytest

from car_agent.drive import DriveLoop, StepRecord
from drivelab.core.artifact import read_artifact
from drivelab.sim import make_sim
from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

FRAMES = 100


@pytest.fixture(scope="module")
def sim_frames() -> list[dict[str, Any]]:
    """FRAMES teacher-driven frames: JPEG bytes and the telemetry a car sends with them."""
    car = make_sim(speed="fast")
    out: list[dict[str, Any]] = []

    def keep(step: StepRecord) -> None:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(step.obs.image, cv2.COLOR_RGB2BGR))
        assert ok
        out.append(
            {
                "jpeg": jpeg.tobytes(),
                "capture_time": step.obs.capture_time,
                "steering": step.applied.steering,
                "throttle": step.applied.throttle,
                "label": step.pilot_command.steering,
                "speed": step.obs.speed,
            }
        )

    DriveLoop(car.backend, car.teacher, car.clock, sinks=[keep]).run(max_frames=FRAMES)
    return out


def _record(server: LiveServer, frames: list[dict[str, Any]], **meta: Any) -> str:
    """Record the frames through the car websocket into a stopped session (with the operator's `meta`:
    name, tags, speed_label); returns its id."""

    async def run() -> str:
        async with (
            WireCar(server.car_url("sim-rec"), "sim-rec") as car,
            httpx.AsyncClient(base_url=server.base_url, headers=server.headers, timeout=10) as client,
        ):
            for _ in range(100):  # the hello is handled asynchronously
                if (await client.get("/api/cars/sim-rec")).status_code == 200:
                    break
                await asyncio.sleep(0.02)
            r = await client.post("/api/sessions", json={"car_id": "sim-rec", **meta})
            assert r.status_code == 201, r.text
            sid = str(r.json()["session_id"])
            for seq, f in enumerate(frames):
                telemetry = {k: v for k, v in f.items() if k != "jpeg"}
                await car.send_frame(seq, f["jpeg"], mode="teacher", **telemetry)
            await car.wait_acked(len(frames) - 1)
            r = await client.post(f"/api/sessions/{sid}/stop")
            assert r.json()["frame_count"] == len(frames)
            return sid

    return asyncio.run(run())


def _poll(client: httpx.Client, job_id: str, until: set[str], timeout_s: float) -> list[dict[str, Any]]:
    """GET the job every 0.1 s until its status is in `until`; returns every snapshot seen."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"/api/jobs/{job_id}").json()
        seen.append(job)
        if job["status"] in until:
            return seen
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {seen[-1]['status']} after {timeout_s} s: {seen[-1]}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.mark.slow
def test_training_job_runs_reports_progress_and_cancels(
    live_server: LiveServer, sim_frames: list[dict[str, Any]]
) -> None:
    sid = _record(live_server, sim_frames)
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=10) as client:
        body = {"kind": "train", "session_ids": [sid], "epochs": 2, "seed": 1}
        assert httpx.post(f"{live_server.base_url}/api/jobs", json=body).status_code == 401
        for bad in (
            {**body, "label_shift_ms": 25},  # not a 50 ms step
            {**body, "label_shift_ms": 250},  # beyond the paper's range
            {**body, "architecture": "resnet"},
            {**body, "session_ids": []},
            {**body, "data": ["/etc"]},  # only sessions of this server, never paths
            {**body, "fold": 5},
            {**body, "epochs": "2"},  # strict: strings and booleans are not numbers
            {**body, "seed": True},
        ):
            r = client.post("/api/jobs", json=bad)
            assert r.status_code == 422, (bad, r.text)
        assert client.post("/api/jobs", json={**body, "session_ids": ["nope"]}).status_code == 422

        job = client.post("/api/jobs", json=body)
        assert job.status_code == 201, job.text
        job_id = job.json()["job_id"]
        # A second, long job waits in the FIFO queue behind the first (one job at a time by default).
        long = client.post("/api/jobs", json={**body, "epochs": 100, "patience": 100}).json()
        assert long["status"] == "queued" and long["queue_position"] == 0

        seen = _poll(client, job_id, {"succeeded", "failed", "cancelled"}, timeout_s=120)
        done = seen[-1]
        assert done["status"] == "succeeded", client.get(f"/api/jobs/{job_id}/log").json()["text"]
        assert any(s["status"] == "running" for s in seen)
        p = done["progress"]
        assert p["phase"] == "finished" and p["epoch"] == 2 and p["max_epochs"] == 2
        assert p["train_samples"] > 0 and p["val_samples"] > 0
        assert p["val_loss"] is not None and p["samples_per_s"] > 0 and p["eta_s"] is not None
        run_dir = Path(done["result"]["run_dir"])
        assert run_dir.parent == live_server.data_dir.resolve() / "runs"
        assert (run_dir / "model.onnx").is_file() and (run_dir / "card.json").is_file()
        card = read_artifact(run_dir).card
        assert card.model_id == done["result"]["model_id"] and card.architecture == "linear"
        assert done["result"]["metrics"]["epochs_run"] == 2
        assert client.get(f"/api/jobs/{job_id}/log").status_code == 200
        assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 409

        # The queued job starts once the first ends; cancel it mid-training: its process group is gone.
        seen = _poll(client, long["job_id"], {"running"}, timeout_s=20)
        _poll_training(client, long["job_id"])
        pid = live_server.app.state.db.get_job(long["job_id"]).pid
        assert pid is not None and _alive(pid)
        assert client.post(f"/api/jobs/{long['job_id']}/cancel").status_code == 200
        final = _poll(client, long["job_id"], {"succeeded", "failed", "cancelled"}, timeout_s=20)[-1]
        assert final["status"] == "cancelled" and final["error"] == "cancelled by the operator"
        assert not _alive(pid)
        listed = [j["job_id"] for j in client.get("/api/jobs").json()]
        assert listed == [long["job_id"], job_id]  # newest first
        assert client.get("/api/jobs/job-missing").status_code == 404


def _poll_training(client: httpx.Client, job_id: str, timeout_s: float = 60) -> None:
    """Until the job reports its first epoch (the trainer process is really training)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get(f"/api/jobs/{job_id}").json()["progress"]["phase"] == "training":
            return
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} never started training")


def test_job_routes_need_the_operator_token(live_server: LiveServer) -> None:
    for method, path in (
        ("GET", "/api/jobs"),
        ("POST", "/api/jobs"),
        ("GET", "/api/jobs/x"),
        ("GET", "/api/jobs/x/log"),
        ("POST", "/api/jobs/x/cancel"),
    ):
        r = httpx.request(method, f"{live_server.base_url}{path}", headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401, (method, path)
    schema = httpx.get(f"{live_server.base_url}/openapi.json").json()
    assert {"/api/jobs", "/api/jobs/{job_id}", "/api/jobs/{job_id}/log", "/api/jobs/{job_id}/cancel"} <= set(
        schema["paths"]
    )


@pytest.mark.slow
def test_a_session_tagged_slow_trains_through_a_job_and_evaluate_accepts_its_run(
    live_server: LiveServer, sim_frames: list[dict[str, Any]]
) -> None:
    slow = _record(live_server, sim_frames, tags=["slow"])
    fast = _record(live_server, sim_frames[:60], speed_label="fast")  # novel-speed data for evaluate
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers, timeout=10) as client:
        # untagged and unlabelled so far: nothing to select, and a run without a speed label
        r = client.post("/api/jobs", json={"tags": ["wet"], "epochs": 2})
        assert r.status_code == 422 and "tag 'wet'" in r.json()["detail"]
        r = client.patch(f"/api/sessions/{slow}", json={"speed_label": "slow"})
        assert r.status_code == 200 and r.json()["tags"] == ["slow"]
        r = client.post("/api/jobs", json={"tags": ["slow"], "session_ids": [fast], "epochs": 2})
        assert r.status_code == 422 and "disagree on their speed label" in r.json()["detail"], r.text
        r = client.post("/api/jobs", json={"tags": ["slow"], "speed": "fast", "epochs": 2})
        assert r.status_code == 422 and "sessions say otherwise" in r.json()["detail"], r.text

        job = client.post("/api/jobs", json={"kind": "train", "tags": ["slow"], "epochs": 2, "seed": 1})
        assert job.status_code == 201, job.text
        params = job.json()["params"]
        assert params["session_ids"] == [slow] and params["tags"] == ["slow"] and params["speed"] == "slow"
        done = _poll(client, job.json()["job_id"], {"succeeded", "failed", "cancelled"}, timeout_s=120)[-1]
        assert done["status"] == "succeeded", client.get(f"/api/jobs/{done['job_id']}/log").json()["text"]
    run_dir = Path(done["result"]["run_dir"])
    card = json.loads((run_dir / "card.json").read_text())
    assert card["speed"] == "slow" and card["training_data_ids"] == [f"session:{slow}"]
    fast_dir = live_server.data_dir / "sessions" / fast
    out = subprocess.run(
        [sys.executable, "-m", "drivelab", "evaluate", str(run_dir), "--data", f"fast={fast_dir}", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    speeds = {row["validation data speed"] for row in json.loads(out.stdout)["rows"]}
    assert {"slow", "fast"} <= speeds, out.stdout  # same-speed (its validation fold) and novel-speed rows
