"""FrameTimes (capture times to frame indexes, per boot, read incrementally) and deleted_count (marks replayed
from events.dlrec alone) on real session folders."""

from __future__ import annotations

import time
from pathlib import Path

from drivelab.core import recording as rec
from drivelab.core.events import EventKind
from server.frame_times import FrameTimes
from server.mark_counts import deleted_count
from tests.recording_helpers import append_frame

JPEG = b"\xff\xd8" + bytes(100) + b"\xff\xd9"


def _session(path: Path) -> rec.SessionWriter:
    meta = rec.SessionMeta(session_id="s1", car_id="c", created_at=time.time(), source="live")
    return rec.SessionWriter.create(path, meta)


def _frame(w: rec.SessionWriter, segment: str, seq: int, t: float, battery: float | None = None) -> None:
    fields = {"battery_v": battery} if battery is not None else {}
    append_frame(
        w,
        segment=segment,
        wall_time=1e9 + t,
        jpeg=JPEG,
        seq=seq,
        capture_time=t,
        steering=0.0,
        throttle=0.2,
        mode="user",
        **fields,
    )


def test_frame_times_by_capture_time_and_boot_and_read_once(tmp_path: Path) -> None:
    path = tmp_path / "s1"
    w = _session(path)
    for k in range(10):  # boot a: capture times 100.0, 100.1, ...
        _frame(w, "boot-a", k + 1, 100.0 + 0.1 * k, battery=8.0 - 0.01 * k)
    for k in range(5):  # boot b after a reboot: its clock starts again near 0
        _frame(w, "boot-b", k + 1, 1.0 + 0.1 * k)
    w.sync()
    cache = FrameTimes()
    with rec.SessionReader(path) as r:
        with cache.use(r) as frames:
            assert frames.in_times(100.2, 100.5, "boot-a") == [2, 3, 4]
            assert frames.in_times(100.2, 100.5, "boot-a", closed=True) == [2, 3, 4, 5]
            assert frames.in_times(1.0, 1.2, None) == [10, 11]  # both boots asked, only b has those times
            a4, b99, latest3 = frames.at_seq("boot-a", 4), frames.at_seq("boot-b", 99), frames.at_seq(None, 3)
            assert a4 is not None and a4.battery_v == 7.97 and a4.capture_time == 100.3
            assert b99 is not None and b99.seq == 5  # the last one before it
            assert latest3 is not None and latest3.capture_time == 1.2  # the latest boot
            assert frames.at_seq("boot-c", 3) is None
        _frame(w, "boot-b", 6, 1.5)
        w.sync()
        r.refresh()
        with cache.use(r) as frames:
            assert len(frames) == 16 and frames.last() == 15 and frames.times[15] == 1.5
    w.close()


def test_deleted_count_follows_the_marks(tmp_path: Path) -> None:
    path = tmp_path / "s1"
    w = _session(path)
    for k in range(20):
        _frame(w, "boot-a", k + 1, float(k))
    w.close()
    assert deleted_count(path, 20) == 0
    rec.append_events(path, rec.mark_events(EventKind.DELETE, [], 20, ranges=[(2, 9)]), wall_time=1.0)
    assert deleted_count(path, 20) == 7
    rec.append_events(path, rec.mark_events(EventKind.RESTORE, [3, 4], 20), wall_time=2.0)
    assert deleted_count(path, 20) == 5
    assert deleted_count(path, 5) == 1  # of the first 5 frames only index 2 is marked
    assert deleted_count(tmp_path / "gone", 5) == 0


def test_time_ranges_find_frames_out_of_time_order_and_skip_unknown_times() -> None:
    from server.frame_times import SessionFrames

    f = SessionFrames()
    times = [1.0, 1.1, 1.05, float("nan"), 1.2, 1.3]  # a resend out of order, a frame without a time
    f.times, f.segments, f.seqs = times, ["a"] * 4 + ["b"] * 2, [1, 2, 3, 4, 1, 2]
    f.by_segment = {"a": [0, 1, 2, 3], "b": [4, 5]}
    assert f.in_times(1.0, 1.1, None) == [0, 2]
    assert f.in_times(1.0, 1.1, "a", closed=True) == [0, 1, 2]
    assert f.in_times(1.15, 2.0, None) == [4, 5] and f.in_times(1.15, 2.0, "a") == []
    f.times.append(1.15)
    f.segments.append("a")
    f.seqs.append(5)
    f.by_segment["a"].append(6)  # the session grew: the time order is rebuilt
    assert f.in_times(1.15, 2.0, "a") == [6]
