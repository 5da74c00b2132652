"""The world's appearance as one texture atlas: the top-down floor and the four room walls, unrolled.

Floor (top of the atlas, 1 cm per texel, north up): speckled linoleum with tile seams every 0.5 m, lamp pools,
white edge tape along both track edges, a dashed yellow centre line and the start tape across the track
(`Track.tape`: blue floor-marking tape, 5 cm, on the start/finish line unless the track file moves it). Walls
(below the floor, side by side in one strip, 2 cm per texel): a coloured wall per side with a dark skirting
board, doors, windows and posters at seeded places, and a band of ceiling above. The renderer samples this
atlas with one `cv2.remap` per frame, so anything drawn here appears in the camera image with the right
perspective.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivelab.sim.track import Track

FLOOR_RES = 0.01  # m per floor texel
WALL_RES = 0.02  # m per wall texel
WALL_HEIGHT = 2.4  # m
CEILING_ROWS = 12  # texels of ceiling colour above each wall strip (rays above the wall top land here)
TAPE_WIDTH = 0.05  # m, edge tape
DASH_WIDTH = 0.03  # m, centre line
DASH_PERIOD, DASH_ON = 0.30, 0.15  # m
WALL_COLOURS = ((196, 205, 214), (222, 214, 190), (190, 208, 190), (210, 200, 205))  # RGB, S E N W


@dataclass(frozen=True)
class Atlas:
    """The texture (RGBA uint8: 4 channels remap twice as fast as 3) and where each part lies in it."""

    image: np.ndarray  # (rows, cols, 4) uint8 RGBA, alpha unused
    floor_shape: tuple[int, int]  # (rows, cols) of the floor region at the top
    wall_row: int  # first row of the wall strip (its ceiling band), below the floor
    wall_cols: tuple[int, int, int, int]  # first column of the S, E, N, W walls in the strip


def _floor(track: Track, rng: np.random.Generator) -> np.ndarray:
    r = track.room
    cols = math.ceil((r.xmax - r.xmin) / FLOOR_RES)
    rows = math.ceil((r.ymax - r.ymin) / FLOOR_RES)
    # World coordinates of every texel centre (row 0 is the north edge).
    xs = r.xmin + (np.arange(cols, dtype=np.float32) + 0.5) * FLOOR_RES
    ys = r.ymax - (np.arange(rows, dtype=np.float32) + 0.5) * FLOOR_RES
    gx, gy = np.meshgrid(xs, ys)
    # Linoleum: base colour, low-frequency mottling, fine speckle.
    base = np.array([122, 117, 108], np.float32)
    mottle = cv2.resize(rng.normal(0, 1, (rows // 40 + 2, cols // 40 + 2)).astype(np.float32), (cols, rows))
    speckle = rng.normal(0, 1, (rows, cols)).astype(np.float32)
    shade = 1.0 + 0.04 * mottle + 0.03 * speckle
    seams = (np.abs(((gx + 0.25) % 0.5) - 0.25) < 0.006) | (np.abs(((gy + 0.25) % 0.5) - 0.25) < 0.006)
    shade[seams] *= 0.82
    # Lamp pools: a few soft bright discs from ceiling lamps.
    lamps = np.ones_like(shade)
    for _ in range(6):
        lx, ly = rng.uniform(r.xmin + 1, r.xmax - 1), rng.uniform(r.ymin + 1, r.ymax - 1)
        radius = rng.uniform(0.9, 1.6)
        lamps *= 1.0 + 0.18 * np.exp(-((gx - lx) ** 2 + (gy - ly) ** 2) / (2 * radius**2))
    shade *= lamps
    img = np.clip(base[None, None, :] * shade[..., None], 0, 255)
    # Track markings from the nearest-centreline grid (same 1 cm cells).
    nearest = track.nearest_index(gx, gy)
    cx, cy = track.x[nearest], track.y[nearest]
    hd = track.heading[nearest]
    dx, dy = gx - cx, gy - cy
    lat = -dx * np.sin(hd) + dy * np.cos(hd)
    prog = (track.s[nearest] + dx * np.cos(hd) + dy * np.sin(hd)) % track.length
    tape = np.abs(np.abs(lat) - track.width / 2) < TAPE_WIDTH / 2
    dash = (np.abs(lat) < DASH_WIDTH / 2) & ((prog % DASH_PERIOD) < DASH_ON)
    st = track.tape
    along = np.abs(np.remainder(prog - st.progress + track.length / 2, track.length) - track.length / 2)
    start = (along < st.width / 2) & (np.abs(lat) < track.width / 2 + TAPE_WIDTH / 2)  # over the edge tapes
    img[tape] = (236, 236, 230)
    img[dash] = (222, 188, 48)
    # Laid on top of the other markings; lit by the lamp pools like the floor (a detector must cope with it).
    img[start] = np.clip(np.array(st.colour, np.float32) * lamps[start][:, None], 0, 255)
    out = img.astype(np.uint8)
    # A slight blur stands in for mip-mapping: distant floor texels are minified several times.
    return cv2.GaussianBlur(out, (3, 3), 0.7)


def _wall(length: float, colour: tuple[int, int, int], rng: np.random.Generator) -> np.ndarray:
    cols = math.ceil(length / WALL_RES) + 1
    rows = round(WALL_HEIGHT / WALL_RES)
    img = np.empty((rows, cols, 3), np.float32)
    img[:] = colour
    img *= (1.0 + 0.02 * rng.normal(0, 1, (rows, cols)))[..., None]

    def rect(x0: float, z0: float, x1: float, z1: float, c: tuple[int, int, int]) -> None:
        c0, c1 = int(x0 / WALL_RES), int(x1 / WALL_RES)
        r0, r1 = rows - int(z1 / WALL_RES), rows - int(z0 / WALL_RES)
        img[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = c

    x = rng.uniform(0.3, 1.0)
    while x < length - 1.4:
        kind = rng.choice(["door", "window", "poster", "radiator"])
        if kind == "door":
            rect(x, 0, x + 0.9, 2.05, (112, 78, 52))
            rect(x + 0.75, 1.0, x + 0.8, 1.06, (200, 190, 120))
            x += 0.9
        elif kind == "window":
            rect(x, 0.9, x + 1.2, 2.1, (92, 90, 96))
            rect(x + 0.05, 0.95, x + 1.15, 2.05, (226, 236, 246))
            x += 1.2
        elif kind == "poster":
            c = tuple(int(v) for v in rng.integers(30, 230, 3))
            rect(x, 1.0, x + 0.6, 1.8, (c[0], c[1], c[2]))
            x += 0.6
        else:
            rect(x, 0.15, x + 1.0, 0.7, (235, 235, 235))
            for k in range(10):
                rect(x + 0.05 + k * 0.1, 0.2, x + 0.08 + k * 0.1, 0.65, (190, 190, 190))
            x += 1.0
        x += rng.uniform(0.4, 1.5)
    rect(0, 0, length + 1, 0.08, (60, 52, 48))  # skirting board
    ceiling = np.empty((CEILING_ROWS, cols, 3), np.float32)
    ceiling[:] = (238, 238, 236)
    return np.clip(np.concatenate([ceiling, img]), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _cached(track: Track, seed: int) -> Atlas:
    rng = np.random.default_rng([seed, 1717])
    floor = _floor(track, rng)
    r = track.room
    lengths = (r.xmax - r.xmin, r.ymax - r.ymin, r.xmax - r.xmin, r.ymax - r.ymin)
    walls = [_wall(length, colour, rng) for length, colour in zip(lengths, WALL_COLOURS, strict=True)]
    # The walls lie side by side in one strip, S E N W: the texel column is then the perimeter position.
    starts = [0]
    for length in lengths[:-1]:
        starts.append(starts[-1] + round(length / WALL_RES))
    strip_cols = starts[-1] + walls[-1].shape[1]
    strip = walls[0].shape[0]
    width = max(floor.shape[1], strip_cols)
    atlas = np.zeros((floor.shape[0] + strip, width, 4), np.uint8)
    atlas[: floor.shape[0], : floor.shape[1], :3] = floor
    r0 = floor.shape[0]
    for c0, w in zip(starts, walls, strict=True):
        atlas[r0 : r0 + strip, c0 : c0 + w.shape[1], :3] = w
    return Atlas(atlas, (floor.shape[0], floor.shape[1]), r0, (starts[0], starts[1], starts[2], starts[3]))


def build_atlas(track: Track, seed: int) -> Atlas:
    """The atlas for a track and a seed (cached: the same pair gives the same, shared, read-only texture)."""
    atlas = _cached(track, seed)
    atlas.image.setflags(write=False)
    return atlas
