"""A real lab's variance, seeded and each source switchable: `LabVariance` in `SimConfig.variance`.

Sources (all on by default; `LabVariance.none()` gives the noise-free world of the first landing):

- `compute`: the pilot's compute time drawn per frame (the paper: mean 24 ms, 99th percentile 40 ms;
  car_agent/compute_time.py, switched on in the drive loop by `lab_delay`);
- `lighting`: the room's lighting differs from session to session and drifts within one (the renderer);
- `start_pose`: the car is put down by hand, a few cm and degrees off the line;
- `friction`: patches of floor with more or less grip (dust, a cleaned tile);
- `servo`: the servo's trim and backlash differ from car to car;
- `battery`: the battery is not always full at the start;
- `pace`: the operator's pace (a human, or a model at a hand-set throttle) wanders around its target (the
  teacher).

Every source draws from its own generator, seeded from the world's seed and the source's name (this module's
and any other's that wants one: `source_rng(seed, name)`, `source_seed`), so switching one source never
changes another's draws. `draw_lab` makes this module's draws
(start pose, friction, servo, battery, the compute seed) once per world; `Simulator.lab` holds them and
`LabDraw.to_dict()` is what a recorded session's provenance carries. The sizes below are chosen as plausible
for a 1:10 car in a lab, not measured on the paper's car or floor: each says why.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from drivelab.core.variance import VARIANCE_SOURCES, variance_sources, variance_text
from drivelab.sim.errors import SimConfigError

if TYPE_CHECKING:
    from car_agent.drive import DelayConfig
    from drivelab.sim.config import SimConfig
    from drivelab.sim.physics import CarParams
    from drivelab.sim.track import Room

SOURCES = VARIANCE_SOURCES

# start_pose: put down by hand on the start line, aimed along the track by eye. A person placing a 30 cm car
# on a tape mark lands within a few cm of it; aiming by eye down a 1.8 m straight is good to a few degrees.
# Uniform within these bounds (a mark to aim at, no preferred error): the car stays far inside the 0.75 m
# track (3 cm + its 15 cm half length x sin 3 deg is < 4 cm of the 18 cm between its side and the edge).
START_ALONG_M = 0.05  # +- along the centreline
START_ACROSS_M = 0.03  # +- across it
START_YAW_DEG = 3.0  # +- off the track's heading

# friction: grip multipliers of the floor's mu. A dusty patch loses grip, a freshly cleaned tile gains a
# little: ranges of 0.8-0.95 and 1.0-1.1 (the brief's 0.8-1.1). Dust films are known to cut rubber-on-floor
# friction by a tenth to a third (slip-resistance testing of contaminated floors); the lower end is kept at
# 0.8 so that a patch is a nuisance, not ice. Patch sizes: dust in discs of 0.15-0.5 m radius, cleaned
# tiles 0.3-0.6 m squares (floor tiles); 0.3 patches per m^2 of room: a 17 m lap crosses ~3 of them and
# drives ~10 % of its length on one.
FRICTION_DUST = (0.8, 0.95)
FRICTION_CLEAN = (1.0, 1.1)
FRICTION_DUST_RADIUS_M = (0.15, 0.5)
FRICTION_TILE_SIDE_M = (0.3, 0.6)
FRICTION_PATCHES_PER_M2 = 0.3
FRICTION_DUST_SHARE = 0.6  # of the patches; the rest are cleaned tiles
FRICTION_CELL_M = 0.02  # grid cell of the mu_scale lookup

# servo (added to the configured car's trim and backlash, whose defaults 0 are an ideal servo). After a
# lab's calibration (Donkey's `donkey calibrate`: centre and end points set in PCA9685 counts of ~4 us, the
# wheels centred by eye) the straight-ahead wheel angle is off by up to about a degree. The backlash at the
# wheels is mostly the linkage's slop (ball links, the servo saver, the gears); the servo's own dead band
# (2-8 us of its +-500 us travel) adds 0.1-0.4 deg: 0.5-2 deg in all. Uniform within these.
SERVO_TRIM_DEG = 1.0  # +- wheel angle at neutral steering
SERVO_BACKLASH_DEG = (0.5, 2.0)  # total free play at the wheels

# battery: a pack is not always fresh; a lab swaps packs when the car slows, so it starts a session between
# 70 % and 100 % charged (uniform), as a fraction of the configured `CarParams.start_charge`.
START_CHARGE_FRACTION = (0.7, 1.0)


@dataclass(frozen=True)
class LabVariance:
    """Which sources of a real lab's variance are on; each is drawn from the world's seed."""

    compute: bool = True
    lighting: bool = True
    start_pose: bool = True
    friction: bool = True
    servo: bool = True
    battery: bool = True
    pace: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            if not isinstance(getattr(self, f.name), bool):
                raise SimConfigError(
                    f"LabVariance.{f.name} must be true or false, got {getattr(self, f.name)!r}"
                )

    @classmethod
    def none(cls) -> LabVariance:
        """Every source off: a run depends on its seed only through the servo jitter, the sensor noise and the
        camera's free-running clock (its phase sets the frame age, 15-65 ms: drivelab/sim/camera.py)."""
        return cls(**{name: False for name in SOURCES})

    @property
    def enabled(self) -> tuple[str, ...]:
        return tuple(name for name in SOURCES if getattr(self, name))

    def describe(self) -> str:
        """'all', 'none' or the sources on, comma-separated (what `parse_variance` reads back)."""
        return variance_text(self.enabled)


