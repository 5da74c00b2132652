"""The live view of a car: its latest frame, built once into the viewer's binary message on demand."""

from __future__ import annotations

import json
import time
from typing import Any, Protocol

from drivelab.core import wire
from drivelab.core.events import Event


class LiveFrame:
    """The latest frame of a car; the viewer message is built once, on first demand."""

    __slots__ = ("_message", "car_id", "fps", "header", "jpeg", "received", "recording_frames")

    def __init__(
        self, car_id: str, header: wire.FrameHeader, jpeg: bytes, recording_frames: int | None, fps: float
    ) -> None:
        self.car_id = car_id
        self.header = header
        self.jpeg = jpeg
        self.received = time.time()
        self.recording_frames = recording_frames
        self.fps = fps
        self._message: bytes | None = None

    def telemetry(self) -> dict[str, Any]:
        h = self.header
        return {
            "car_id": self.car_id,
            "seq": h.seq,
            "capture_time": h.capture_time,
            "steering": h.steering,
            "throttle": h.throttle,
            "pilot_steering": h.pilot_steering,
            "pilot_throttle": h.pilot_throttle,
            "label": h.label,
            "mode": h.mode,
            "speed": h.speed,
            "pose": h.pose,
            "compute_ms": h.compute_ms,
            "latency_ms": h.latency_ms,
            "fps": round(self.fps, 2),
            "recording_frames": self.recording_frames,
            "server_time": self.received,
        }

    def viewer_message(self) -> bytes:
        """4-byte big-endian header length + JSON header {"type": "frame", ...telemetry} + JPEG."""
        if self._message is None:
            head = json.dumps({"type": "frame", **self.telemetry()}, separators=(",", ":")).encode()
            self._message = len(head).to_bytes(4, "big") + head + self.jpeg
        return self._message


class ViewerSink(Protocol):
    """What the hub needs from a connected viewer (server.viewer.Viewer)."""

    def offer_frame(self, frame: LiveFrame) -> None: ...
    def offer_cars(self, message: str) -> None: ...
    def offer_event(self, car_id: str, event: Event) -> None: ...
