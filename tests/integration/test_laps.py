"""Laps and infractions against a real server: each source stored and counted, the live car table and the
session's table agree, statistics match values computed here, reject and split over REST, clear errors."""

from __future__ import annotations

import asyncio
import itertools
import math
import threading
from typing import Any

import httpx

from car_agent.agent import AgentConfig, CarAgent
from car_agent.link import LinkConfig
from drivelab.sim import SimConfig, make_sim
from tests.integration.conftest import LiveServer
from tests.unit.car.harness import car_public, wait_until
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(300) + b"\xff\xd9"
LAP_TIMES = [9.0, 8.5, 8.75, 8.25, 9.25]


def mean_sd(xs: list[float]) -> tuple[float, float]:
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _ok(r: httpx.Response, code: int = 200) -> Any:
    assert r.status_code == code, r.text
    return r.json()


def test_laps_and_infractions_of_every_source_reject_and_split(live_server: LiveServer) -> None:
    car_id = "lap-car"

    async def run() -> None:
        async with (
            WireCar(live_server.car_url(car_id), car_id) as car,
            httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client,
        ):
            sid = _ok(await client.post("/api/sessions", json={"car_id": car_id}), 201)["session_id"]
            await car.wait_command("record")
            seq, t = 0, 50.0
            detector_times = []
            for k, lap_time in enumerate(LAP_TIMES):
                for j in range(4):  # a few frames per lap; the battery sags lap by lap
                    seq += 1
                    await car.send_frame(
                        seq,
                        JPEG,
                        capture_time=t + j * lap_time / 4,
                        battery_v=8.0 - 0.1 * k,
                        pose=(k, j, 0.0),
                    )
                t += lap_time
                seq += 1
                await car.send_frame(seq, JPEG, capture_time=t, battery_v=8.0 - 0.1 * k, pose=(9.0, 1.5, 0.0))
                if k == 2:  # a wall hit in the third lap
                    await car.send_event(
                        "infraction", source="sim", time=t - 1.0, seq=seq - 1, lap=3, position=(2.0, 3.0)
                    )
                await car.send_event("lap", source="sim", time=t, seq=seq, lap=k + 1, lap_time_s=lap_time)
                detector_times.append(t + 0.05)
                await car.send_event("lap", source="detector", time=t + 0.05, seq=seq)
            await car.wait_event_acked(car.last_eseq)
            await car.wait_acked(seq)

            # The operator: an infraction and a lap, now (at the latest frame, its seq and position).
            table = _ok(await client.post(f"/api/cars/{car_id}/infractions", json={"detail": "cone"}), 201)
            hit = table["infractions"][-1]
            assert hit["source"] == "operator" and hit["seq"] == seq and hit["position"] == [9.0, 1.5]
            assert hit["lap"] == 6 and hit["time"] == t and hit["detail"] == "cone"
            table = _ok(await client.post(f"/api/cars/{car_id}/laps", json={}), 201)
            assert table["source"] == "sim"  # the simulator's ground truth wins; each source is kept
            assert table["crossings"] == {"sim": 5, "detector": 5, "operator": 1}

            car_table = _ok(await client.get(f"/api/cars/{car_id}/laps"))
            session_table = _ok(await client.get(f"/api/sessions/{sid}/laps"))
            key = ("lap", "source", "lap_time_s", "infractions", "valid", "clean", "end_seq", "battery_v")
            assert [[r[k] for k in key] for r in session_table["laps"]] == [
                [r[k] for k in key] for r in car_table["laps"]
            ]
            laps = session_table["laps"]
            assert [r["lap_time_s"] for r in laps] == LAP_TIMES
            assert [r["infractions"] for r in laps] == [0, 0, 1, 0, 0]
            assert [r["battery_v"] for r in laps] == [8.0 - 0.1 * k for k in range(5)]
            # in user mode the remote user decides the throttle: no constant throttle is in force
            assert [r["mode"] for r in laps] == ["user"] * 5 and laps[0]["throttle"] is None
            stats = session_table["stats"]
            m, sd = mean_sd(LAP_TIMES)
            assert math.isclose(stats["mean_s"], m) and math.isclose(stats["sd_s"], sd)
            assert stats["best_s"] == 8.25 and stats["best_lap"] == 4 and stats["infractions"] == 2
            # every run of 3 consecutive laps contains lap 3, which is not clean
            assert stats["best_consecutive_laps"] == [] and stats["clean_laps"] == 4
            detector = _ok(await client.get(f"/api/sessions/{sid}/laps", params={"source": "detector"}))
            expected = [b - a for a, b in itertools.pairwise(detector_times)]
            assert [round(r["lap_time_s"], 9) for r in detector["laps"]] == [round(x, 9) for x in expected]

            events = _ok(
                await client.get(f"/api/sessions/{sid}/events", params={"kind": ["lap", "infraction"]})
            )
            counted: dict[tuple[str, str], int] = {}
            for e in events["events"]:
                counted[e["kind"], e["source"]] = counted.get((e["kind"], e["source"]), 0) + 1
            assert counted == {
                ("lap", "sim"): 5,
                ("lap", "detector"): 5,
                ("lap", "operator"): 1,
                ("infraction", "sim"): 1,
                ("infraction", "operator"): 1,
            }

            # Split the detector's last lap 3 s in, then reject the sim's last lap.
            split = _ok(
                await client.post(
                    f"/api/cars/{car_id}/laps/last/split", json={"source": "detector", "at_s": 3.0}
                )
            )
            assert split["source"] == "detector" and len(split["laps"]) == 5
            assert [round(r["lap_time_s"], 9) for r in split["laps"][-2:]] == [
                3.0,
                round(expected[-1] - 3.0, 9),
            ]
            rejected = _ok(
                await client.post(f"/api/cars/{car_id}/laps/last/reject", json={"reason": "pushed"})
            )
            last = rejected["laps"][-1]
            assert rejected["source"] == "sim" and not last["valid"] and last["reason"] == "rejected: pushed"
            assert rejected["stats"]["valid_laps"] == 4
            again = await client.post(f"/api/cars/{car_id}/laps/last/reject", json={})
            assert again.status_code == 409 and "already" in again.json()["detail"]
            for bad in (
                {"at_s": "3"},
                {"at_s": True},
                {"at_s": 0},
                {"at_s": 0.0001},
                {"at_s": 100.0},
                {"when": 1},
            ):
                r = await client.post(f"/api/cars/{car_id}/laps/last/split", json=bad)
                assert r.status_code == 422, (bad, r.text)
            r = await client.post(f"/api/cars/{car_id}/laps/last/split", json={"source": "teacher"})
            assert r.status_code == 422
            assert (await client.post("/api/cars/nobody/laps", json={})).status_code == 404
            assert (await client.get("/api/cars/nobody/laps")).status_code == 404
            assert (await client.get("/api/sessions/s-none/laps")).status_code == 404
            r = await client.post(f"/api/cars/{car_id}/infractions", json={"detail": 5})
            assert r.status_code == 422

            _ok(await client.post(f"/api/sessions/{sid}/stop"))
            # The session's table is reproducible from its stored events: the corrections are in it.
            final = _ok(await client.get(f"/api/sessions/{sid}/laps"))
            assert final["laps"][-1]["reason"] == "rejected: pushed" and final["stats"]["valid_laps"] == 4
            split_again = _ok(await client.get(f"/api/sessions/{sid}/laps", params={"source": "detector"}))
            assert split_again["laps"] == split["laps"]
            # The live table starts again once the car stopped recording.
            assert _ok(await client.get(f"/api/cars/{car_id}/laps"))["crossings"] == {}
        async with httpx.AsyncClient(base_url=live_server.base_url, headers=live_server.headers) as client:
            gone = await client.post(f"/api/cars/{car_id}/laps", json={})
            assert gone.status_code == 409 and "not connected" in gone.json()["detail"]

    asyncio.run(run())


