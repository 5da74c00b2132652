"""Hostile or broken input: tokens are required, bad messages get a clear close code, other cars go on."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import re
import socket
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from drivelab.core import wire
from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(2000) + b"\xff\xd9"


def test_rest_refuses_requests_without_a_valid_token(live_server: LiveServer) -> None:
    base = live_server.base_url
    assert httpx.get(f"{base}/api/health").status_code == 200
    calls = [
        ("GET", "/api/cars", None),
        ("POST", "/api/cars/x/commands", {"kind": "estop"}),
        ("POST", "/api/cars/x/estop", None),
        ("POST", "/api/cars/x/token", None),
        ("POST", "/api/sessions", {"car_id": "x"}),
        ("GET", "/api/sessions", None),
        ("DELETE", "/api/sessions/s1?confirm=s1", None),
    ]
    for headers in (
        {},
        {"Authorization": "Bearer wrong-token"},
        {"Authorization": live_server.operator_token},
    ):
        for method, path, body in calls:
            r = httpx.request(method, base + path, json=body, headers=headers)
            assert r.status_code == 401, (method, path, headers, r.status_code)
    assert httpx.get(f"{base}/api/cars", headers=live_server.headers).status_code == 200
    # Two Authorization headers, one of them right: ambiguous (a proxy and the app could read different
    # ones), so refused whichever comes first.
    good = ("Authorization", f"Bearer {live_server.operator_token}")
    for pair in ([good, ("Authorization", "Bearer wrong")], [("Authorization", "Bearer wrong"), good]):
        r = httpx.get(f"{base}/api/cars", headers=httpx.Headers(pair))
        assert r.status_code == 401 and "more than one" in r.json()["detail"], r.text


def test_every_api_route_but_health_needs_the_operator_token(live_server: LiveServer) -> None:
    """Walks the OpenAPI paths, so a route added later without the token check fails here."""
    with httpx.Client(base_url=live_server.base_url) as client:
        paths = client.get("/openapi.json").json()["paths"]
        checked = 0
        for template, operations in paths.items():
            path = re.sub(r"\{[^}]+\}", "1", template)
            for method in operations:
                r = client.request(method.upper(), path)
                if template == "/api/health":
                    assert r.status_code == 200
                    continue
                assert r.status_code == 401, (method, template, r.status_code)
                checked += 1
    assert checked >= 15  # the cars, sessions and jobs routes were all found


async def _closed_with(url: str, *messages: bytes | str) -> int | None:
    async with connect(url, compression=None, max_size=None) as ws:
        try:
            for m in messages:
                await ws.send(m)
            async with asyncio.timeout(5):
                async for _ in ws:
                    pass
        except ConnectionClosed:
            pass
        return ws.protocol.close_rcvd.code if ws.protocol.close_rcvd else None


def _hello(car_id: str, **kw: object) -> str:
    state = WireCar("", car_id).state
    msg = wire.Hello(
        protocol_version=wire.PROTOCOL_VERSION, car_id=car_id, boot_id="b1", backend="test",
        clock_offset_s=0.0, state=state,
    )  # fmt: skip
    return json.dumps({**json.loads(msg.model_dump_json()), **kw})


def _raw_frame(header: str, jpeg: bytes = JPEG, version: int = wire.PROTOCOL_VERSION) -> bytes:
    head = header.encode()
    return struct.pack(">4sBH", wire.FRAME_MAGIC, version, len(head)) + head + jpeg


def test_websockets_refuse_bad_tokens(live_server: LiveServer) -> None:
    ws = live_server.ws_url
    good_a = live_server.car_token("car-a")

    async def run() -> None:
        assert await _closed_with(f"{ws}/ws/viewer") == wire.CLOSE_AUTH
        assert await _closed_with(f"{ws}/ws/viewer?token=nope") == wire.CLOSE_AUTH
        assert await _closed_with(f"{ws}/ws/car?token=nope", _hello("car-a")) == wire.CLOSE_AUTH
        op = live_server.operator_token
        assert await _closed_with(f"{ws}/ws/car?token={op}", _hello("car-a")) == wire.CLOSE_AUTH
        # car-a's token cannot speak for car-b
        assert await _closed_with(f"{ws}/ws/car?token={good_a}", _hello("car-b")) == wire.CLOSE_AUTH

    asyncio.run(run())


@pytest.mark.parametrize(
    ("name", "code"),
    [
        ("not_json", wire.CLOSE_MALFORMED),
        ("unknown_type", wire.CLOSE_MALFORMED),
        ("frame_before_hello", wire.CLOSE_MALFORMED),
        ("old_version", wire.CLOSE_VERSION),
        ("nan_header", wire.CLOSE_INVALID),
        ("out_of_range", wire.CLOSE_INVALID),
        ("oversized", wire.CLOSE_OVERSIZED),
        ("bad_magic", wire.CLOSE_MALFORMED),
        ("nested_json", wire.CLOSE_MALFORMED),
        ("frame_says_hello", wire.CLOSE_MALFORMED),
        ("string_number", wire.CLOSE_INVALID),
        ("bool_number", wire.CLOSE_INVALID),
        ("seq_poison", wire.CLOSE_INVALID),
    ],
)
def test_bad_messages_close_that_car_only(live_server: LiveServer, name: str, code: int) -> None:
    good = '{"type":"frame","seq":%d,"capture_time":1.0,"steering":0.0,"throttle":0.0,"mode":"user"}'
    nan = '{"type":"frame","seq":1,"capture_time":NaN,"steering":0.0,"throttle":0.0,"mode":"user"}'
    hello = _hello("bad-car")
    cases: dict[str, list[bytes | str]] = {
        "not_json": [hello, "{nope"],
        "unknown_type": [hello, '{"type": "teleport"}'],
        "frame_before_hello": [_raw_frame(good % 1)],
        "old_version": [_hello("bad-car", protocol_version=wire.PROTOCOL_VERSION + 1)],
        "nan_header": [hello, _raw_frame(nan)],
        "out_of_range": [hello, _raw_frame((good % 1).replace('"steering":0.0', '"steering":7.0'))],
        "oversized": [hello, _raw_frame(good % 1, JPEG + bytes(wire.MAX_JPEG_BYTES))],
        "bad_magic": [hello, b"XXXX" + _raw_frame(good % 1)[4:]],
        "nested_json": [hello, "[" * 1000],
        "frame_says_hello": [hello, _raw_frame((good % 1).replace('"type":"frame"', '"type":"hello"'))],
        "string_number": [hello, _raw_frame((good % 1).replace('"throttle":0.0', '"throttle":"0.1"'))],
        "bool_number": [hello, _raw_frame((good % 1).replace('"steering":0.0', '"steering":true'))],
        "seq_poison": [hello, _raw_frame(good % (2**63 - 1))],
    }
    bad_url = live_server.car_url("bad-car")

    async def run() -> None:
        async with WireCar(live_server.car_url("good-car"), "good-car") as other:
            await other.send_frame(0, JPEG)
            await other.wait_acked(0)
            assert await _closed_with(bad_url, *cases[name]) == code
            for seq in range(1, 6):  # the other car was never disturbed
                await other.send_frame(seq, JPEG)
            await other.wait_acked(5)
            assert other.close_code is None

    asyncio.run(run())


def test_second_connection_of_a_car_replaces_the_first(live_server: LiveServer) -> None:
    async def run() -> None:
        async with WireCar(live_server.car_url("car-r"), "car-r") as first:
            await first.send_frame(0, JPEG)
            await first.wait_acked(0)
            async with WireCar(live_server.car_url("car-r"), "car-r") as second:
                assert await first.wait_closed() == 4409
                await second.send_frame(0, JPEG)
                await second.wait_acked(0)

    asyncio.run(run())


def test_unauthenticated_bodies_are_refused_before_they_are_read(server_process: Any) -> None:
    """A 200 MB body without a token: 401 at once, and the server's memory does not take it in."""
    server = server_process()
    assert server.proc is not None
    pid, port = server.proc.pid, int(server.base_url.rsplit(":", 1)[1])
    rss_before = _rss_mb(pid)
    huge = 200 * 1024 * 1024
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(
            b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {huge}\r\n\r\n".encode()
        )
        chunk = b"x" * (1024 * 1024)
        sent = 0
        with contextlib.suppress(OSError):  # the server may close its side once it has answered
            while sent < 16 * len(chunk):
                sock.sendall(chunk)
                sent += len(chunk)
        answer = sock.recv(4096).decode(errors="replace")
    assert answer.startswith("HTTP/1.1 401"), answer[:200]
    assert _rss_mb(pid) - rss_before < 20
    base, auth = server.base_url, {"Authorization": f"Bearer {server.operator_token}"}
    # 401 wins over 422: malformed JSON without a token is an auth failure first
    r = httpx.post(f"{base}/api/sessions", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 401 and r.json() == {"detail": "missing or wrong operator token"}
    # with the token: over the route's limit is 413 before reading, malformed is 422, one error shape
    r = httpx.post(f"{base}/api/cars/x/commands", content=b"x" * (2 * 1024 * 1024), headers=auth)
    assert r.status_code == 413 and "over" in r.json()["detail"]
    r = httpx.post(f"{base}/api/sessions", json={"car_id": 5}, headers=auth)
    assert r.status_code == 422 and r.json()["detail"].startswith("body.car_id") and r.json()["errors"]
    r = httpx.post(f"{base}/api/sessions/s1/frames/delete", json={"indexes": [True]}, headers=auth)
    assert r.status_code == 422  # strict: a boolean is not a frame index


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_viewer_junk_then_estop_still_works(live_server: LiveServer) -> None:
    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-n"), "car-n") as car,
            connect(live_server.viewer_url(), compression=None) as viewer,
        ):
            await car.wait_registered()
            for junk in (
                "[" * 1000,
                "{" * 5000,
                b"\x00" * 100,
                '{"type":"drive","car_id":"car-n","steering":"1"}',
            ):
                await viewer.send(junk)
            errors = 0
            async with asyncio.timeout(5):
                while errors < 4:
                    msg = await viewer.recv()
                    if isinstance(msg, str) and json.loads(msg)["type"] == "error":
                        errors += 1
            await viewer.send(json.dumps({"type": "estop", "car_id": "car-n"}))
            await car.wait_command("estop")

    asyncio.run(run())


