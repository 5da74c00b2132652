"""The on-disk session format: round trip, durability, torn tails, deletion marks, file rolling."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pydantic
import pytest

from drivelab.core import recording as rec
from drivelab.core.recording import (
    InvalidRecordError,
    SessionExistsError,
    SessionMeta,
    SessionNotFoundError,
    SessionReader,
    SessionWriter,
)
from tests.recording_helpers import append_frame


def _meta(session_id: str = "s1") -> SessionMeta:
    return SessionMeta(
        session_id=session_id, car_id="car1", created_at=1.7e9, source="sim", mode="teacher", throttle=0.4
    )


def _jpeg(i: int) -> bytes:
    # Not a real JPEG: the format stores bytes opaquely, so any payload must come back identical.
    return b"\xff\xd8" + os.urandom(50 + i % 300) + i.to_bytes(4, "big") + b"\xff\xd9"


def _append(w: SessionWriter, i: int, segment: str = "boot-a", **kw: object) -> int:
    args: dict = dict(
        segment=segment,
        seq=i,
        capture_time=10.0 + i * 0.05,
        wall_time=1.7e9 + i * 0.05,
        steering=math.sin(i) * 0.5,
        throttle=0.3,
        mode="teacher",
        jpeg=_jpeg(i),
        pilot_steering=0.1,
        label=-0.2,
        speed=1.1,
        pose=(1.0, 2.0, 0.5),
        latency_ms=31.5,
    )
    args.update(kw)
    return append_frame(w, **args)


def test_round_trip_is_byte_identical(tmp_path: Path) -> None:
    jpegs = []
    with SessionWriter.create(tmp_path / "s", _meta()) as w:
        for i in range(50):
            jpeg = _jpeg(i)
            jpegs.append(jpeg)
            assert _append(w, i, jpeg=jpeg) == i
    with SessionReader(tmp_path / "s") as r:
        assert r.meta == _meta()
        assert len(r) == 50
        assert [f.jpeg for f in r] == jpegs
        f = r[7]
        assert (f.index, f.segment, f.seq, f.mode) == (7, "boot-a", 7, "teacher")
        assert f.capture_time == pytest.approx(10.35) and f.steering == pytest.approx(math.sin(7) * 0.5)
        assert f.pilot_throttle is None and f.compute_ms is None and f.label == -0.2
        assert f.pose == (1.0, 2.0, 0.5) and f.latency_ms == 31.5
        assert r[-1].index == 49
        assert r.jpeg(3) == jpegs[3] and r.header(3)["seq"] == 3
        with pytest.raises(IndexError):
            r[50]
        t = r.telemetry()
        assert t["seq"].tolist() == list(range(50))
        assert np.isnan(t["pilot_throttle"]).all() and (t["pose_yaw"] == 0.5).all()
        assert t["mode"][0] == "teacher" and not t["deleted"].any()


def test_only_synced_frames_are_visible_and_durable_counts(tmp_path: Path) -> None:
    w = SessionWriter.create(tmp_path / "s", _meta())
    for i in range(5):
        _append(w, i)
    assert (w.count, w.durable) == (5, 0)
    with SessionReader(tmp_path / "s") as r:
        assert len(r) == 0
        assert w.sync() == 5
        assert r.refresh() == 5
        _append(w, 5)
        w.sync()
        assert r.refresh() == 6 and r[5].seq == 5
    w.close()
    w.close()  # idempotent
    with pytest.raises(rec.WriterClosedError):
        _append(w, 6)


@pytest.mark.parametrize("tail", ["partial", "zeros", "bad_crc"])
def test_torn_tail_is_ignored_then_truncated_on_reopen(tmp_path: Path, tail: str) -> None:
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta()) as w:
        for i in range(10):
            _append(w, i)
    data_file = next(path.glob("frames-*.dlrec"))
    size = data_file.stat().st_size
    with open(data_file, "r+b") as f:
        if tail == "partial":
            # A record cut short: the prefix and a bit of the header of frame 10.
            w2 = SessionWriter.create(tmp_path / "other", _meta())
            _append(w2, 10)
            w2.close()
            whole = next((tmp_path / "other").glob("frames-*.dlrec")).read_bytes()
            f.seek(size)
            f.write(whole[:40])
        elif tail == "zeros":
            f.seek(size)
            f.write(b"\0" * 4096)  # what a filesystem can leave after a crash: length extended, data not
        else:
            f.seek(size - 3)
            f.write(b"XYZ")  # last record's JPEG corrupted
    expect = 9 if tail == "bad_crc" else 10
    with SessionReader(path) as r:
        assert len(r) == expect and r.torn_bytes > 0
        assert [f.seq for f in r] == list(range(expect))
    with SessionWriter.open(path) as w:
        assert w.count == expect and w.last_seq("boot-a") == expect - 1
        assert _append(w, 20) == expect
    with SessionReader(path) as r:
        assert r.torn_bytes == 0 and [f.seq for f in r][-2:] == [expect - 1, 20]


def test_invalid_values_are_refused(tmp_path: Path) -> None:
    with SessionWriter.create(tmp_path / "s", _meta()) as w:
        _append(w, 0)
        for bad_field in (  # refused by the one schema, FrameHeader, before the writer sees them
            {"steering": math.nan},
            {"throttle": math.inf},
            {"speed": "fast"},
            {"pose": (1.0, 2.0)},
            {"mode": "turbo"},
        ):
            with pytest.raises(pydantic.ValidationError):
                _append(w, 1, **bad_field)
        for bad in (
            {"seq": 0},  # not increasing within the segment
            {"jpeg": "text"},
            {"segment": ""},
            {"wall_time": math.nan},
        ):
            with pytest.raises(InvalidRecordError):
                _append(w, 1, **bad)
        with pytest.raises(InvalidRecordError):
            w.append({"seq": 1}, b"", segment="boot-a", wall_time=0.0)  # type: ignore[arg-type]
        assert w.count == 1
        assert _append(w, 0, segment="boot-b") == 1  # seq restarts in a new segment
        assert w.last_seq("boot-a") == 0 and w.last_seq("nope") is None


def test_create_and_open_errors(tmp_path: Path) -> None:
    SessionWriter.create(tmp_path / "s", _meta()).close()
    with pytest.raises(SessionExistsError):
        SessionWriter.create(tmp_path / "s", _meta())
    with pytest.raises(SessionNotFoundError):
        SessionReader(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "session.json").write_text("{not json")
    with pytest.raises(rec.RecordingError):
        SessionReader(tmp_path / "bad")


def test_deletion_marks_are_atomic_and_restorable(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta()) as w:
        for i in range(10):
            _append(w, i)
    assert rec.mark_deleted(path, [1, 2, 3]) == {1, 2, 3}
    assert rec.mark_deleted(path, [3, 9]) == {1, 2, 3, 9}
    assert rec.restore(path, [2]) == {1, 3, 9}
    with pytest.raises(InvalidRecordError):
        rec.mark_deleted(path, [10])
    assert sorted(p.name for p in path.iterdir()) == ["events.dlrec", "frames-00000.dlrec", "session.json"]
    with SessionReader(path) as r:
        assert r.deleted == {1, 3, 9} and len(r) == 10  # data stays
        assert r.telemetry()["deleted"].nonzero()[0].tolist() == [1, 3, 9]


def test_meta_rewrite(tmp_path: Path) -> None:
    path = tmp_path / "s"
    SessionWriter.create(path, _meta()).close()
    new = SessionMeta(**{**_meta().__dict__, "provenance": {"stopped_at": 5.0}})
    rec.write_meta(path, new)
    assert rec.read_meta(path).provenance == {"stopped_at": 5.0}


def test_data_files_roll_and_read_in_order(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta(), file_bytes=2000) as w:
        for i in range(40):
            _append(w, i)
            if i % 4 == 3:
                w.sync()
    assert len(list(path.glob("frames-*.dlrec"))) > 3
    with SessionReader(path) as r:
        assert [f.seq for f in r] == list(range(40))
    with SessionWriter.open(path, file_bytes=2000) as w:
        _append(w, 40)
    with SessionReader(path) as r:
        assert len(r) == 41 and r[40].seq == 40


def test_append_while_another_thread_syncs(tmp_path: Path) -> None:
    w = SessionWriter.create(tmp_path / "s", _meta())
    stop = threading.Event()
    durable: list[int] = []

    def syncer() -> None:
        while not stop.is_set():
            durable.append(w.sync())

    t = threading.Thread(target=syncer)
    t.start()
    for i in range(2000):
        _append(w, i)
    stop.set()
    t.join(timeout=10)
    w.close()
    assert durable == sorted(durable)
    with SessionReader(tmp_path / "s") as r:
        assert [f.seq for f in r] == list(range(2000))


_KILL_WRITER = """
import sys
from drivelab.core.recording import SessionMeta, SessionWriter
from drivelab.core.wire import FrameHeader
w = SessionWriter.create(sys.argv[1], SessionMeta("k", "car", 0.0, "live"))
i = 0
while True:
    for _ in range(20):
        h = FrameHeader(seq=i, capture_time=i, steering=0, throttle=0, mode="user")
        w.append(h, bytes([i % 256]) * 3000, segment="b", wall_time=i)
        i += 1
    print(w.sync(), flush=True)