def parse_variance(text: str) -> LabVariance:
    """'all' | 'none' | a comma-separated list of sources to turn on (e.g. 'compute,pace') -> LabVariance."""
    try:
        on = variance_sources(text)
    except ValueError as exc:
        raise SimConfigError(str(exc)) from None
    return LabVariance(**{name: name in on for name in SOURCES})


# ---- seeds -------------------------------------------------------------------------------------------------


def _entropy(seed: int, name: str) -> list[int]:
    if name not in SOURCES:
        raise SimConfigError(f"unknown variance source {name!r}: known {', '.join(SOURCES)}")
    return [zlib.crc32(name.encode("ascii")), seed]  # crc32: stable across processes, unlike hash()


def source_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of one variance source of a world seeded `seed`: independent of every other source."""
    return np.random.default_rng(np.random.SeedSequence(_entropy(seed, name)))


def source_seed(seed: int, name: str) -> int:
    """An integer seed (< 2**63) for one source, for code that seeds its own generator (the drive loop)."""
    state = np.random.SeedSequence(_entropy(seed, name)).generate_state(2, np.uint32)
    return (int(state[0]) << 31) ^ int(state[1])


# ---- friction ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrictionPatch:
    """One patch of floor: a dust disc (size: radius) or a cleaned square tile (size: half side)."""

    kind: str  # "dust" | "clean"
    x: float
    y: float
    size: float  # m: a disc's radius or a tile's half side
    mu_scale: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "x": round(self.x, 3),
            "y": round(self.y, 3),
            "size_m": round(self.size, 3),
            "mu_scale": round(self.mu_scale, 4),
        }


class FrictionField:
    """mu_scale(x, y): the floor's grip multiplier on a 2 cm grid over the room, looked up in O(1)."""

    def __init__(self, room: Room, patches: list[FrictionPatch], cell: float = FRICTION_CELL_M) -> None:
        if not (math.isfinite(cell) and 0.005 <= cell <= 0.5):
            raise SimConfigError(f"friction grid cell must be within [0.005, 0.5] m, got {cell}")
        self.room, self.patches, self.cell = room, list(patches), cell
        w = math.ceil((room.xmax - room.xmin) / cell) + 1
        h = math.ceil((room.ymax - room.ymin) / cell) + 1
        xs = room.xmin + np.arange(w) * cell
        ys = room.ymin + np.arange(h) * cell
        grid = np.ones((h, w), np.float64)
        for p in self.patches:  # painted in order, each in its bounding box: a later one covers an earlier
            i0, i1 = np.searchsorted(xs, [p.x - p.size, p.x + p.size], side="left")
            j0, j1 = np.searchsorted(ys, [p.y - p.size, p.y + p.size], side="left")
            i1, j1 = min(i1 + 1, w), min(j1 + 1, h)
            gx, gy = np.meshgrid(xs[i0:i1] - p.x, ys[j0:j1] - p.y)  # (rows, cols) of the box
            if p.kind == "dust":
                inside = gx * gx + gy * gy <= p.size * p.size
            else:
                inside = (np.abs(gx) <= p.size) & (np.abs(gy) <= p.size)
            grid[j0:j1, i0:i1][inside] = p.mu_scale
        self.grid = grid  # (h, w); row j is y = ymin + j * cell, column i is x = xmin + i * cell
        self._rows: list[list[float]] = grid.tolist()  # plain floats: fast scalar lookups
        self._w, self._h = w, h
        self._inv = 1.0 / cell

    @classmethod
    def draw(cls, room: Room, rng: np.random.Generator) -> FrictionField:
        """A seeded set of patches over the room (sizes and ranges: the FRICTION_* constants)."""
        area = (room.xmax - room.xmin) * (room.ymax - room.ymin)
        n = int(rng.poisson(FRICTION_PATCHES_PER_M2 * area))
        patches = []
        for _ in range(n):
            x = float(rng.uniform(room.xmin, room.xmax))
            y = float(rng.uniform(room.ymin, room.ymax))
            if rng.random() < FRICTION_DUST_SHARE:
                size = float(rng.uniform(*FRICTION_DUST_RADIUS_M))
                patches.append(FrictionPatch("dust", x, y, size, float(rng.uniform(*FRICTION_DUST))))
            else:
                size = float(rng.uniform(*FRICTION_TILE_SIDE_M)) / 2.0
                patches.append(FrictionPatch("clean", x, y, size, float(rng.uniform(*FRICTION_CLEAN))))
        return cls(room, patches)

    def mu_scale(self, x: float, y: float) -> float:
        """The grip multiplier at (x, y) m (the nearest grid cell; outside the room: its edge)."""
        r = self.room
        i = min(max(int((x - r.xmin) * self._inv + 0.5), 0), self._w - 1)
        j = min(max(int((y - r.ymin) * self._inv + 0.5), 0), self._h - 1)
        return self._rows[j][i]

    def to_dict(self) -> dict[str, Any]:
        return {
            "patches": [p.to_dict() for p in self.patches],
            "mu_scale_min": round(float(self.grid.min()), 4),
            "mu_scale_max": round(float(self.grid.max()), 4),
            "cell_m": self.cell,
        }


