"""The world's appearance as one texture atlas: the top-down floor and the four room walls, unrolled, each
with its mip pyramid.

Floor (top of the atlas, 1 cm per texel, north up): speckled linoleum with 3 mm grout seams every 0.5 m, lamp
pools, white edge tape along both track edges, a dashed yellow centre line and the start tape across the track
(`Track.tape`: blue floor-marking tape, 5 cm, on the start/finish line unless the track file moves it). Walls
(below the floor, side by side in one strip, 2 cm per texel): a painted wall per side with a dark skirting
board, the room's door and window (`ROOM_DECOR`) at seeded places, and a band of ceiling above. The renderer
samples this atlas with one `cv2.remap` per frame, so anything drawn here appears in the camera image with the
right perspective.

Mip pyramid: a camera pixel sees a patch of floor or wall from under a centimetre (the floor below the
bumper) to tens of centimetres (the far floor, at a grazing angle), and a real sensor downscaled to 160x120
averages the scene over that patch. Each part of the atlas is therefore stored at scales 2^(-k/2), k = 0, 1,
2, ... (area-averaged: `cv2.INTER_AREA`), packed side by side with a replicated border; the renderer picks
per pixel the level whose texel matches the pixel's footprint (`Level` maps a level-0 texel coordinate into
the atlas).

The room's light (`drivelab/sim/lighting.py`: a session's colour cast and lamp-pool strength) is baked into
the texels, so an atlas belongs to a (track, seed, light).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from drivelab.sim.lighting import RoomLight
from drivelab.sim.track import Track

FLOOR_RES = 0.01  # m per floor texel
WALL_RES = 0.02  # m per wall texel
WALL_HEIGHT = 2.4  # m
CEILING_ROWS = 12  # texels of ceiling colour above each wall strip (rays above the wall top land here)
TAPE_WIDTH = 0.05  # m, edge tape
DASH_WIDTH = 0.03  # m, centre line
DASH_PERIOD, DASH_ON = 0.30, 0.15  # m
WALL_COLOURS = ((196, 205, 214), (222, 214, 190), (190, 208, 190), (210, 200, 205))  # RGB, S E N W
SEAM_WIDTH, SEAM_DARK = 0.003, 0.25  # m, and how much darker: a vinyl tile's grout line
# What hangs on the room's walls, each placed on a wall and along it by the seed. Calibrated: the lab's walls
# are unknown, and the paper's consecutive-frame differences (22.4 / 38.2) are the only figure about them.
# Measured with today's camera (drivelab/sim/frame_stats.py): the first landing's decoration every 0.4-1.5 m
# of wall (about 20 in a room) gave MSD 77 / 133 (slow / fast, seed 0), two thirds of it from the wall band;
# bare walls 25 / 41 (seeds 0-3); this door and window 29 / 49 (seeds 0-2).
ROOM_DECOR: tuple[str, ...] = ("door", "window")  # kinds: door, window, poster, radiator
DECOR_WIDTH_M = {"door": 0.9, "window": 1.2, "poster": 0.6, "radiator": 1.0}
DOOR_COLOUR = (176, 146, 110)  # light wood: the first landing's dark brown door alone added ~45 % to the MSD


MIP_PAD = 2  # texels of replicated border around each packed level (bilinear taps never bleed across)
MIP_MIN = 4  # texels: the coarsest level is the last one at least this small side


@dataclass(frozen=True)
class Level:
    """Where one mip level lies in the atlas: level-0 coordinate c maps to c * scale + offset, per axis."""

    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float


@dataclass(frozen=True)
class Atlas:
    """The texture (RGBA uint8: 4 channels remap twice as fast as 3) and where each part lies in it.

    Level-0 coordinates are what they were without the pyramid: floor texel (column, row) from the room's
    north-west corner; wall strip (column, row) with rows counted from the atlas top as if the strip began at
    `wall_row`. `floor_levels[k]` / `wall_levels[k]` map them to the level of scale 2^(-k/2)."""

    image: np.ndarray  # (rows, cols, 4) uint8 RGBA, alpha unused
    floor_shape: tuple[int, int]  # (rows, cols) of the floor at level 0
    wall_row: int  # level-0 wall strip coordinates: the strip's first row (its ceiling band)
    wall_cols: tuple[int, int, int, int]  # first column of the S, E, N, W walls in the strip
    floor_levels: tuple[Level, ...]
    wall_levels: tuple[Level, ...]


def _floor(track: Track, rng: np.random.Generator, pools: float) -> np.ndarray:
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
    # Tile seams: a grout line SEAM_WIDTH wide, SEAM_DARK darker, area-averaged into the texel it crosses.
    half = FLOOR_RES / 2
    seams = (np.abs(((gx + 0.25) % 0.5) - 0.25) < half) | (np.abs(((gy + 0.25) % 0.5) - 0.25) < half)
    shade[seams] *= 1.0 - SEAM_DARK * SEAM_WIDTH / FLOOR_RES
    # Lamp pools: a few soft bright discs from ceiling lamps.
    lamps = np.ones_like(shade)
    for _ in range(6):
        lx, ly = rng.uniform(r.xmin + 1, r.xmax - 1), rng.uniform(r.ymin + 1, r.ymax - 1)
        radius = rng.uniform(0.9, 1.6)
        lamps *= 1.0 + 0.18 * pools * np.exp(-((gx - lx) ** 2 + (gy - ly) ** 2) / (2 * radius**2))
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
    # The speckle's grain is finer than a texel: a slight blur keeps it from showing as 1 cm squares up close
    # (farther away the renderer's mip levels average it over each pixel's footprint).
    return cv2.GaussianBlur(out, (3, 3), 0.7)


def _wall(
    length: float, colour: tuple[int, int, int], decor: list[tuple[str, float]], rng: np.random.Generator
) -> np.ndarray:
    """One wall, `length` m long: its paint (2 % mottled), the decorations (kind, m from its start), the
    skirting board and the ceiling band above."""
    cols = math.ceil(length / WALL_RES) + 1
    rows = round(WALL_HEIGHT / WALL_RES)
    img = np.empty((rows, cols, 3), np.float32)
    img[:] = colour
    img *= (1.0 + 0.02 * rng.normal(0, 1, (rows, cols)))[..., None]

    def rect(x0: float, z0: float, x1: float, z1: float, c: tuple[int, int, int]) -> None:
        c0, c1 = int(x0 / WALL_RES), int(x1 / WALL_RES)
        r0, r1 = rows - int(z1 / WALL_RES), rows - int(z0 / WALL_RES)
        img[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = c

    for kind, x in decor:
        if kind == "door":
            rect(x, 0, x + 0.9, 2.05, DOOR_COLOUR)
            rect(x + 0.75, 1.0, x + 0.8, 1.06, (200, 190, 120))
        elif kind == "window":
            rect(x, 0.9, x + 1.2, 2.1, (92, 90, 96))
            rect(x + 0.05, 0.95, x + 1.15, 2.05, (226, 236, 246))
        elif kind == "poster":
            c = tuple(int(v) for v in rng.integers(30, 230, 3))
            rect(x, 1.0, x + 0.6, 1.8, (c[0], c[1], c[2]))
        else:
            rect(x, 0.15, x + 1.0, 0.7, (235, 235, 235))
            for k in range(10):
                rect(x + 0.05 + k * 0.1, 0.2, x + 0.08 + k * 0.1, 0.65, (190, 190, 190))
    rect(0, 0, length + 1, 0.08, (60, 52, 48))  # skirting board
    ceiling = np.empty((CEILING_ROWS, cols, 3), np.float32)
    ceiling[:] = (238, 238, 236)
    return np.clip(np.concatenate([ceiling, img]), 0, 255).astype(np.uint8)


def _decor(lengths: tuple[float, ...], rng: np.random.Generator) -> list[list[tuple[str, float]]]:
    """The room's decorations, ROOM_DECOR, each on a wall and at a place drawn from `rng` (no two overlap)."""
    out: list[list[tuple[str, float]]] = [[] for _ in lengths]
    for kind in ROOM_DECOR:
        width = DECOR_WIDTH_M[kind]
        for _ in range(20):  # a free place: the room's walls are long and its decorations few
            wall = int(rng.integers(0, len(lengths)))
            x = float(rng.uniform(0.3, lengths[wall] - width - 0.3))
            if all(x + width + 0.2 < x2 or x2 + DECOR_WIDTH_M[k2] + 0.2 < x for k2, x2 in out[wall]):
                out[wall].append((kind, x))
                break
    return out


