"""The car agent's start-line detector through the real link and server: lap events with source detector."""

from __future__ import annotations

from typing import Any

import httpx

from car_agent.detector import LapDetector
from car_agent.link import LinkConfig
from drivelab.sim import SimConfig, get_track, make_sim
from tests.unit.car.harness import car_public, command, wait_until


def lap_events(server: Any, session_id: str) -> list[dict[str, Any]]:
    r = httpx.get(
        f"{server.base_url}/api/sessions/{session_id}/events",
        params={"kind": "lap"},
        headers=server.headers,
        timeout=10,
    )
    r.raise_for_status()
    return list(r.json()["events"])


def test_detector_laps_reach_the_session_beside_the_simulators(live_server: Any) -> None:
    import threading

    from car_agent.agent import AgentConfig, CarAgent

    before_line = get_track("tartu17").length - 1.7  # on the start straight, 1.7 m before the line
    sim = make_sim(SimConfig(start_progress=before_line).with_effects(True), realtime=True, speed="fast")
    config = AgentConfig(car_id="sim-laps", backend="sim", mode="user", armed_at_start=True, track="tartu17")
    link = LinkConfig(
        server=live_server.base_url,
        token=live_server.car_token("sim-laps"),
        backoff_initial_s=0.05,
        backoff_max_s=0.3,
    )
    agent = CarAgent(
        config,
        sim.backend,
        link,
        teacher=sim.teacher,
        label_from_teacher=True,
        clock=sim.clock,
        lap_detector=LapDetector(),
    )
    stop = threading.Event()
    thread = threading.Thread(target=agent.run, args=(stop,), name="car-sim-laps")
    thread.start()
    base, hdr = live_server.base_url, live_server.headers
    try:
        wait_until(lambda: (car_public(base, hdr, "sim-laps") or {}).get("connected"), what="connected")
        r = httpx.post(f"{base}/api/sessions", json={"car_id": "sim-laps"}, headers=hdr, timeout=10)
        assert r.status_code == 201, r.text
        sid = r.json()["session_id"]
        # The car stands still in user mode until now; the teacher drives it over the line in ~2.5 s.
        assert command(base, hdr, "sim-laps", {"kind": "set_mode", "mode": "teacher"})["status"] == "acked"
        laps = wait_until(
            lambda: (
                (got := lap_events(live_server, sid))
                and {e["source"] for e in got} >= {"sim", "detector"}
                and got
            ),
            timeout=20,
            what="lap events from the simulator and the detector",
        )
        httpx.post(f"{base}/api/sessions/{sid}/stop", headers=hdr, timeout=10).raise_for_status()
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive()
    laps = lap_events(live_server, sid)
    by_source = {s: [e for e in laps if e["source"] == s] for s in ("sim", "detector")}
    assert len(by_source["detector"]) == 1 and len(by_source["sim"]) == 1  # one crossing, one lap each
    det, truth = by_source["detector"][0], by_source["sim"][0]
    assert det["lap"] == 1 and det["eseq"] is not None and det["segment"] is not None
    assert abs(det["seq"] - truth["seq"]) <= 1  # the frame it happened at
    assert abs(det["time"] - truth["time"]) < 0.02  # the car clock, both
    assert 0.5 < det["data"]["speed_m_s"] < 1.5
