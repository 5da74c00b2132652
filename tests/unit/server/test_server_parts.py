"""The CLI's parser and settings, the hub's frame dedup without sockets."""

from __future__ import annotations

import argparse
import asyncio
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from drivelab.core import wire
from server import cli
from server.db import Database
from server.hub import CarHub
from server.recorder import ActiveRecording, Recorder
from tests.car_states import car_state


def test_cli_registers_server_and_up_with_overrides(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    cli.add_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["server", "--port", "9001", "--data-dir", str(tmp_path)])
    assert args.func is cli.run_server
    s = cli._settings(args)
    assert s.port == 9001 and s.data_dir == tmp_path and s.host == "127.0.0.1"
    up = parser.parse_args(["up"])
    assert up.func is cli.run_up and (up.host, up.port) == ("127.0.0.1", 8000)
    cmd = cli._car_command(up, "http://127.0.0.1:8000")
    assert cmd[2:] == ["drivelab.cli", "car", "--server", "http://127.0.0.1:8000",
                       "--backend", "sim", "--car-id", cli.UP_CAR_ID]  # fmt: skip
    assert "--token" not in cmd  # `ps` shows argv: the token travels in the environment
    assert cli._car_env("tok")["DRIVELAB_CAR_TOKEN"] == "tok"


def _hello(car_id: str, boot: str) -> wire.Hello:
    state = car_state(throttle=0.2)
    return wire.Hello(
        protocol_version=wire.PROTOCOL_VERSION, car_id=car_id, boot_id=boot, backend="t", clock_offset_s=5.0,
        state=state,
    )  # fmt: skip


def _frame(seq: int) -> wire.Frame:
    h = wire.FrameHeader(seq=seq, capture_time=float(seq), steering=0.0, throttle=0.0, mode="user")
    return wire.Frame(h, b"\xff\xd8" + bytes([seq % 256]) * 10)


def test_hub_dedups_records_and_acks_once_durable(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    recorder = Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=1)

    async def run() -> list[str]:
        hub = CarHub(recorder, commit_interval_s=0.0)
        await hub.start()
        out: asyncio.Queue[str] = asyncio.Queue()

        async def close(code: int, reason: str) -> None:
            pass

        link = await hub.connect(_hello("c1", "b1"), out, close)
        row = await recorder.start("c1", link.state)
        for seq in (0, 1, 2, 1, 2, 3):  # 1 and 2 replayed
            hub.on_frame(link, _frame(seq))
        sent: list[str] = []

        def acked(seq: int) -> bool:
            msgs = (wire.decode_server_message(m) for m in sent)
            return any(isinstance(m, wire.FrameAck) and m.seq == seq for m in msgs)

        async with asyncio.timeout(10):
            while not acked(3):
                sent.append(await out.get())
        await recorder.stop("c1")
        await hub.stop()
        while not out.empty():
            sent.append(out.get_nowait())
        assert db.get_session(row.id).frame_count == 4  # type: ignore[union-attr]
        return sent

    sent = asyncio.run(run())
    recorder.close()
    acks = [wire.decode_server_message(m) for m in sent]
    frame_acks = [m for m in acks if isinstance(m, wire.FrameAck)]
    assert frame_acks and frame_acks[-1].seq == 3 and frame_acks[-1].boot_id == "b1"
    assert [m.seq for m in frame_acks] == sorted(m.seq for m in frame_acks)
    db.close()


async def _recording_hub(recorder: Recorder) -> tuple[CarHub, Any, asyncio.Queue[str]]:
    """A started hub (no commit window, no ack pacing) with car c1 (boot b1) connected and recording."""
    hub = CarHub(recorder, commit_interval_s=0.0, ack_interval_s=0.0)
    await hub.start()
    out: asyncio.Queue[str] = asyncio.Queue()

    async def close(code: int, reason: str) -> None:
        pass

    link = await hub.connect(_hello("c1", "b1"), out, close)
    await recorder.start("c1", link.state)
    return hub, link, out


def test_no_frame_ack_before_a_stopping_session_is_durable(tmp_path: Path) -> None:
    """Stop takes the car out of the commit batch: no ack for its last frames until close synced them."""
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    recorder = Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=2)
    closed = threading.Event()

    async def run() -> tuple[list[wire.FrameAck], bool]:
        hub, link, out = await _recording_hub(recorder)
        writer = recorder.active["c1"].writer
        real_close = writer.close

        def slow_close() -> None:
            time.sleep(0.3)  # a slow final fsync
            real_close()
            closed.set()

        writer.close = slow_close  # type: ignore[method-assign]
        for seq in range(3):
            hub.on_frame(link, _frame(seq))
        stopping = asyncio.create_task(recorder.stop("c1"))
        await asyncio.sleep(0)  # the stop has popped the recording and started closing
        acked_early = False
        acks: list[wire.FrameAck] = []
        while not stopping.done() or not out.empty():
            try:
                msg = wire.decode_server_message(await asyncio.wait_for(out.get(), 0.05))
            except TimeoutError:
                continue
            if isinstance(msg, wire.FrameAck):
                acked_early = acked_early or not closed.is_set()
                acks.append(msg)
        await stopping
        await hub.stop()
        return acks, acked_early

    acks, acked_early = asyncio.run(run())
    recorder.close()
    db.close()
    assert acks and acks[-1].seq == 2
    assert not acked_early


