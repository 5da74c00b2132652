"""What a car sends for each decided frame: the wire header built from a drive-loop step, and the JPEG.

One place for both, used by the live car (`CarAgent._sink`, `FrameStreamer`) and by headless recording
(`drivelab sim record`), so a recorded session holds exactly what a live car would have sent.
"""

from __future__ import annotations

import cv2
import numpy as np

from car_agent.drive import StepRecord
from car_agent.pilots.modes import Decision
from drivelab.core import wire
from drivelab.core.errors import DrivelabError


class FrameEncodeError(DrivelabError, ValueError):
    """A camera frame that OpenCV could not encode as JPEG."""


def frame_header(record: StepRecord, decision: Decision | None, mode: wire.Mode) -> wire.FrameHeader:
    """The header of one decided frame; `decision` is the mode pilot's record of it (None: `mode` decided)."""
    return wire.FrameHeader(
        seq=record.obs.seq,
        capture_time=record.obs.capture_time,
        steering=record.applied.steering,
        throttle=record.applied.throttle,
        pilot_steering=decision.pilot.steering if decision else record.pilot_command.steering,
        pilot_throttle=decision.pilot.throttle if decision else record.pilot_command.throttle,
        label=decision.label if decision else None,
        mode=decision.mode if decision else mode,
        compute_ms=min(record.compute_s * 1e3, 600_000.0),
        latency_ms=min(max(record.latency_s * 1e3, 0.0), 600_000.0),
        frame_age_ms=min(max(record.frame_age_s * 1e3, 0.0), 600_000.0),
        speed=finite_or_none(record.obs.speed),
        battery_v=finite_or_none(record.obs.battery_v, 0.0),
        pose=decision.pose if decision else None,
    )


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB frame at `quality` (1..100)."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise FrameEncodeError("JPEG encoding failed")
    return buf.tobytes()


def finite_or_none(x: float | None, lo: float = -100.0, hi: float = 100.0) -> float | None:
    """x when a number in [lo, hi] (the header's range), else None: a wild sensor never stops a frame."""
    if x is None or not (lo <= x <= hi):
        return None
    return float(x)
