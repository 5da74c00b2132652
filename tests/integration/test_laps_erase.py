"""Erasing the last N seconds and time-range marks against a real server: exactly the frames captured in the
window (by capture time, on a car whose frame rate is not constant), restorable, and the session's live and
deleted counts follow."""

from __future__ import annotations

import asyncio
from typing import Any

import httpx

from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(300) + b"\xff\xd9"
# 20 Hz with frames dropped: gaps of 50 and 150 ms alternate, so a time is never index / rate.
TIMES = [10.0 + 0.1 * k - (0.05 if k % 2 else 0.0) for k in range(120)]


def _ok(r: httpx.Response, code: int = 200) -> Any:
    assert r.status_code == code, r.text
    return r.json()


async def _deleted(client: httpx.AsyncClient, sid: str) -> set[int]:
    page = _ok(await client.get(f"/api/sessions/{sid}/frames", params={"limit": 1000}))
    return {f["index"] for f in page["frames"] if f["deleted"]}


async def _counts(client: httpx.AsyncClient, sid: str) -> tuple[int, int]:
    s = _ok(await client.get(f"/api/sessions/{sid}"))
    assert s["live_frames"] + s["deleted_frames"] == s["frame_count"]
    listed = [x for x in _ok(await client.get("/api/sessions")) if x["session_id"] == sid]
    assert (listed[0]["live_frames"], listed[0]["deleted_frames"]) == (s["live_frames"], s["deleted_frames"])
    return s["live_frames"], s["deleted_frames"]


def window(end: float, seconds: float) -> set[int]:
    return {i for i, t in enumerate(TIMES) if end - seconds <= t <= end}


