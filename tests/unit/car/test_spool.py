"""The spool keeps unacknowledged frames in order, bounded by count and bytes, and forgets acked ones."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from car_agent.spool import FrameStreamer, OutgoingFrame, Spool, SpoolError
from drivelab.core import wire


def test_ack_is_cumulative_and_after_returns_in_order() -> None:
    sp = Spool(max_frames=10, max_bytes=1000)
    for seq in (1, 2, 3, 5):
        sp.add(seq, bytes([seq]) * 10)
    assert [s for s, _ in sp.after(1)] == [2, 3, 5]
    assert sp.ack(3) == 3
    assert [s for s, _ in sp.after(-1)] == [5]
    st = sp.stats()
    assert (st.added, st.acked, st.held, st.held_bytes, st.acked_upto) == (4, 3, 1, 10, 3)


def test_full_spool_drops_oldest_and_counts(caplog: pytest.LogCaptureFixture) -> None:
    sp = Spool(max_frames=3, max_bytes=1000)
    with caplog.at_level(logging.WARNING):
        for seq in range(5):
            sp.add(seq, b"x" * 10)
    assert [s for s, _ in sp.after(-1)] == [2, 3, 4]
    assert sp.stats().dropped == 2
    assert caplog.text.count("spool full") == 1  # rate-limited: the first drop, then at 10, 100, ...
    for seq in range(5, 20):
        sp.add(seq, b"x" * 10)
    assert sp.stats().dropped == 17 and caplog.text.count("spool full") == 2


def test_byte_bound_drops_enough_old_frames() -> None:
    sp = Spool(max_frames=100, max_bytes=100)
    sp.add(0, b"a" * 40)
    sp.add(1, b"b" * 40)
    assert sp.add(2, b"c" * 50) == 1  # 80 + 50 > 100: the oldest goes, 40 + 50 fits
    assert [s for s, _ in sp.after(-1)] == [1, 2]
    assert sp.stats().held_bytes == 90
    assert sp.add(3, b"d" * 100) == 2
    assert [s for s, _ in sp.after(-1)] == [3]


def test_refuses_out_of_order_and_oversized_frames() -> None:
    sp = Spool(max_frames=10, max_bytes=100)
    sp.add(5, b"x")
    with pytest.raises(SpoolError):
        sp.add(5, b"y")
    with pytest.raises(SpoolError):
        sp.add(9, b"z" * 101)


def header(seq: int) -> wire.FrameHeader:
    return wire.FrameHeader(seq=seq, capture_time=1.0 + seq, steering=0.1, throttle=0.2, mode="user")


def test_streamer_encodes_frames_into_the_spool_and_never_blocks() -> None:
    sp = Spool()
    streamer = FrameStreamer(sp, max_queued=2)
    img = np.zeros((12, 16, 3), np.uint8)
    img[..., 0] = 200  # red in RGB
    # not started: the queue fills and further offers are dropped at once
    assert streamer.offer(OutgoingFrame(img, header(1)))
    assert streamer.offer(OutgoingFrame(img, header(2)))
    assert not streamer.offer(OutgoingFrame(img, header(3)))
    assert streamer.dropped == 1
    streamer.start()
    streamer.close()
    frames = [wire.decode_frame(data) for _, data in sp.after(-1)]
    assert [f.header.seq for f in frames] == [1, 2]
    bgr = cv2.imdecode(np.frombuffer(frames[0].jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert bgr is not None
    assert bgr[..., 2].mean() > 150 and bgr[..., 0].mean() < 50  # channel order survived the trip


def test_streamer_outlives_a_failing_frame_and_a_failing_callback(caplog: pytest.LogCaptureFixture) -> None:
    sp = Spool()
    calls: list[int] = []

    def flaky_notify() -> None:
        calls.append(len(sp))
        if len(calls) == 1:
            raise RuntimeError("link gone")

    class BuggyStreamer(FrameStreamer):
        def encode(self, frame: OutgoingFrame) -> bytes:
            if frame.header.seq == 2:
                raise TypeError("a bug in the encoder")
            return super().encode(frame)

    streamer = BuggyStreamer(sp, on_spooled=flaky_notify)
    img = np.zeros((12, 16, 3), np.uint8)
    for seq in (1, 2, 3):
        streamer.offer(OutgoingFrame(img, header(seq)))
    with caplog.at_level(logging.ERROR, logger="car_agent.spool"):
        streamer.start()
        streamer.close()
    assert [seq for seq, _ in sp.after(-1)] == [1, 3] and streamer.encode_errors == 1
    assert calls == [1, 2]  # the callback failed once and was called again for the next frame
    assert "on_spooled callback failed" in caplog.text
