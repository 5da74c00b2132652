"""The live view of a car: its latest frame, built once into the viewer's binary message on demand."""

from __future__ import annotations

import time
from typing import Protocol

from drivelab.core import wire
from drivelab.core.events import Event
from drivelab.core.viewer import ViewerFrame, encode_viewer_frame


class LiveFrame:
    """The latest frame of a car; the viewer message is built once, on first demand."""

    __slots__ = ("_message", "boot_id", "car_id", "fps", "header", "jpeg", "received", "recording_frames")

    def __init__(
        self,
        car_id: str,
        boot_id: str,
        header: wire.FrameHeader,
        jpeg: bytes,
        recording_frames: int | None,
        fps: float,
    ) -> None:
        self.car_id = car_id
        self.boot_id = boot_id
        self.header = header
        self.jpeg = jpeg
        self.received = time.time()
        self.recording_frames = recording_frames
        self.fps = fps
        self._message: bytes | None = None

    def viewer_frame(self) -> ViewerFrame:
        """The header the dashboard gets: the car's frame header plus the server's view of it."""
        return ViewerFrame(
            **self.header.model_dump(),
            car_id=self.car_id,
            boot_id=self.boot_id,
            fps=round(self.fps, 2),
            recording_frames=self.recording_frames,
            server_time=self.received,
        )

    def viewer_message(self) -> bytes:
        """The binary live-frame message (drivelab.core.viewer framing)."""
        if self._message is None:
            self._message = encode_viewer_frame(self.viewer_frame(), self.jpeg)
        return self._message


class ViewerSink(Protocol):
    """What the hub needs from a connected viewer (server.viewer.Viewer)."""

    def offer_frame(self, frame: LiveFrame) -> None: ...
    def offer_cars(self, message: str) -> None: ...
    def offer_event(self, car_id: str, event: Event) -> None: ...
