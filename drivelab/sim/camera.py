"""The car's front camera: an equidistant fisheye (r = f·θ), rigidly mounted, tilted down, above a flat floor,
free-running at its own frame rate.

Car frame: x forward, y left, z up, origin at the body centre on the floor. Camera frame: x right, y down, z
along the optical axis; pixel (u, v) has u to the right, v down, centre at ((W-1)/2, (H-1)/2). Because the
floor is flat and the mount rigid, every pixel always sees the same floor point in car coordinates:
`PixelTable` holds that table (and each ray's azimuth and elevation for the walls), computed once.

Timing (`CameraClock`, `CaptureLog`): a real camera is not triggered by the drive loop; it runs free on its
own oscillator, and the loop takes the newest frame (Donkey's threaded camera part, and car_agent's
`ThreadedCamera`). Capture k happens at `phase + k * period` (the instant is mid-exposure: what the frame
shows, motion blur centred on it); it can be read once its exposure has ended and it has been read out
(`readout_s`). The phase is drawn from the world's seed (uniform over one period), and the period is 1/fps off
by a clock rate error drawn within ±`clock_ppm`: a camera's frame timing comes from the sensor's own crystal
and its frame length in whole lines, not from the car's timer, so against a loop at exactly 20 Hz the frame
age walks slowly (a drift, not a per-frame jitter: the sensor's frame interval is hardware-timed to well
under a microsecond; the jitter a real car sees is in when its software wakes, which the drive loop owns).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from drivelab.sim.errors import SimConfigError

FLOOR_FAR = 40.0  # m; floor points of near-horizontal rays are clamped here (walls hide them anyway)


@dataclass(frozen=True)
class CameraParams:
    """Camera geometry, timing and image effects; defaults match the paper's Raspberry Pi wide-angle camera.

    Where a value is a property of the real camera that nobody measured on the paper's car, the comment says
    where the figure comes from; docs/sim.md's camera section has the measured frame statistics.
    """

    width: int = 160
    height: int = 120
    fov_diag_deg: float = 160.0  # diagonal field of view: ~128 deg horizontally on 160x120
    mount_height: float = 0.17  # m above the floor
    mount_forward: float = 0.12  # m ahead of the body centre
    tilt_deg: float = 25.0  # pitched down
    fps: float = 20.0  # the camera's own frame rate (Donkey: CAMERA_FRAMERATE = DRIVE_LOOP_HZ = 20)
    # Bound of the camera clock's rate error against the car's clock, drawn per seed: a crystal's +-50 ppm
    # plus the frame period rounded to whole sensor lines (OV5647/IMX219 line times of ~20-30 us: up to
    # ~300 ppm of a 50 ms frame).
    clock_ppm: float = 300.0
    # Motion blur: the image integrates ego-motion over this time. Indoors (~300-500 lux) at 20 fps an auto
    # exposure runs long: at f/2 and ISO 100-400 it meters 1/100-1/25 s; 30 ms is inside that range.
    exposure_s: float = 0.030
    readout_s: float = 0.0  # end of exposure -> frame readable (sensor readout, ISP); 0: at exposure end
    # Temporal noise of an output pixel, 8-bit levels: an estimate, not fitted. The sensor's own noise (2-4 %
    # of full scale per native pixel indoors, ~5-10 levels) is averaged by the ISP's downscale to 160x120
    # (~8x8 binned pixels per output pixel for an OV5647 in its 1296x972 mode: /8) and its denoise. It adds
    # under 1 to the consecutive-frame MSD once the frame is JPEG-coded (the first landing's 4.0 added ~12).
    noise_std: float = 1.0
    # Auto exposure: the exposure that brings the lab's mean linear luminance to this (the Raspberry Pi AGC's
    # y_target, 0.16, in libcamera's rpi tuning files); None: a fixed exposure with a white wall near 255.
    ae_target: float | None = 0.16
    noise: bool = True
    motion_blur: bool = True
    # Pixel-footprint antialiasing (mip-mapped textures, drivelab/sim/render.py); off: one level-0 texel per
    # pixel, as the first landing rendered (the far floor aliases)
    antialias: bool = True
    lighting: bool = True  # auto-exposure drift; the room's own lighting changes are SimConfig.variance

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
        if not (math.isfinite(self.fps) and 1.0 <= self.fps <= 240.0):
            raise SimConfigError(f"fps must be within [1, 240], got {self.fps!r}")
        if not (math.isfinite(self.clock_ppm) and 0.0 <= self.clock_ppm <= 10_000.0):
            raise SimConfigError(f"clock_ppm must be within [0, 10000], got {self.clock_ppm!r}")
        if not (0.0 <= self.exposure_s <= min(0.1, 1.0 / self.fps) and 0.0 <= self.noise_std <= 50.0):
            raise SimConfigError(
                "exposure_s must be within [0, min(0.1 s, 1/fps)] and noise_std within [0, 50], got "
                f"{self.exposure_s!r} and {self.noise_std!r}"
            )
        if self.ae_target is not None and not 0.01 <= self.ae_target <= 0.9:
            raise SimConfigError(f"ae_target must be within [0.01, 0.9] or None, got {self.ae_target!r}")
        if not 0.0 <= self.readout_s <= 0.2:
            raise SimConfigError(f"readout_s must be within [0, 0.2] s, got {self.readout_s!r}")

    @property
    def frame_lag_s(self) -> float:
        """Capture instant (mid-exposure) -> the frame can be read: half the exposure plus the readout."""
        return self.exposure_s / 2.0 + self.readout_s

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
        # Floor footprint of each pixel: the Jacobian of its floor point over (u, v), m per pixel. A sensor
        # downscaled to this size averages the scene over this footprint; the renderer picks its texture
        # level from it (mip-mapping). Rays at or above the horizon get the far clamp's footprint.
        dxu, dxv = np.gradient(self.floor_xy[..., 0], axis=1), np.gradient(self.floor_xy[..., 0], axis=0)
        dyu, dyv = np.gradient(self.floor_xy[..., 1], axis=1), np.gradient(self.floor_xy[..., 1], axis=0)
        self.floor_area = np.abs(dxu * dyv - dxv * dyu)  # (H, W) m^2 of floor per pixel


@dataclass(frozen=True)
class CameraClock:
    """When the free-running camera captures: capture k at `phase + k * period` (mid-exposure), any k."""

    period: float  # s between captures, on the car's clock
    phase: float  # s, the time of capture 0, within [0, period)
    lag: float  # s from a capture instant until its frame can be read

    @classmethod
    def draw(cls, cam: CameraParams, seed: int) -> CameraClock:
        """The camera of a world seeded `seed`: rate error within ±clock_ppm, phase uniform over a period."""
        rng = np.random.default_rng([seed, 3131])
        rate_error = float(rng.uniform(-1.0, 1.0)) * cam.clock_ppm * 1e-6
        period = 1.0 / (cam.fps * (1.0 + rate_error))
        return cls(period, float(rng.uniform(0.0, period)), cam.frame_lag_s)

    def time_of(self, k: int) -> float:
        return self.phase + k * self.period

    def last_before(self, t: float) -> int:
        """Index of the last capture at or before t."""
        return math.floor((t - self.phase) / self.period + 1e-9)


class Capture(NamedTuple):
    """The car's state at one capture instant: what frame k shows (rendered only if it is taken)."""

    frame: int  # the capture's number k
    time: float  # s, sim time of the capture (mid-exposure)
    x: float
    y: float
    yaw: float
    speed: float  # m/s
    yaw_rate: float  # rad/s


