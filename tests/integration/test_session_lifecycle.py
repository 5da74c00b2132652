"""A session's life beyond start and stop: interrupted when its car stays away (and resumed when it
returns), the trash purged for good over REST and the CLI, a trash folder that vanished."""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import httpx

from drivelab.core.recording import SessionReader
from tests.integration.conftest import LiveServer
from tests.integration.test_server_sessions import _record
from tests.wire_car import WireCar

JPEG = b"\xff\xd8" + bytes(300) + b"\xff\xd9"


def _wait(what: str, check: Callable[[], Any], timeout_s: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_a_session_whose_car_stays_away_is_interrupted_then_resumed(server_factory: Any) -> None:
    server: LiveServer = server_factory(session_interrupt_after_s=0.5)
    c = httpx.Client(base_url=server.base_url, headers=server.headers)

    async def first_boot() -> str:
        async with WireCar(server.car_url("car-i"), "car-i") as car:
            await car.wait_registered()
            r = await asyncio.to_thread(c.post, "/api/sessions", json={"car_id": "car-i"})
            for seq in range(1, 6):
                await car.send_frame(seq, JPEG)
            await car.wait_acked(5)
            return str(r.json()["session_id"])

    sid = asyncio.run(first_boot())  # the car goes away without stopping its recording
    row = _wait(
        "interrupted", lambda: (s := c.get(f"/api/sessions/{sid}").json())["status"] == "interrupted" and s
    )
    assert row["frame_count"] == 5 and row["stopped_at"] is None

    async def car_returns() -> None:
        async with WireCar(server.car_url("car-i"), "car-i") as car:
            await car.wait_registered()
            assert c.get(f"/api/sessions/{sid}").json()["status"] == "recording"  # resumed on hello
            for seq in range(1, 4):  # a new boot of the car
                await car.send_frame(seq, JPEG)
            await car.wait_acked(3)

    asyncio.run(car_returns())
    assert c.post(f"/api/sessions/{sid}/stop").json()["status"] == "stopped"
    with SessionReader(server.data_dir / "sessions" / sid) as r:
        assert len(r) == 8 and len({f.segment for f in r}) == 2
    c.close()


def test_trash_is_purged_for_good_and_a_vanished_trash_is_handled(live_server: LiveServer) -> None:
    keep, gone, third = (_record(live_server, f"car-p{i}", 4) for i in range(3))
    with httpx.Client(base_url=live_server.base_url, headers=live_server.headers) as c:
        for sid in (keep, gone):
            assert c.delete(f"/api/sessions/{sid}", params={"confirm": sid}).status_code == 200
        # without confirm nothing happens; a young session survives older_than_s
        assert c.post("/api/sessions/trash/purge", json={}).status_code == 422
        assert (
            c.post("/api/sessions/trash/purge", json={"confirm": "purge", "older_than_s": "5"}).status_code
            == 422
        )
        r = c.post("/api/sessions/trash/purge", json={"confirm": "purge", "older_than_s": 3600})
        assert r.json() == {"purged": []}
        r = c.post("/api/sessions/trash/purge", json={"confirm": "purge", "session_ids": [gone]})
        assert r.json() == {"purged": [gone]} and not (live_server.data_dir / "trash" / gone).exists()
        assert c.get(f"/api/sessions/{gone}").status_code == 404
        assert c.get(f"/api/sessions/{keep}").json()["status"] == "deleted"  # still restorable
        # someone removed the whole trash folder: deleting still works, restoring says the files are gone
        shutil.rmtree(live_server.data_dir / "trash")
        assert c.delete(f"/api/sessions/{third}", params={"confirm": third}).status_code == 200
        r = c.post(f"/api/sessions/{keep}/restore")
        assert r.status_code == 404 and "gone" in r.json()["detail"]
        assert c.post(f"/api/sessions/{third}/restore").json()["status"] == "stopped"
        # the CLI asks the running server (token from the environment), and wants --yes
        env = {**os.environ, "DRIVELAB_OPERATOR_TOKEN": live_server.operator_token}
        cmd = [sys.executable, "-m", "drivelab", "trash", "purge", "--server", live_server.base_url]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "--yes" in out.stderr
        out = subprocess.run([*cmd, "--yes"], env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and keep in out.stdout, out.stderr
        assert c.get(f"/api/sessions/{keep}").status_code == 404
