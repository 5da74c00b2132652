"""First-person camera renderer: one `cv2.remap` of the mip-mapped texture atlas per frame, plus blur,
lighting and noise.

Per frame: (1) the fixed per-pixel floor points (car frame) go through one 2-D rigid transform into atlas
texels (`cv2.transform`), then into each pixel's own mip level (a fixed per-pixel scale and offset: a pixel's
floor footprint never changes, the camera being rigid); (2) for the upper rows that can see a wall, a ray cast
per azimuth bin (720 bins) against the room rectangle gives the wall distance, the texel column along the
unrolled walls and the bin's mip level (from the distance and the angle of incidence), gathered per pixel
with `np.take`; a pixel shows the wall when the wall is nearer than its floor hit, the ceiling above the wall
top; (3) one remap samples the RGBA atlas; (4) motion blur averages 3 taps along the ego-motion flow (forward
speed and yaw rate times the exposure), the outer two affine warps fitted to the true per-pixel flow, one
fit per band of rows; (5) one factor for the light (the auto exposure, which brings the lab's mean linear
luminance to `CameraParams.ae_target`; the room's light level, `drivelab/sim/lighting.py`; the auto
exposure's drift) and sensor noise from a seeded bank of noise tiles (a tile per capture number), in one
`cv2.addWeighted`. All maps are float32 (numpy-2 float64 scalars would otherwise promote them; `cv2.remap`
rejects float64 maps).

Mip levels (drivelab/sim/textures.py) stand in for what a real camera does: its 160x120 frame is downscaled
from a sensor several times finer, so each pixel is the average of the scene over its footprint. Sampling
one level-0 texel per pixel instead aliases the far floor (1 cm tile speckle and seams under pixels that
cover 10-50 cm): flicker from frame to frame that no real camera shows. Checked against
`drivelab.sim.frame_stats.reference_frames` (the scene 4x finer, area-averaged, the exposure integrated over
12 poses): ~2 levels RMS, and the frame-to-frame differences within a few per cent.

Speed (the headless run renders ~1,600 frames a sim-lap): every intermediate image and map lives in a buffer
allocated once per renderer (OpenCV `dst=`, numpy `out=`), the wall's per-bin values are computed per bin
(720) instead of per pixel, and the gathers use `np.take(..., mode="clip")` (the indices are in range by
construction; "raise" buffers and checks them). Only the returned frame is a new array, since a frame is
kept (pipelined decisions, the recorder) after the next one is rendered; so a renderer renders one frame at
a time (its callers already hold the backend's lock).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from drivelab.sim.camera import CameraParams, PixelTable
from drivelab.sim.lighting import LightLevel, RoomLight
from drivelab.sim.textures import CEILING_ROWS, FLOOR_RES, WALL_HEIGHT, WALL_RES, build_atlas
from drivelab.sim.track import Track

WALL_BINS = 720
BLUR_FAR = 3.0  # m: range assumed for the blur flow of pixels that see a wall
NOISE_BANK = 8
NOISE_PAD = 8
# A wall bin's mip level is taken half an octave finer than its footprint (distance / focal length, over the
# square root of the cosine of incidence) says: against a 4x4-supersampled reference render (drivelab/sim/
# frame_stats.py; measured on the first landing's busily decorated walls) the wall band's RMS error was 4.5
# levels with it and 5.5 without, and its frame-to-frame MSD within 5 % of the reference's.
WALL_LEVEL_BIAS = -1  # in half octaves


def fit_affine_flow(flow: np.ndarray) -> np.ndarray:
    """Least-squares 2x3 affine A with flow(u, v) ≈ A @ (u, v, 1) over the pixels of an (H, W, 2) flow."""
    h, w = flow.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    design = np.stack([uu.ravel(), vv.ravel(), np.ones(h * w)], axis=1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(design, flow.reshape(-1, 2).astype(np.float64), rcond=None)
    return coef.T.astype(np.float32)  # (2, 3)


class Renderer:
    """Renders RGB uint8 frames of a track's room from the car pose; the same inputs give the same frame.

    `room_lighting`: the room's light varies with the seed and over time (`SimConfig.variance.lighting`)."""

    def __init__(
        self, track: Track, cam: CameraParams, seed: int = 0, *, room_lighting: bool = False
    ) -> None:
        self.track, self.cam = track, cam
        light = RoomLight.draw(seed) if room_lighting else None
        self.atlas = build_atlas(track, seed, light)
        self._light = LightLevel(seed) if room_lighting else None
        self._room_level = light.level if light is not None else 1.0
        table = PixelTable(cam)
        self.table = table
        h, w = cam.height, cam.width
        self._floor_pts = table.floor_xy.reshape(-1, 1, 2).astype(np.float32)  # (H*W, 1, 2)
        self._floor_scale, self._floor_offset = self._floor_levels(table)  # (H*W, 1, 2) each
        room = track.room
        self._room = (room.xmin, room.ymin, room.xmax, room.ymax)
        # A wall is at least (room margin - 0.45 m) away while the car is on the track or just off it (it is
        # reset when its body crosses an edge); nearer floor hits can never be hidden by a wall.
        margin = (
            min(
                room.xmax - track.x.max(),
                track.x.min() - room.xmin,
                room.ymax - track.y.max(),
                track.y.min() - room.ymin,
            )
            - track.width / 2
        )
        min_range = max(0.2, margin - 0.45)
        far_rows = np.nonzero((table.floor_range > min_range).any(axis=1))[0]
        self._band = int(far_rows.max()) + 1 if far_rows.size else 0
        band = slice(0, self._band)
        az = table.azimuth[band]
        self._az0 = float(az.min())
        step = (float(az.max()) - self._az0) / (WALL_BINS - 1)
        bin_az = self._az0 + step * np.arange(WALL_BINS)
        self._bin_cos, self._bin_sin = np.cos(bin_az), np.sin(bin_az)
        pos = (az - self._az0) / step
        self._bin_idx = np.clip(np.floor(pos), 0, WALL_BINS - 2).astype(np.intp)  # (band, W)
        self._bin_frac = (pos - self._bin_idx).astype(np.float32)
        self._slope_px = (table.slope[band] / WALL_RES).astype(np.float32)  # atlas rows per metre of range
        self._floor_range = table.floor_range[band].astype(np.float32)
        self._wall_map = np.empty((self._band, w, 2), np.float32)
        # Per-frame scratch, reused: floor/wall maps, the band's gathered wall values, the image stages.
        self._maps = np.empty((h * w, 1, 2), np.float32)
        self._band_f32 = [np.empty((self._band, w), np.float32) for _ in range(6)]
        self._band_mask = np.empty((self._band, w), np.bool_)
        self._rgba = np.empty((h, w, 4), np.uint8)
        self._rgb = np.empty((h, w, 3), np.uint8)
        self._blur_bufs = [np.empty((h, w, 3), np.uint8) for _ in range(3)]
        perimeter = [room.xmax - room.xmin, room.ymax - room.ymin]
        self._perim = (perimeter[0], perimeter[1])
        self._eye_row = self.atlas.wall_row + CEILING_ROWS + (WALL_HEIGHT - cam.mount_height) / WALL_RES - 0.5
        self._top_row = self.atlas.wall_row + 0.5
        # Wall levels: a bin's footprint on the wall is (distance / focal length) / sqrt(cos incidence) metres
        # (the pixel's solid angle at the band's typical off-axis angle is within 15 % of 1 / f^2).
        levels = self.atlas.wall_levels
        self._wall_kmax = len(levels) - 1
        self._wall_px_m = 1.0 / (cam.focal_px * WALL_RES)  # level-0 texels per metre of distance
        self._wall_sx = np.array([lv.scale_x for lv in levels], np.float64)
        self._wall_ox = np.array([lv.offset_x for lv in levels], np.float64)
        sy = np.array([lv.scale_y for lv in levels], np.float64)
        oy = np.array([lv.offset_y for lv in levels], np.float64)
        self._wall_sy = sy
        self._wall_eye = self._eye_row * sy + oy  # the level's row of the camera's eye height
        self._wall_top = self._top_row * sy + oy  # the level's ceiling row
        self._blur_bands, self._ext_fwd, self._ext_yaw = self._flow_fits(table)
        rng = np.random.default_rng([seed, 4242])
        bank = rng.normal(128.0, cam.noise_std, (NOISE_BANK, h + NOISE_PAD, w + NOISE_PAD, 3))
        self._noise = np.clip(np.rint(bank), 0, 255).astype(np.uint8)
        self._noise_key = int(rng.integers(0, 2**31))
        self._light_phase = rng.uniform(0, 2 * math.pi, 2)
        self.exposure = self._auto_exposure()

    def _auto_exposure(self) -> float:
        """The factor on 8-bit values that brings the lab's mean linear luminance to `ae_target`.

        The lab's mean is taken over frames at 16 places along the centreline, heading along it: where the
        exposure settles while the car drives (a real auto exposure follows each view within about a second;
        the remaining swing is `CameraParams.lighting`'s drift). Values are taken as gamma-2.2 encoded, so a
        gain g on linear light is g ** (1 / 2.2) on them."""
        target = self.cam.ae_target
        if target is None:
            return 1.0
        lin = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)
        luma = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709 weights of linear R, G, B
        means = []
        for s in np.linspace(0.0, self.track.length, 16, endpoint=False):
            x, y, h = self.track.pose_at(float(s))
            maps = self._geometry(x, y, h, mip=self.cam.antialias)
            rgba = cv2.remap(self.atlas.image, maps, None, cv2.INTER_LINEAR, self._rgba)
            means.append(float(lin[rgba[..., :3].astype(np.intp)].reshape(-1, 3).mean(axis=0) @ luma))
        return float((target / max(float(np.mean(means)), 1e-4)) ** (1 / 2.2))

    def _floor_levels(self, table: PixelTable) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel: the scale and offset from level-0 floor texels to its mip level's atlas texels.

        The level is the one whose texel is as wide as the pixel's footprint is on average: the square root of
        its area (a grazing view's footprint is much longer than wide; an isotropic level trades aliasing
        along it against blur across it, and the area keeps the mean right). Against a 4x4-supersampled
        reference render (the first landing's scene) this was the best of the choices between the area and
        the longer axis: floor RMS error 2.0 levels, frame-to-frame MSD within 3 % of the reference's."""
        width = np.sqrt(np.maximum(table.floor_area, 1e-12))
        levels = self.atlas.floor_levels
        k = np.clip(np.rint(2.0 * np.log2(np.maximum(width / FLOOR_RES, 1e-6))), 0, len(levels) - 1)
        k = k.astype(np.intp).reshape(-1)
        scale = np.array([[lv.scale_x, lv.scale_y] for lv in levels], np.float32)[k]
        offset = np.array([[lv.offset_x, lv.offset_y] for lv in levels], np.float32)[k]
        return scale.reshape(-1, 1, 2), offset.reshape(-1, 1, 2)

    def _flow_fits(
        self, table: PixelTable
    ) -> tuple[list[tuple[int, int, np.ndarray, np.ndarray, float, float]], float, float]:
        """Affine fits of the image motion per metre forward and per radian of yaw, per band of rows, and the
        largest motions (px) they give anywhere.

        Two bands: the rows that may see a wall or the far floor (their flow taken at BLUR_FAR) and the rows
        that see only floor nearer than that. One fit over the whole frame got the floor's flow wrong (its
        blur put the frame further from a 12-tap exposure integral than no blur at all); two bands halve the
        error (drivelab/sim/frame_stats.py's reference)."""
        cam = self.cam
        rng_ = np.minimum(table.floor_range, BLUR_FAR)
        cx = cam.mount_forward + rng_ * np.cos(table.azimuth)
        cy = rng_ * np.sin(table.azimuth)
        cz = np.where(table.floor_range < BLUR_FAR, 0.0, cam.mount_height + rng_ * table.slope)
        pts = np.stack([cx, cy, cz], axis=-1).reshape(-1, 3)
        base, _ = cam.project(pts)
        eps = 1e-3
        fwd, _ = cam.project(pts - np.array([eps, 0.0, 0.0]))
        c, s = math.cos(eps), math.sin(eps)
        yaw, _ = cam.project(pts @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))
        h, w = cam.height, cam.width
        flows = [np.clip((moved - base) / eps, -4000, 4000).reshape(h, w, 2) for moved in (fwd, yaw)]
        near = np.nonzero((table.floor_range < BLUR_FAR).all(axis=1))[0]
        split = int(min(max(near[0] if near.size else h, 1), h - 1))
        bands = []
        for r0, r1 in ((0, split), (split, h)):
            fits, extents = [], []
            corners = np.array(
                [[0, 0, 1], [w - 1, 0, 1], [0, r1 - r0 - 1, 1], [w - 1, r1 - r0 - 1, 1]], float
            )
            for flow in flows:
                # in the band's own rows: a warp of the band, destination row y being the frame's row y + r0
                a = fit_affine_flow(flow[r0:r1])
                fits.append(a)
                extents.append(float(np.abs(corners @ a.T.astype(np.float64)).max()))
            bands.append((r0, r1, fits[0], fits[1], extents[0], extents[1]))
        return bands, max(b[4] for b in bands), max(b[5] for b in bands)

    def floor_matrix(self, x: float, y: float, yaw: float) -> np.ndarray:
        """2x3 float32 affine map from car-frame floor points (m) to atlas (column, row) texel coordinates."""
        c, s = math.cos(yaw), math.sin(yaw)
        xmin, _, _, ymax = self._room
        k = 1.0 / FLOOR_RES
        return np.array(
            [[c * k, -s * k, (x - xmin) * k - 0.5], [-s * k, -c * k, (ymax - y) * k - 0.5]], np.float32
        )

    def _walls(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per azimuth bin: horizontal distance (m) from the camera to the room wall, its level-0 atlas column
        and the cosine of the ray's angle of incidence on that wall (horizontally)."""
        xmin, ymin, xmax, ymax = self._room
        cy, sy = math.cos(yaw), math.sin(yaw)
        px = x + self.cam.mount_forward * cy
        py = y + self.cam.mount_forward * sy
        c = self._bin_cos * cy - self._bin_sin * sy
        s = self._bin_sin * cy + self._bin_cos * sy
        c[np.abs(c) < 1e-9] = 1e-9
        s[np.abs(s) < 1e-9] = 1e-9
        ic, is_ = 1.0 / c, 1.0 / s
        tx = np.maximum((xmax - px) * ic, (xmin - px) * ic)  # the positive root: the wall ahead of the ray
        ty = np.maximum((ymax - py) * is_, (ymin - py) * is_)
        hit_x = tx < ty
        d = np.minimum(tx, ty)
        hx, hy = px + d * c, py + d * s
        wx, wy = self._perim
        # Position along the walls, counter-clockwise from the SW corner: S, E, N, W.
        along_x = np.where(c > 0, wx + (hy - ymin), 2 * wx + wy + (ymax - hy))
        along_y = np.where(s > 0, wx + wy + (xmax - hx), hx - xmin)
        col = np.where(hit_x, along_x, along_y) * (1.0 / WALL_RES) - 0.5
        cos_inc = np.abs(np.where(hit_x, c, s))  # an x-wall (E, W) faces along x
        return d, col, cos_inc

    def geometry(self, x: float, y: float, yaw: float) -> np.ndarray:
        """(H, W, 2) float32 level-0 atlas coordinates of each pixel at this pose (floor, wall or ceiling)."""
        return self._geometry(x, y, yaw, mip=False).copy()

    def _geometry(self, x: float, y: float, yaw: float, mip: bool = True) -> np.ndarray:
        """Atlas coordinates in the renderer's own buffer (each pixel at its mip level, or all at level 0):
        valid until the next call."""
        h, w = self.cam.height, self.cam.width
        maps = cv2.transform(self._floor_pts, self.floor_matrix(x, y, yaw), self._maps)
        if mip:
            np.multiply(maps, self._floor_scale, out=maps)
            np.add(maps, self._floor_offset, out=maps)
        maps = maps.reshape(h, w, 2)
        if self._band:
            d_bin, col_bin, cos_inc = self._walls(x, y, yaw)
            # the column step to the next bin, per bin: what col_bin[idx + 1] - col_bin[idx] is per pixel
            dcol_bin = np.empty_like(col_bin)
            np.subtract(col_bin[1:], col_bin[:-1], out=dcol_bin[:-1])
            dcol_bin[-1] = 0.0  # never gathered: bin indices stop at WALL_BINS - 2
            dcol_bin[np.abs(dcol_bin) > 20.0] = (
                0.0  # a wall corner lies between the two bins: no interpolation
            )
            if mip:  # each bin at its own level: column and row scaled and offset into it
                texels = d_bin * self._wall_px_m / np.sqrt(np.maximum(cos_inc, 0.05))
                half_octaves = np.rint(2.0 * np.log2(np.maximum(texels, 1e-6))) + WALL_LEVEL_BIAS
                k = np.clip(half_octaves, 0, self._wall_kmax).astype(np.intp)
                sx = self._wall_sx[k]
                col_bin = col_bin * sx + self._wall_ox[k]
                dcol_bin *= sx
                row_d = d_bin * self._wall_sy[k]  # rows of the level per unit of slope_px
                eye, top = self._wall_eye[k], self._wall_top[k]
            else:
                row_d, eye, top = (
                    d_bin,
                    np.full_like(d_bin, self._eye_row),
                    np.full_like(d_bin, self._top_row),
                )
            idx = self._bin_idx
            d, col0, dcol, tmp, eye_px, top_px = self._band_f32
            np.take(d_bin.astype(np.float32), idx, out=d, mode="clip")
            np.take(col_bin.astype(np.float32), idx, out=col0, mode="clip")
            np.take(dcol_bin.astype(np.float32), idx, out=dcol, mode="clip")
            wall = self._wall_map
            np.multiply(self._bin_frac, dcol, out=tmp)
            np.add(col0, tmp, out=wall[..., 0])
            np.take(row_d.astype(np.float32), idx, out=tmp, mode="clip")
            np.take(eye.astype(np.float32), idx, out=eye_px, mode="clip")
            np.take(top.astype(np.float32), idx, out=top_px, mode="clip")
            np.multiply(tmp, self._slope_px, out=tmp)
            np.subtract(eye_px, tmp, out=tmp)
            np.maximum(tmp, top_px, out=wall[..., 1])
            mask = np.less(d, self._floor_range, out=self._band_mask).view(np.uint8)
            cv2.copyTo(wall, mask, maps[: self._band])
        return maps

    def light_gain(self, t: float) -> float:
        """The factor on the frame's 8-bit values at sim time t: the auto exposure, the room's light level
        (variance) and the auto-exposure drift."""
        gain = self.exposure * self._room_level
        if self._light is not None:
            gain *= self._light.at(t)
        if self.cam.lighting:
            p0, p1 = self._light_phase
            gain *= (
                1.0
                + 0.07 * math.sin(2 * math.pi * t / 11.3 + p0)
                + 0.04 * math.sin(2 * math.pi * t / 3.7 + p1)
            )
        return gain

    def render(
        self, x: float, y: float, yaw: float, speed: float, yaw_rate: float, t: float, frame: int = 0
    ) -> np.ndarray:
        """The (H, W, 3) uint8 RGB frame at this pose, moving at `speed` m/s, turning at `yaw_rate` rad/s, at
        sim time `t` (the light); `frame` (the capture's number) picks its sensor noise."""
        cam = self.cam
        rgba = cv2.remap(
            self.atlas.image,
            self._geometry(x, y, yaw, mip=cam.antialias),
            None,
            cv2.INTER_LINEAR,
            self._rgba,
            cv2.BORDER_REPLICATE,
        )
        img = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB, self._rgb)
        if cam.motion_blur and cam.exposure_s > 0:
            img = self._blur(img, speed * cam.exposure_s, yaw_rate * cam.exposure_s)
        gain = self.light_gain(t)
        if cam.noise and cam.noise_std > 0:
            # a splitmix-style mix of the frame number: the same capture always gets the same noise tile
            k = ((frame * 0x9E3779B1) ^ self._noise_key) * 0x85EBCA6B % (NOISE_BANK * NOISE_PAD * NOISE_PAD)
            bank, oy, ox = k // (NOISE_PAD * NOISE_PAD), (k // NOISE_PAD) % NOISE_PAD, k % NOISE_PAD
            noise = self._noise[bank, oy : oy + cam.height, ox : ox + cam.width]
            return cv2.addWeighted(img, gain, noise, 1.0, -128.0)
        if gain != 1.0:
            return cv2.convertScaleAbs(img, alpha=gain)
        return img.copy()  # img is one of the renderer's buffers

    def blur_extent(self, dist: float, dyaw: float) -> float:
        """Largest image motion (px) in the exposure for a forward move `dist` (m) and a yaw `dyaw` (rad)."""
        return abs(dist) * self._ext_fwd + abs(dyaw) * self._ext_yaw

    def _blur(self, img: np.ndarray, dist: float, dyaw: float) -> np.ndarray:
        """Three taps at -1/3, 0, +1/3 of the exposure's motion: a box blur along the ego-motion flow, each
        band of rows warped by its own affine fit.

        Returns `img` itself (no blur) or one of the renderer's buffers."""
        if self.blur_extent(dist, dyaw) < 0.75:
            return img
        w = self.cam.width
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        a_buf, b_buf, ab_buf = self._blur_bufs
        fd, fy = np.float32(dist / 3.0), np.float32(dyaw / 3.0)
        for r0, r1, fwd, yaw, ext_fwd, ext_yaw in self._blur_bands:
            if abs(dist) * ext_fwd + abs(dyaw) * ext_yaw < 0.75:  # this band hardly moves: left sharp
                a_buf[r0:r1] = img[r0:r1]
                b_buf[r0:r1] = img[r0:r1]
                continue
            flow = fwd * fd + yaw * fy
            shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, r0]], np.float32)  # band row y is frame row y + r0
            size = (w, r1 - r0)
            cv2.warpAffine(img, shift + flow, size, a_buf[r0:r1], flags, cv2.BORDER_REPLICATE)
            cv2.warpAffine(img, shift - flow, size, b_buf[r0:r1], flags, cv2.BORDER_REPLICATE)
        ab = cv2.addWeighted(a_buf, 0.5, b_buf, 0.5, 0.0, ab_buf)
        return cv2.addWeighted(ab, 2.0 / 3.0, img, 1.0 / 3.0, 0.0, a_buf)
