"""kill -9 of the server mid-recording loses no acknowledged frame; the car's resend completes the session."""

from __future__ import annotations

import asyncio
import os

import httpx
import pytest

from drivelab.core.recording import SessionReader
from tests.integration.conftest import ServerProcess
from tests.wire_car import WireCar


def _jpeg(seq: int) -> bytes:
    return b"\xff\xd8" + seq.to_bytes(4, "big") + os.urandom(1500) + b"\xff\xd9"


@pytest.mark.slow
def test_kill_9_mid_recording_keeps_every_acked_frame(server_process) -> None:  # type: ignore[no-untyped-def]
    server: ServerProcess = server_process()
    sent: dict[int, bytes] = {}

    async def stream_until_killed() -> tuple[str, int, str]:
        async with WireCar(server.car_url("crash-car"), "crash-car") as car:
            async with httpx.AsyncClient(base_url=server.base_url, headers=server.headers) as client:
                r = await client.post("/api/sessions", json={"car_id": "crash-car"})
                assert r.status_code == 201
                sid = r.json()["session_id"]
            seq = 0
            while car.acked_seq is None or car.acked_seq < 300:
                sent[seq] = _jpeg(seq)
                await car.send_frame(seq, sent[seq])
                seq += 1
                if seq % 20 == 0:
                    await asyncio.sleep(0.005)
            # Keep frames in flight while the server dies.
            for _ in range(200):
                sent[seq] = _jpeg(seq)
                await car.send_frame(seq, sent[seq])
                seq += 1
            server.kill9()
            await car.wait_closed(10)
            assert car.acked_seq is not None
            return sid, car.acked_seq, car.boot_id

    sid, acked, boot = asyncio.run(stream_until_killed())
    path = server.data_dir / "sessions" / sid
    with SessionReader(path) as reader:
        stored = {f.seq: f.jpeg for f in reader}
    assert acked >= 300
    for seq in range(acked + 1):
        assert stored.get(seq) == sent[seq], f"acknowledged frame {seq} lost"

    # The car reconnects to a restarted server and resends everything not acknowledged (its spool).
    restarted: ServerProcess = server_process(server.data_dir)

    async def resend() -> None:
        async with WireCar(restarted.car_url("crash-car"), "crash-car", boot_id=boot) as car:
            for seq in range(acked + 1, len(sent)):
                await car.send_frame(seq, sent[seq])
            await car.wait_acked(len(sent) - 1)
            async with httpx.AsyncClient(base_url=restarted.base_url, headers=restarted.headers) as client:
                r = await client.post(f"/api/sessions/{sid}/stop")
                assert r.status_code == 200, r.text
                assert r.json()["frame_count"] == len(sent)

    asyncio.run(resend())
    with SessionReader(path) as reader:
        assert reader.torn_bytes == 0
        assert [f.seq for f in reader] == list(range(len(sent)))  # no loss, no duplicates
        assert all(f.jpeg == sent[f.seq] for f in reader)
