"""The car agent against the real server: streaming the simulated car, commands with acks, spool replay."""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from typing import Any

import httpx
import pytest

from drivelab.sim import SimConfig, make_sim
from tests.unit.car.carside import FakeBackend
from tests.unit.car.harness import SteadyTeacher, car_public, car_running, command, wait_until


def frames_of(server: Any, session_id: str) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    while True:
        r = httpx.get(
            f"{server.base_url}/api/sessions/{session_id}/frames",
            params={"offset": len(out), "limit": 500},
            headers=server.headers,
            timeout=10,
        )
        r.raise_for_status()
        page = r.json()["frames"]
        if not page:
            return out
        out += page


def test_simulated_car_streams_teacher_labels_pose_and_latency(live_server: Any) -> None:
    sim = make_sim(SimConfig(), realtime=True)
    with car_running(
        live_server.base_url,
        live_server.car_token("sim-7"),
        sim.backend,
        car_id="sim-7",
        backend="sim",
        mode="teacher",
        armed_at_start=True,
        teacher=sim.teacher,
        label_from_teacher=True,
    ):
        car = wait_until(
            lambda: (
                (c := car_public(live_server.base_url, live_server.headers, "sim-7")) and c["connected"] and c
            ),
            what="car connected",
        )
        track = httpx.get(f"{live_server.base_url}/api/cars/sim-7/track", headers=live_server.headers)
        assert track.status_code == 200, track.text
        r = httpx.post(
            f"{live_server.base_url}/api/sessions", json={"car_id": "sim-7"}, headers=live_server.headers
        )
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        wait_until(
            lambda: (
                (car_public(live_server.base_url, live_server.headers, "sim-7") or {})
                .get("recording", {})
                .get("frames", 0)
                >= 30
            ),
            what="30 recorded frames",
        )
        httpx.post(
            f"{live_server.base_url}/api/sessions/{sid}/stop", headers=live_server.headers
        ).raise_for_status()
    assert car["backend"] == "sim" and car["mode"] == "teacher"
    frames = frames_of(live_server, sid)
    assert len(frames) >= 30
    seqs = [f["seq"] for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # contiguous, no duplicates
    last = frames[-1]
    assert last["mode"] == "teacher" and last["label"] is not None and last["label"] == last["pilot_steering"]
    assert last["pose"] is not None and last["speed"] is not None
    assert last["latency_ms"] is not None and 0.0 <= last["latency_ms"] < 100.0
    assert last["throttle"] > 0.0  # armed: the teacher drives
    gaps = sorted(b["capture_time"] - a["capture_time"] for a, b in itertools.pairwise(frames))
    assert 0.04 < gaps[len(gaps) // 2] < 0.06  # 20 Hz on the car clock
    offsets = [f["wall_time"] - f["capture_time"] for f in frames]
    assert max(offsets) - min(offsets) < 0.05  # one clock-offset estimate maps car time to wall time
    # The track outline for maps: the simulator's centreline every ~5 cm, in the frame the poses are in.
    outline = track.json()
    assert outline["name"] == "tartu17" and outline["width_m"] == 0.75
    pts = outline["centreline"]
    spacing = [math.dist(a, b) for a, b in itertools.pairwise([*pts, pts[0]])]
    assert 300 <= len(pts) <= 400 and max(spacing) < 0.06  # the 17 m track
    for f in frames:
        x, y, _ = f["pose"]
        assert min(math.dist((x, y), p) for p in pts) < outline["width_m"] / 2  # the car is on the track


def test_commands_round_trip_with_acks(live_server: Any) -> None:
    backend = FakeBackend()
    with car_running(
        live_server.base_url, live_server.car_token("car-c"), backend, car_id="car-c", teacher=SteadyTeacher()
    ):
        wait_until(
            lambda: (car_public(live_server.base_url, live_server.headers, "car-c") or {}).get("connected"),
            what="connected",
        )
        base, hdr = live_server.base_url, live_server.headers
        assert command(base, hdr, "car-c", {"kind": "set_throttle", "throttle": 0.25})["status"] == "acked"
        assert command(base, hdr, "car-c", {"kind": "set_trim", "steering_trim": 0.03})["status"] == "acked"
        assert (
            command(base, hdr, "car-c", {"kind": "set_delay", "artificial_delay_ms": 50})["status"] == "acked"
        )
        refused = httpx.post(
            f"{base}/api/cars/car-c/commands",
            json={"kind": "set_mode", "mode": "pilot"},
            headers=hdr,
            timeout=10,
        )
        assert refused.status_code == 409 and "model" in refused.json()["detail"], refused.text
        assert refused.json()["command_id"]
        assert command(base, hdr, "car-c", {"kind": "set_mode", "mode": "teacher"})["status"] == "acked"
        assert command(base, hdr, "car-c", {"kind": "arm"})["status"] == "acked"
        wait_until(lambda: backend.last().throttle > 0, what="driving")
        assert backend.last().steering == pytest.approx(0.23)  # trim added at the actuators
        car = wait_until(
            lambda: (
                (c := car_public(base, hdr, "car-c")) and c["armed"] and c["artificial_delay_ms"] == 50 and c
            ),
            what="car state on the server",
        )
        assert car["throttle"] == 0.25 and car["steering_trim"] == 0.03 and car["mode"] == "teacher"
        r = httpx.post(f"{base}/api/cars/car-c/estop", headers=hdr, timeout=10)
        assert r.json()["status"] == "acked"
        assert backend.last().throttle == 0.0  # stopped by the time the ack came back
        bad = httpx.post(
            f"{base}/api/cars/car-c/commands", json={"kind": "set_throttle", "throttle": "fast"}, headers=hdr
        )
        assert bad.status_code == 422


def test_spool_replays_across_dropped_links_with_no_loss_and_no_duplicates(live_server: Any) -> None:
    backend = FakeBackend()
    with car_running(
        live_server.base_url, live_server.car_token("car-s"), backend, car_id="car-s", teacher=SteadyTeacher()
    ) as agent:
        base, hdr = live_server.base_url, live_server.headers
        wait_until(lambda: (car_public(base, hdr, "car-s") or {}).get("connected"), what="connected")
        r = httpx.post(f"{base}/api/sessions", json={"car_id": "car-s"}, headers=hdr)
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        first = agent.link.stats.connects
        held: list[int] = []
        for i in range(3):  # the Wi-Fi drops three times while recording, for 0.3 s each
            up = first + i

            def link_up(up: int = up) -> bool:
                return agent.link.connected and agent.link.stats.connects == up

            wait_until(link_up, what="link up")
            n = agent.spool.stats().added

            def more_frames(n: int = n) -> bool:
                return agent.spool.stats().added >= n + 10

            wait_until(more_frames, what="ten more frames")
            agent.link.drop_connection(hold_s=0.3)
            wait_until(lambda: not agent.link.connected, what="link down")
            wait_until(lambda: len(agent.spool) >= 4, what="frames spooled while off the air")
            held.append(len(agent.spool))
        wait_until(
            lambda: agent.link.stats.connects == first + 3 and agent.link.connected, what="reconnected"
        )
        n = agent.spool.stats().added
        wait_until(lambda: agent.spool.stats().acked_upto >= n + 5, what="acks after the last drop")
        httpx.post(f"{base}/api/sessions/{sid}/stop", headers=hdr).raise_for_status()
    assert agent.spool.stats().dropped == 0
    frames = frames_of(live_server, sid)
    seqs = [f["seq"] for f in frames]
    assert len(seqs) == len(set(seqs))  # the server dropped the replayed duplicates
    assert seqs == list(range(seqs[0], seqs[-1] + 1))  # and lost nothing in between
    assert len(seqs) >= 35
    assert {f["segment"] for f in frames} == {agent.boot_id}
    assert min(held) >= 4  # each outage left frames in the spool, and all of them reached the session


def test_drivelab_car_command_streams_the_simulated_car(live_server: Any) -> None:
    """`drivelab car --backend sim` as its own process: the same path as a real car."""
    env = {**os.environ, "DRIVELAB_CAR_TOKEN": live_server.car_token("sim-cli")}
    cmd = [sys.executable, "-m", "drivelab", "car", "--server", live_server.base_url, "--backend", "sim"]
    cmd += ["--car-id", "sim-cli", "--max-frames", "40", "--json"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    assert figures["frames"] == 40 and figures["pilot_errors"] == 0
    assert figures["spool"]["dropped"] == 0 and figures["spool"]["held"] == 0  # every frame acknowledged
    car = car_public(live_server.base_url, live_server.headers, "sim-cli")
    assert car is not None and car["backend"] == "sim" and car["last_seq"] == 40


def test_drivelab_car_refuses_a_missing_token(live_server: Any) -> None:
    env = {k: v for k, v in os.environ.items() if k != "DRIVELAB_CAR_TOKEN"}
    cmd = [sys.executable, "-m", "drivelab", "car", "--server", live_server.base_url]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 2 and "--token" in out.stderr


def test_drivelab_car_starts_in_a_pilot_mode_with_its_model(live_server: Any, tmp_path: Any) -> None:
    """`--model M --mode pilot_steering` used to exit 2: the mode was set before the model was loaded."""
    from tests.unit.car.onnx_models import card_for, mean_model

    model = mean_model("NHWC", 1, 120, 160)
    (tmp_path / "model.onnx").write_bytes(model)
    (tmp_path / "card.json").write_text(json.dumps(card_for(model, model_id="m-cli")))
    env = {**os.environ, "DRIVELAB_CAR_TOKEN": live_server.car_token("sim-m")}
    base = [sys.executable, "-m", "drivelab", "car", "--server", live_server.base_url, "--backend", "sim"]
    cmd = [*base, "--car-id", "sim-m", "--max-frames", "20", "--json", "--model", str(tmp_path)]
    out = subprocess.run(
        [*cmd, "--mode", "pilot_steering"], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    car = car_public(live_server.base_url, live_server.headers, "sim-m")
    assert car is not None and car["mode"] == "pilot_steering" and car["model_id"] == "m-cli"
    no_model = [*base, "--car-id", "sim-n", "--max-frames", "5", "--mode", "pilot"]
    out = subprocess.run(no_model, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "model" in out.stderr
