"""Test shorthand: append a frame given as keyword fields (the writer takes a validated FrameHeader)."""

from __future__ import annotations

from typing import Any

from drivelab.core.recording import SessionWriter
from drivelab.core.wire import FrameHeader


def append_frame(writer: SessionWriter, *, segment: str, wall_time: float, jpeg: bytes, **fields: Any) -> int:
    """writer.append(FrameHeader(**fields), jpeg, segment=..., wall_time=...); returns the frame's index."""
    return writer.append(FrameHeader(**fields), jpeg, segment=segment, wall_time=wall_time)
