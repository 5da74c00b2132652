"""The session writer under a failing disk: a write or fdatasync error loses no frame and corrupts no file."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from drivelab.core import recording as rec
from drivelab.core.recording import SessionMeta, SessionReader, SessionWriter
from tests.recording_helpers import append_frame


def _append(w: SessionWriter, seq: int) -> int:
    jpeg = b"\xff\xd8" + seq.to_bytes(4, "big") * 200 + b"\xff\xd9"
    return append_frame(
        w,
        segment="boot", seq=seq, capture_time=seq * 0.05, wall_time=1.7e9, steering=0.1, throttle=0.3,
        mode="user", jpeg=jpeg,
    )  # fmt: skip


@pytest.mark.parametrize("failing", ["write", "fdatasync"])
def test_a_failed_sync_keeps_the_batch_and_the_file_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, failing: str
) -> None:
    meta = SessionMeta(session_id="s", car_id="c", created_at=1.7e9, source="live")
    writer = SessionWriter.create(tmp_path / "s", meta)
    for seq in range(3):
        _append(writer, seq)
    assert writer.sync() == 3
    for seq in range(3, 6):
        _append(writer, seq)
    real_write = os.write

    def half_then_full(fd: int, data: memoryview | bytes) -> int:
        real_write(fd, bytes(data[: len(data) // 2]))  # a torn batch in the middle of the file
        raise OSError(errno.ENOSPC, "No space left on device")

    def no_sync(fd: int) -> None:
        raise OSError(errno.EIO, "I/O error")

    with monkeypatch.context() as m:
        if failing == "write":
            m.setattr(rec.os, "write", half_then_full)
        else:
            m.setattr(rec, "_fdatasync", no_sync)
        with pytest.raises(OSError):
            writer.sync()
        assert writer.durable == 3 and writer.count == 6
    with SessionReader(tmp_path / "s") as reader:  # what a crash right now would leave
        assert len(reader) == 3 and reader.torn_bytes == 0
    _append(writer, 6)
    assert writer.sync() == 7  # the kept batch goes out first, in order
    writer.close()
    with SessionReader(tmp_path / "s") as reader:
        assert [r.seq for r in reader] == list(range(7)) and reader.torn_bytes == 0
