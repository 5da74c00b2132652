"""Session management over REST: list, frame marks, confirmed atomic delete to trash, restore; OpenAPI."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import httpx
import pytest

from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(500) + b"\xff\xd9"


def _record(server: LiveServer, car_id: str, n: int) -> str:
    async def run() -> str:
        async with (
            WireCar(server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=server.base_url, headers=server.headers) as client,
        ):
            await car.wait_registered()
            sid = (await client.post("/api/sessions", json={"car_id": car_id})).json()["session_id"]
            assert (await client.post("/api/sessions", json={"car_id": car_id})).status_code == 409
            for seq in range(n):
                await car.send_frame(seq, JPEG, capture_time=100.0 + seq * 0.05)
            await car.wait_acked(n - 1)
            assert (await client.post(f"/api/sessions/{sid}/stop")).status_code == 200
            return str(sid)

    return asyncio.run(run())


def test_sessions_list_marks_delete_and_restore(live_server: LiveServer) -> None:
    sid = _record(live_server, "car-s", 12)
    c = httpx.Client(base_url=live_server.base_url, headers=live_server.headers)
    with c:
        listed = c.get("/api/sessions", params={"car_id": "car-s"}).json()
        assert [s["session_id"] for s in listed] == [sid]
        assert listed[0]["frame_count"] == 12 and abs(listed[0]["duration_s"] - 0.55) < 1e-6
        assert c.post(f"/api/sessions/{sid}/stop").status_code == 409
        assert c.post("/api/sessions", json={"car_id": "ghost"}).status_code == 409
        assert c.post("/api/sessions", json={"car_id": "car-s", "x": 1}).status_code == 422

        r = c.post(f"/api/sessions/{sid}/frames/delete", json={"indexes": [2, 3, 3]})
        assert r.json()["deleted"] == [2, 3]
        frames = c.get(f"/api/sessions/{sid}/frames").json()["frames"]
        assert [f["index"] for f in frames if f["deleted"]] == [2, 3] and len(frames) == 12
        assert c.post(f"/api/sessions/{sid}/frames/restore", json={"indexes": [3]}).json()["deleted"] == [2]
        assert c.post(f"/api/sessions/{sid}/frames/delete", json={"indexes": [99]}).status_code == 422

        assert c.delete(f"/api/sessions/{sid}").status_code == 400  # no confirmation
        assert c.delete(f"/api/sessions/{sid}", params={"confirm": "other"}).status_code == 400
        r = c.delete(f"/api/sessions/{sid}", params={"confirm": sid})
        assert r.status_code == 200 and r.json()["status"] == "deleted"
        assert not (live_server.data_dir / "sessions" / sid).exists()
        assert (live_server.data_dir / "trash" / sid / "session.json").exists()  # moved, not removed
        assert c.get("/api/sessions").json() == []
        assert c.get(f"/api/sessions/{sid}/frames").status_code == 404
        assert len(c.get("/api/sessions", params={"include_deleted": True}).json()) == 1

        r = c.post(f"/api/sessions/{sid}/restore")
        assert r.status_code == 200 and r.json()["status"] == "stopped"
        assert c.get(f"/api/sessions/{sid}/frames/11.jpg").content == JPEG
        assert c.get(f"/api/sessions/{sid}/frames").json()["frames"][2]["deleted"] is True
        assert c.get("/api/sessions/nope").status_code == 404


def test_openapi_documents_the_rest_api(live_server: LiveServer) -> None:
    spec = httpx.get(f"{live_server.base_url}/openapi.json").json()
    paths = spec["paths"]
    for path in (
        "/api/health",
        "/api/cars",
        "/api/cars/{car_id}/commands",
        "/api/cars/{car_id}/estop",
        "/api/sessions",
        "/api/sessions/{session_id}/frames",
        "/api/sessions/{session_id}/frames/{index}.jpg",
    ):
        assert path in paths, path
    schemas = spec["components"]["schemas"]
    assert {"CarPublic", "SessionPublic", "SessionCreate", "CommandPublic", "FramePage"} <= set(schemas)
    ok = paths["/api/cars"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert ok["items"]["$ref"].endswith("/CarPublic")
    assert "HTTPBearer" in spec["components"]["securitySchemes"]


def test_duration_adds_up_the_boots_of_a_car_restarted_mid_session(live_server: LiveServer) -> None:
    """A restarted car's clock starts afresh: the session's duration is the two boots' spans summed (the
    capture times of two boots used to be subtracted: -409 s in a review)."""
    h = live_server.headers

    async def run() -> str:
        async with httpx.AsyncClient(base_url=live_server.base_url, headers=h) as client:
            async with WireCar(live_server.car_url("car-boots"), "car-boots", boot_id="b1") as car:
                await car.wait_registered()
                sid = str(
                    (await client.post("/api/sessions", json={"car_id": "car-boots"})).json()["session_id"]
                )
                for seq in range(1, 21):  # 1000.05 .. 1001.0: 0.95 s
                    await car.send_frame(seq, JPEG, capture_time=1000.0 + seq * 0.05)
                await car.wait_acked(20)
            async with WireCar(live_server.car_url("car-boots"), "car-boots", boot_id="b2") as car:
                await car.wait_registered()
                for seq in range(1, 11):  # 5.05 .. 5.5: 0.45 s, on a clock that started again
                    await car.send_frame(seq, JPEG, capture_time=5.0 + seq * 0.05)
                await car.wait_acked(10)
                assert (await client.post(f"/api/sessions/{sid}/stop")).status_code == 200
        return sid

    sid = asyncio.run(run())
    session = httpx.get(f"{live_server.base_url}/api/sessions/{sid}", headers=h).json()
    assert session["frame_count"] == 30
    assert abs(session["duration_s"] - (0.95 + 0.45)) < 1e-6


def test_restore_into_a_taken_id_is_409_and_a_bug_is_500_in_the_one_error_shape(
    live_server: LiveServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    h, base = live_server.headers, live_server.base_url
    sid = _record(live_server, "car-taken", 3)
    assert httpx.delete(f"{base}/api/sessions/{sid}", params={"confirm": sid}, headers=h).status_code == 200
    (live_server.data_dir / "sessions" / sid).mkdir()  # another folder took the id meanwhile
    r = httpx.post(f"{base}/api/sessions/{sid}/restore", headers=h)
    assert r.status_code == 409 and "exists" in r.json()["detail"], r.text
    (live_server.data_dir / "sessions" / sid).rmdir()
    assert httpx.post(f"{base}/api/sessions/{sid}/restore", headers=h).status_code == 200

    def broken(session_id: str) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(live_server.app.state.recorder, "restore_session", broken)
    r = httpx.post(f"{base}/api/sessions/{sid}/restore", headers=h)
    assert r.status_code == 500 and r.json() == {"detail": "internal server error (OSError)"}, r.text


def test_duration_after_a_resume_by_a_restarted_car_whose_clock_kept_counting(
    server_factory: Callable[..., LiveServer],
) -> None:
    """The car's clock is time.monotonic(): a restarted agent's keeps counting up. An interrupted session
    resumed by the new boot used to span the gap (500 s for 1.4 s of frames)."""
    server = server_factory(session_interrupt_after_s=0.5)
    h = server.headers

    async def run() -> str:
        async with httpx.AsyncClient(base_url=server.base_url, headers=h) as client:
            async with WireCar(server.car_url("car-rs"), "car-rs", boot_id="b1") as car:
                sid = str(
                    (await client.post("/api/sessions", json={"car_id": "car-rs"})).json()["session_id"]
                )
                for seq in range(1, 21):  # 1000.05 .. 1001.0
                    await car.send_frame(seq, JPEG, capture_time=1000.0 + seq * 0.05)
                await car.wait_acked(20)
            async with asyncio.timeout(15):
                while (await client.get(f"/api/sessions/{sid}")).json()["status"] != "interrupted":
                    await asyncio.sleep(0.1)
            async with WireCar(server.car_url("car-rs"), "car-rs", boot_id="b2") as car:
                for seq in range(1, 11):  # 1500.05 .. 1500.5: the same clock, 500 s later
                    await car.send_frame(seq, JPEG, capture_time=1500.0 + seq * 0.05)
                await car.wait_acked(10)
                assert (await client.post(f"/api/sessions/{sid}/stop")).status_code == 200
        return sid

    sid = asyncio.run(run())
    session = httpx.get(f"{server.base_url}/api/sessions/{sid}", headers=h).json()
    assert session["frame_count"] == 30 and abs(session["duration_s"] - (0.95 + 0.45)) < 1e-6, session
