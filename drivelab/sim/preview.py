"""Preview pictures of a simulated drive: a contact sheet of camera frames, and a top-down map of the driven
path coloured by speed with the wall hits marked. OpenCV only (no matplotlib on the car).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from drivelab.sim.events import InfractionEvent
from drivelab.sim.textures import FLOOR_RES, build_atlas
from drivelab.sim.track import Track


def contact_sheet(
    frames: Sequence[np.ndarray], labels: Sequence[str], *, cols: int = 6, scale: int = 2
) -> np.ndarray:
    """Frames (RGB uint8, one shape) tiled `cols` wide, each enlarged `scale` times, its label below it."""
    if not frames:
        raise ValueError("contact_sheet needs at least one frame")
    h, w = frames[0].shape[:2]
    th, tw, pad = h * scale, w * scale, 4
    label_h = 18
    rows = math.ceil(len(frames) / cols)
    sheet = np.full((rows * (th + label_h + pad) + pad, cols * (tw + pad) + pad, 3), 32, np.uint8)
    for i, (frame, label) in enumerate(zip(frames, labels, strict=True)):
        r, c = divmod(i, cols)
        y0, x0 = pad + r * (th + label_h + pad), pad + c * (tw + pad)
        sheet[y0 : y0 + th, x0 : x0 + tw] = cv2.resize(frame, (tw, th), interpolation=cv2.INTER_NEAREST)
        cv2.putText(
            sheet,
            label,
            (x0 + 2, y0 + th + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (230, 230, 230),
            1,
            cv2.LINE_AA,
        )
    return sheet


def path_map(
    track: Track,
    samples: Sequence[tuple[float, float, float, float, float]],
    hits: Sequence[InfractionEvent],
    *,
    seed: int = 0,
    px_per_m: float = 90.0,
    title: str = "",
) -> np.ndarray:
    """Top-down RGB picture of the room: the path (samples t, x, y, yaw, v) coloured by speed, hits as X."""
    atlas = build_atlas(track, seed)
    fr, fc = atlas.floor_shape
    floor = np.ascontiguousarray(atlas.image[:fr, :fc, :3])
    k = px_per_m * FLOOR_RES
    img = cv2.resize(floor, (round(fc * k), round(fr * k)), interpolation=cv2.INTER_AREA)
    img = (img.astype(np.float32) * 0.7).astype(np.uint8)
    room = track.room

    def px(x: float, y: float) -> tuple[int, int]:
        return round((x - room.xmin) * px_per_m), round((room.ymax - y) * px_per_m)

    speeds = np.array([s[4] for s in samples], np.float32) if samples else np.zeros(0, np.float32)
    # Colour range from the speeds driven (2nd-99.5th percentile), so corner slow-downs show.
    vmin = float(np.percentile(speeds, 2)) if speeds.size else 0.0
    vmax = max(float(np.percentile(speeds, 99.5)) if speeds.size else 1.0, vmin + 0.1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO)[:, 0, ::-1]
    for (_, x0, y0, _, v0), (_, x1, y1, _, _) in itertools.pairwise(samples):
        if math.hypot(x1 - x0, y1 - y0) > 0.5:  # a reset after a wall hit: no line across
            continue
        colour = lut[min(255, max(0, int(255 * (v0 - vmin) / (vmax - vmin))))]
        cv2.line(img, px(x0, y0), px(x1, y1), tuple(int(c) for c in colour), 2, cv2.LINE_AA)
    for hit in hits:
        cx, cy = px(hit.x, hit.y)
        cv2.line(img, (cx - 7, cy - 7), (cx + 7, cy + 7), (255, 40, 40), 3, cv2.LINE_AA)
        cv2.line(img, (cx - 7, cy + 7), (cx + 7, cy - 7), (255, 40, 40), 3, cv2.LINE_AA)
    sx, sy, sh = track.pose_at(0.0)
    nx, ny = -math.sin(sh) * track.width / 2, math.cos(sh) * track.width / 2
    cv2.line(img, px(sx - nx, sy - ny), px(sx + nx, sy + ny), (255, 255, 255), 3)
    # Legend: speed colour bar and the title.
    bar_w, bar_h, x0, y0 = 200, 12, 12, img.shape[0] - 34
    bar = np.repeat(cv2.resize(lut[None, :, :], (bar_w, 1)), bar_h, axis=0)
    img[y0 : y0 + bar_h, x0 : x0 + bar_w] = bar
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"{vmin:.2f}", (x0, y0 + bar_h + 14), font, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(img, f"{vmax:.2f} m/s", (x0 + bar_w - 60, y0 + bar_h + 14), font, 0.45, (255, 255, 255), 1)
    cv2.putText(img, f"{len(hits)} wall hits (X)", (x0 + bar_w + 16, y0 + 11), font, 0.5, (255, 90, 90), 1)
    if title:
        cv2.putText(img, title, (12, 24), font, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB image as PNG (parents created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(p), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {p}")
    return p