def test_viewer_junk_cannot_flood_the_log(live_server: LiveServer, caplog: pytest.LogCaptureFixture) -> None:
    async def run() -> None:
        async with connect(live_server.viewer_url(), compression=None) as viewer:
            for i in range(300):
                await viewer.send(f"junk {i}")
            errors = 0
            async with asyncio.timeout(10):
                while errors < 8:  # the latest few refusals are answered; wait until the server read them
                    msg = await viewer.recv()
                    if isinstance(msg, str) and json.loads(msg)["type"] == "error":
                        errors += 1
                        if "junk 299" in msg:
                            break

    with caplog.at_level("WARNING", logger="server.viewer"):
        asyncio.run(run())
    refused = [r for r in caplog.records if "viewer message refused" in r.getMessage()]
    assert 1 <= len(refused) <= 20, len(refused)  # server.budget.LogLimiter: 20 lines per 10 s


def test_a_flooding_car_trips_no_other_cars_watchdog(live_server: LiveServer) -> None:
    """One car floods pings, events and 1 MiB frames without reading its socket; honest cars keep their
    heartbeats (a car's watchdog trips after 0.5 s without one) and their frames are acked."""
    flood_s = 3.0
    frame_head = '{"type":"frame","seq":%d,"capture_time":1.0,"steering":0.0,"throttle":0.0,"mode":"user"}'

    async def flood() -> int:
        n = 0
        async with connect(live_server.car_url("flooder"), compression=None, max_size=None) as ws:
            await ws.send(_hello("flooder"))
            ping = wire.encode_car_message(wire.Ping(t=1.0))
            big = b"\xff\xd8" + bytes(wire.MAX_JPEG_BYTES - 4) + b"\xff\xd9"
            t_end = time.monotonic() + flood_s
            with contextlib.suppress(ConnectionClosed, TimeoutError):
                async with asyncio.timeout(flood_s + 1):  # sends block once the server stops reading us
                    while time.monotonic() < t_end:
                        n += 1
                        await ws.send(ping)
                        event = {
                            "type": "event",
                            "kind": "info",
                            "source": "car",
                            "eseq": n,
                            "detail": "x" * 900,
                        }
                        await ws.send(json.dumps(event))
                        if n % 50 == 0:
                            await ws.send(_raw_frame(frame_head % n, big))
        return n

    async def honest(car: WireCar) -> None:
        seq = 0
        t_end = time.monotonic() + flood_s + 0.5
        while time.monotonic() < t_end:
            seq += 1
            await car.send_frame(seq, JPEG)
            await asyncio.sleep(0.05)
        await car.wait_acked(seq, timeout_s=10)

    beats: dict[str, list[float]] = {"honest-1": [], "honest-2": []}

    def on_message(car_id: str) -> Callable[[wire.ServerMessage, float], None]:
        def seen(msg: wire.ServerMessage, t: float) -> None:
            if isinstance(msg, wire.Heartbeat):
                beats[car_id].append(t)

        return seen

    async def run() -> int:
        cars = [WireCar(live_server.car_url(c), c, on_message=on_message(c)) for c in beats]
        async with cars[0] as a, cars[1] as b:
            await a.wait_registered()
            await b.wait_registered()
            sent, *_ = await asyncio.gather(flood(), honest(a), honest(b))
            assert a.close_code is None and b.close_code is None
        return sent

    sent = asyncio.run(run())
    assert sent > 100  # the flood did flood
    for car_id, times in beats.items():
        gap = max(b - a for a, b in itertools.pairwise(times))
        assert gap < 0.5, f"{car_id} went {gap:.3f} s without a heartbeat: its watchdog would have tripped"