def test_the_lap_tracker_tells_subscribers_of_each_completed_lap(live_server: LiveServer) -> None:
    car_id = "sub-car"
    got: list[tuple[str, int, float | None]] = []
    live_server.app.state.laps.subscribe(lambda car, lap: got.append((car, lap.lap, lap.lap_time_s)))

    async def run() -> None:
        async with WireCar(live_server.car_url(car_id), car_id) as car:
            await car.send_event("lap", source="detector", time=1.0)  # the start line: no lap yet
            await car.send_event("lap", source="detector", time=9.5)
            await car.send_event("lap", source="detector", time=18.25)
            await car.wait_event_acked(car.last_eseq)

    asyncio.run(run())
    assert got == [(car_id, 1, 8.5), (car_id, 2, 8.75)]


def test_a_simulated_car_through_the_car_agent_fills_its_lap_table(live_server: LiveServer) -> None:
    """The real simulator in virtual time (laps in about a second each) behind the real car agent."""
    car_id = "sim-laps"
    sim = make_sim(SimConfig())
    base, hdr = live_server.base_url, live_server.headers
    config = AgentConfig(car_id=car_id, backend="sim", mode="teacher", armed_at_start=True)
    link = LinkConfig(server=base, token=live_server.car_token(car_id), backoff_initial_s=0.05)
    agent = CarAgent(config, sim.backend, link, teacher=sim.teacher, label_from_teacher=True, clock=sim.clock)
    stop = threading.Event()
    thread = threading.Thread(target=agent.run, args=(stop,), name="sim-laps")
    thread.start()
    try:
        wait_until(lambda: (car_public(base, hdr, car_id) or {}).get("connected"), what="car connected")
        sid = _ok(httpx.post(f"{base}/api/sessions", json={"car_id": car_id}, headers=hdr), 201)["session_id"]
        table = wait_until(
            lambda: (
                (t := _ok(httpx.get(f"{base}/api/cars/{car_id}/laps", headers=hdr)))["stats"]["laps"] >= 2
                and t
            ),
            timeout=60.0,
            what="two sim laps",
        )
        _ok(httpx.post(f"{base}/api/sessions/{sid}/stop", headers=hdr))
    finally:
        stop.set()
        thread.join(10.0)
    assert not thread.is_alive()
    session = _ok(httpx.get(f"{base}/api/sessions/{sid}/laps", headers=hdr))
    # Live and stored tables agree; only the battery may differ (when a crossing's event came before its
    # frame, the live table took the frame just before it), and the positions of events, which index
    # different streams: the session's every event (turn margins too) against the car's live lap-relevant
    # events.
    positions = {"battery_v", "event_index", "infraction_events"}
    diff = {
        (a["lap"], k): (a[k], b[k])
        for a, b in zip(session["laps"], table["laps"], strict=False)
        for k in a
        if a[k] != b[k] and k not in positions
    }
    assert session["source"] == "sim" and not diff, diff
    truth = {lap.lap: lap for lap in sim.sim.laps}  # the simulator's own record of its crossings
    for record in session["laps"]:
        crossing = truth[record["source_lap"]]
        assert record["lap_time_s"] == crossing.lap_time and record["infractions"] == crossing.infractions
        assert (
            record["mode"] == "teacher"
            and record["battery_v"] is not None
            and 6.0 < record["battery_v"] < 9.0
        )
        assert record["end_seq"] == crossing.seq
