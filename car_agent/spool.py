"""The car's outgoing frame path: a non-blocking hand-off from the drive loop, JPEG encoding, and the spool.

The spool holds encoded frames the server has not acknowledged yet.

Frames enter in sequence order and leave only when a cumulative `frame_ack` covers them, so a frame sent
just before the link dropped is sent again after reconnecting (the server deduplicates by car, boot, seq).
The spool is bounded by count and by bytes; when full, the oldest frames are dropped and counted, with a
warning, because a car that cannot reach its server must keep driving (or stopping) without growing memory.
The spool is thread-safe: the frame encoder adds, the link thread reads and acknowledges.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from car_agent.frames import FrameEncodeError, encode_jpeg
from drivelab.core import wire
from drivelab.core.errors import DrivelabError

log = logging.getLogger(__name__)


class SpoolError(DrivelabError, ValueError):
    """A frame that cannot be spooled (out of order, or larger than the whole spool)."""


@dataclass(frozen=True)
class SpoolStats:
    """Counters since start: frames added, acknowledged, dropped when full; what is held now."""

    added: int
    acked: int
    dropped: int
    held: int
    held_bytes: int
    acked_upto: int


class Spool:
    """Ordered seq -> encoded frame bytes, bounded by `max_frames` and `max_bytes`."""

    def __init__(self, max_frames: int = 2400, max_bytes: int = 64 * 1024 * 1024) -> None:
        if max_frames < 1 or max_bytes < 1:
            raise ValueError("spool bounds must be positive")
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        self._frames: OrderedDict[int, bytes] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self._added = 0
        self._acked = 0
        self._dropped = 0
        self._acked_upto = -1
        self._last_seq = -1

    def add(self, seq: int, data: bytes) -> int:
        """Keep a frame until acknowledged; returns how many old frames were dropped to make room."""
        if len(data) > self.max_bytes:
            raise SpoolError(f"frame {seq} is {len(data)} bytes, the whole spool holds {self.max_bytes}")
        dropped = 0
        with self._lock:
            if seq <= self._last_seq:
                raise SpoolError(f"frame {seq} is not after the last spooled frame {self._last_seq}")
            self._last_seq = seq
            while self._frames and (
                len(self._frames) >= self.max_frames or self._bytes + len(data) > self.max_bytes
            ):
                _, old = self._frames.popitem(last=False)
                self._bytes -= len(old)
                dropped += 1
            self._frames[seq] = data
            self._bytes += len(data)
            self._added += 1
            self._dropped += dropped
            total = self._dropped
        if dropped and (total - dropped < 1 <= total or _crossed_power_of_ten(total - dropped, total)):
            # rate-limited: a long outage drops a frame per capture, which must not flood the log
            log.warning("spool full: dropping the oldest unacknowledged frames (%d dropped in all)", total)
        return dropped

    def ack(self, upto_seq: int) -> int:
        """Forget every frame with seq <= upto_seq; returns how many were released."""
        released = 0
        with self._lock:
            self._acked_upto = max(self._acked_upto, upto_seq)
            while self._frames:
                seq = next(iter(self._frames))
                if seq > upto_seq:
                    break
                self._bytes -= len(self._frames.pop(seq))
                released += 1
            self._acked += released
        return released

    def after(self, seq: int, limit: int = 64) -> list[tuple[int, bytes]]:
        """Up to `limit` held frames with seq > `seq`, oldest first (what to send next)."""
        with self._lock:
            out: list[tuple[int, bytes]] = []
            for s, data in self._frames.items():
                if s > seq:
                    out.append((s, data))
                    if len(out) >= limit:
                        break
            return out

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)

    def stats(self) -> SpoolStats:
        with self._lock:
            return SpoolStats(
                self._added, self._acked, self._dropped, len(self._frames), self._bytes, self._acked_upto
            )


def _crossed_power_of_ten(before: int, after: int) -> bool:
    """True when a counter went past 10, 100, 1000, ... (or another multiple of 1000) in this step."""
    marks = [10**k for k in range(1, 4)]
    return any(before < m <= after for m in marks) or after // 1000 > before // 1000


@dataclass(frozen=True)
class OutgoingFrame:
    """What the drive loop hands over: the raw image and its finished header (encoding happens later)."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    header: wire.FrameHeader


class FrameStreamer:
    """Bounded hand-off from the drive loop to an encoder thread that JPEG-encodes frames into the spool.

    `offer()` never blocks: when the hand-off queue is full the frame is dropped and counted (the encoder is
    behind, which only happens when the CPU is starved). `on_spooled` is called after each frame lands in the
    spool (the link's `notify_frames`).
    """

    def __init__(
        self,
        spool: Spool,
        *,
        on_spooled: Callable[[], None] = lambda: None,
        jpeg_quality: int = 90,
        max_queued: int = 64,
    ) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
        self.spool = spool
        self.on_spooled = on_spooled
        self.jpeg_quality = jpeg_quality
        self.dropped = 0
        self.encode_errors = 0
        self._queue: queue.Queue[OutgoingFrame | None] = queue.Queue(maxsize=max_queued)
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="car-frame-encoder", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """Encode what is queued, then stop the thread."""
        if self._thread is None:
            return
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)

    def offer(self, frame: OutgoingFrame) -> bool:
        """Hand a frame over without blocking; False when it was dropped."""
        try:
            self._queue.put_nowait(frame)
            return True
        except queue.Full:
            self.dropped += 1
            if self.dropped in (1, 10, 100) or self.dropped % 1000 == 0:
                log.warning("frame encoder behind: %d frame(s) dropped before the spool", self.dropped)
            return False

    def encode(self, frame: OutgoingFrame) -> bytes:
        """The binary wire message of one frame."""
        try:
            jpeg = encode_jpeg(frame.image, self.jpeg_quality)
        except FrameEncodeError:
            raise SpoolError(f"JPEG encoding failed for frame {frame.header.seq}") from None
        return wire.encode_frame(frame.header, jpeg)

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            try:
                self.spool.add(frame.header.seq, self.encode(frame))
            except (SpoolError, wire.WireError, cv2.error) as exc:
                self.encode_errors += 1
                log.error("frame %d not spooled: %s", frame.header.seq, exc)
                continue
            except Exception:  # a bug must not end the thread: every later frame would be lost unseen
                self.encode_errors += 1
                log.exception("frame %d not spooled", frame.header.seq)
                continue
            try:
                self.on_spooled()
            except Exception:
                log.exception("on_spooled callback failed")
