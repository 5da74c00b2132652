"""A target lap time held against battery drift: a real server, two simulated cars through `drivelab car`.

Both cars are the paper's constant-throttle setup (teacher steering at throttle 0.40, battery drain and motor
heating on, the simulator's defaults), run 20x faster than the wall clock (`--time-scale 20`). The server's
tuner holds one at the target lap time; the other keeps its fixed throttle and drifts (docs/speed.md).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.integration.conftest import REPO
from tests.unit.car.harness import car_public, wait_until

TARGET_S = 12.45  # s: throttle 0.40 on a fresh pack laps tartu17 in ~12.5 s, then drifts ~+0.12 % a lap
FLYING_LAPS = 30
TIME_SCALE = 20.0


def start_car(server: Any, car_id: str, log_path: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "DRIVELAB_CAR_TOKEN": server.car_token(car_id), "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "drivelab.cli", "car", "--server", server.base_url, "--backend", "sim"]
    cmd += ["--car-id", car_id, "--mode", "teacher", "--teacher-throttle", "constant", "--throttle", "0.40"]
    cmd += ["--time-scale", str(TIME_SCALE), "--jpeg-quality", "60"]
    with open(log_path, "wb") as log:
        return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)


def session_events(server: Any, session_id: str, **params: Any) -> list[dict[str, Any]]:
    r = httpx.get(
        f"{server.base_url}/api/sessions/{session_id}/events",
        params={"limit": 10_000, **params},
        headers=server.headers,
        timeout=10,
    )
    r.raise_for_status()
    return list(r.json()["events"])


@pytest.mark.timeout(240)
def test_a_target_lap_time_is_held_over_30_laps_where_a_fixed_throttle_drifts_out(
    live_server: Any, tmp_path: Path
) -> None:
    server = live_server
    started = time.monotonic()
    cars = {name: start_car(server, name, tmp_path / f"{name}.log") for name in ("tuned", "fixed")}
    sessions: dict[str, str] = {}
    try:
        for name in cars:

            def connected(n: str = name) -> bool:
                return bool((c := car_public(server.base_url, server.headers, n)) and c["connected"])

            wait_until(connected, timeout=60, what=f"car {name} connected")
            r = httpx.post(f"{server.base_url}/api/sessions", json={"car_id": name}, headers=server.headers)
            assert r.status_code == 201, r.text
            sessions[name] = r.json()["session_id"]
        tuned = car_public(server.base_url, server.headers, "tuned")
        assert tuned is not None
        assert tuned["throttle_source"] == "constant" and tuned["teacher_throttle"] == "constant"
        assert tuned["throttle"] == pytest.approx(0.40) and tuned["max_throttle"] == 1.0
        url = f"{server.base_url}/api/cars/tuned/target"
        for bad in (
            {"lap_time_s": "12"},
            {"lap_time_s": 12.0, "speed_m_s": 1.0},
            {"lap": 12.0},
            {"lap_time_s": 0.1},
        ):
            assert httpx.put(url, json=bad, headers=server.headers).status_code == 422, bad
        r = httpx.put(
            f"{server.base_url}/api/cars/nobody/target", json={"lap_time_s": 12.0}, headers=server.headers
        )
        assert r.status_code == 404
        assert httpx.get(url, headers=server.headers).json() is None
        r = httpx.put(url, json={"lap_time_s": TARGET_S}, headers=server.headers)
        assert r.status_code == 200, r.text
        assert r.json()["lap_time_s"] == TARGET_S and r.json()["controls"] == "throttle"

        def laps(name: str) -> list[dict[str, Any]]:
            return session_events(server, sessions[name], kind="lap")

        # lap 1 is a standing start: 30 flying laps after it (polled gently: this test is about the cars)
        deadline = time.monotonic() + 180
        while not all(len(laps(n)) >= FLYING_LAPS + 1 for n in cars):
            assert time.monotonic() < deadline, f"timed out waiting for {FLYING_LAPS + 1} laps of each car"
            for name in cars:
                state = car_public(server.base_url, server.headers, name)
                assert state and state["armed"], f"car {name} stopped: {state and state['stop_reason']}"
            time.sleep(1.0)
        target = car_public(server.base_url, server.headers, "tuned")["target"]  # type: ignore[index]
        for name in cars:
            httpx.post(f"{server.base_url}/api/sessions/{sessions[name]}/stop", headers=server.headers)
    finally:
        for proc in cars.values():
            proc.terminate()
        for name, proc in cars.items():
            assert proc.wait(15) == 0, (tmp_path / f"{name}.log").read_text()[-3000:]
    wall_s = time.monotonic() - started

    def paused() -> dict[str, Any] | None:
        target = (car_public(server.base_url, server.headers, "tuned") or {}).get("target") or {}
        return target if target.get("status") == "paused" else None

    gone = wait_until(paused, timeout=5, what="the tuner pausing for the gone car")
    assert "disconnected" in gone["reason"]
    r = httpx.put(
        f"{server.base_url}/api/cars/fixed/target", json={"lap_time_s": 12.0}, headers=server.headers
    )
    assert r.status_code == 409  # not connected

    def flying(name: str) -> list[float]:
        events = [e for e in laps_of(server, sessions[name]) if e["source"] == "sim"]
        return [float(e["lap_time_s"]) for e in events[1 : FLYING_LAPS + 1]]

    held, drifting = flying("tuned"), flying("fixed")
    errors_held = [t / TARGET_S - 1.0 for t in held]
    errors_fixed = [t / TARGET_S - 1.0 for t in drifting]
    print(  # the figures docs/speed.md quotes (pytest -s)
        f"\ntuned: {min(held):.3f}..{max(held):.3f} s, error {min(errors_held):+.2%}..{max(errors_held):+.2%}"
        f"\nfixed: {min(drifting):.3f}..{max(drifting):.3f} s, error "
        f"{min(errors_fixed):+.2%}..{max(errors_fixed):+.2%}; wall {wall_s:.1f} s; target {target}"
    )
    made = [e for e in session_events(server, sessions["tuned"], source="server") if e["kind"] == "throttle"]
    print("held", [round(t, 3) for t in held], "\nfixed", [round(t, 3) for t in drifting])
    print("\n".join(e["detail"] for e in made))
    assert len(held) == len(drifting) == FLYING_LAPS
    assert all(abs(e) <= 0.03 for e in errors_held), errors_held
    assert max(abs(e) for e in errors_fixed) > 0.03, (
        errors_fixed
    )  # the same run at a fixed throttle drifts out
    assert drifting[-1] - drifting[0] > 0.025 * TARGET_S  # and it is the battery: slower lap after lap

    # every adjustment is a session event from the server, and the fixed car got none
    made = [e for e in session_events(server, sessions["tuned"], source="server") if e["kind"] == "throttle"]
    assert made and all(e["detail"].startswith("tuner:") for e in made)
    assert all(e["data"]["throttle"] <= 1.0 for e in made)
    assert max(e["data"]["throttle"] for e in made) > 0.40  # it opened the throttle as the pack drained
    assert not session_events(server, sessions["fixed"], source="server")


def laps_of(server: Any, session_id: str) -> list[dict[str, Any]]:
    return session_events(server, session_id, kind="lap")
