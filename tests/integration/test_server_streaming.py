"""A car streams into a real server: recording reads back byte-identical, commands round-trip, viewers."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

import cv2
import httpx
import numpy as np
from websockets.asyncio.client import connect

from drivelab.core.recording import SessionReader
from drivelab.core.viewer import EventMessage, decode_viewer_frame, decode_viewer_server_message
from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar


def _jpegs(n: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        ok, buf = cv2.imencode(".jpg", img)
        assert ok
        out.append(buf.tobytes())
    return out


def test_session_records_frames_byte_identical(live_server: LiveServer) -> None:
    jpegs = _jpegs(40)
    h = live_server.headers

    async def run() -> str:
        async with WireCar(live_server.car_url("car-a"), "car-a") as car:
            await car.send_frame(0, jpegs[0])  # before recording: acked, not stored
            await car.wait_acked(0)
            async with httpx.AsyncClient(base_url=live_server.base_url, headers=h) as client:
                r = await client.post("/api/sessions", json={"car_id": "car-a"})
                assert r.status_code == 201, r.text
                sid = r.json()["session_id"]
                rec_cmd = await car.wait_command("record")
                assert rec_cmd.command == rec_cmd.command.model_copy(update={"on": True, "session_id": sid})
                for i, jpeg in enumerate(jpegs):
                    await car.send_frame(i + 1, jpeg, steering=0.01 * i, label=-0.5, pose=(1, 2, 3))
                await car.send_frame(5, jpegs[4])  # a replayed duplicate: acked, not stored twice
                await car.wait_acked(len(jpegs))
                cars = (await client.get("/api/cars")).json()
                assert cars[0]["recording"] == {"session_id": sid, "frames": 40}
                r = await client.post(f"/api/sessions/{sid}/stop")
                assert r.status_code == 200 and r.json()["frame_count"] == 40
            return str(sid)

    sid = asyncio.run(run())
    with httpx.Client(base_url=live_server.base_url, headers=h) as client:
        meta = client.get(f"/api/sessions/{sid}").json()
        assert meta["status"] == "stopped" and meta["car_id"] == "car-a" and meta["mode"] == "user"
        assert meta["throttle"] == 0.3 and meta["duration_s"] > 0
        page = client.get(f"/api/sessions/{sid}/frames", params={"offset": 10, "limit": 5}).json()
        assert page["total"] == 40 and [f["seq"] for f in page["frames"]] == [11, 12, 13, 14, 15]
        assert page["frames"][0]["steering"] == 0.1 and page["frames"][0]["pose"] == [1, 2, 3]
        r = client.get(f"/api/sessions/{sid}/frames/7.jpg")
        assert r.headers["content-type"] == "image/jpeg" and r.content == jpegs[7]
        assert client.get(f"/api/sessions/{sid}/frames/40.jpg").status_code == 404
        assert client.get(f"/api/sessions/{sid}/frames/-1.jpg").status_code == 422  # no wrap-around
    with SessionReader(live_server.data_dir / "sessions" / sid) as reader:
        assert [f.jpeg for f in reader] == jpegs
        assert [f.seq for f in reader] == list(range(1, 41))


def test_commands_round_trip_with_acks(live_server: LiveServer) -> None:
    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-b"), "car-b") as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            await car.wait_registered()
            r = await client.post("/api/cars/car-b/commands", json={"kind": "set_mode", "mode": "teacher"})
            assert r.json()["status"] == "acked", r.text
            r = await client.post("/api/cars/car-b/commands", json={"kind": "set_throttle", "throttle": 0.45})
            assert r.json()["status"] == "acked"
            car_view = (await client.get("/api/cars/car-b")).json()
            assert car_view["mode"] == "teacher" and car_view["throttle"] == 0.45 and car_view["connected"]
            r = await client.post("/api/cars/car-b/estop")
            assert r.json()["status"] == "acked"
            estopped = (await client.get("/api/cars/car-b")).json()
            assert estopped["estopped"] is True and estopped["stop_reason"] == "estop"
            # invalid bodies are refused before reaching the car
            r = await client.post("/api/cars/car-b/commands", json={"kind": "set_throttle", "throttle": 3})
            assert r.status_code == 422
            r = await client.post("/api/cars/car-b/commands", json={"kind": "fly"})
            assert r.status_code == 422
            # a car that does not answer: timeout, reported as such
            car.auto_ack = False
            t0 = time.monotonic()
            r = await client.post("/api/cars/car-b/commands", json={"kind": "arm"})
            assert r.status_code == 504 and time.monotonic() - t0 < 5, r.text
            assert r.json()["command_id"] == car.commands[-1].id and "no ack" in r.json()["detail"]
            assert (await client.post("/api/cars/nope/estop")).status_code == 409
            assert car.heartbeats >= 10  # ~10 Hz over the ~2 s above

    asyncio.run(run())


def test_viewer_gets_cars_frames_and_drives(live_server: LiveServer) -> None:
    jpeg = _jpegs(1)[0]

    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-c"), "car-c") as car,
            connect(live_server.viewer_url(), compression=None) as viewer,
        ):
            async with asyncio.timeout(5):  # the car list arrives on connect, and again when it changes
                cars: list = []
                while not cars:
                    msg = json.loads(await viewer.recv())
                    assert msg["type"] == "cars"
                    cars = msg["cars"]
            assert cars[0]["car_id"] == "car-c" and cars[0]["connected"]
            await car.send_frame(1, jpeg, steering=0.25)
            async with asyncio.timeout(5):
                msg = await viewer.recv()
                while not isinstance(msg, bytes):  # car lists may come first
                    msg = await viewer.recv()
            head, frame_jpeg = decode_viewer_frame(msg)  # the car protocol's framing
            assert head.car_id == "car-c" and head.seq == 1 and head.steering == 0.25
            assert frame_jpeg == jpeg
            await car.send_event("lap", source="sim", lap=1, lap_time_s=14.5, seq=1)
            async with asyncio.timeout(5):  # events reach viewers as they happen
                event = None
                while event is None:
                    msg = await viewer.recv()
                    if isinstance(msg, str) and json.loads(msg)["type"] == "event":
                        event = decode_viewer_server_message(msg)
            assert isinstance(event, EventMessage) and event.car_id == "car-c"
            assert (event.event.kind, event.event.lap, event.event.lap_time_s) == ("lap", 1, 14.5)
            drive = {"type": "drive", "car_id": "car-c", "steering": 0.5, "throttle": 0.2}
            await viewer.send(json.dumps(drive))
            await viewer.send(json.dumps({**drive, "steering": float("nan")}))
            await viewer.send(json.dumps({"type": "estop", "car_id": "car-c"}))
            await car.wait_command("estop")
            assert [(d.steering, d.throttle) for d in car.drives] == [(0.5, 0.2)]

    asyncio.run(run())


def test_a_stalled_viewer_skips_frames_and_never_blocks_the_car(live_server: LiveServer) -> None:
    jpeg = b"\xff\xd8" + bytes(60_000) + b"\xff\xd9"
    n = 300  # 18 MB: far more than the socket buffers between the server and a viewer that does not read

    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-v"), "car-v") as car,
            connect(live_server.viewer_url(), compression=None, max_size=None, max_queue=1) as viewer,
        ):
            # The viewer reads nothing while the car streams: the car's acks must keep coming.
            for seq in range(n):
                await car.send_frame(seq, jpeg)
            await car.wait_acked(n - 1, timeout_s=10)
            frames = 0
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    async for msg in viewer:
                        frames += isinstance(msg, bytes)
            assert 0 < frames < n / 2, frames

    asyncio.run(run())


def test_viewer_junk_is_ignored_and_estop_still_works(live_server: LiveServer) -> None:
    async def errors(viewer: object, n: int) -> list[str]:
        details: list[str] = []
        async with asyncio.timeout(5):
            while len(details) < n:
                msg = await viewer.recv()  # type: ignore[attr-defined]
                if isinstance(msg, str) and json.loads(msg)["type"] == "error":
                    details.append(json.loads(msg)["detail"])
        return details

    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-j"), "car-j") as car,
            connect(live_server.viewer_url(), compression=None) as viewer,
        ):
            await viewer.send(b"\x00\x01binary")
            await viewer.send("not json")
            await viewer.send(json.dumps({"type": "teleport", "car_id": "car-j"}))
            details = await errors(viewer, 3)
            assert "binary" in details[0] and "not valid JSON" in details[1] and "teleport" in details[2]
            await viewer.send(json.dumps({"type": "estop", "car_id": "ghost"}))
            assert "not delivered" in (await errors(viewer, 1))[0]  # an e-stop that went nowhere is said
            await car.wait_registered()  # the hub may still be registering the car (it resumes first)
            await viewer.send(json.dumps({"type": "estop", "car_id": "car-j"}))
            await car.wait_command("estop")

    asyncio.run(run())


def test_track_outline_is_404_for_unknown_cars_and_cars_without_one(live_server: LiveServer) -> None:
    async def run() -> tuple[httpx.Response, httpx.Response]:
        async with WireCar(live_server.car_url("car-t"), "car-t") as car:  # its hello has no outline
            await car.wait_registered()
            async with httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as c:
                return await c.get("/api/cars/car-t/track"), await c.get("/api/cars/nobody/track")

    no_outline, unknown = asyncio.run(run())
    assert no_outline.status_code == 404 and "did not send a track outline" in no_outline.json()["detail"]
    assert unknown.status_code == 404 and unknown.json()["detail"] == "no car nobody"
