"""Session events end to end: a car's events (protocol 2, numbered by eseq, acked once durable) and the
operator's commands land in the recording session, REST serves and filters them, and kill -9 of the server
loses no acknowledged event."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed

from drivelab.core import wire
from drivelab.core.events import StoredEvent
from drivelab.core.recording import SessionReader
from tests.integration.conftest import LiveServer, ServerProcess
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(300) + b"\xff\xd9"


def _jpeg(seq: int) -> bytes:
    return b"\xff\xd8" + seq.to_bytes(4, "big") + bytes(600) + b"\xff\xd9"


async def _events(client: httpx.AsyncClient, sid: str, **params: Any) -> list[dict[str, Any]]:
    r = await client.get(f"/api/sessions/{sid}/events", params=params)
    assert r.status_code == 200, r.text
    page = r.json()
    assert page["session_id"] == sid and page["total"] == len(page["events"]), page
    return list(page["events"])


def test_car_events_are_recorded_served_filtered_and_deduplicated(live_server: LiveServer) -> None:
    car_id = "ev-car"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            # Not recording: acked at once (nowhere to store it), and not in the session started later.
            before = await car.send_event("info", detail="before the session")
            await car.wait_event_acked(before)

            r = await client.post("/api/sessions", json={"car_id": car_id})
            assert r.status_code == 201, r.text
            sid = r.json()["session_id"]
            await car.wait_command("record")

            expected: dict[int, dict[str, Any]] = {}  # eseq -> what the car said
            lap = 0
            for seq in range(60):
                await car.send_frame(seq, JPEG, capture_time=50.0 + seq * 0.05)
                if seq % 10 == 9:
                    lap += 1
                    fields: dict[str, Any] = {
                        "kind": "lap",
                        "source": "sim",
                        "seq": seq,
                        "lap": lap,
                        "lap_time_s": 4.5 + lap,
                        "position": (1.0 * lap, -0.5),
                        "time": 50.0 + seq * 0.05,
                    }
                elif seq % 10 == 4:
                    fields = {
                        "kind": "infraction",
                        "source": "detector",
                        "seq": seq,
                        "lap": lap,
                        "position": (0.25, 2.0 + seq),
                        "detail": f"wall at frame {seq}",
                        "data": {"wheels_off": 2},
                    }
                else:
                    continue
                eseq = await car.send_event(**fields)
                expected[eseq] = fields
            last = max(expected)
            assert sorted(expected) == list(range(before + 1, last + 1))  # numbered 2, 3, ... after `before`
            # The car resends one it already sent (e.g. after a reconnect) and a newer one: stored once each.
            resent = sorted(expected)[3]
            await car.send_event(**{**expected[resent], "detail": "resent copy"}, eseq=resent)
            await car.send_frame(60, JPEG, capture_time=53.0)
            await car.wait_event_acked(last)
            await car.wait_acked(60)
            assert car.acked_eseq == last

            stored = await _events(client, sid)
            assert [e["eseq"] for e in stored] == sorted(expected), stored
            assert [e["index"] for e in stored] == list(range(len(stored)))
            for e in stored:
                want = expected[e["eseq"]]
                assert e["kind"] == want["kind"] and e["source"] == want["source"]
                assert e["seq"] == want["seq"] and e["lap"] == want["lap"]
                assert e["position"] == list(want["position"])
                assert e["segment"] == car.boot_id
                assert e["detail"] == want.get("detail", "")  # the original, not the resent copy
                assert e["data"] == want.get("data", {})
                assert e.get("lap_time_s") == want.get("lap_time_s")
                assert e.get("time") == want.get("time")
                assert abs(e["wall_time"] - time.time()) < 60

            laps = await _events(client, sid, kind="lap")
            assert [e["lap"] for e in laps] == [1, 2, 3, 4, 5, 6]
            assert all(e["kind"] == "lap" for e in laps)
            infractions = await _events(client, sid, kind="infraction")
            assert [e["seq"] for e in infractions] == [4, 14, 24, 34, 44, 54]
            both = await _events(client, sid, kind=["lap", "infraction"])
            assert len(both) == len(stored)
            assert await _events(client, sid, kind="mode") == []
            window = await _events(client, sid, seq_from=14, seq_to=29)
            assert [e["seq"] for e in window] == [14, 19, 24, 29]
            window_laps = await _events(client, sid, kind="lap", seq_from=15)
            assert [e["seq"] for e in window_laps] == [19, 29, 39, 49, 59]
            assert [e["seq"] for e in await _events(client, sid, source="detector")] == [
                4,
                14,
                24,
                34,
                44,
                54,
            ]
            page = (await client.get(f"/api/sessions/{sid}/events", params={"offset": 2, "limit": 3})).json()
            assert page["total"] == len(stored) and [e["index"] for e in page["events"]] == [2, 3, 4]
            assert (
                await client.get(f"/api/sessions/{sid}/events", params={"kind": "nope"})
            ).status_code == 422

            r = await client.post(f"/api/sessions/{sid}/stop")
            assert r.status_code == 200, r.text
            # After the stop: the stored events are unchanged, on disk as REST served them.
            assert await _events(client, sid) == stored
            session_dir = live_server.data_dir / "sessions" / sid
            with SessionReader(session_dir) as reader:
                on_disk = reader.events()
            assert [(e.segment, e.eseq) for e in on_disk] == [(car.boot_id, s) for s in sorted(expected)]

    asyncio.run(run())


def test_event_numbered_zero_is_stored_before_it_is_acked(live_server: LiveServer) -> None:
    car_id = "ev-zero"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            sid = (await client.post("/api/sessions", json={"car_id": car_id})).json()["session_id"]
            await car.send_event("lap", source="sim", lap=1, eseq=0)
            await car.send_event("lap", source="sim", lap=2, eseq=1)
            await car.wait_event_acked(1)  # cumulative: says eseq 0 is durable too
            assert [e["eseq"] for e in await _events(client, sid)] == [0, 1]

    asyncio.run(run())


def test_operator_commands_become_session_events(live_server: LiveServer) -> None:
    car_id = "ev-op"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            # A command while not recording is no session's event.
            r = await client.post(
                f"/api/cars/{car_id}/commands", json={"kind": "set_throttle", "throttle": 0.2}
            )
            assert r.status_code == 200 and r.json()["status"] == "acked", r.text

            sid = (await client.post("/api/sessions", json={"car_id": car_id})).json()["session_id"]
            await car.wait_command("record")
            for seq in range(5):
                await car.send_frame(seq, JPEG)
            await car.wait_acked(4)
            for body in (
                {"kind": "set_throttle", "throttle": 0.45},
                {"kind": "set_mode", "mode": "pilot_steering"},
                {"kind": "set_throttle", "throttle": 0.5},
            ):
                r = await client.post(f"/api/cars/{car_id}/commands", json=body)
                assert r.status_code == 200 and r.json()["status"] == "acked", r.text
            lap = await car.send_event("lap", source="sim", lap=1, seq=4)
            await car.wait_event_acked(lap)
            assert car.state.throttle == 0.5 and car.state.mode == "pilot_steering"

            # A command the car refuses is no event either.
            car.auto_ack = False
            body = {"kind": "set_delay", "artificial_delay_ms": 50}
            answer = asyncio.create_task(client.post(f"/api/cars/{car_id}/commands", json=body))
            refused = await car.wait_command("set_delay")
            await car.send_raw(wire.encode_car_message(wire.Ack(command_id=refused.id, ok=False, error="no")))
            r = await answer
            assert r.status_code == 409 and r.json()["command_id"] == refused.id, r.text
            car.auto_ack = True

            # Server-made events are made durable by the commit loop (not by the command's answer): the
            # car's later event is acked only once everything before it is durable, so they are all here.
            throttle = await _events(client, sid, kind="throttle")
            assert [e["data"] for e in throttle] == [{"throttle": 0.45}, {"throttle": 0.5}]
            for e in throttle:
                assert e["source"] == "operator" and e["segment"] is None and e["eseq"] is None
                assert e["time"] is not None and abs(e["wall_time"] - time.time()) < 60
            mode = await _events(client, sid, kind="mode")
            assert [(e["source"], e["data"]) for e in mode] == [("operator", {"mode": "pilot_steering"})]
            assert [e["kind"] for e in await _events(client, sid, source="operator")] == [
                "throttle",
                "mode",
                "throttle",
            ]
            assert [e["kind"] for e in await _events(client, sid)] == ["throttle", "mode", "throttle", "lap"]
            assert await _events(client, sid, kind="delay") == []
            assert (await client.post(f"/api/sessions/{sid}/stop")).status_code == 200
            assert len(await _events(client, sid)) == 4

    asyncio.run(run())


@pytest.mark.slow
def test_kill_9_keeps_every_acknowledged_event(
    server_process: Callable[..., ServerProcess], tmp_path: Path
) -> None:
    """Rounds of: a car streams frames and events into a recording session, the server is killed with
    kill -9 mid-stream; the session on disk holds every event acknowledged before the kill, once. The
    session resumes on the next start; the third round is boot-b again, reconnecting and resending what
    was not acknowledged (some of which may be stored already) plus some that were."""
    data_dir = tmp_path / "kill9-events"
    car_id = "ev-crash"
    acked: dict[tuple[str, int], dict[str, Any]] = {}  # (boot, eseq) -> fields, every acked event so far
    sid: str | None = None
    boots = ["boot-a", "boot-b", "boot-b", "boot-c"]
    next_seq: dict[str, int] = {}
    sent_events: dict[str, dict[int, dict[str, Any]]] = {}
    last_eseq: dict[str, int] = {}
    acked_upto: dict[str, int] = {}  # boot -> highest acked eseq
    acked_frames: dict[str, int] = {}  # boot -> highest acked frame seq

    async def round_(server: ServerProcess, boot: str) -> tuple[str, int, int]:
        nonlocal sid
        car = WireCar(server.car_url(car_id), car_id, boot_id=boot)
        car.last_eseq = last_eseq.get(boot, 0)
        events = sent_events.setdefault(boot, {})
        async with car, httpx.AsyncClient(base_url=server.base_url, headers=server.headers) as client:
            if sid is None:
                r = await client.post("/api/sessions", json={"car_id": car_id})
                assert r.status_code == 201, r.text
                sid = r.json()["session_id"]
            else:  # left recording by the kill: resumed when the car said hello
                r = await client.get(f"/api/sessions/{sid}")
                assert r.status_code == 200 and r.json()["status"] == "recording", r.text
                cars = (await client.get(f"/api/cars/{car_id}")).json()
                assert cars["recording"]["session_id"] == sid, cars
            # A reconnecting boot resends every frame and event it kept (all not acked; here also a few
            # events that were): acks are cumulative, so a gap it left would be acked unseen.
            for seq in range(acked_frames.get(boot, -1) + 1, next_seq.get(boot, 0)):
                await car.send_frame(seq, _jpeg(seq))
            for eseq in sorted(e for e in events if e > acked_upto.get(boot, 0) - 3):
                await car.send_event(eseq=eseq, **events[eseq])
            target = car.last_eseq + 40
            stop = asyncio.Event()

            async def stream() -> None:
                seq = next_seq.get(boot, 0)
                with contextlib.suppress(ConnectionClosed):
                    while True:
                        await car.send_frame(seq, _jpeg(seq))
                        next_seq[boot] = seq = seq + 1
                        if seq % 3 == 0:
                            kind = "lap" if seq % 2 else "infraction"
                            fields: dict[str, Any] = {"kind": kind, "source": "sim", "seq": seq - 1}
                            fields["lap"] = seq // 6
                            fields["position"] = (seq * 0.01, -seq * 0.02)
                            eseq = car.last_eseq + 1
                            # numbered and kept before sending, like the car agent's spool: one the
                            # kill interrupted may still have reached the server
                            events[eseq] = fields
                            last_eseq[boot] = eseq
                            assert await car.send_event(**fields) == eseq
                        if stop.is_set():
                            await asyncio.sleep(0)  # keep frames and events in flight while it dies
                        elif seq % 15 == 0:
                            await asyncio.sleep(0.003)

            streamer = asyncio.create_task(stream())
            try:
                await car.wait_event_acked(target, timeout_s=15)
                stop.set()
                await asyncio.sleep(0.02)
                await asyncio.to_thread(server.kill9)
                await car.wait_closed(10)
                await asyncio.wait_for(streamer, 10)
            finally:
                streamer.cancel()
                with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                    await streamer
            assert car.acked_eseq is not None and car.acked_eseq >= target
            for eseq in range(1, car.acked_eseq + 1):
                acked[(boot, eseq)] = events[eseq]
            acked_upto[boot] = car.acked_eseq
            if car.acked_seq is not None:
                acked_frames[boot] = max(car.acked_seq, acked_frames.get(boot, -1))
            assert sid is not None
            return sid, car.acked_eseq, car.last_eseq

    def check_on_disk(session_id: str) -> list[StoredEvent]:
        with SessionReader(data_dir / "sessions" / session_id) as reader:
            stored = reader.events()
            frames = {(h["segment"], h["seq"]) for h in map(reader.header, range(len(reader)))}
        for boot, upto in acked_frames.items():
            lost = [seq for seq in range(upto + 1) if (boot, seq) not in frames]
            assert not lost, f"acknowledged frames of {boot} lost: {lost[:10]}"
        keys = [(e.segment, e.eseq) for e in stored]
        assert len(keys) == len(set(keys)), "a car event is stored twice"
        by_key = {(e.segment, e.eseq): e for e in stored}
        for (boot, eseq), fields in acked.items():
            e = by_key.get((boot, eseq))
            assert e is not None, f"acknowledged event {boot}/{eseq} lost"
            assert (e.kind, e.source, e.seq, e.lap) == (
                fields["kind"],
                fields["source"],
                fields["seq"],
                fields["lap"],
            )
            assert e.position == fields["position"]
        return stored

    for k, boot in enumerate(boots):
        server = server_process(data_dir)
        session_id, got, sent = asyncio.run(round_(server, boot))
        stored = check_on_disk(session_id)
        assert got <= sent and len(stored) >= len(acked), (k, boot, got, sent)

    # Restarted once more: the session stops cleanly and REST serves exactly what is on disk.
    server = server_process(data_dir)
    with httpx.Client(base_url=server.base_url, headers=server.headers, timeout=10) as client:
        assert sid is not None
        r = client.post(f"/api/sessions/{sid}/stop")
        assert r.status_code == 200, r.text
        page = client.get(f"/api/sessions/{sid}/events", params={"limit": 10_000}).json()
    stored = check_on_disk(sid)
    assert [(e["segment"], e["eseq"]) for e in page["events"]] == [(e.segment, e.eseq) for e in stored]


@pytest.mark.parametrize(
    ("kind", "fields"),
    [
        ("delete", {"ranges": [[0, 5]]}),
        ("throttle", {}),
        ("lap", {"ranges": [[0, 1]]}),
        ("lap", {"eseq": 2**62}),
    ],
)
def test_a_car_cannot_delete_frames_or_claim_operator_events(
    live_server: LiveServer, kind: str, fields: dict[str, Any]
) -> None:
    async def run() -> None:
        async with WireCar(live_server.car_url("ev-bad"), "ev-bad") as car:
            await car.wait_registered()
            await car.send_event(kind, **fields)
            assert await car.wait_closed() == wire.CLOSE_INVALID

    asyncio.run(run())