# ---- one world's draws -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StartOffset:
    """How far from the start line's centre the car was put down: along and across the track, and yaw."""

    along_m: float
    across_m: float  # > 0 left of the centreline
    yaw_deg: float  # > 0 turned left of the track's heading

    def to_dict(self) -> dict[str, float]:
        return {k: round(v, 5) for k, v in vars(self).items()}


@dataclass(frozen=True)
class LabDraw:
    """What one world drew for the sources this module makes; None where a source is off."""

    variance: LabVariance
    seed: int
    start: StartOffset | None
    friction: FrictionField | None
    servo_trim_deg: float | None
    servo_backlash_deg: float | None
    start_charge_fraction: float | None
    compute_seed: int | None  # the drive loop's compute-time seed (DelayConfig.seed)

    def car(self, base: CarParams) -> CarParams:
        """`base` with the drawn servo trim and backlash added to its own, and its start charge scaled."""
        changes: dict[str, float] = {}
        if self.servo_trim_deg is not None:
            changes["servo_trim_deg"] = base.servo_trim_deg + self.servo_trim_deg
        if self.servo_backlash_deg is not None:
            changes["servo_backlash_deg"] = base.servo_backlash_deg + self.servo_backlash_deg
        if self.start_charge_fraction is not None:
            changes["start_charge"] = base.start_charge * self.start_charge_fraction
        return replace(base, **changes) if changes else base

    def to_dict(self) -> dict[str, Any]:
        """The switches and the draws, for a session's provenance."""
        return {
            "variance": self.variance.describe(),
            "seed": self.seed,
            "start_pose": self.start.to_dict() if self.start is not None else None,
            "friction": self.friction.to_dict() if self.friction is not None else None,
            "servo": None
            if self.servo_trim_deg is None or self.servo_backlash_deg is None
            else {
                "trim_deg": round(self.servo_trim_deg, 4),
                "backlash_deg": round(self.servo_backlash_deg, 4),
            },
            "battery": None
            if self.start_charge_fraction is None
            else {"start_charge_fraction": round(self.start_charge_fraction, 4)},
            "compute": None if self.compute_seed is None else {"seed": self.compute_seed},
        }


def draw_lab(config: SimConfig, room: Room) -> LabDraw:
    """This module's draws for a world: each source from its own generator, only when switched on."""
    v, seed = config.variance, config.seed
    start = None
    if v.start_pose:
        rng = source_rng(seed, "start_pose")
        start = StartOffset(
            along_m=float(rng.uniform(-START_ALONG_M, START_ALONG_M)),
            across_m=float(rng.uniform(-START_ACROSS_M, START_ACROSS_M)),
            yaw_deg=float(rng.uniform(-START_YAW_DEG, START_YAW_DEG)),
        )
    friction = FrictionField.draw(room, source_rng(seed, "friction")) if v.friction else None
    trim = backlash = None
    if v.servo:
        rng = source_rng(seed, "servo")
        trim = float(rng.uniform(-SERVO_TRIM_DEG, SERVO_TRIM_DEG))
        backlash = float(rng.uniform(*SERVO_BACKLASH_DEG))
    charge = float(source_rng(seed, "battery").uniform(*START_CHARGE_FRACTION)) if v.battery else None
    compute = source_seed(seed, "compute") if v.compute else None
    return LabDraw(v, seed, start, friction, trim, backlash, charge, compute)


def lab_delay(delay: DelayConfig, config: SimConfig) -> DelayConfig:
    """`delay` with the compute spread that `config.variance.compute` says (nominal compute only), seeded.

    The world's config decides: a spread asked for in `delay` is turned off when the source is off."""
    if delay.compute != "nominal" or not config.variance.compute:
        return replace(delay, compute_spread=False)
    return replace(delay, compute_spread=True, seed=source_seed(config.seed, "compute"))
