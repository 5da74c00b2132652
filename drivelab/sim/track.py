"""Tracks made of straights and circular arcs: centreline samples, turns, room walls, O(1) nearest-point
lookup.

A track is a closed centreline driven counter-clockwise, starting at the start/finish line (s = 0). Its spec
is a dict, or a JSON file read by trackfile.py (schema in docs/tracks.md):

    {"name": "tartu17", "width": 0.75, "room_margin": 1.0,
     "segments": [{"type": "straight", "length": 1.8}, {"type": "arc", "radius": 0.9, "angle_deg": 90}, ...]}

Arcs with a positive angle turn left. The start line lies at the beginning of the first segment, which must be
a straight; the car starts there heading along +x from (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from drivelab.sim.errors import TrackError

SAMPLE_STEP = 0.01  # m between centreline samples
GRID_RES = 0.01  # m per cell of the nearest-point lookup grid
CLOSURE_TOLERANCE = 0.02  # m; and 0.5 degree of heading
# Lab-sized tracks only: the lookup grid, the floor texture and the friction grid cover the room at 1-2 cm, so
# memory grows with its area (a 33 x 23 m room took 1.4 GB), and the overlap check with the length squared.
MAX_LENGTH_M = 100.0  # centreline
MAX_ROOM_SIDE_M = 20.0  # each side of the room (the track's extent plus its half width and room margin)


@dataclass(frozen=True)
class Segment:
    """One piece of centreline: a straight (radius 0) or a circular arc (angle > 0 turns left)."""

    kind: str  # "straight" | "arc"
    length: float  # m along the centreline
    radius: float = 0.0  # m, arcs only
    angle: float = 0.0  # rad, signed, arcs only

    @property
    def curvature(self) -> float:
        return 0.0 if self.kind == "straight" else math.copysign(1.0 / self.radius, self.angle)


@dataclass(frozen=True)
class Turn:
    """A run of consecutive arcs bending the same way."""

    direction: str  # "left" | "right"
    angle_deg: float
    min_radius: float
    start_s: float
    end_s: float


@dataclass(frozen=True)
class StartTape:
    """The coloured tape laid across the track at the start/finish line: what a start-line detector sees.

    Blue vinyl floor-marking tape, 50 mm wide: a colour labs mark floors with, far in hue from the white
    edge tape, the yellow centre line and the grey floor (car_agent/detector.py looks for it by hue).
    """

    colour: tuple[int, int, int] = (28, 94, 196)  # RGB
    width: float = 0.05  # m along the track
    progress: float = 0.0  # m along the centreline of the tape's middle (0: the start/finish line)


@dataclass(frozen=True)
class Room:
    """The rectangle of room walls around the track, in track coordinates (m)."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float


