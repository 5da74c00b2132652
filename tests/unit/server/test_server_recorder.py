"""Recorder: sessions left recording by a crash are resumed or closed out from what is on disk."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from drivelab.core import wire
from server.db import DELETED, RECORDING, STOPPED, Database
from server.recorder import AlreadyRecording, NotRecording, Recorder, SessionBusy, SessionMissing


def _header(seq: int) -> wire.FrameHeader:
    return wire.FrameHeader(seq=seq, capture_time=10.0 + seq, steering=0.1, throttle=0.2, mode="teacher")


def _recorder(tmp_path: Path) -> Recorder:
    db = Database(f"sqlite:///{tmp_path / 'db.sqlite3'}")
    return Recorder(db, tmp_path / "sessions", tmp_path / "trash", sync_threads=2)


def test_crashed_session_is_resumed_then_closed_out(tmp_path: Path) -> None:
    first = _recorder(tmp_path)
    row = asyncio.run(first.start("car", None))
    with pytest.raises(AlreadyRecording):
        asyncio.run(first.start("car", None))
    active = first.active["car"]
    for seq in range(5):
        first.append(active, "boot", _header(seq), b"\xff\xd8x", offset=1000.0)
    active.writer.sync()
    # "Crash": the first recorder is abandoned without close(); a new server starts on the same data.
    second = _recorder(tmp_path)
    assert second.db.get_session(row.id).status == RECORDING  # type: ignore[union-attr]
    resumed = asyncio.run(second.resume("car"))
    assert resumed is not None and resumed.writer.count == 5 and resumed.writer.last_seq("boot") == 4
    second.append(resumed, "boot", _header(5), b"\xff\xd8y", offset=1000.0)
    stopped = asyncio.run(second.stop("car"))
    assert stopped.status == STOPPED and stopped.frame_count == 6
    with pytest.raises(NotRecording):
        asyncio.run(second.stop("car"))
    second.close()
    first.active.clear()  # its in-memory state died with the "crash"
    first.close()


def test_orphan_session_stopped_from_disk_and_delete_restore(tmp_path: Path) -> None:
    first = _recorder(tmp_path)
    row = asyncio.run(first.start("car", None))
    active = first.active["car"]
    for seq in range(3):
        first.append(active, "boot", _header(seq), b"\xff\xd8x", offset=0.0)
    active.writer.sync()
    second = _recorder(tmp_path)
    with pytest.raises(SessionBusy):
        second.delete_session(row.id)
    stopped = asyncio.run(second.stop_session(row.id))  # no car connected: counted from the files
    assert stopped.frame_count == 3 and stopped.duration_s == 2.0
    deleted = second.delete_session(row.id)
    assert deleted.status == DELETED and Path(deleted.path).parent == tmp_path / "trash"
    with pytest.raises(SessionMissing):
        second.delete_session(row.id)
    restored = second.restore_session(row.id)
    assert restored.status == STOPPED and Path(restored.path).exists()
    with pytest.raises(SessionMissing):
        asyncio.run(second.stop_session("nope"))
    second.close()
    first.active.clear()  # its in-memory state died with the "crash"
    first.close()