def test_a_replaced_connection_no_longer_speaks_for_the_car(live_server: LiveServer) -> None:
    """The old socket's backlog, read after a new connection of the same car took over, used to be
    recorded (and acked) under the new boot, so the new boot's own frames were dropped as resends."""
    frame_head = '{"type":"frame","seq":%d,"capture_time":1.0,"steering":0.0,"throttle":0.0,"mode":"user"}'

    async def run() -> str:
        async with connect(live_server.car_url("car-r2"), compression=None) as old:
            await old.send(_hello("car-r2"))  # boot b1
            await asyncio.sleep(0.3)
            async with httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as c:
                sid = str((await c.post("/api/sessions", json={"car_id": "car-r2"})).json()["session_id"])
                flooding = True

                async def backlog() -> None:  # keeps the server reading the old socket while b2 connects
                    seq = 5_000_000
                    with contextlib.suppress(ConnectionClosed):
                        while flooding:
                            seq += 1
                            await old.send(_raw_frame(frame_head % seq))
                            if seq % 20 == 0:
                                await asyncio.sleep(0)

                flood = asyncio.create_task(backlog())
                await asyncio.sleep(0.2)
                async with WireCar(live_server.car_url("car-r2"), "car-r2", boot_id="b2") as new:
                    await asyncio.sleep(0.3)
                    flooding = False
                    await flood
                    for seq in range(1, 21):
                        await new.send_frame(seq, JPEG)
                    await new.wait_acked(20)
                    assert new.acked_seq == 20  # its own frames, not the old boot's seqs
                assert (await c.post(f"/api/sessions/{sid}/stop")).status_code == 200
                frames = (await c.get(f"/api/sessions/{sid}/frames", params={"limit": 5000})).json()["frames"]
        mine = [f["seq"] for f in frames if f["segment"] == "b2"]
        assert mine == list(range(1, 21))
        assert all(f["segment"] == "b1" for f in frames if f["seq"] > 20)
        return sid

    asyncio.run(run())