"""


def test_kill_9_keeps_every_synced_frame(tmp_path: Path) -> None:
    path = tmp_path / "k"
    proc = subprocess.Popen(
        [sys.executable, "-c", _KILL_WRITER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[3],
    )
    assert proc.stdout is not None
    last = 0
    deadline = time.monotonic() + 20
    while last < 400 and time.monotonic() < deadline:
        last = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    assert last >= 400
    with SessionReader(path) as r:
        assert len(r) >= last
        assert [f.seq for f in r] == list(range(len(r)))
        assert all(f.jpeg == bytes([f.seq % 256]) * 3000 for f in r)


def test_marks_after_a_torn_events_tail_are_kept(tmp_path: Path) -> None:
    path = tmp_path / "s"
    with SessionWriter.create(path, _meta()) as w:
        for i in range(10):
            _append(w, i)
    rec.mark_deleted(path, [1])
    with open(path / rec.EVENTS_FILE, "ab") as f:
        f.write(b"DLR1\x00\x01")  # a crash in the middle of the next mark
    assert rec.mark_deleted(path, [2]) == {1, 2}  # the torn record is cut off, the new mark is read
    with SessionReader(path) as r:
        assert r.torn_bytes == 0 and [e.ranges for e in r.events()] == [((1, 2),), ((2, 3),)]


def test_mark_ranges_are_checked_and_merged_never_expanded() -> None:
    from drivelab.core.events import EventKind

    (ev,) = rec.mark_events(EventKind.DELETE, [5, 9], 100, ranges=[(0, 6), (50, 100)])
    assert ev.ranges == ((0, 6), (9, 10), (50, 100))
    for bad in ((0, 101), (2**39, 2**40), (5, 5)):
        with pytest.raises(InvalidRecordError):
            rec.mark_events(EventKind.DELETE, [], 100, ranges=[bad])
