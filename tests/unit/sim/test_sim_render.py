"""The camera renderer: frame format, determinism, agreement with an independent fisheye projection and with a
supersampled reference, the room's lighting, auto exposure, and the paper's frame statistics."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from drivelab.core.types import Command
from drivelab.sim import CameraParams, SimBackend, SimConfig, Simulator, Track
from drivelab.sim.frame_stats import PAPER_MSD, frame_msd, reference_frames
from drivelab.sim.lighting import LightLevel, RoomLight
from drivelab.sim.render import Renderer
from drivelab.sim.textures import FLOOR_RES
from drivelab.sim.variance import LabVariance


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
    sim = Simulator()
    backend = SimBackend(sim)
    obs = backend.read()
    assert obs.image.shape == (120, 160, 3) and obs.image.dtype == np.uint8
    assert obs.image.flags["C_CONTIGUOUS"]
    # the camera ran before time 0: the newest frame readable at 0 was captured up to a period (+ half the
    # exposure) earlier, with the car at rest where it was put down
    period, lag = sim.captures.clock.period, sim.captures.clock.lag
    assert obs.seq == 1 and -period - lag <= obs.capture_time <= -lag and obs.speed == 0.0
    second = backend.read()  # nothing newer yet: it waits for the next capture
    assert second.seq == 2 and second.capture_time == pytest.approx(obs.capture_time + period, abs=1e-12)
    assert sim.time == pytest.approx(second.capture_time + lag, abs=sim.params.dt)
    now = sim.render()  # what a camera exposed now would show: previews and tests still have it
    assert now.shape == (120, 160, 3) and now.dtype == np.uint8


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
    cam = replace(CameraParams(), noise=False, motion_blur=False, lighting=False, ae_target=None)
    config = SimConfig(start_progress=16.2, camera=cam, variance=LabVariance.none())  # 0.8 m before the line
    sim = Simulator(config)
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

    def sharpness(speed: float) -> float:
        img = renderer.render(0.0, 0.0, 0.0, speed, 0.0, 0.0)
        return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())

    s0, s1, s2 = sharpness(0.0), sharpness(1.2), sharpness(2.2)
    assert s0 > s1 > s2
    lit = Renderer(tartu17, replace(cam, lighting=True, motion_blur=False))
    means = [lit.render(0.0, 0.0, 0.0, 0.0, 0.0, t).mean() for t in np.linspace(0, 12, 9)]
    assert np.ptp(means) / np.mean(means) > 0.05  # the auto exposure's drift: up to +-11 %


def test_invalid_camera_parameters_are_refused() -> None:
    from drivelab.sim import SimConfigError

    with pytest.raises(SimConfigError, match="fov_diag_deg"):
        CameraParams(fov_diag_deg=10)
    for bad in ({"fps": 0.0}, {"fps": float("nan")}, {"clock_ppm": -1.0}, {"readout_s": 0.5}):
        with pytest.raises(SimConfigError):
            CameraParams(**bad)  # type: ignore[arg-type]
    with pytest.raises(SimConfigError, match="exposure_s"):
        CameraParams(fps=40.0, exposure_s=0.03)  # longer than the frame period
    with pytest.raises(SimConfigError, match="ae_target"):
        CameraParams(ae_target=0.0)


def test_antialiased_frames_agree_with_a_supersampled_reference(tartu17: Track) -> None:
    """The mip levels stand in for a sensor downscaled to 160x120, the banded 3-tap blur for the exposure: the
    frames are within ~2 levels RMS of the scene rendered 4x finer and area-averaged down, with the exposure
    integrated over 12 poses; one texel a pixel, or no blur, is further off."""
    cam = replace(CameraParams(), noise=False, lighting=False)
    picks = [(1.0, 1.1, 0.0), (5.0, 1.1, 1.2), (9.5, 0.7, -0.8), (13.0, 1.1, 0.5)]
    states = [(*tartu17.pose_at(s), v, w) for s, v, w in picks]
    refs = reference_frames(tartu17, cam, states)

    def rms(renderer: Renderer) -> list[float]:
        return [
            math.sqrt(float(np.mean((renderer.render(x, y, h, v, w, 0.0).astype(np.float32) - ref) ** 2)))
            for (x, y, h, v, w), ref in zip(states, refs, strict=True)
        ]

    err = rms(Renderer(tartu17, cam))
    aliased = rms(Renderer(tartu17, replace(cam, antialias=False)))
    unblurred = rms(Renderer(tartu17, replace(cam, motion_blur=False)))
    assert max(err) < 2.3
    assert np.mean(aliased) > 1.4 * np.mean(err) and np.mean(unblurred) > 1.1 * np.mean(err)


def test_auto_exposure_brings_the_mean_luminance_to_its_target(tartu17: Track) -> None:
    cam = replace(CameraParams(), noise=False, lighting=False, motion_blur=False)
    renderer = Renderer(tartu17, cam)
    fixed = Renderer(tartu17, replace(cam, ae_target=None))
    assert fixed.exposure == 1.0 and 0.5 < renderer.exposure < 0.9  # the lab's bright walls: exposed down
    lin = (np.arange(256) / 255.0) ** 2.2
    luma = []
    for s in np.linspace(0.3, tartu17.length, 7, endpoint=False):  # other places than it metered
        img = renderer.render(*tartu17.pose_at(float(s)), 0.0, 0.0, 0.0)
        luma.append(float((lin[img] @ [0.2126, 0.7152, 0.0722]).mean()))
    assert np.mean(luma) == pytest.approx(cam.ae_target, rel=0.1)


def test_room_lighting_varies_with_the_seed_and_within_a_session(tartu17: Track) -> None:
    cam = replace(CameraParams(), noise=False, lighting=False, motion_blur=False)
    pose = tartu17.pose_at(3.0)
    plain = Renderer(tartu17, cam, seed=1).render(*pose, 0.0, 0.0, 0.0)
    lit = [Renderer(tartu17, cam, seed=s, room_lighting=True).render(*pose, 0.0, 0.0, 0.0) for s in (1, 2)]
    diff = [float(np.abs(img.astype(np.int16) - plain).mean()) for img in lit]
    assert min(diff) > 1.0  # on: another light than the nominal one
    assert float(np.abs(lit[0].astype(np.int16) - lit[1]).mean()) > 1.0  # and another per seed
    lights = [RoomLight.draw(s) for s in range(50)]
    assert all(0.88 <= li.level <= 1.12 and -1 <= li.warmth <= 1 and 0.5 <= li.pools <= 1.5 for li in lights)
    assert np.std([li.pools for li in lights]) > 0.2
    level = LightLevel(1)
    t = np.arange(0.0, 1800.0, 0.05)  # half an hour at 20 Hz
    levels = np.array([level.at(float(x)) for x in t])
    assert np.array_equal(levels[:200], [LightLevel(1).at(float(x)) for x in t[:200]])  # a function of time
    assert 0.7 < levels.min() < 0.97 and levels.max() < 1.04  # clouds dip it, the drift is a few per cent
    steps = np.abs(np.diff(levels))
    assert 0 < np.count_nonzero(steps > 0.04) < 0.01 * steps.size  # a flickering lamp, now and then
    assert np.median(steps) < 1e-3  # otherwise the light changes slowly


def test_consecutive_frame_differences_are_the_papers(tartu17: Track) -> None:
    """The issue's bounds: within x1.5 of the paper's 22.4 (slow) and 38.2 (fast), fast/slow in [1.5, 1.9];
    one lap per regime and seed, frames as recorded (JPEG q90, decoded)."""
    slow = frame_msd("slow", seeds=(0, 1))
    fast = frame_msd("fast", seeds=(0, 1))
    assert PAPER_MSD["slow"] / 1.5 <= slow <= PAPER_MSD["slow"] * 1.5
    assert PAPER_MSD["fast"] / 1.5 <= fast <= PAPER_MSD["fast"] * 1.5
    assert 1.5 <= fast / slow <= 1.9