def _pyramid(image: np.ndarray) -> list[np.ndarray]:
    """Level k of an RGB image at scale 2^(-k/2), area-averaged from level 0, down to MIP_MIN texels."""
    rows, cols = image.shape[:2]
    levels = [image]
    k = 1
    while True:
        s = 2.0 ** (-k / 2)
        size = (max(1, round(cols * s)), max(1, round(rows * s)))
        if min(size) < MIP_MIN:
            return levels
        levels.append(cv2.resize(image, size, interpolation=cv2.INTER_AREA))
        k += 1


def _pack(parts: list[np.ndarray], width: int) -> tuple[list[tuple[int, int]], int]:
    """Top-left (row, col) of each part, padded by MIP_PAD all round, in shelves `width` wide, tallest first,
    except the first part, which sits unpadded at the atlas's top-left corner; and the atlas's row count."""
    spots: list[tuple[int, int]] = [(0, 0)] * len(parts)
    first_h, first_w = parts[0].shape[0] + MIP_PAD, parts[0].shape[1] + MIP_PAD
    row, col, shelf = 0, first_w, first_h
    for i in sorted(range(1, len(parts)), key=lambda i: -parts[i].shape[0]):
        h, w = parts[i].shape[0] + 2 * MIP_PAD, parts[i].shape[1] + 2 * MIP_PAD
        if col + w > width and col > 0:
            row, col, shelf = row + shelf, 0, 0
        spots[i] = (row + MIP_PAD, col + MIP_PAD)
        col += w
        shelf = max(shelf, h)
    return spots, row + shelf


