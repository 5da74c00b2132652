"""The room's lighting: how one session's light differs from another's and how it changes within a session.

`SimConfig.variance.lighting` on: each seed draws its room light (`RoomLight`): its colour cast and lamp-pool
strength are baked into that world's texture atlas (drivelab/sim/textures.py), its level and the level over
time (`LightLevel`) multiply every frame (drivelab/sim/render.py). Off: the nominal light, constant. The
camera's auto exposure (`CameraParams.ae_target`) and its drift (`CameraParams.lighting`) are the camera's.

The sizes are what plausibly reaches the image of an indoor lab through a camera whose auto exposure and
auto white balance take out most of a change in the room's light (they settle within about a second): chosen,
not measured in the paper's lab.

- Level: what the auto exposure leaves of a brighter or darker session, 0.88-1.12 of nominal.
- Colour temperature: warm lamps or cool daylight; what auto white balance leaves is a cast of up to ±6 %
  between red and blue (gains 1 ± 0.06·w, w uniform in [-1, 1]).
- Lamp pools: the ceiling lamps' share of the light, 0.5-1.5 of nominal (strong on a dark day, washed out by
  daylight); no exposure takes out a change in where the light falls.
- Within a session: a slow drift of the level (±1-3 %, period 2-10 min: daylight, lamps warming up), clouds
  passing a window (about one every 90 s: the level dips 4-12 % and recovers over 4-20 s) and now and then a
  flickering lamp (about one every 4 min, 0.2-1 s long: in each 1/12 s the level drops by a lamp's share,
  5-15 %, or not: faster than any auto exposure follows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivelab.sim.variance import source_rng, source_seed

BLOCK_S = 60.0  # events (clouds, flickers) are drawn per block of sim time, each from its own generator
CLOUD_RATE_HZ = 1.0 / 90.0
FLICKER_RATE_HZ = 1.0 / 240.0
FLICKER_SLOT_S = 1.0 / 12.0  # a failing tube's on/off pattern, seen at the camera's rate


@dataclass(frozen=True)
class RoomLight:
    """One session's room light, relative to the texture's nominal: overall level, colour cast, lamp pools."""

    level: float = 1.0
    warmth: float = 0.0  # -1 (cool, bluish) .. 1 (warm, reddish)
    pools: float = 1.0  # strength of the ceiling lamps' pools on the floor

    @property
    def colour_gain(self) -> tuple[float, float, float]:
        """Per-channel multiplier of every texel: the colour cast (the level multiplies whole frames)."""
        return (1 + 0.06 * self.warmth, 1.0, 1 - 0.06 * self.warmth)

    @classmethod
    def draw(cls, seed: int) -> RoomLight:
        rng = source_rng(seed, "lighting")
        return cls(
            level=float(rng.uniform(0.88, 1.12)),
            warmth=float(rng.uniform(-1.0, 1.0)),
            pools=float(rng.uniform(0.5, 1.5)),
        )


class LightLevel:
    """The room's light level over sim time (1 = the session's own level): drift, clouds and flickers.

    A pure function of (seed, t): the same seed gives the same light at the same instant, whichever frames
    were rendered."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        rng = source_rng(seed, "lighting")
        rng.uniform(size=3)  # RoomLight's draws come first from the same generator
        self._drift_amp = float(rng.uniform(0.01, 0.03))
        self._drift_period = float(rng.uniform(120.0, 600.0))
        self._drift_phase = float(rng.uniform(0.0, 2 * math.pi))
        self._block_seed = source_seed(seed, "lighting")
        self._blocks: dict[int, tuple[list[list[float]], list[list[float]]]] = {}

    def _events(self, block: int) -> tuple[list[list[float]], list[list[float]]]:
        """(clouds, flickers) starting in one block: rows of (start s, duration s, depth)."""
        got = self._blocks.get(block)
        if got is None:
            rng = np.random.default_rng([self._block_seed, block + 2**31])
            t0 = block * BLOCK_S
            n = rng.poisson(CLOUD_RATE_HZ * BLOCK_S)
            clouds = np.stack(
                [t0 + rng.uniform(0, BLOCK_S, n), rng.uniform(4.0, 20.0, n), rng.uniform(0.04, 0.12, n)], 1
            )
            m = rng.poisson(FLICKER_RATE_HZ * BLOCK_S)
            flickers = np.stack(
                [t0 + rng.uniform(0, BLOCK_S, m), rng.uniform(0.2, 1.0, m), rng.uniform(0.05, 0.15, m)], 1
            )
            got = (clouds.reshape(-1, 3).tolist(), flickers.reshape(-1, 3).tolist())
            if len(self._blocks) > 64:
                self._blocks.clear()
            self._blocks[block] = got
        return got

    def at(self, t: float) -> float:
        """The light level at sim time t."""
        level = 1.0 + self._drift_amp * math.sin(2 * math.pi * t / self._drift_period + self._drift_phase)
        block = math.floor(t / BLOCK_S)
        for b in (block - 1, block):  # an event lasts at most 20 s < one block
            clouds, flickers = self._events(b)
            for start, duration, depth in clouds:
                if start <= t < start + duration:  # a raised-cosine dip
                    level *= 1.0 - depth * 0.5 * (1.0 - math.cos(2 * math.pi * (t - start) / duration))
            for start, duration, depth in flickers:
                if start <= t < start + duration:
                    slot = math.floor((t - start) / FLICKER_SLOT_S)
                    if _coin(self._block_seed, int(start * 1000.0), slot):
                        level *= 1.0 - depth
        return level


def _coin(seed: int, event: int, slot: int) -> bool:
    """A fair, reproducible coin per (seed, event, slot): a splitmix64 mix of the three."""
    z = (seed * 0x9E3779B97F4A7C15 + event * 0xBF58476D1CE4E5B9 + slot * 0x94D049BB133111EB) & (2**64 - 1)
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & (2**64 - 1)
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & (2**64 - 1)
    return bool((z ^ (z >> 31)) & 1)