def test_commit_loop_survives_an_unexpected_error(tmp_path: Path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    recorder = Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=1)
    real_commit = recorder.commit
    calls = []

    async def commit_failing_once(batch: list[ActiveRecording], **kw: Any) -> list[ActiveRecording]:
        calls.append(len(batch))
        if len(calls) == 1:
            raise RuntimeError("a bug in one round")
        return await real_commit(batch, **kw)

    recorder.commit = commit_failing_once  # type: ignore[method-assign]

    async def run() -> int:
        hub = CarHub(recorder, commit_interval_s=0.0, ack_interval_s=0.0)
        await hub.start()
        out: asyncio.Queue[str] = asyncio.Queue()

        async def close(code: int, reason: str) -> None:
            pass

        link = await hub.connect(_hello("c1", "b1"), out, close)
        await recorder.start("c1", link.state)
        hub.on_frame(link, _frame(0))
        seq = -1
        async with asyncio.timeout(10):
            while seq < 1:
                msg = wire.decode_server_message(await out.get())
                if isinstance(msg, wire.FrameAck):
                    seq = msg.seq
                elif len(calls) >= 1:
                    hub.on_frame(link, _frame(1))  # the car goes on streaming after the failed round
        await recorder.stop("c1")
        await hub.stop()
        return seq

    assert asyncio.run(run()) == 1
    assert len(calls) >= 2
    recorder.close()
    db.close()


def test_no_frame_ack_when_the_final_close_fails(tmp_path: Path) -> None:
    """A close whose last fsync fails made nothing after the last commit durable: no ack may claim it."""
    from server.recorder import RecorderError

    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    recorder = Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=1)

    async def run() -> list[int]:
        hub, link, out = await _recording_hub(recorder)
        writer = recorder.active["c1"].writer

        def failing_close() -> None:
            time.sleep(0.05)
            raise OSError(5, "EIO on the final fsync")

        writer.close = failing_close  # type: ignore[method-assign]
        writer.sync = lambda: writer.durable  # type: ignore[method-assign]  # nothing reaches the disk
        for seq in range(1, 4):
            hub.on_frame(link, _frame(seq))
        with pytest.raises(RecorderError, match="could not be closed"):
            await recorder.stop("c1")
        await asyncio.sleep(0.3)
        await hub.stop()
        acks = []
        while not out.empty():
            msg = wire.decode_server_message(out.get_nowait())
            if isinstance(msg, wire.FrameAck):
                acks.append(msg.seq)
        return acks

    acks = asyncio.run(run())
    recorder._pool.shutdown()
    db.close()
    assert acks == []


class _BacklogSocket:
    """The old connection's socket at the ASGI seam: `receive()` yields its backlog of frames, and the
    first receive lets the car's new connection take over first (the race a real server can lose)."""

    def __init__(self, frames: list[bytes], take_over: Any) -> None:
        self.frames = frames
        self.take_over = take_over

    async def receive(self) -> dict[str, Any]:
        if self.take_over is not None:
            await self.take_over()
            self.take_over = None
        if not self.frames:
            return {"type": "websocket.disconnect", "code": 1000}
        return {"type": "websocket.receive", "bytes": self.frames.pop(0)}


def test_a_replaced_connection_stops_serving_before_its_backlog(tmp_path: Path) -> None:
    """Frames the old socket still delivers after the same car reconnected are not the new boot's: they must
    be neither recorded under it nor counted as its seqs (its own seq 1.. would be dropped as resends)."""
    from server.budget import BudgetSettings, RateBudget
    from server.car_socket import _serve

    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    recorder = Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=1)

    async def run() -> tuple[dict[str, int], int]:
        hub = CarHub(recorder, commit_interval_s=0.0)
        await hub.start()

        async def close(code: int, reason: str) -> None:
            pass

        old_out: asyncio.Queue[str] = asyncio.Queue()
        link = await hub.connect(_hello("c1", "b1"), old_out, close)
        await recorder.start("c1", link.state)
        for seq in (1, 2):
            hub.on_frame(link, _frame(seq))

        async def take_over() -> None:
            await hub.connect(_hello("c1", "b2"), asyncio.Queue(), close)

        backlog = [wire.encode_frame(_frame(seq).header, _frame(seq).jpeg) for seq in (3, 4, 5)]
        ws = _BacklogSocket(backlog, take_over)
        await asyncio.wait_for(_serve(ws, hub, link, old_out, RateBudget(BudgetSettings())), 5)  # type: ignore[arg-type]
        active = recorder.active["c1"]
        stored = active.frames
        await recorder.stop("c1")
        await hub.stop()
        return dict(link.seen), stored

    seen, stored = asyncio.run(run())
    assert "b2" not in seen  # the new boot has no frames yet: its seq 1 will be stored, not dropped
    assert seen["b1"] == 2 and stored == 2  # nothing of the backlog was recorded
    db.close()
