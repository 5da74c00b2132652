"""Hostile or broken input: tokens are required, bad messages get a clear close code, other cars go on."""

from __future__ import annotations

import asyncio
import json
import re
import struct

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
