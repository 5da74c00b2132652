"""Capture times (and a few facts) of each session's durable frames: from times to frame indexes.

Erasing "the last N seconds" and marking time ranges go by capture time, never by frame index: a car that
drops frames, or runs one frame at a time behind an artificial delay, has no fixed frame rate (LeRobot's
25 Hz session saved as 30 Hz). Reading every header for each request would cost a pread and a JSON parse per
frame, so `FrameTimes` keeps, per session, what it has read and reads only the frames added since.

Capture times are on the car's monotonic clock, which starts again when the car reboots: a session resumed
after a reboot has several segments (boot ids), and a time only means something within its segment.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from drivelab.core.recording import SessionReader
from server.laps import FrameFacts


def _float(v: object) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


@dataclass
class SessionFrames:
    """Per frame index: segment, seq, capture time, battery and position; indexes of each segment by seq."""

    segments: list[str] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    battery: list[float] = field(default_factory=list)  # NaN: not measured
    pose: list[tuple[float, float] | None] = field(default_factory=list)
    by_segment: dict[str, list[int]] = field(default_factory=dict)  # segment -> its indexes, seq order
    lock: threading.Lock = field(default_factory=threading.Lock)
    _by_time: dict[str, tuple[list[float], list[int], int]] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.seqs)

    def extend(self, reader: SessionReader) -> None:
        """Read the headers of the frames the reader has and this does not (yet)."""
        for i in range(len(self.seqs), len(reader)):
            h = reader.header(i)
            seg = str(h.get("segment", ""))
            pose = h.get("pose")
            self.segments.append(seg)
            self.seqs.append(int(h.get("seq", -1)))
            self.times.append(_float(h.get("capture_time")))
            self.battery.append(_float(h.get("battery_v")))
            self.pose.append((float(pose[0]), float(pose[1])) if isinstance(pose, list) and pose else None)
            self.by_segment.setdefault(seg, []).append(i)

    def facts(self, i: int) -> FrameFacts:
        b = self.battery[i]
        return FrameFacts(self.seqs[i], self.times[i], None if math.isnan(b) else b, self.pose[i])

    def at_seq(self, segment: str | None, seq: int) -> FrameFacts | None:
        """The frame with this seq (or the last one before it) in `segment` (None: the latest segment)."""
        if segment is None:
            segment = self.segments[-1] if self.segments else None
        idx = self.by_segment.get(segment) if segment is not None else None
        if not idx:
            return None
        k = bisect.bisect_right(idx, seq, key=lambda i: self.seqs[i]) - 1
        return self.facts(idx[k]) if k >= 0 else None

    def last(self) -> int | None:
        """Index of the last frame (None when there is none)."""
        return len(self.seqs) - 1 if self.seqs else None

    def in_times(self, start: float, stop: float, segment: str | None, *, closed: bool = False) -> list[int]:
        """Indexes of the frames captured in [start, stop) ([start, stop] when `closed`), in `segment` (None:
        every segment), by capture time (frames need not be in time order: a resend, a clock step)."""
        out: list[int] = []
        for seg in self.by_segment:
            if segment is not None and seg != segment:
                continue
            times, order = self._time_order(seg)
            lo = bisect.bisect_left(times, start)
            hi = bisect.bisect_right(times, stop) if closed else bisect.bisect_left(times, stop)
            out.extend(order[lo:hi])
        return sorted(out)

    def _time_order(self, segment: str) -> tuple[list[float], list[int]]:
        """The segment's frames sorted by capture time (unknown times left out), kept until it grows: a mark
        of many time ranges is a bisection per range, not a pass over every frame."""
        idx = self.by_segment[segment]
        cached = self._by_time.get(segment)
        if cached is None or cached[2] != len(idx):
            order = sorted((i for i in idx if not math.isnan(self.times[i])), key=self.times.__getitem__)
            cached = ([self.times[i] for i in order], order, len(idx))
            self._by_time[segment] = cached
        return cached[0], cached[1]


class FrameTimes:
    """Up to `size` sessions' SessionFrames, least recently used dropped first (keyed by session path)."""

    def __init__(self, size: int = 16) -> None:
        self.size = size
        self._frames: OrderedDict[str, SessionFrames] = OrderedDict()
        self._lock = threading.Lock()

    @contextmanager
    def use(self, reader: SessionReader) -> Iterator[SessionFrames]:
        """The session's frames, up to date with `reader` (a leased, refreshed reader), locked while used."""
        key = str(reader.path)
        with self._lock:
            frames = self._frames.pop(key, None)
            if frames is None or len(frames) > len(reader):  # new, or renumbered (a repair): read again
                frames = SessionFrames()
            self._frames[key] = frames
            while len(self._frames) > self.size:
                self._frames.popitem(last=False)
        with frames.lock:
            frames.extend(reader)
            yield frames
