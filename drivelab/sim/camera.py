"""The car's front camera: an equidistant fisheye (r = f·θ), rigidly mounted, tilted down, above a flat floor.

Car frame: x forward, y left, z up, origin at the body centre on the floor. Camera frame: x right, y down, z
along the optical axis; pixel (u, v) has u to the right, v down, centre at ((W-1)/2, (H-1)/2). Because the
floor is flat and the mount rigid, every pixel always sees the same floor point in car coordinates:
`PixelTable` holds that table (and each ray's azimuth and elevation for the walls), computed once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivelab.sim.errors import SimConfigError

FLOOR_FAR = 40.0  # m; floor points of near-horizontal rays are clamped here (walls hide them anyway)


@dataclass(frozen=True)
class CameraParams:
    """Camera geometry and image effects; defaults match the paper's Raspberry Pi wide-angle camera."""

    width: int = 160
    height: int = 120
    fov_diag_deg: float = 160.0  # diagonal field of view: ~128 deg horizontally on 160x120
    mount_height: float = 0.17  # m above the floor
    mount_forward: float = 0.12  # m ahead of the body centre
    tilt_deg: float = 25.0  # pitched down
    exposure_s: float = 0.012  # motion blur: the image integrates ego-motion over this time
    noise_std: float = 4.0  # sensor noise, in 8-bit levels
    noise: bool = True
    motion_blur: bool = True
    lighting: bool = True  # slow exposure drift; the lamp pools on the floor are always there

    def __post_init__(self) -> None:
        if not (16 <= self.width <= 1280 and 12 <= self.height <= 960):
            raise SimConfigError(
                f"camera size must be within 16x12..1280x960, got {self.width}x{self.height}"
            )
        if not 30.0 <= self.fov_diag_deg <= 220.0:
            raise SimConfigError(f"fov_diag_deg must be within [30, 220], got {self.fov_diag_deg}")
        if not 0.03 <= self.mount_height <= 1.0:
            raise SimConfigError(f"mount_height must be within [0.03, 1] m, got {self.mount_height}")
        if not -10.0 <= self.tilt_deg <= 80.0:
            raise SimConfigError(f"tilt_deg must be within [-10, 80], got {self.tilt_deg}")
        if not (0.0 <= self.exposure_s <= 0.1 and 0.0 <= self.noise_std <= 50.0):
            raise SimConfigError("exposure_s must be within [0, 0.1] s and noise_std within [0, 50]")

    @property
    def focal_px(self) -> float:
        """Equidistant focal length: the image's half-diagonal spans half the diagonal field of view."""
        return math.hypot(self.width, self.height) / 2.0 / math.radians(self.fov_diag_deg / 2.0)

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera right, down and forward unit vectors in the car frame."""
        t = math.radians(self.tilt_deg)
        right = np.array([0.0, -1.0, 0.0])
        down = np.array([-math.sin(t), 0.0, -math.cos(t)])
        fwd = np.array([math.cos(t), 0.0, -math.sin(t)])
        return right, down, fwd

    def project(self, points_car: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (u, v) of points (N, 3) in the car frame, and whether each lies in front within the image."""
        right, down, fwd = self.axes()
        rel = np.asarray(points_car, np.float64) - np.array([self.mount_forward, 0.0, self.mount_height])
        xc, yc, zc = rel @ right, rel @ down, rel @ fwd
        theta = np.arctan2(np.hypot(xc, yc), zc)
        phi = np.arctan2(yc, xc)
        r = self.focal_px * theta
        u = (self.width - 1) / 2.0 + r * np.cos(phi)
        v = (self.height - 1) / 2.0 + r * np.sin(phi)
        ok = (theta < math.radians(self.fov_diag_deg / 2.0)) & (u > -0.5) & (u < self.width - 0.5)
        ok &= (v > -0.5) & (v < self.height - 0.5)
        return np.stack([u, v], axis=-1), ok


class PixelTable:
    """Per-pixel constants of the rigid camera: floor point (car frame), horizontal range, azimuth, slope."""

    def __init__(self, cam: CameraParams) -> None:
        h, w = cam.height, cam.width
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
        du, dv = uu - (w - 1) / 2.0, vv - (h - 1) / 2.0
        theta = np.hypot(du, dv) / cam.focal_px
        phi = np.arctan2(dv, du)
        xc, yc, zc = np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)
        right, down, fwd = cam.axes()
        ray = xc[..., None] * right + yc[..., None] * down + zc[..., None] * fwd  # (H, W, 3) car frame
        horiz = np.hypot(ray[..., 0], ray[..., 1])
        self.azimuth = np.arctan2(ray[..., 1], ray[..., 0])  # (H, W) rad, > 0 left
        self.slope = ray[..., 2] / np.maximum(horiz, 1e-9)  # (H, W) tan(elevation)
        down_going = ray[..., 2] < -1e-6
        t = np.where(down_going, cam.mount_height / np.maximum(-ray[..., 2], 1e-9), np.inf)
        self.floor_range = np.minimum(
            t * horiz, FLOOR_FAR
        )  # (H, W) horizontal m from the camera to the floor hit
        self.floor_range[~down_going] = FLOOR_FAR
        cos_a, sin_a = np.cos(self.azimuth), np.sin(self.azimuth)
        # (H, W, 2) floor point of each pixel in the car frame (x forward, y left)
        self.floor_xy = np.stack(
            [cam.mount_forward + self.floor_range * cos_a, self.floor_range * sin_a], axis=-1
        )
        self.cam = cam
