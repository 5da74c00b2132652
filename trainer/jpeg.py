"""JPEG checks shared by tub import, tub check/repair and dataset decoding.

A frame's JPEG is whole when it starts with the SOI marker (FF D8 FF), ends with the EOI marker (FF D9,
trailing zero padding allowed) and OpenCV decodes it to a 3-channel image. A 0-byte file, garbage and a
file cut off mid-write all fail one of those, with a reason a person can act on (never a raw cv2.error).
"""

from __future__ import annotations

import cv2
import numpy as np

SOI = b"\xff\xd8\xff"
EOI = b"\xff\xd9"


def jpeg_problem(data: bytes) -> str | None:
    """Why `data` is not a whole JPEG by its markers (cheap, no decoding), or None when it looks whole."""
    if not data:
        return "empty (0 bytes)"
    if not data.startswith(SOI):
        return f"not a JPEG (no SOI marker; starts with {data[:4].hex() or 'nothing'})"
    if not data.rstrip(b"\x00").endswith(EOI):
        return f"cut off (no EOI marker at its end; {len(data)} bytes)"
    return None


def decode_rgb(data: bytes) -> tuple[np.ndarray | None, str | None]:
    """(H, W, 3) uint8 RGB image and None, or None and why the bytes are not a decodable JPEG."""
    problem = jpeg_problem(data)
    if problem is not None:
        return None, problem
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as exc:  # OpenCV asserts on some malformed buffers instead of returning None
        return None, f"undecodable ({str(exc).strip().splitlines()[-1]})"
    if img is None or img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        return None, f"undecodable JPEG data ({len(data)} bytes)"
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), None