class Track:
    """A closed track: centreline samples every 1 cm, width, turns, room walls and a nearest-point grid."""

    def __init__(
        self,
        name: str,
        width: float,
        segments: list[Segment],
        room_margin: float = 1.0,
        where: str = "",
        tape: StartTape | None = None,
    ) -> None:
        where = f"{where}: track {name!r}" if where else f"track {name!r}"
        if not (0.2 <= width <= 5.0):
            raise TrackError(f"{where}: 'width' must be within [0.2, 5] m, got {width}")
        if not (0.3 <= room_margin <= 10.0):
            raise TrackError(f"{where}: 'room_margin' must be within [0.3, 10] m, got {room_margin}")
        for i, seg in enumerate(segments):
            if seg.kind == "arc" and seg.radius < width / 2 + 0.05:
                raise TrackError(
                    f"{where}: segments[{i}] radius {seg.radius} m is tighter than half the width + 5 cm"
                )
        self.name, self.width, self.segments = name, float(width), list(segments)
        self.length = float(sum(seg.length for seg in segments))
        if self.length > MAX_LENGTH_M:
            raise TrackError(
                f"{where}: the centreline is {self.length:.1f} m long; a lab-sized track is at most "
                f"{MAX_LENGTH_M:g} m"
            )
        self._sample(where)
        pad = width / 2 + room_margin
        sides = (float(np.ptp(self.x)) + 2 * pad, float(np.ptp(self.y)) + 2 * pad)
        if max(sides) > MAX_ROOM_SIDE_M:
            raise TrackError(
                f"{where}: its room would be {sides[0]:.1f} x {sides[1]:.1f} m; a lab-sized track's room is "
                f"at most {MAX_ROOM_SIDE_M:g} m a side"
            )
        self._check_overlap(where)
        self.tape = tape or StartTape()
        if not 0.0 <= self.tape.progress < self.length:
            raise TrackError(
                f"{where}: 'start_tape.progress' must be within [0, {self.length:.3f}) m (the centreline "
                f"length), got {self.tape.progress}"
            )
        xs, ys = self.x, self.y
        pad = width / 2 + room_margin
        self.room = Room(
            float(xs.min() - pad), float(ys.min() - pad), float(xs.max() + pad), float(ys.max() + pad)
        )
        self._build_grid()

    # --- geometry -------------------------------------------------------------------------------------------
    def _sample(self, where: str) -> None:
        n = max(round(self.length / SAMPLE_STEP), 8)
        s = np.arange(n, dtype=np.float64) * (self.length / n)
        x = np.empty(n)
        y = np.empty(n)
        h = np.empty(n)
        k = np.empty(n)
        px = py = ph = 0.0
        s0 = 0.0
        for seg in self.segments:
            sel = (s >= s0 - 1e-12) & (s < s0 + seg.length - 1e-12)
            u = s[sel] - s0
            if seg.kind == "straight":
                x[sel] = px + u * math.cos(ph)
                y[sel] = py + u * math.sin(ph)
                h[sel] = ph
                k[sel] = 0.0
            else:
                c = seg.curvature
                x[sel] = px + (np.sin(ph + c * u) - math.sin(ph)) / c
                y[sel] = py - (np.cos(ph + c * u) - math.cos(ph)) / c
                h[sel] = ph + c * u
                k[sel] = c
            px, py, ph = self._advance(px, py, ph, seg)
            s0 += seg.length
        closure = math.hypot(px, py)
        turn = math.degrees(ph)
        if closure > CLOSURE_TOLERANCE or abs(turn - 360.0) > 0.5:
            raise TrackError(
                f"{where}: centreline does not close: ends {closure:.3f} m from the start (x {px:+.3f} m "
                f"along the start heading, y {py:+.3f} m to its left) with total turning {turn:.1f} deg "
                f"(needs < {CLOSURE_TOLERANCE} m and +360 deg, i.e. counter-clockwise; docs/tracks.md)"
            )
        self.s, self.x, self.y = s, x, y
        self.heading = np.mod(h + math.pi, 2 * math.pi) - math.pi
        self.curvature = k
        self.step = self.length / n

    @staticmethod
    def _advance(px: float, py: float, ph: float, seg: Segment) -> tuple[float, float, float]:
        if seg.kind == "straight":
            return px + seg.length * math.cos(ph), py + seg.length * math.sin(ph), ph
        c = seg.curvature
        nh = ph + seg.angle
        return px + (math.sin(nh) - math.sin(ph)) / c, py - (math.cos(nh) - math.cos(ph)) / c, nh

    def _check_overlap(self, where: str) -> None:
        stride = 5  # 5 cm: enough to catch a crossing or parallel runs closer than the width
        xs, ys, ss = self.x[::stride], self.y[::stride], self.s[::stride]
        d = np.hypot(xs[:, None] - xs[None, :], ys[:, None] - ys[None, :])
        ds = np.abs(ss[:, None] - ss[None, :])
        ds = np.minimum(ds, self.length - ds)
        # Points far apart along the track must be at least a width plus a margin apart in space.
        bad = (d < self.width + 0.15) & (ds > 1.6 * (self.width + 0.15))
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise TrackError(
                f"{where}: the track comes within {d[i, j]:.2f} m of itself between s={ss[i]:.2f} m and "
                f"s={ss[j]:.2f} m (needs the width + 0.15 m)"
            )

    def _build_grid(self) -> None:
        r = self.room
        self.grid_w = math.ceil((r.xmax - r.xmin) / GRID_RES) + 1
        self.grid_h = math.ceil((r.ymax - r.ymin) / GRID_RES) + 1
        src = np.ones((self.grid_h, self.grid_w), np.uint8)
        gx = np.round((self.x - r.xmin) / GRID_RES).astype(np.int64)
        gy = np.round((self.y - r.ymin) / GRID_RES).astype(np.int64)
        src[gy, gx] = 0
        _, raw = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        labels = np.asarray(raw, np.int32)  # (grid_h, grid_w) label of the nearest zero pixel
        lut = np.zeros(int(labels.max()) + 1, np.int32)
        lut[labels[gy, gx]] = np.arange(len(gx), dtype=np.int32)
        self._nearest = lut[labels]  # (grid_h, grid_w) index of the nearest centreline sample
        self._nearest_list: list[list[int]] = self._nearest.tolist()  # plain ints: fast scalar lookups
        self._xl = self.x.tolist()
        self._yl = self.y.tolist()
        self._cl = np.cos(self.heading).tolist()
        self._sl = np.sin(self.heading).tolist()
        self._hl = self.heading.tolist()
        self._kl = self.curvature.tolist()

    # --- queries --------------------------------------------------------------------------------------------
    def locate(self, x: float, y: float) -> tuple[float, float, float]:
        """(progress s in [0, length), signed lateral offset (m, > 0 left of the centreline), heading)."""
        r = self.room
        gi = min(max(int((x - r.xmin) / GRID_RES + 0.5), 0), self.grid_w - 1)
        gj = min(max(int((y - r.ymin) / GRID_RES + 0.5), 0), self.grid_h - 1)
        i = self._nearest_list[gj][gi]
        n = len(self._xl)
        c, s = self._cl[i], self._sl[i]
        # One refinement: the grid cell's sample may be a centimetre or two off along the track.
        i = (i + round(((x - self._xl[i]) * c + (y - self._yl[i]) * s) / self.step)) % n
        dx, dy = x - self._xl[i], y - self._yl[i]
        c, s = self._cl[i], self._sl[i]
        along = dx * c + dy * s
        lateral = -dx * s + dy * c
        prog = (i * self.step + along) % self.length
        return prog, lateral, self._hl[i] + self._kl[i] * along

    def nearest_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index of the nearest centreline sample (grid resolution) for arrays of points."""
        r = self.room
        gi = np.clip(np.rint((x - r.xmin) / GRID_RES), 0, self.grid_w - 1).astype(np.int64)
        gj = np.clip(np.rint((y - r.ymin) / GRID_RES), 0, self.grid_h - 1).astype(np.int64)
        return self._nearest[gj, gi]

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """Centreline (x, y, heading) at progress s (wraps)."""
        u = (s % self.length) / self.step
        i = int(u) % len(self.s)
        j = (i + 1) % len(self.s)
        f = u - int(u)
        dh = math.remainder(self._hl[j] - self._hl[i], 2 * math.pi)
        return (
            self._xl[i] + f * (self._xl[j] - self._xl[i]),
            self._yl[i] + f * (self._yl[j] - self._yl[i]),
            self._hl[i] + f * dh,
        )

    def curvature_at(self, s: float) -> float:
        """Signed curvature (1/m, > 0 left) of the centreline at progress s."""
        return float(self.curvature[int((s % self.length) / self.step) % len(self.s)])

    def turns(self) -> list[Turn]:
        """Consecutive same-direction arcs merged into turns, in driving order."""
        out: list[Turn] = []
        s0 = 0.0
        for seg in self.segments:
            if seg.kind == "arc":
                direction = "left" if seg.angle > 0 else "right"
                prev = out[-1] if out else None
                if prev is not None and prev.direction == direction and abs(prev.end_s - s0) < 1e-9:
                    out[-1] = Turn(
                        direction,
                        prev.angle_deg + abs(math.degrees(seg.angle)),
                        min(prev.min_radius, seg.radius),
                        prev.start_s,
                        s0 + seg.length,
                    )
                else:
                    out.append(Turn(direction, abs(math.degrees(seg.angle)), seg.radius, s0, s0 + seg.length))
            s0 += seg.length
        return out

    @property
    def min_radius(self) -> float:
        return min((seg.radius for seg in self.segments if seg.kind == "arc"), default=math.inf)

    def longest_straight(self) -> float:
        return max(seg.length for seg in self.segments if seg.kind == "straight")

    def to_spec(self) -> dict[str, Any]:
        """The JSON-able spec this track was built from."""
        segs: list[dict[str, Any]] = []
        for seg in self.segments:
            if seg.kind == "straight":
                segs.append({"type": "straight", "length": seg.length})
            else:
                segs.append({"type": "arc", "radius": seg.radius, "angle_deg": math.degrees(seg.angle)})
        spec: dict[str, Any] = {"name": self.name, "width": self.width, "segments": segs}
        if self.tape != StartTape():
            t = self.tape
            spec["start_tape"] = {"colour": list(t.colour), "width": t.width, "progress": t.progress}
        return spec
