"""Record jobs and adoption against a real server (uvicorn on 127.0.0.1, SQLite in tmp_path, real files).

A record job runs `drivelab sim record` as a subprocess into the server's sessions folder; when it ends the
server registers the session, which is then served like any live recording. Folders without a row are
adopted at start-up and on POST /api/sessions/adopt; folders that are not sessions are reported.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from drivelab.sim.record import RecordPlan, record_session
from tests.integration.conftest import LiveServer


def _wait_job(server: LiveServer, job_id: str, timeout_s: float = 90.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = httpx.get(f"{server.base_url}/api/jobs/{job_id}", headers=server.headers, timeout=10).json()
        if job["status"] not in ("queued", "running"):
            return job
        assert time.monotonic() < deadline, f"job still {job['status']}: {job}"
        time.sleep(0.1)


def test_a_record_job_makes_a_registered_session(live_server: LiveServer) -> None:
    body = {"kind": "record", "laps": 1, "speed": "expert", "tags": ["fast"], "speed_label": "fast"}
    r = httpx.post(f"{live_server.base_url}/api/jobs", json=body, headers=live_server.headers, timeout=10)
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["kind"] == "record" and created["params"]["laps"] == 1
    job = _wait_job(live_server, created["job_id"])
    assert job["status"] == "succeeded", job
    result = job["result"]
    assert result["laps"] == 1 and result["completed"] and result["frames"] > 150
    assert job["progress"]["phase"] == "finished" and job["progress"]["frames"] == result["frames"]
    sid = result["session_id"]

    sessions = httpx.get(f"{live_server.base_url}/api/sessions", headers=live_server.headers, timeout=10)
    row = next(s for s in sessions.json() if s["session_id"] == sid)
    assert (row["status"], row["source"], row["frame_count"]) == ("stopped", "sim", result["frames"])
    assert (row["tags"], row["speed_label"], row["track"], row["mode"]) == (
        ["fast"],
        "fast",
        "tartu17",
        "teacher",
    )
    assert row["duration_s"] > 8.0  # one ~8.3 s lap in capture time
    frames = httpx.get(
        f"{live_server.base_url}/api/sessions/{sid}/frames",
        params={"limit": 10},
        headers=live_server.headers,
        timeout=10,
    ).json()
    assert frames["total"] == result["frames"] and len(frames["frames"]) == 10
    assert all(f["label"] == f["steering"] and f["mode"] == "teacher" for f in frames["frames"])
    jpg = httpx.get(f"{live_server.base_url}/api/sessions/{sid}/frames/5.jpg", headers=live_server.headers)
    assert jpg.status_code == 200 and jpg.content[:2] == b"\xff\xd8"
    events = httpx.get(
        f"{live_server.base_url}/api/sessions/{sid}/events",
        params={"kind": "lap"},
        headers=live_server.headers,
        timeout=10,
    ).json()
    assert [(e["lap"], e["source"]) for e in events["events"]] == [(1, "sim")]


def test_bad_record_requests_get_a_clear_4xx(live_server: LiveServer) -> None:
    url, h = f"{live_server.base_url}/api/jobs", live_server.headers
    bad: list[tuple[dict[str, Any], str]] = [
        ({"kind": "record"}, "exactly one of laps or seconds"),
        ({"kind": "record", "laps": 1, "seconds": 3}, "exactly one of laps or seconds"),
        ({"kind": "record", "laps": 1, "mode": "pilot"}, "model_job_id"),
        ({"kind": "record", "laps": 1, "track": "../etc"}, "track"),
        ({"kind": "record", "laps": 0}, "laps"),
        ({"kind": "record", "laps": 1, "tags": ["Bad Tag"]}, "tags"),
        ({"kind": "record", "laps": 1, "warp": 9}, "warp"),
        ({"kind": "teleport", "laps": 1}, "kind"),
        ({"kind": "record", "laps": 1, "seed": "5"}, "seed"),  # strict: "5", true, "yes" are not values
        ({"kind": "record", "laps": 1, "seed": True}, "seed"),
        ({"kind": "record", "laps": 1, "delay_ms": "100"}, "delay_ms"),
        ({"kind": "record", "laps": 1, "pipelined": "yes"}, "pipelined"),
        ({"kind": "record", "laps": 1, "throttle": 0.5}, "ignores it"),  # the teacher drives its own speed
    ]
    for body, word in bad:
        r = httpx.post(url, json=body, headers=h, timeout=10)
        assert r.status_code == 422, (body, r.text)
        assert word in json.dumps(r.json()), (body, r.json())
    r = httpx.post(
        url,
        json={"kind": "record", "laps": 1, "mode": "pilot_steering", "model_job_id": "job-nope"},
        headers=h,
        timeout=10,
    )
    assert r.status_code == 422 and "no training job job-nope" in r.json()["detail"]
    assert httpx.post(url, json={"kind": "record", "laps": 1}, timeout=10).status_code == 401
    assert httpx.get(url, headers=h, timeout=10).json() == []  # nothing was queued


def test_adoption_registers_sessions_and_reports_broken_folders(
    server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    data = tmp_path / "data"
    sessions = data / "sessions"
    early = record_session(sessions, RecordPlan(seconds=1.0), session_id="early")
    server = server_factory(data_dir=data)
    listed = httpx.get(f"{server.base_url}/api/sessions", headers=server.headers, timeout=10).json()
    assert [(s["session_id"], s["frame_count"]) for s in listed] == [("early", early.frames)]  # at start-up

    late = record_session(sessions, RecordPlan(seconds=0.5), session_id="late")
    (sessions / "junk").mkdir()
    (sessions / "junk" / "session.json").write_text("{not json")
    (sessions / "empty").mkdir()
    (sessions / ".rec-s-killed").mkdir()
    (sessions / "README.txt").write_text("plain files are ignored")
    r = httpx.post(f"{server.base_url}/api/sessions/adopt", headers=server.headers, timeout=30)
    assert r.status_code == 200, r.text
    report = r.json()
    assert [(s["session_id"], s["frame_count"], s["status"]) for s in report["adopted"]] == [
        ("late", late.frames, "stopped")
    ]
    problems = {p["folder"]: p["detail"] for p in report["problems"]}
    assert set(problems) == {"junk", "empty", ".rec-s-killed"}
    assert "unreadable" in problems["junk"] and "missing session.json" in problems["empty"]
    assert "unfinished" in problems[".rec-s-killed"]
    frames = httpx.get(f"{server.base_url}/api/sessions/late/frames", headers=server.headers, timeout=10)
    assert frames.json()["total"] == late.frames == 10

    again = httpx.post(f"{server.base_url}/api/sessions/adopt", headers=server.headers, timeout=30).json()
    assert again["adopted"] == [] and len(again["problems"]) == 3  # nothing twice; still reported
    assert (sessions / "junk" / "session.json").read_text() == "{not json"  # left as it was
    assert httpx.post(f"{server.base_url}/api/sessions/adopt", timeout=10).status_code == 401


def test_a_cancelled_record_job_keeps_its_frames_as_a_session(live_server: LiveServer) -> None:
    url, h = f"{live_server.base_url}/api/jobs", live_server.headers
    job = httpx.post(url, json={"kind": "record", "seconds": 3600}, headers=h, timeout=10).json()
    deadline = time.monotonic() + 60
    while (
        httpx.get(f"{url}/{job['job_id']}", headers=h, timeout=10).json()["progress"].get("frames") or 0
    ) < 1:
        assert time.monotonic() < deadline, "the recording never reported a frame"
        time.sleep(0.1)
    assert httpx.post(f"{url}/{job['job_id']}/cancel", headers=h, timeout=10).status_code == 200
    done = _wait_job(live_server, job["job_id"])
    assert done["status"] == "cancelled" and "the frames recorded so far are session" in done["error"], done
    sid = done["error"].rsplit(" ", 1)[-1]
    row = httpx.get(f"{live_server.base_url}/api/sessions/{sid}", headers=h, timeout=10).json()
    assert row["status"] == "stopped" and 0 < row["frame_count"] < 72_000
    frames = httpx.get(f"{live_server.base_url}/api/sessions/{sid}/frames", headers=h, timeout=10).json()
    assert frames["total"] == row["frame_count"]
