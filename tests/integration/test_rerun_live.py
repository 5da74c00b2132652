"""The Rerun bridge on a real server: what it logs (read back from the .rrd it also writes), that a stalled or
absent viewer costs the cars nothing, and the endpoint's safety (busy ports, non-loopback binds)."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from drivelab.core import wire
from drivelab.core.events import EventKind, EventSource
from server.rerun_viewer import RerunExposureError, RerunPortError, RerunViewerProcess, check_rerun_exposure
from tests.integration.conftest import REPO, LiveServer
from tests.rrd_helpers import read_rrd
from tests.wire_car import WireCar

RERUN_ON = {"rerun_enabled": True, "rerun_grpc_port": 0, "rerun_web_port": 0}


def _jpeg(i: int) -> bytes:
    img = np.full((120, 160, 3), (i * 7) % 255, dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return bytes(buf.tobytes())


def _rerun(server: LiveServer) -> dict:
    r = httpx.get(f"{server.base_url}/api/rerun", headers=server.headers, timeout=10)
    assert r.status_code == 200, r.text
    return dict(r.json())


def _wait(what: str, ready: Callable[[], bool], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not ready():
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
        time.sleep(0.05)


def test_rerun_is_off_by_default_and_says_how_to_turn_it_on(live_server: LiveServer) -> None:
    info = _rerun(live_server)
    assert info["enabled"] is False and info["viewer_url"] is None
    assert "drivelab server --rerun" in info["detail"] and "DRIVELAB_RERUN_ENABLED=1" in info["detail"]
    assert httpx.get(f"{live_server.base_url}/api/rerun", timeout=10).status_code == 401


def test_bridge_logs_each_frame_and_event_of_a_car(
    server_factory: Callable[..., LiveServer], tmp_path: Path
) -> None:
    save = tmp_path / "rrd"
    server = server_factory(**RERUN_ON, rerun_save_dir=save)
    frames = [
        {"seq": i, "capture_time": 100.0 + 0.05 * i, "steering": round(0.02 * i - 0.5, 3), "throttle": 0.3,
         "pilot_steering": round(0.01 * i, 3), "label": round(-0.01 * i, 3), "speed": 1.0 + 0.01 * i,
         "compute_ms": 2.0 + i % 3, "latency_ms": 40.0 + i % 5}
        for i in range(1, 41)
    ]  # fmt: skip

    async def run() -> str:
        async with WireCar(server.car_url("car-r"), "car-r") as car:
            for f in frames:
                seq = int(f["seq"])
                await car.send_frame(seq, _jpeg(seq), **{k: v for k, v in f.items() if k != "seq"})
                if seq == 20:
                    await car.send_event(
                        EventKind.LAP, source=EventSource.SIM, seq=20, lap=1, lap_time_s=12.5
                    )
            await car.wait_acked(40)
            async with httpx.AsyncClient(base_url=server.base_url, headers=server.headers, timeout=10) as c:
                r = await c.post("/api/cars/car-r/commands", json={"kind": "set_mode", "mode": "teacher"})
                assert r.json()["status"] == "acked", r.text
            return car.boot_id

    boot = asyncio.run(run())
    _wait("logged frames", lambda: _rerun(server)["stats"]["logged_events"] >= 2)
    info = _rerun(server)
    port = server.base_url.rsplit(":", 1)[1]
    assert info["enabled"] and info["viewer_running"] and info["rerun_version"] == "0.46.1"
    (car,) = info["cars"]
    assert car["car_id"] == "car-r" and car["recording_id"] == f"car-r-{boot}" and car["frames"] == 40
    assert info["stats"]["dropped_frames"] == 0 and info["stats"]["failures"] == 0
    # The viewer URL is the page's host (here 127.0.0.1) with the viewer's ports, never the server's port.
    web = info["viewer_url"].split("/?")[0]
    assert web.startswith("http://127.0.0.1:") and not web.endswith(f":{port}")
    assert info["grpc_url"].startswith("rerun+http://127.0.0.1:") and info["grpc_url"].endswith("/proxy")
    assert httpx.get(web, timeout=10).status_code == 200  # the web viewer itself answers
    server.stop()  # the lifespan ends each recording: the file gets its footer

    contents = read_rrd(save / f"car-r-{boot}.rrd")
    assert (contents.application_id, contents.recording_id) == ("drivelab", f"car-r-{boot}")
    assert contents.blueprints == 1
    for entity, field in [("steering/applied", "steering"), ("steering/pilot", "pilot_steering"),
                          ("steering/label", "label"), ("throttle/applied", "throttle"), ("speed", "speed"),
                          ("latency/compute_ms", "compute_ms"),
                          ("latency/capture_to_actuation_ms", "latency_ms")]:  # fmt: skip
        got = contents.series(entity)
        assert [seq for seq, _ in got] == [f["seq"] for f in frames], entity
        assert [v for _, v in got] == pytest.approx([f[field] for f in frames]), entity
    camera = contents.temporal["camera"]
    assert [r.times["frame"] for r in camera] == list(range(1, 41))
    assert camera[4].times["capture_time"] == pytest.approx(100.25)
    texts = {r.values["TextLog:text"][0].split()[0]: r for r in contents.texts()}
    assert texts["lap"].times["frame"] == 20  # on the frame it names
    assert "mode" in texts and "teacher" in texts["mode"].values["TextLog:text"][0]
    # a server-made event without a frame sits at the car's newest logged frame
    assert texts["mode"].times["frame"] == 40


def test_a_backlog_after_a_lone_frame_keeps_the_frame_order(tmp_path: Path) -> None:
    """Lone frames and backlogs, one after the other, reach the file in frame order. (When a lone frame went
    row-wise through the SDK's batcher, held up to its flush tick, and a backlog column-wise straight to the
    sinks, the backlog overtook the frame before it: frame 1's rows landed after frame 40's.)"""
    from drivelab.core.wire import FrameHeader
    from server.rerun_bridge import RerunBridge

    bridge = RerunBridge(None, lambda car_id: None, save_dir=tmp_path)
    bridge.start()
    try:
        for first, last in ((1, 1), (2, 40), (41, 41), (42, 60)):
            for seq in range(first, last + 1):
                header = FrameHeader(
                    seq=seq, capture_time=0.05 * seq, steering=0.1, throttle=0.2, mode="user"
                )
                bridge.offer_frame("car-o", "b", header, _jpeg(seq))
            _wait("logged frames", lambda: bridge.logged_frames >= last)  # noqa: B023 (waited on here)
    finally:
        bridge.stop()
    contents = read_rrd(tmp_path / "car-o-b.rrd")
    assert [r.times["frame"] for r in contents.temporal["camera"]] == list(range(1, 61))
    assert [r.times["frame"] for r in contents.temporal["steering/applied"]] == list(range(1, 61))


def test_frames_offered_while_the_thread_logs_are_each_logged_once(tmp_path: Path) -> None:
    """Frames (and an event) offered in bursts, some while a round runs, some while it gathers: all are logged
    without a further wake-up, each frame reaches the file exactly once, in order, and the event sits on the
    frame it names."""
    from drivelab.core.events import Event
    from drivelab.core.wire import FrameHeader
    from server.rerun_bridge import RerunBridge

    bridge = RerunBridge(None, lambda car_id: None, save_dir=tmp_path)
    bridge.start()
    jpeg = _jpeg(1)
    try:
        for seq in range(1, 301):
            header = FrameHeader(seq=seq, capture_time=0.05 * seq, steering=0.1, throttle=0.2, mode="user")
            bridge.offer_frame("car-b", "b", header, jpeg)
            if seq == 150:
                bridge.offer_event(
                    "car-b", "b", Event(kind=EventKind.NOTE, source=EventSource.OPERATOR, seq=150)
                )
            if seq % 7 == 0:
                time.sleep(0.003 * (seq % 5))  # now inside a round, now inside the gathering wait
        _wait("every frame logged", lambda: bridge.logged_frames >= 300)  # a lost wake-up stalls here
    finally:
        bridge.stop()
    assert (bridge.logged_frames, bridge.logged_events, bridge.dropped_frames, bridge.failures) == (
        300,
        1,
        0,
        0,
    )
    contents = read_rrd(tmp_path / "car-b-b.rrd")
    assert [r.times["frame"] for r in contents.temporal["camera"]] == list(range(1, 301))
    (note,) = contents.texts()
    assert note.times["frame"] == 150


def test_a_stalled_then_absent_viewer_costs_the_car_nothing(
    server_factory: Callable[..., LiveServer],
) -> None:
    server = server_factory(**RERUN_ON, rerun_queue_frames=50)
    service = server.app.state.rerun
    jpeg = _jpeg(1) * 1  # ~1 KB; 400 frames/s below keep the bridge and the stalled proxy busy
    heartbeats: list[float] = []

    def on_message(msg: wire.ServerMessage, t: float) -> None:
        if isinstance(msg, wire.Heartbeat):
            heartbeats.append(t)

    async def drive(car: WireCar, first: int, seconds: float) -> int:
        seq, t_end = first, time.monotonic() + seconds
        while time.monotonic() < t_end:
            await car.send_frame(seq, jpeg, steering=0.1)
            seq += 1
            await asyncio.sleep(0.0025)
        await car.wait_acked(seq - 1)
        return seq

    async def run() -> None:
        async with WireCar(server.car_url("car-s"), "car-s", on_message=on_message) as car:
            seq = await drive(car, 1, 1.0)
            os.kill(service.viewer.proc.pid, signal.SIGSTOP)  # a viewer that stopped reading
            try:
                heartbeats.clear()
                seq = await drive(car, seq, 3.0)
                stalled = list(heartbeats)
            finally:
                os.kill(service.viewer.proc.pid, signal.SIGCONT)
            gaps = np.diff(stalled)
            assert len(stalled) >= 25 and gaps.max() < 0.25, f"heartbeat gaps {gaps.max():.3f} s"
            service.viewer.proc.kill()  # and one that is gone
            service.viewer.proc.wait(5)
            heartbeats.clear()
            await drive(car, seq, 1.5)
            assert np.diff(heartbeats).max() < 0.25

    asyncio.run(run())
    info = _rerun(server)
    assert info["viewer_running"] is False and "exited" in info["detail"]
    stats = info["stats"]
    assert stats["queue_depth"] <= stats["queue_capacity"] == 50
    t0 = time.monotonic()
    server.stop()
    assert time.monotonic() - t0 < 15  # ending the recordings does not hang on the dead viewer


def test_busy_rerun_ports_fail_loudly() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        for grpc, web, setting in (
            (port, 0, "DRIVELAB_RERUN_GRPC_PORT"),
            (0, port, "DRIVELAB_RERUN_WEB_PORT"),
        ):
            viewer = RerunViewerProcess("127.0.0.1", grpc, web)
            with pytest.raises(RerunPortError, match=f"port {port} on 127.0.0.1 is already in use") as err:
                viewer.start()
            assert f"{setting}={port + 1}" in str(err.value) and viewer.proc is None  # nothing was started


def test_server_with_rerun_on_a_busy_port_exits_before_printing_a_url(tmp_path: Path) -> None:
    with socket.socket() as busy, socket.socket() as free:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        free.bind(("127.0.0.1", 0))
        port, server_port = busy.getsockname()[1], free.getsockname()[1]
        free.close()
        cmd = [sys.executable, "-m", "drivelab.cli", "server", "--port", str(server_port), "--rerun",
               "--rerun-grpc-port", str(port), "--data-dir", str(tmp_path)]  # fmt: skip
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"Rerun gRPC port {port} on 127.0.0.1 is already in use" in out.stderr
    assert "http://" not in out.stdout and "token" not in out.stdout


def test_non_loopback_rerun_is_refused_unless_the_operator_opts_in(tmp_path: Path) -> None:
    with pytest.raises(RerunExposureError, match="no authentication"):
        check_rerun_exposure("0.0.0.0", allow_remote=False)
    with pytest.raises(RerunExposureError):
        check_rerun_exposure("192.168.1.20", allow_remote=False)
    assert check_rerun_exposure("127.0.0.1", allow_remote=False) == []
    assert check_rerun_exposure("::1", allow_remote=False) == []
    (warning,) = check_rerun_exposure("0.0.0.0", allow_remote=True)
    assert "without authentication" in warning
    # `drivelab server --host 0.0.0.0 --rerun` refuses before it listens anywhere
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        server_port = free.getsockname()[1]
    cmd = [sys.executable, "-m", "drivelab.cli", "server", "--host", "0.0.0.0", "--port", str(server_port),
           "--rerun", "--data-dir", str(tmp_path)]  # fmt: skip
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "refusing to serve Rerun on 0.0.0.0" in out.stderr, out.stderr
    assert "DRIVELAB_RERUN_ALLOW_REMOTE=1" in out.stderr


def test_a_port_taken_after_the_check_is_not_mistaken_for_the_viewer(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The check-then-start race: another program binds a port between the check and the child's bind. Its
    listener answers connects, but it is not the viewer: start must wait for the child's own sockets."""
    import server.rerun_viewer as rv

    fake = (
        tmp_path / "rerun"
    )  # a viewer that never comes up on its ports (as rerun does when a port is taken)
    fake.write_text("#!/bin/sh\nsleep 1\necho 'Address already in use (os error 98)'\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(rv, "rerun_cli", lambda: fake)
    monkeypatch.setattr(rv, "rerun_port_problem", lambda *a: None)  # the check passed a moment ago
    with socket.socket() as grpc, socket.socket() as web:
        for s in (grpc, web):
            s.bind(("127.0.0.1", 0))
            s.listen()
        viewer = RerunViewerProcess("127.0.0.1", grpc.getsockname()[1], web.getsockname()[1])
        with pytest.raises(RerunPortError, match=r"exited .* Address already in use"):
            viewer.start()
    assert viewer.proc is None and viewer.endpoint is None


def test_the_proxy_lets_the_viewer_page_in_however_the_browser_names_the_server() -> None:
    """Rerun's gRPC proxy allows cross-origin reads only from http://localhost and http://127.0.0.1 pages; a
    dashboard opened as http://lab-laptop:8000 (a bind beyond loopback) embeds http://lab-laptop:WEB, whose
    viewer must still read http://lab-laptop:GRPC/proxy (and [::1] pages on a ::1 bind)."""
    from server.rerun_viewer import viewer_origins

    assert viewer_origins("127.0.0.1", 9090) == []  # Rerun's default covers loopback by name and address
    assert viewer_origins("::1", 9090) == ["http://[::1]:9090"]
    assert viewer_origins("0.0.0.0", 9090) == ["http://*:9090"]
    viewer = RerunViewerProcess("0.0.0.0", 0, 0)
    endpoint = viewer.start()
    try:

        def allowed(origin: str) -> str | None:
            r = httpx.options(
                f"http://127.0.0.1:{endpoint.grpc_port}/proxy/rerun.redap.v1alpha1.MessageProxyService/x",
                headers={"Origin": origin, "Access-Control-Request-Method": "POST"},
                timeout=10,
            )
            return r.headers.get("access-control-allow-origin")

        web = endpoint.web_port
        assert allowed(f"http://lab-laptop:{web}") == f"http://lab-laptop:{web}"
        assert allowed(f"http://192.168.1.20:{web}") == f"http://192.168.1.20:{web}"
        assert allowed(f"http://elsewhere:{web + 1}") is None  # only the viewer's own page
        assert "url=rerun%2Bhttp%3A%2F%2Flab-laptop%3A" in endpoint.viewer_url("lab-laptop")
    finally:
        viewer.stop()


def test_ended_car_boots_free_their_recordings(tmp_path: Path) -> None:
    """Each car boot is its own recording; an ended one must be freed. The SDK keeps every recording (and
    the blueprint stream of every set_sinks) until a cleanup sweep: without the reaper (drivelab.viz.layout's
    release) and its own blueprint stream, each boot left 4 threads and ~1.5 MB behind for ever (1,200 threads
    after 300 boots)."""
    from drivelab.core.wire import FrameHeader
    from drivelab.viz import layout
    from server.rerun_bridge import RerunBridge

    def threads() -> int:
        return len(os.listdir("/proc/self/task"))

    viewer = RerunViewerProcess("127.0.0.1", 0, 0)
    endpoint = viewer.start()
    bridge = RerunBridge(endpoint.grpc_url, lambda car_id: None, save_dir=tmp_path)
    bridge.start()
    try:

        def boot(k: int) -> None:
            for seq in range(1, 4):
                header = FrameHeader(
                    seq=seq, capture_time=0.05 * seq, steering=0.1, throttle=0.2, mode="teacher"
                )
                bridge.offer_frame("car-b", f"boot{k}", header, _jpeg(seq))
            _wait("logged boot", lambda: bridge.logged_frames >= 3 * (k + 1))

        sweeps = layout.REAPER.sweeps  # one reaper per process: count from here
        boot(0)
        boot(1)
        _wait("a sweep", lambda: layout.REAPER.sweeps > sweeps)
        before = threads()
        for k in range(2, 22):
            boot(k)
        # the reaper frees ended boots in the background: the thread count comes back (without it, +80)
        _wait("ended boots freed", lambda: threads() - before < 10, 10)
    finally:
        bridge.stop()
        viewer.stop()
    # every ended boot's file still got its footer and its blueprint
    contents = read_rrd(tmp_path / "car-b-boot5.rrd")
    assert contents.blueprints == 1 and len(contents.temporal["camera"]) == 3