def test_erase_last_seconds_marks_exactly_the_window_and_restores(live_server: LiveServer) -> None:
    car_id = "erase-car"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            assert (await client.post(f"/api/cars/{car_id}/erase-last", json={})).status_code == 409
            sid = _ok(await client.post("/api/sessions", json={"car_id": car_id}), 201)["session_id"]
            await car.wait_command("record")
            crash = 80
            for i, t in enumerate(TIMES):
                await car.send_frame(i + 1, JPEG, capture_time=t)
                if i == crash:
                    await car.send_event("infraction", source="sim", time=t, seq=i + 1, lap=1)
            await car.wait_acked(len(TIMES))
            await car.wait_event_acked(car.last_eseq)
            assert await _counts(client, sid) == (120, 0)

            # Before the last infraction: 1.5 s of frames up to the crash, by capture time.
            erased = _ok(
                await client.post(
                    f"/api/cars/{car_id}/erase-last", json={"seconds": 1.5, "before": "last_infraction"}
                )
            )
            expected = window(TIMES[crash], 1.5)
            n = len(expected)
            assert n == 15 and erased["frames"] == n and erased["segment"] == car.boot_id
            assert erased["to_time"] == TIMES[crash] and erased["from_time"] == TIMES[crash] - 1.5
            assert await _deleted(client, sid) == expected
            assert (erased["live_frames"], erased["deleted_frames"]) == (120 - n, n)
            assert await _counts(client, sid) == (120 - n, n)
            restored = _ok(
                await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": erased["ranges"]})
            )
            assert restored["deleted"] == [] and await _counts(client, sid) == (120, 0)

            # Frames another mark deleted inside the window are not the erase's: undoing it leaves them.
            _ok(await client.post(f"/api/sessions/{sid}/frames/delete", json={"ranges": [[75, 78]]}))
            erased = _ok(
                await client.post(
                    f"/api/cars/{car_id}/erase-last", json={"seconds": 1.5, "before": "last_infraction"}
                )
            )
            assert (erased["frames"], erased["already_deleted"]) == (n - 3, 3)
            assert not any(a < 78 and b > 75 for a, b in erased["ranges"])
            _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": erased["ranges"]}))
            assert await _deleted(client, sid) == {75, 76, 77}
            _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": [[75, 78]]}))

            # Before now (the car's latest frame), the default 5 s.
            erased = _ok(await client.post(f"/api/cars/{car_id}/erase-last", json={}))
            now = window(TIMES[-1], 5.0)
            assert await _deleted(client, sid) == now and erased["frames"] == len(now) == 51
            for bad in ({"seconds": "5"}, {"seconds": True}, {"seconds": 0}, {"seconds": 5, "x": 1}):
                r = await client.post(f"/api/cars/{car_id}/erase-last", json=bad)
                assert r.status_code == 422, (bad, r.text)
            _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": [[0, 120]]}))

            _ok(await client.post(f"/api/sessions/{sid}/stop"))
            r = await client.post(f"/api/cars/{car_id}/erase-last", json={})
            assert r.status_code == 409 and "not recording" in r.json()["detail"]

            # A stopped session, before an event named by its index (the infraction's).
            events = _ok(await client.get(f"/api/sessions/{sid}/events", params={"kind": "infraction"}))
            index = events["events"][0]["index"]
            erased = _ok(
                await client.post(f"/api/sessions/{sid}/erase", json={"before_event": index, "seconds": 0.75})
            )
            expected = window(TIMES[crash], 0.75)
            assert await _deleted(client, sid) == expected and erased["frames"] == len(expected) == 8
            assert await _counts(client, sid) == (112, 8)
            _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": erased["ranges"]}))
            r = await client.post(f"/api/sessions/{sid}/erase", json={"before_event": 999})
            assert r.status_code == 422
            r = await client.post(f"/api/sessions/{sid}/erase", json={"before_time": 11.0, "before_event": 0})
            assert r.status_code == 422
            assert (await client.post("/api/sessions/s-none/erase", json={})).status_code == 404
            erased = _ok(
                await client.post(f"/api/sessions/{sid}/erase", json={"before_time": 12.0, "seconds": 1})
            )
            assert await _deleted(client, sid) == window(12.0, 1.0)
            _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": erased["ranges"]}))

            # Time ranges: [start, stop) of capture time, marked and unmarked like index ranges.
            body = {"time_ranges": [[11.0, 12.5], [20.0, 20.3]]}
            marked = _ok(await client.post(f"/api/sessions/{sid}/frames/delete", json=body))
            expected = {i for i, t in enumerate(TIMES) if 11.0 <= t < 12.5 or 20.0 <= t < 20.3}
            assert set(marked["deleted"]) == expected and await _counts(client, sid) == (
                120 - len(expected),
                len(expected),
            )
            partly = _ok(
                await client.post(f"/api/sessions/{sid}/frames/restore", json={"time_ranges": [[11.0, 12.0]]})
            )
            assert set(partly["deleted"]) == {i for i in expected if TIMES[i] >= 12.0}
            other = {"time_ranges": [[11.0, 12.5]], "segment": "another-boot"}
            unchanged = _ok(await client.post(f"/api/sessions/{sid}/frames/delete", json=other))
            assert unchanged["deleted"] == partly["deleted"]  # no frame of that boot: nothing marked
            bad_marks: list[dict[str, Any]] = [
                {"time_ranges": [["11", 12]]},
                {"time_ranges": [[12.0, 11.0]]},
                {"time_ranges": [[True, 12]]},
            ]
            for marks in bad_marks:
                r = await client.post(f"/api/sessions/{sid}/frames/delete", json=marks)
                assert r.status_code == 422, (marks, r.text)

    asyncio.run(run())


def test_concurrent_erases_claim_each_frame_once(live_server: LiveServer) -> None:
    """Two erases at once used to read the same deleted set and both claim the frames they share, so
    undoing one restored frames the other had erased."""
    car_id = "erase-race"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            sid = _ok(await client.post("/api/sessions", json={"car_id": car_id}), 201)["session_id"]
            await car.wait_command("record")
            for i, t in enumerate(TIMES):
                await car.send_frame(i + 1, JPEG, capture_time=t)
            await car.wait_acked(len(TIMES))
            _ok(await client.post(f"/api/sessions/{sid}/stop"))
            for _ in range(4):
                a, b = await asyncio.gather(
                    client.post(f"/api/sessions/{sid}/erase", json={"before_time": 20.0, "seconds": 3}),
                    client.post(f"/api/sessions/{sid}/erase", json={"before_time": 19.0, "seconds": 3}),
                )
                ea, eb = _ok(a), _ok(b)
                mine = [{i for s, e in x["ranges"] for i in range(s, e)} for x in (ea, eb)]
                assert not mine[0] & mine[1] and ea["frames"] + eb["frames"] == len(mine[0] | mine[1])
                assert await _deleted(client, sid) == mine[0] | mine[1]
                _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": ea["ranges"]}))
                assert await _deleted(client, sid) == mine[1]  # the other erase's frames stay deleted
                _ok(await client.post(f"/api/sessions/{sid}/frames/restore", json={"ranges": [[0, 120]]}))

    asyncio.run(run())
