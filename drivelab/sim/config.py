"""SimConfig: everything that defines one simulated world (track, seed, physics, camera, wall-hit penalty, the
lab's variance)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from drivelab.sim.camera import CameraParams
from drivelab.sim.errors import SimConfigError
from drivelab.sim.physics import CarParams
from drivelab.sim.variance import LabVariance


@dataclass(frozen=True)
class SimConfig:
    """A simulated world: same config and seed, same physics and the same frames."""

    track: str = "tartu17"  # a built-in track name or a path to a track JSON file
    seed: int = 0
    car: CarParams = field(default_factory=CarParams)
    camera: CameraParams = field(default_factory=CameraParams)
    penalty_s: float = 1.0  # s the car is held at rest on the centreline after a wall hit
    start_progress: float = 0.0  # m along the centreline where the car starts (0 = on the start line)
    variance: LabVariance = field(default_factory=LabVariance)  # a real lab's variance (sim/variance.py)

    def __post_init__(self) -> None:
        if not isinstance(self.track, str) or not self.track:
            raise SimConfigError(f"SimConfig.track must be a track name or path, got {self.track!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SimConfigError(f"SimConfig.seed must be a non-negative integer, got {self.seed!r}")
        if not (math.isfinite(self.penalty_s) and 0.0 <= self.penalty_s <= 60.0):
            raise SimConfigError(f"SimConfig.penalty_s must be within [0, 60] s, got {self.penalty_s!r}")
        if not math.isfinite(self.start_progress):
            raise SimConfigError("SimConfig.start_progress must be finite")
        if not isinstance(self.variance, LabVariance):
            raise SimConfigError(
                f"SimConfig.variance must be a LabVariance (parse_variance('all'|'none'|...)), "
                f"got {self.variance!r}"
            )

    def with_effects(self, on: bool) -> SimConfig:
        """The same world with every camera effect (noise, motion blur, lighting drift) on or off."""
        cam = replace(self.camera, noise=on, motion_blur=on, lighting=on)
        return replace(self, camera=cam)
