"""Session metadata over REST against a real server: settings in force at start, the operator's name,
notes, tags and speed label at start and by PATCH (while recording too), list filters, session.json."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import httpx
import pytest

from drivelab.core import recording as rec
from drivelab.core import wire
from tests.car_states import car_state
from tests.integration.conftest import LiveServer
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(300) + b"\xff\xd9"


def _teacher_state() -> wire.CarState:
    return car_state(mode="teacher", artificial_delay_ms=50.0, teacher_speed_m_s=0.8, pipelined=True)


def test_a_session_carries_its_settings_and_the_operators_metadata(live_server: LiveServer) -> None:
    async def run() -> None:
        async with (
            WireCar(live_server.car_url("car-m"), "car-m", state=_teacher_state(), track="tartu17") as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            body = {"car_id": "car-m", "name": "slow laps", "tags": ["slow", "lamp-b"], "speed_label": "slow"}
            r = await client.post("/api/sessions", json=body)
            assert r.status_code == 201, r.text
            s = r.json()
            sid = s["session_id"]
            assert (s["name"], s["tags"], s["speed_label"], s["notes"]) == (
                "slow laps",
                ["slow", "lamp-b"],
                "slow",
                "",
            )
            assert (s["mode"], s["throttle"], s["teacher_speed_m_s"], s["artificial_delay_ms"]) == (
                "teacher",
                0.3,
                0.8,
                50.0,
            )
            assert (s["pipelined"], s["track"], s["model_id"]) == (True, "tartu17", None)

            # edits while frames stream in: each lands in session.json and the row, no frame is lost
            async def stream() -> None:
                for seq in range(40):
                    await car.send_frame(seq, JPEG, capture_time=10.0 + seq * 0.05)
                    await asyncio.sleep(0.002)

            async def edit() -> list[httpx.Response]:
                out = []
                for i in range(6):
                    out.append(await client.patch(f"/api/sessions/{sid}", json={"notes": f"pass {i}"}))
                return out

            _, answers = await asyncio.gather(stream(), edit())
            assert [a.status_code for a in answers] == [200] * 6, answers[-1].text
            await car.wait_acked(39)
            r = await client.patch(f"/api/sessions/{sid}", json={"tags": ["fast"], "speed_label": "fast"})
            assert r.status_code == 200 and r.json()["tags"] == ["fast"] and r.json()["notes"] == "pass 5"
            assert (await client.post(f"/api/sessions/{sid}/stop")).json()["frame_count"] == 40
            r = await client.patch(f"/api/sessions/{sid}", json={"name": None, "tags": ["slow", "best"]})
            s = r.json()
            assert r.status_code == 200 and s["name"] is None and s["tags"] == ["slow", "best"]
            assert s["status"] == "stopped" and s["teacher_speed_m_s"] == 0.8  # settings are not editable

            meta = rec.read_meta(live_server.data_dir / "sessions" / sid)
            assert (meta.name, meta.tags, meta.speed_label, meta.notes) == (
                None,
                ("slow", "best"),
                "fast",
                "pass 5",
            )
            assert (meta.teacher_speed_m_s, meta.pipelined, meta.track, meta.mode) == (
                0.8,
                True,
                "tartu17",
                "teacher",
            )
            raw = json.loads((live_server.data_dir / "sessions" / sid / rec.META_FILE).read_text())
            assert raw["format_version"] == rec.FORMAT_VERSION and raw["tags"] == ["slow", "best"]

    asyncio.run(run())


def _session(server: LiveServer, car_id: str, **meta: object) -> str:
    async def run() -> str:
        async with (
            WireCar(server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=server.base_url, headers=server.headers) as client,
        ):
            r = await client.post("/api/sessions", json={"car_id": car_id, **meta})
            assert r.status_code == 201, r.text
            sid = r.json()["session_id"]
            await car.send_frame(0, JPEG, capture_time=1.0)
            await car.wait_acked(0)
            assert (await client.post(f"/api/sessions/{sid}/stop")).status_code == 200
            return str(sid)

    return asyncio.run(run())


def test_sessions_are_listed_by_tags_speed_label_and_car(live_server: LiveServer) -> None:
    a = _session(live_server, "car-a", tags=["slow", "lamp_b"], speed_label="slow")
    b = _session(live_server, "car-b", tags=["slow", "lamp-b"], speed_label="fast")
    c = _session(live_server, "car-a", tags=["fast"])
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers) as client:

        def ids(**params: object) -> set[str]:
            r = client.get("/api/sessions", params=params)  # type: ignore[arg-type]
            assert r.status_code == 200, r.text
            return {s["session_id"] for s in r.json()}

        assert ids(tag="slow") == {a, b}
        assert ids(tag=["slow", "lamp_b"]) == {a}  # every tag given
        assert ids(tag="lamp_b") == {a} and ids(tag="lamp-b") == {b}  # exact: "_" is no LIKE wildcard here
        assert ids(speed_label="slow") == {a} and ids(speed_label="fast") == {b}
        assert ids(tag="slow", car_id="car-b") == {b} and ids(car_id="car-a") == {a, c}
        assert ids(tag="nothing") == set()
        assert client.get("/api/sessions", params={"tag": "Slow"}).status_code == 422


def test_bad_metadata_is_refused_with_the_one_error_shape(live_server: LiveServer) -> None:
    sid = _session(live_server, "car-x")
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers) as client:
        for body, where in (
            ({"tags": ["Slow"]}, "tags.0"),
            ({"tags": "slow"}, "tags"),
            ({"tags": ["a", "a"]}, "tags"),
            ({"tags": [f"t{i}" for i in range(17)]}, "tags"),
            ({"speed_label": "very fast"}, "speed_label"),
            ({"speed_label": 2}, "speed_label"),
            ({"name": "a\nb"}, "name"),
            ({"notes": None}, "body"),
            ({"mode": "user"}, "mode"),  # a setting in force is a fact, not editable
            ({}, "body"),
        ):
            r = client.patch(f"/api/sessions/{sid}", json=body)
            assert r.status_code == 422, (body, r.text)
            assert r.json()["detail"].startswith(f"body.{where}" if where != "body" else "body"), r.text
            assert isinstance(r.json()["errors"], list)
        assert client.patch("/api/sessions/nope", json={"name": "x"}).status_code == 404
        assert (
            client.patch(
                f"/api/sessions/{sid}", json={"name": "x"}, headers={"Authorization": ""}
            ).status_code
            == 401
        )
        r = client.post("/api/sessions", json={"car_id": "car-x", "tags": ["BAD"]})
        assert r.status_code == 422
        assert rec.read_meta(live_server.data_dir / "sessions" / sid).name is None  # nothing changed
        spec = client.get("/openapi.json").json()
        patch = spec["paths"]["/api/sessions/{session_id}"]["patch"]
        assert {"200", "401", "404", "422"} <= set(patch["responses"])
        assert "SessionUpdate" in json.dumps(patch["requestBody"])


@pytest.mark.parametrize(
    ("source", "throttle", "teacher_speed"),
    [("speed_plan", None, 0.8), ("constant", 0.3, None), ("model", None, None)],
)
def test_a_session_stores_the_throttle_and_teacher_speed_only_where_they_are_in_force(
    live_server: LiveServer, source: str, throttle: float | None, teacher_speed: float | None
) -> None:
    """The teacher on its speed plan ignores the constant throttle (sessions stored 0.3 for it)."""
    state = _teacher_state().model_copy(update={"throttle_source": source})
    car_id = f"car-{source.replace('_', '-')}"

    async def run() -> dict[str, Any]:
        async with (
            WireCar(live_server.car_url(car_id), car_id, state=state) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            await car.wait_registered()
            r = await client.post("/api/sessions", json={"car_id": car_id})
            assert r.status_code == 201, r.text
            return dict(r.json())

    s = asyncio.run(run())
    assert (s["throttle"], s["teacher_speed_m_s"]) == (throttle, teacher_speed)