class CaptureLog:
    """The newest captures while the physics steps past them; the frames themselves are rendered on demand.

    `Simulator.step_to` records a capture whenever a physics step passes a capture instant (`due`, `record`),
    with the pose interpolated within the step; the backend reads `newest_readable`.
    """

    def __init__(self, clock: CameraClock, at_rest: tuple[float, float, float]) -> None:
        self.clock = clock
        keep = math.ceil(clock.lag / clock.period) + 3  # enough to hold the newest readable one
        self._log: deque[Capture] = deque(maxlen=keep)
        # The camera ran before the world's time 0 (it is started before the drive loop): the captures up to
        # time 0 show the car at rest where it was put down.
        last = clock.last_before(0.0)
        for k in range(last - keep + 1, last + 1):
            self._log.append(Capture(k, clock.time_of(k), *at_rest, 0.0, 0.0))
        self._next = last + 1
        self.next_time = clock.time_of(self._next)

    def due(self, t: float) -> bool:
        """Whether a capture instant falls at or before t (the end of the coming physics step)."""
        return self.next_time <= t + 1e-12

    def record(
        self, t0: float, dt: float, before: tuple[float, ...], after: tuple[float, ...], jumped: bool
    ) -> None:
        """Record the captures within the step (t0, t0 + dt]; states are (x, y, yaw, speed, yaw_rate).

        The pose is interpolated linearly within the step (yaw the short way round); across a jump (a wall
        hit put the car back on the centreline) the state before the step stands until the step's end."""
        while self.next_time <= t0 + dt + 1e-12:
            tk = self.next_time
            f = min(max((tk - t0) / dt, 0.0), 1.0)
            if jumped:
                state = after if f >= 1.0 else before
            else:
                x0, y0, h0, v0, _ = before
                x1, y1, h1, v1, w1 = after
                dh = math.remainder(h1 - h0, 2 * math.pi)
                state = (x0 + f * (x1 - x0), y0 + f * (y1 - y0), h0 + f * dh, v0 + f * (v1 - v0), w1)
            self._log.append(Capture(self._next, tk, *state))
            self._next += 1
            self.next_time = self.clock.time_of(self._next)

    def newest_readable(self, t: float) -> Capture | None:
        """The newest recorded capture whose frame can be read at time t (None: none yet)."""
        lag = self.clock.lag
        for cap in reversed(self._log):
            if cap.time + lag <= t + 1e-12:
                return cap
        return None

    @property
    def oldest_index(self) -> int:
        return self._log[0].frame

    def readable_at(self, k: int) -> float:
        """When capture k's frame can be read (sim time); it must also have been recorded by then."""
        return self.clock.time_of(k) + self.clock.lag
