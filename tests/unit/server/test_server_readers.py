"""SessionReaders: cached readers, evicted or forgotten ones closed only once no request still reads them."""

from __future__ import annotations

from pathlib import Path

from drivelab.core import recording as rec
from server.sessions_store import SessionReaders
from tests.recording_helpers import append_frame


def _session(root: Path, name: str, frames: int) -> Path:
    path = root / name
    meta = rec.SessionMeta(session_id=name, car_id="car", created_at=0.0, source="live")
    writer = rec.SessionWriter.create(path, meta)
    for seq in range(frames):
        append_frame(
            writer,
            segment="boot", seq=seq, capture_time=float(seq), wall_time=float(seq), steering=0.0,
            throttle=0.0, mode="user", jpeg=b"\xff\xd8" + bytes([seq]) * 8,
        )  # fmt: skip
    writer.close()
    return path


def test_a_reader_in_use_survives_eviction_and_forget(tmp_path: Path) -> None:
    paths = [_session(tmp_path, f"s{i}", 3 + i) for i in range(3)]
    readers = SessionReaders(size=1)
    with readers.use(paths[0]) as first:
        with readers.use(paths[1]) as second:  # evicts the first from the cache while it is read
            assert len(second) == 4
        assert first.jpeg(2) == b"\xff\xd8" + bytes([2]) * 8  # still open
        readers.forget(paths[0])  # not cached any more: a no-op
        with readers.use(paths[2]) as third:
            readers.forget(paths[2])  # forgotten while read: closed at the end of the lease
            assert len(third) == 5 and third.jpeg(4)[2] == 4
        assert len(third) == 0  # closed now
        assert len(first) == 3
    assert len(first) == 0  # its lease ended after eviction: closed
    with readers.use(paths[0]) as again:  # a fresh reader
        assert len(again) == 3
    readers.close()
