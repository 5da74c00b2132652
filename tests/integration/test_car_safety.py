"""Car safety against the real server: lost link, e-stop, stalled pilot and a wrong token all stop the car."""

from __future__ import annotations

import time
from typing import Any

import httpx

from drivelab.core.types import STOP, Command
from server.runner import ThreadedServer
from server.settings import ServerSettings
from tests.unit.car.carside import FakeBackend
from tests.unit.car.harness import SteadyTeacher, car_public, car_running, command, wait_until

DRIVE = Command(0.2, 0.3)


def first_stop_after(backend: FakeBackend, t: float) -> float:
    with backend.lock:
        return next(at for at, c in backend.applied if at >= t and c == STOP)


def test_lost_server_stops_the_car_within_half_a_second_and_it_waits_for_re_arming(
    server_factory: Any, tmp_path: Any
) -> None:
    server = server_factory(data_dir=tmp_path / "data")
    port = int(server.base_url.rsplit(":", 1)[1])  # the server comes back on the same port
    backend = FakeBackend()
    with car_running(
        server.base_url,
        server.car_token("car-w"),
        backend,
        car_id="car-w",
        mode="teacher",
        armed_at_start=True,
        teacher=SteadyTeacher(),
    ) as agent:
        wait_until(lambda: backend.last() == DRIVE, what="driving")
        t_down = time.monotonic()
        server.stop()  # the laptop's server process goes away mid-drive
        wait_until(lambda: backend.last() == STOP, timeout=3.0, what="stopped")
        stopped_at = first_stop_after(backend, t_down)
        last_beat = agent.link.last_heartbeat
        assert last_beat is not None and stopped_at - last_beat <= 0.5
        assert agent.guard.trips == 1 and not agent.guard.armed
        # the server comes back on the same port and data dir: the car reconnects but stays stopped
        settings = ServerSettings.model_validate(
            {"host": "127.0.0.1", "port": port, "data_dir": tmp_path / "data"}
        )
        again = ThreadedServer(settings).start()
        try:
            hdr = {"Authorization": f"Bearer {again.app.state.tokens.operator_token}"}
            wait_until(
                lambda: (car_public(server.base_url, hdr, "car-w") or {}).get("connected"), what="reconnected"
            )
            time.sleep(0.3)
            assert backend.last() == STOP and not agent.guard.armed
            car = car_public(server.base_url, hdr, "car-w")
            assert car is not None and car["armed"] is False
            assert command(server.base_url, hdr, "car-w", {"kind": "arm"})["status"] == "acked"
            wait_until(lambda: backend.last() == DRIVE, what="driving after re-arming")
        finally:
            again.stop()


def test_rest_estop_stops_the_car_at_once_and_latches(live_server: Any) -> None:
    backend = FakeBackend()
    with car_running(
        live_server.base_url,
        live_server.car_token("car-e"),
        backend,
        car_id="car-e",
        mode="teacher",
        armed_at_start=True,
        teacher=SteadyTeacher(),
    ):
        wait_until(lambda: backend.last() == DRIVE, what="driving")
        latencies = []
        for _ in range(5):
            t0 = time.monotonic()
            r = httpx.post(
                f"{live_server.base_url}/api/cars/car-e/estop", headers=live_server.headers, timeout=5
            )
            t_ack = time.monotonic()
            assert r.json()["status"] == "acked"
            stopped = first_stop_after(backend, t0)
            assert stopped <= t_ack  # the actuators had STOP before the REST call returned
            latencies.append(stopped - t0)
            time.sleep(0.15)
            assert backend.last() == STOP  # latched: the teacher still asks to drive
            base, hdr = live_server.base_url, live_server.headers
            assert command(base, hdr, "car-e", {"kind": "arm"})["status"] == "acked"
            wait_until(lambda: backend.last() == DRIVE, what="driving again")
        # typically a few ms; room left for a loaded 2-core machine (server and car share one process)
        assert sorted(latencies)[len(latencies) // 2] < 0.25, latencies


def test_stalled_pilot_stops_the_car_from_the_watchdog_thread(live_server: Any) -> None:
    backend = FakeBackend()
    teacher = SteadyTeacher()
    with car_running(
        live_server.base_url,
        live_server.car_token("car-p"),
        backend,
        car_id="car-p",
        mode="teacher",
        armed_at_start=True,
        teacher=teacher,
        stall_timeout_s=0.3,
    ) as agent:
        wait_until(lambda: backend.last() == DRIVE, what="driving")
        t0 = time.monotonic()
        teacher.hang.set()  # the pilot never returns: the drive loop is blocked inside it
        wait_until(lambda: backend.last() == STOP, timeout=3.0, what="watchdog stop")
        assert first_stop_after(backend, t0) - t0 < 0.3 + 0.05 + 0.1  # stall budget + one cycle + slack
        assert "stalled" in (agent.guard.stop_reason or "")
        car = wait_until(
            lambda: (
                (c := car_public(live_server.base_url, live_server.headers, "car-p")) and not c["armed"] and c
            ),
            what="server sees the car disarmed",
        )
        assert car["connected"]
        teacher.hang.clear()
        teacher.release.set()  # the pilot comes back, but the car stays stopped until re-armed
        time.sleep(0.3)
        assert backend.last() == STOP


def test_car_with_a_wrong_token_never_moves(live_server: Any) -> None:
    backend = FakeBackend()
    with car_running(
        live_server.base_url,
        "not-the-token",
        backend,
        car_id="car-x",
        mode="teacher",
        armed_at_start=True,
        teacher=SteadyTeacher(),
    ) as agent:
        wait_until(lambda: len(backend.applied) >= 10, what="ten drive-loop steps")
        time.sleep(0.3)
        # The server accepts the socket, then closes it for the token: a loaded machine may let the car send
        # its hello (and count a connect) before it reads the close, but the server never serves it.
        assert agent.link.last_heartbeat is None
        with backend.lock:
            assert all(c == STOP for _, c in backend.applied)
    assert car_public(live_server.base_url, live_server.headers, "car-x") is None