def test_reconnecting_does_not_refill_a_cars_budget(server_factory: Callable[..., LiveServer]) -> None:
    """One budget per car, kept across its connections: a car that reconnected before each burst used to get
    a fresh one every time (18,000 messages/s through a 400/s budget in a review)."""
    server = server_factory(car_messages_per_s=50.0, car_close_after_s=60.0)  # burst 100, then 50/s
    connections, pings = 6, 50

    async def run() -> float:
        t0 = time.monotonic()
        for k in range(connections):
            pongs = 0

            def on_message(msg: wire.ServerMessage, _t: float) -> None:
                nonlocal pongs
                pongs += isinstance(msg, wire.Pong)

            async with WireCar(
                server.car_url("car-rc"), "car-rc", boot_id=f"b{k}", on_message=on_message
            ) as car:
                assert car.ws is not None
                for _ in range(pings):
                    await car.ws.send(wire.encode_car_message(wire.Ping(t=time.monotonic())))
                async with asyncio.timeout(30):
                    while pongs < pings:  # the server read them all
                        await asyncio.sleep(0.01)
        return time.monotonic() - t0

    elapsed = asyncio.run(run())
    # 300 pings and 6 hellos: 100 at once, the other ~206 at 50/s. A fresh budget per connection: ~0.5 s.
    assert elapsed > 3.0, f"{connections * pings} pings read in {elapsed:.2f} s: the budget was refilled"