def _levels(pyr: list[np.ndarray], spots: list[tuple[int, int]], row0: int = 0) -> tuple[Level, ...]:
    """`Level`s of a pyramid whose levels' top-left texels are at `spots`; level-0 rows count from `row0`."""
    rows, cols = pyr[0].shape[:2]
    out = []
    for img, (r, c) in zip(pyr, spots, strict=True):
        sx, sy = img.shape[1] / cols, img.shape[0] / rows
        # texel centres: level-0 coordinate u (centre of texel u at u) -> (u + 0.5) * s - 0.5 in the level
        out.append(Level(sx, sy, 0.5 * sx - 0.5 + c, 0.5 * sy - 0.5 + r - row0 * sy))
    return tuple(out)


@functools.lru_cache(maxsize=8)
def _cached(track: Track, seed: int, light: RoomLight) -> Atlas:
    rng = np.random.default_rng([seed, 1717])
    floor = _floor(track, rng, light.pools)
    r = track.room
    lengths = (r.xmax - r.xmin, r.ymax - r.ymin, r.xmax - r.xmin, r.ymax - r.ymin)
    decor = _decor(lengths, rng)
    walls = [
        _wall(length, colour, items, rng)
        for length, colour, items in zip(lengths, WALL_COLOURS, decor, strict=True)
    ]
    # The walls lie side by side in one strip, S E N W: the texel column is then the perimeter position.
    starts = [0]
    for length in lengths[:-1]:
        starts.append(starts[-1] + round(length / WALL_RES))
    strip = np.zeros((walls[0].shape[0], starts[-1] + walls[-1].shape[1], 3), np.uint8)
    for c0, w in zip(starts, walls, strict=True):
        strip[:, c0 : c0 + w.shape[1]] = w
    gain = np.array(light.colour_gain, np.float32)
    if not np.allclose(gain, 1.0):
        floor = np.clip(floor * gain, 0, 255).astype(np.uint8)
        strip = np.clip(strip * gain, 0, 255).astype(np.uint8)
    floor_pyr, wall_pyr = _pyramid(floor), _pyramid(strip)
    parts = floor_pyr + wall_pyr
    # the floor's level 0 at the top-left corner (floor texel (col, row) is atlas texel (col, row)), the
    # other levels beside and below it
    width = max(max(p.shape[1] for p in parts) + 2 * MIP_PAD, round(1.8 * floor.shape[1]))
    spots, rows = _pack(parts, width)
    atlas = np.zeros((rows, width, 4), np.uint8)
    for i, (img, (r0, c0)) in enumerate(zip(parts, spots, strict=True)):
        pad = 0 if i == 0 else MIP_PAD
        padded = cv2.copyMakeBorder(img, pad, MIP_PAD, pad, MIP_PAD, cv2.BORDER_REPLICATE)
        atlas[r0 - pad : r0 - pad + padded.shape[0], c0 - pad : c0 - pad + padded.shape[1], :3] = padded
    n = len(floor_pyr)
    wall_row = spots[n][0]  # level 0 of the strip, unscaled: its rows are the atlas rows
    floor_levels = _levels(floor_pyr, spots[:n])
    wall_levels = _levels(wall_pyr, spots[n:], row0=wall_row)
    return Atlas(
        atlas,
        (floor.shape[0], floor.shape[1]),
        wall_row,
        (starts[0], starts[1], starts[2], starts[3]),
        floor_levels,
        wall_levels,
    )


def build_atlas(track: Track, seed: int, light: RoomLight | None = None) -> Atlas:
    """The atlas for a track, a seed and the room's light (cached: the same inputs give the same, shared,
    read-only texture); `light` None is the nominal light. The light's level is not in the texels."""
    light = replace(light, level=1.0) if light is not None else RoomLight()
    atlas = _cached(track, seed, light)
    atlas.image.setflags(write=False)
    return atlas
