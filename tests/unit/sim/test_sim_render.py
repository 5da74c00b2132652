"""The camera renderer: frame format, determinism, and agreement with an independent fisheye projection."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from drivelab.core.types import Command
from drivelab.sim import CameraParams, SimBackend, SimConfig, Simulator, Track
from drivelab.sim.render import Renderer
from drivelab.sim.textures import FLOOR_RES


def _project(cam: CameraParams, pose: tuple[float, float, float], world: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of world points (N, 3), written out from the camera's definition: equidistant r = f·θ."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    rel = world - np.array([x, y, 0.0])
    fwd_car = rel[:, 0] * c + rel[:, 1] * s  # car frame: x forward, y left
    left_car = -rel[:, 0] * s + rel[:, 1] * c
    px, py, pz = fwd_car - cam.mount_forward, left_car, rel[:, 2] - cam.mount_height
    tilt = math.radians(cam.tilt_deg)
    # Optical axis pitched down by the tilt; image x to the right (-y), image y down.
    z_opt = px * math.cos(tilt) - pz * math.sin(tilt)
    y_img = -px * math.sin(tilt) - pz * math.cos(tilt)
    x_img = -py
    theta = np.arctan2(np.hypot(x_img, y_img), z_opt)
    f = math.hypot(cam.width, cam.height) / 2 / math.radians(cam.fov_diag_deg / 2)
    rho = np.hypot(x_img, y_img)
    u = (cam.width - 1) / 2 + f * theta * x_img / rho
    v = (cam.height - 1) / 2 + f * theta * y_img / rho
    return np.stack([u, v], axis=1)


def test_frames_are_160x120_rgb_uint8() -> None:
    backend = SimBackend(Simulator())
    obs = backend.read()
    assert obs.image.shape == (120, 160, 3) and obs.image.dtype == np.uint8
    assert obs.image.flags["C_CONTIGUOUS"]
    assert obs.seq == 1 and obs.capture_time == 0.0 and obs.speed == 0.0
    assert backend.read().seq == 2


def test_same_seed_same_frames_other_seed_other_frames() -> None:
    def frames(seed: int) -> list[np.ndarray]:  # a few frames while driving
        sim = Simulator(SimConfig(seed=seed))
        backend = SimBackend(sim)
        out = []
        backend.apply(Command(0.2, 0.6))
        for _ in range(5):
            sim.step(0.05)
            out.append(backend.read().image)
        return out

    a, b, c = frames(1), frames(1), frames(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not any(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_floor_pixels_agree_with_an_independent_projection(tartu17: Track) -> None:
    cam = CameraParams()
    renderer = Renderer(tartu17, cam, seed=0)
    for pose in [(0.0, 0.0, 0.0), (2.4, 1.3, 1.9), (-1.5, 2.2, -2.6)]:
        maps = renderer.geometry(*pose)
        r = tartu17.room
        # Back from atlas texels to world floor points, for the pixels that see the floor.
        wx = r.xmin + (maps[..., 0] + 0.5) * FLOOR_RES
        wy = r.ymax - (maps[..., 1] + 0.5) * FLOOR_RES
        floor = (maps[..., 1] < renderer.atlas.floor_shape[0] - 1) & (renderer.table.floor_range < 3.0)
        vv, uu = np.nonzero(floor)
        world = np.stack([wx[floor], wy[floor], np.zeros(floor.sum())], axis=1)
        uv = _project(cam, pose, world)
        err = np.hypot(uv[:, 0] - uu, uv[:, 1] - vv)
        assert floor.sum() > 8000
        assert np.percentile(err, 99) < 0.05 and err.max() < 0.2


def test_known_floor_markings_appear_where_projected(tartu17: Track) -> None:
    cam = replace(CameraParams(), noise=False, motion_blur=False, lighting=False)
    sim = Simulator(SimConfig(start_progress=16.2, camera=cam))  # 0.8 m before the start line
    img = SimBackend(sim).read().image.astype(np.float32)
    pose = (sim.car.x, sim.car.y, sim.car.yaw)
    sx, sy, sh = tartu17.pose_at(0.0)
    # Points on the start tape across the track, and on both edge tapes 0.5-1.5 m ahead.
    line = [(sx - math.sin(sh) * o, sy + math.cos(sh) * o, 0.0) for o in np.linspace(-0.25, 0.25, 6)]
    tapes = []
    for ahead in np.linspace(0.5, 1.5, 5):
        px, py, ph = tartu17.pose_at(16.2 + ahead)
        for side in (-1, 1):
            o = side * tartu17.width / 2
            tapes.append((px - math.sin(ph) * o, py + math.cos(ph) * o, 0.0))
    floor_probe = []
    for ahead in np.linspace(0.5, 1.5, 5):
        px, py, ph = tartu17.pose_at(16.2 + ahead)
        floor_probe.append((px - math.sin(ph) * 0.2, py + math.cos(ph) * 0.2, 0.0))  # bare floor, in lane

    def colours(points: list[tuple[float, float, float]]) -> np.ndarray:
        uv = np.rint(_project(cam, pose, np.array(points))).astype(int)
        assert ((uv >= 0) & (uv < [cam.width, cam.height])).all()
        return img[uv[:, 1], uv[:, 0]]

    start_tape, white_tape, bare = colours(line), colours(tapes), colours(floor_probe)
    # The start line is the track's coloured tape (blue by default; lamp pools brighten it a little) ...
    assert np.abs(start_tape - np.array(tartu17.tape.colour)).max() < 45
    assert (start_tape[:, 2] - start_tape[:, 0]).min() > 100 and np.abs(start_tape - bare.mean(0)).max() > 80
    # ... the edge tape stays white.
    assert white_tape.mean() > bare.mean() + 40
    assert np.ptp(white_tape, axis=1).max() < 30  # white, not coloured


def test_motion_blur_grows_with_speed_and_lighting_drifts(tartu17: Track) -> None:
    cam = replace(CameraParams(), noise=False, lighting=False)
    renderer = Renderer(tartu17, cam)
    rng = np.random.default_rng(0)

    def sharpness(speed: float) -> float:
        img = renderer.render(0.0, 0.0, 0.0, speed, 0.0, 0.0, rng)
        return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())

    s0, s1, s2 = sharpness(0.0), sharpness(1.2), sharpness(2.2)
    assert s0 > s1 > s2
    lit = Renderer(tartu17, replace(cam, lighting=True, motion_blur=False))
    means = [lit.render(0.0, 0.0, 0.0, 0.0, 0.0, t, rng).mean() for t in np.linspace(0, 12, 9)]
    assert np.ptp(means) > 4.0


def test_invalid_camera_parameters_are_refused() -> None:
    from drivelab.sim import SimConfigError

    with pytest.raises(SimConfigError, match="fov_diag_deg"):
        CameraParams(fov_diag_deg=10)
