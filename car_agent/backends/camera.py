"""Cameras for the hardware car: OpenCV VideoCapture or Picamera2, read on a thread, latest frame wins.

A grabber thread reads the source as fast as it delivers and keeps only the newest frame with its capture
time, so the drive loop never gets a frame that waited in a driver buffer (which would add latency that no
telemetry shows). `read()` returns the next frame newer than the last one it returned.
The seam is `FrameSource`: `read() -> (ok, BGR image)` and `release()`, i.e. cv2.VideoCapture's shape.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import cv2
import numpy as np

from drivelab.core.errors import DrivelabError

log = logging.getLogger(__name__)


class CameraError(DrivelabError, RuntimeError):
    """The camera could not be opened, or delivered no frame in time."""


class FrameSource(Protocol):
    """What the grabber needs from a camera (cv2.VideoCapture has exactly this)."""

    def read(self) -> tuple[bool, Any]: ...

    def release(self) -> None: ...


def open_opencv(source: int | str, width: int, height: int, fps: float) -> FrameSource:
    """A cv2.VideoCapture on a device index, file or URL, asked for the given size and rate."""
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise CameraError(f"OpenCV cannot open camera {source!r}")
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    cap.set(cv2.CAP_PROP_FPS, fps)
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    return cap


class Picamera2Source:
    """The Raspberry Pi camera through Picamera2, as a FrameSource of BGR frames."""

    def __init__(self, width: int, height: int, fps: float) -> None:
        try:
            from picamera2 import Picamera2  # type: ignore[import-not-found]
        except ImportError as exc:
            raise CameraError(
                "camera type 'picamera2' needs the picamera2 package (Raspberry Pi OS)"
            ) from exc
        self.cam = Picamera2()
        # "RGB888" in libcamera's naming is B, G, R in memory: already OpenCV's order.
        config = self.cam.create_video_configuration(
            main={"size": (width, height), "format": "RGB888"}, controls={"FrameRate": fps}
        )
        self.cam.configure(config)
        self.cam.start()

    def read(self) -> tuple[bool, Any]:
        return True, self.cam.capture_array()

    def release(self) -> None:
        self.cam.stop()
        self.cam.close()


class ThreadedCamera:
    """Grabs frames on a thread; `read()` -> (RGB image (H, W, 3) uint8 at the output size, capture time)."""

    def __init__(
        self,
        source: FrameSource,
        *,
        width: int,
        height: int,
        rotate180: bool = False,
        timeout_s: float = 1.0,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.source = source
        self.size = (width, height)
        self.rotate180 = rotate180
        self.timeout_s = timeout_s
        self._now = now
        self._cond = threading.Condition()
        self._frame: np.ndarray | None = None
        self._time = 0.0
        self._count = 0
        self._returned = 0
        self._failures = 0
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._grab, name="car-camera", daemon=True)
        self._thread.start()

    def _grab(self) -> None:
        while not self._closing.is_set():
            try:
                ok, bgr = self.source.read()
            except Exception as exc:  # a driver error must not kill the grabber silently
                ok, bgr = False, None
                log.error("camera read raised: %s", exc)
            t = self._now()
            if not ok or bgr is None:
                self._failures += 1
                time.sleep(0.01)
                continue
            with self._cond:
                self._frame, self._time = bgr, t
                self._count += 1
                self._cond.notify_all()

    def read(self) -> tuple[np.ndarray, float]:
        """The next new frame; raises CameraError after `timeout_s` without one."""
        deadline = self._now() + self.timeout_s
        with self._cond:
            while self._count == self._returned:
                left = deadline - self._now()
                if left <= 0:
                    raise CameraError(
                        f"no camera frame for {self.timeout_s:.1f} s ({self._failures} failed reads)"
                    )
                self._cond.wait(left)
            bgr, t = self._frame, self._time
            self._returned = self._count
        assert bgr is not None
        if bgr.ndim != 3 or bgr.shape[2] != 3:
            raise CameraError(f"camera gave a frame of shape {bgr.shape}, expected (H, W, 3)")
        if (bgr.shape[1], bgr.shape[0]) != self.size:
            bgr = cv2.resize(bgr, self.size, interpolation=cv2.INTER_AREA)
        if self.rotate180:
            bgr = cv2.rotate(bgr, cv2.ROTATE_180)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t

    def close(self) -> None:
        self._closing.set()
        self._thread.join(2.0)
        self.source.release()
