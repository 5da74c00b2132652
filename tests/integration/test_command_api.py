"""The typed command API against a real server: per-kind schemas in OpenAPI, strict bodies, refused and
unanswered commands as 409 / 504 in the one error shape, model loads pending with a way to wait, auth
first."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any, get_args

import httpx

from drivelab.core import wire
from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

LOAD = {"kind": "load_model", "model_id": "m-1", "url": "/api/models/m-1.zip", "sha256": "ab" * 32}


def test_openapi_has_one_schema_per_command_kind_and_every_answer(live_server: LiveServer) -> None:
    spec = httpx.get(f"{live_server.base_url}/openapi.json").json()
    post = spec["paths"]["/api/cars/{car_id}/commands"]["post"]
    body = post["requestBody"]["content"]["application/json"]["schema"]
    union = spec["components"]["schemas"][body["$ref"].rsplit("/", 1)[-1]]
    kinds = {c.model_fields["kind"].default: c.__name__ for c in get_args(wire.AnyCommand)}
    kinds.pop("record")  # recording goes through /api/sessions
    assert union["discriminator"]["propertyName"] == "kind"
    assert set(union["discriminator"]["mapping"]) == set(kinds)  # a new wire command appears by itself
    for kind, name in kinds.items():
        schema = spec["components"]["schemas"][name]
        assert schema["properties"]["kind"]["const"] == kind and schema["additionalProperties"] is False
        assert schema["required"][0] == "kind"  # {"throttle": 0.3} alone is not a command
    throttle = spec["components"]["schemas"]["SetThrottle"]["properties"]["throttle"]
    assert (throttle["type"], throttle["minimum"], throttle["maximum"]) == ("number", -1.0, 1.0)
    assert {"200", "202", "401", "409", "413", "422", "500", "504"} <= set(post["responses"])
    error = spec["components"]["schemas"]["ErrorPublic"]["properties"]
    assert {"detail", "errors", "command_id"} <= set(error)
    estop = spec["paths"]["/api/cars/{car_id}/estop"]["post"]["responses"]
    assert {"200", "401", "409", "504"} <= set(estop)
    get = spec["paths"]["/api/cars/{car_id}/commands/{command_id}"]["get"]
    assert {"200", "401", "404", "422"} <= set(get["responses"])
    assert any(p["name"] == "wait" for p in get["parameters"])


def test_bodies_are_strict_and_refused_before_reaching_the_car(live_server: LiveServer) -> None:
    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-s"), "car-s") as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            for bad, where in (
                ({"kind": "set_throttle", "throttle": "0.3"}, "set_throttle.throttle"),  # a string
                ({"kind": "set_throttle", "throttle": True}, "set_throttle.throttle"),  # a boolean
                ({"kind": "set_throttle", "throttle": 3}, "set_throttle.throttle"),
                ({"kind": "set_pilot_options", "shadow": 1}, "set_pilot_options.shadow"),
                ({"kind": "set_delay", "artificial_delay_ms": float("nan")}, "body"),
                ({"kind": "set_mode", "mode": "user", "speed": 2}, "set_mode.speed"),
                ({"kind": "fly"}, "body"),
                ({"mode": "user"}, "body"),
                ({"kind": "record", "on": True}, "body"),
                ([{"kind": "estop"}], "body"),
            ):
                try:
                    r = await client.post("/api/cars/car-s/commands", json=bad)
                except ValueError:  # httpx will not send NaN as JSON: send the token itself
                    r = await client.post(
                        "/api/cars/car-s/commands",
                        content=b'{"kind": "set_delay", "artificial_delay_ms": NaN}',
                        headers={"Content-Type": "application/json"},
                    )
                assert r.status_code == 422, (bad, r.text)
                detail = r.json()["detail"]
                assert detail.startswith("body") and where.split(".")[0] in detail, (bad, detail)
                assert isinstance(r.json()["errors"], list)
            r = await client.post("/api/cars/car-s/commands", json={"kind": "record", "on": True})
            assert "POST /api/sessions" in r.json()["detail"]
            assert car.commands == []  # none of them was sent
            r = await client.post("/api/cars/car-s/commands", json={"kind": "set_throttle", "throttle": 1})
            assert r.status_code == 200 and r.json()["status"] == "acked"  # an integer is a number

    asyncio.run(run())


def test_the_token_is_checked_before_the_body(live_server: LiveServer) -> None:
    url = f"{live_server.base_url}/api/cars/x/commands"
    for body in ({"kind": "set_throttle", "throttle": "0.3"}, b"not json", b"x" * (4 * 1024 * 1024)):
        kw: dict[str, Any] = {"json": body} if isinstance(body, dict) else {"content": body}
        r = httpx.post(url, headers={"Authorization": "Bearer wrong"}, **kw)
        assert r.status_code == 401 and set(r.json()) == {"detail"}
    r = httpx.get(f"{url}/c1", headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401


def _answer_next(car: WireCar, kind: str, ok: bool, error: str | None = None) -> Callable[[], Any]:
    async def go() -> str:
        cmd = await car.wait_command(kind)
        ack = wire.Ack(command_id=cmd.id, ok=ok, error=error, state=car.state)
        await car.send_raw(wire.encode_car_message(ack))
        return cmd.id

    return go


def test_a_refused_command_is_a_409_and_an_unanswered_one_a_504_with_its_id(
    server_factory: Callable[..., LiveServer],
) -> None:
    server = server_factory(command_timeout_s=0.3)

    async def run() -> None:
        async with (
            WireCar(server.car_url("car-r"), "car-r", auto_ack=False) as car,
            httpx.AsyncClient(base_url=server.base_url, headers=server.headers) as client,
        ):
            post = client.post("/api/cars/car-r/commands", json={"kind": "set_mode", "mode": "pilot"})
            r, cid = await asyncio.gather(post, _answer_next(car, "set_mode", False, "no model loaded")())
            assert r.status_code == 409, r.text
            assert r.json() == {"detail": "set_mode refused by car-r: no model loaded", "command_id": cid}
            got = (await client.get(f"/api/cars/car-r/commands/{cid}")).json()
            assert (got["status"], got["detail"], got["kind"]) == ("failed", "no model loaded", "set_mode")

            t0 = time.monotonic()
            r = await client.post("/api/cars/car-r/estop")
            assert r.status_code == 504 and time.monotonic() - t0 < 2, r.text
            cid = r.json()["command_id"]
            assert cid == car.commands[-1].id and "no ack from car-r within 0.3 s" in r.json()["detail"]
            assert (await client.get(f"/api/cars/car-r/commands/{cid}")).json()["status"] == "timeout"

            r = await client.post("/api/cars/gone/commands", json={"kind": "arm"})
            assert r.status_code == 409 and "not connected" in r.json()["detail"]
            assert "command_id" not in r.json()  # nothing was sent
            assert (await client.get("/api/cars/car-r/commands/c-unknown")).status_code == 404

    asyncio.run(run())


def test_a_model_load_is_pending_then_waited_for(server_factory: Callable[..., LiveServer]) -> None:
    server = server_factory(model_load_timeout_s=0.5, commands_kept_per_car=4)

    async def run() -> None:
        async with (
            WireCar(server.car_url("car-l"), "car-l", auto_ack=False) as car,
            httpx.AsyncClient(base_url=server.base_url, headers=server.headers, timeout=10) as client,
        ):
            r = await client.post("/api/cars/car-l/commands", json=LOAD)
            assert r.status_code == 202, r.text
            pending = r.json()
            cid = pending["command_id"]
            assert (pending["status"], pending["kind"], pending["finished_at"]) == (
                "pending",
                "load_model",
                None,
            )
            assert r.headers["location"] == f"/api/cars/car-l/commands/{cid}"
            assert (await client.get(r.headers["location"])).json()["status"] == "pending"  # no wait

            async def ack_later() -> None:
                cmd = await car.wait_command("load_model")
                await asyncio.sleep(0.2)
                await car.send_raw(wire.encode_car_message(wire.Ack(command_id=cmd.id, ok=True)))

            t0 = time.monotonic()
            waited, _ = await asyncio.gather(
                client.get(f"/api/cars/car-l/commands/{cid}?wait=5"), ack_later()
            )
            assert waited.json()["status"] == "acked" and waited.json()["finished_at"] is not None
            assert 0.15 < time.monotonic() - t0 < 3  # answered when the ack came, not after 5 s

            car.commands.clear()
            r = await client.post("/api/cars/car-l/commands", json={**LOAD, "model_id": "m-2"})
            cid = r.json()["command_id"]
            await _answer_next(car, "load_model", False, "sha256 mismatch")()
            got = (await client.get(f"/api/cars/car-l/commands/{cid}?wait=5")).json()
            assert (got["status"], got["detail"]) == ("failed", "sha256 mismatch")

            r = await client.post("/api/cars/car-l/commands", json={**LOAD, "model_id": "m-3"})
            cid = r.json()["command_id"]
            got = (await client.get(f"/api/cars/car-l/commands/{cid}?wait=5")).json()  # never acked
            assert got["status"] == "timeout" and "0.5 s" in got["detail"]

            assert (await client.get(f"/api/cars/car-l/commands/{cid}?wait=61")).status_code == 422
            # bounded: the last 4 commands of the car are kept
            for _ in range(3):
                await client.post("/api/cars/car-l/commands", json={**LOAD, "model_id": "m-4"})
            listed = (await client.get("/api/cars/car-l/commands")).json()
            assert len(listed) == 4 and listed[-1]["command_id"] == cid  # newest first
            assert (await client.get(f"/api/cars/car-l/commands/{pending['command_id']}")).status_code == 404

    asyncio.run(run())


def test_the_operators_max_throttle_is_reapplied_when_the_car_comes_back(live_server: LiveServer) -> None:
    """A restarted car starts at its own cap (1.0 by default): the operator's 0.3 used to be lost."""

    async def run() -> None:
        async with httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as c:
            async with WireCar(live_server.car_url("car-cap"), "car-cap", boot_id="b1") as car:
                r = await c.post(
                    "/api/cars/car-cap/commands", json={"kind": "set_max_throttle", "max_throttle": 0.3}
                )
                assert r.status_code == 200, r.text
            async with WireCar(live_server.car_url("car-cap"), "car-cap", boot_id="b2") as car:
                command = await car.wait_command("set_max_throttle")
                assert command.command == wire.SetMaxThrottle(max_throttle=0.3)

    asyncio.run(run())
