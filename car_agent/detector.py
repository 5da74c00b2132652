"""Start-line detector: lap events from a coloured tape across the track, seen in the car's camera frames.

numpy + OpenCV only, so it runs on the car (a Raspberry Pi) beside the drive loop; it reads nothing but the
frames and their capture times. Per frame (RGB uint8, as every car backend delivers it):

1. a region of interest in the lower image, where the floor just ahead of the car is seen (`roi_rows`,
   `roi_cols`: central columns, so the tape's fisheye curvature and the edge tape stay out);
2. lighting normalisation: grey-world gains from the region's per-channel median (the floor dominates it),
   so a warm lamp or an exposure drift does not move the tape's hue; then HSV;
3. tapeness per pixel: hue within `hue` (OpenCV's 0-179; lo > hi wraps round red) and value at least
   `min_value`, weighted by a saturation ramp (`min_saturation` -> 0, `full_saturation` -> 1, so a pixel
   half on the tape's edge counts half); per row, the mean over the region's columns;
4. the tape's far edge (the edge away from the car): the first row from the top with at least `coverage` of
   tape (and `min_rows` tape rows in a run), interpolated to a fraction of a row at the `coverage` level;
5. that row, through the `calibration` table, as metres from the car's lap reference point to the far edge.

The camera cannot see the floor under the car: the lowest row of the default camera looks 17 cm ahead of
the body centre, which is 5 frames at 0.7 m/s. So the detector does not call the lap when the tape leaves the
bottom of the image; it fits the far edge's distance against capture time over the last `history` sightings
(the speed, measured from the frames) and calls the crossing when the reference point reaches the tape's
middle (the far edge `tape_width_m / 2` ahead of it). A lap is reported on the first frame captured after
that time, carrying the last frame captured before it (the frame the lap happened at) and the interpolated
crossing time on the car clock.

Hysteresis and refractory period, so one crossing gives one lap: the tape must be seen in `enter_frames`
consecutive frames before it counts as approaching; when it disappears, it counts as crossed only if it was
coming nearer and its extrapolated far edge is at or below the lowest calibrated row (it left through the
bottom, not by a glitch or a turn); a tape lost elsewhere is forgotten after `lost_frames` frames; after a
lap, the tape is ignored for `refractory_s` seconds. Calibration for a real car: docs/lap-detector.md.

    python -m car_agent.detector [--config lap.toml] IMAGE...   # the tape's colour and far edge in each image
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
import tomllib
from collections import deque
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivelab.core.errors import DrivelabError

Hue = Annotated[int, Field(ge=0, le=179)]
Byte = Annotated[int, Field(ge=0, le=255)]

# The simulated car's default camera (160x120 equidistant fisheye, 160 deg diagonal, 17 cm high, 12 cm ahead
# of the body centre, tilted 25 deg down), calibrated as a lab would: the car square on the centreline, the
# tape's far edge at a known distance ahead of the body centre (where the simulator checks its lap line),
# the far-edge row this detector reports (noise, blur and lighting off). tests/unit/car/test_detector.py
# redoes it.
SIM_CALIBRATION: tuple[tuple[float, float], ...] = (
    (56.5, 0.52), (59.5, 0.48), (62.6, 0.44), (66.6, 0.40), (70.1, 0.37), (74.3, 0.34), (79.2, 0.31),
    (85.1, 0.28), (89.7, 0.26), (94.9, 0.24), (100.6, 0.22), (107.0, 0.20), (110.4, 0.19), (113.9, 0.18),
    (117.7, 0.17),
)  # fmt: skip


class DetectorError(DrivelabError, ValueError):
    """A lap-detector settings file or value that cannot be used; the message names the field."""


class LapDetectorConfig(BaseModel):
    """How to find the tape in a frame and when to call a crossing (defaults: the simulated car)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    hue: tuple[Hue, Hue] = (95, 130)  # OpenCV hue 0-179 (x2 = degrees); blue tape ~108; lo > hi wraps (red)
    min_saturation: Byte = 60  # tapeness 0 at or below (the floor, white and grey markings stay below)
    full_saturation: Byte = 180  # tapeness 1 at or above (the tape itself; a mixed edge pixel in between)
    min_value: Byte = 40  # too dark to trust the hue below this
    normalise: bool = True  # grey-world gains from the region's median before HSV
    image_size: tuple[Annotated[int, Field(ge=16)], Annotated[int, Field(ge=12)]] = (160, 120)  # (W, H)
    roi_rows: tuple[int, int] = (56, 120)  # [top, bottom) rows of image_size; bottom = the lowest row + 1
    roi_cols: tuple[int, int] = (56, 104)  # [left, right) columns
    coverage: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.5  # fraction of a row's columns that is tape
    min_rows: Annotated[int, Field(ge=1, le=50)] = 2  # consecutive tape rows: a speck is no tape
    calibration: tuple[tuple[float, float], ...] = SIM_CALIBRATION  # (far-edge row, metres ahead), >= 2
    tape_width_m: Annotated[float, Field(gt=0.0, le=0.5)] = 0.05
    enter_frames: Annotated[int, Field(ge=1, le=20)] = 2
    lost_frames: Annotated[int, Field(ge=0, le=20)] = 2
    history: Annotated[int, Field(ge=2, le=20)] = 4  # sightings in the speed fit
    min_speed_m_s: Annotated[float, Field(gt=0.0, le=5.0)] = 0.05
    exit_slack_m: Annotated[float, Field(ge=0.0, le=0.5)] = 0.05
    refractory_s: Annotated[float, Field(ge=0.0, le=600.0)] = 3.0

    @model_validator(mode="after")
    def _consistent(self) -> LapDetectorConfig:
        w, h = self.image_size
        top, bottom = self.roi_rows
        left, right = self.roi_cols
        if not 0 <= top < bottom <= h:
            raise ValueError(
                f"roi_rows must satisfy 0 <= top < bottom <= {h} (image height), got {self.roi_rows}"
            )
        if not 0 <= left < right <= w:
            raise ValueError(
                f"roi_cols must satisfy 0 <= left < right <= {w} (image width), got {self.roi_cols}"
            )
        if self.full_saturation <= self.min_saturation:
            raise ValueError("full_saturation must be greater than min_saturation")
        if bottom - top < self.min_rows + 1:
            raise ValueError("roi_rows must span more than min_rows rows")
        cal = self.calibration
        if len(cal) < 2:
            raise ValueError("calibration needs at least 2 (row, metres) points")
        rows = [r for r, _ in cal]
        metres = [m for _, m in cal]
        if any(b <= a for a, b in itertools.pairwise(rows)):
            raise ValueError("calibration rows must increase (top of the image first)")
        if any(b >= a for a, b in itertools.pairwise(metres)):
            raise ValueError("calibration metres must decrease as the rows go down (nearer the car)")
        if rows[0] < 0 or rows[-1] > h - 1:
            raise ValueError(f"calibration rows must lie within the image (0..{h - 1})")
        return self


def load_detector_config(path: str | Path) -> LapDetectorConfig:
    """Read a lap-detector TOML file (the fields of LapDetectorConfig, or under [lap_detector])."""
    p = Path(path)
    try:
        raw: dict[str, Any] = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise DetectorError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DetectorError(f"{p}: not valid TOML: {exc}") from exc
    section = raw.get("lap_detector", raw)
    try:
        return LapDetectorConfig.model_validate(section)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(x) for x in first["loc"]) or "(file)"
        raise DetectorError(f"{p}: {field}: {first['msg']}") from exc


@dataclass(frozen=True)
class Sighting:
    """What one frame shows: whether tape is in the region, and where its far edge is when measurable."""

    present: bool
    edge_row: float | None = None  # image row (of the frame's own size) of the far edge, interpolated
    distance_m: float | None = None  # far edge ahead of the lap reference point, through the calibration


@dataclass(frozen=True)
class DetectedLap:
    """A crossing of the tape: the lap number (1 = the first seen), the frame it happened at, and when."""

    lap: int
    seq: int  # the last frame captured before the crossing
    time: float  # car clock (the frames' capture clock), interpolated
    lap_time_s: float | None  # since the previous detected crossing
    speed_m_s: float  # at the line, from the tape's motion in the frames


class Phase(StrEnum):
    IDLE = "idle"  # no tape
    APPROACH = "approach"  # tape coming nearer
    CROSSING = "crossing"  # tape gone through the bottom; waiting for the reference point to reach it
    REFRACTORY = "refractory"  # just counted a lap


class LapDetector:
    """Feed it every frame in order (`update`); it returns a DetectedLap on the frame after each crossing."""

    def __init__(self, config: LapDetectorConfig | None = None) -> None:
        self.config = config or LapDetectorConfig()
        self.phase = Phase.IDLE
        self.laps = 0
        self._shape: tuple[int, int] | None = None
        self._samples: deque[tuple[float, float]] = deque(maxlen=self.config.history)
        self._streak = 0
        self._lost = 0
        self._cross_time = 0.0
        self._cross_speed = 0.0
        self._quiet_until = -float("inf")
        self._last_lap_time: float | None = None
        self._frames: deque[tuple[int, float]] = deque(maxlen=256)  # (seq, capture time) of recent frames

    # ---- geometry -----------------------------------------------------------------------------------------

    def _fit_to(self, shape: tuple[int, int]) -> None:
        """Scale the configured rows and columns to this frame size (pixel centres map to pixel centres)."""
        h, w = shape
        cfg = self.config
        sy, sx = h / cfg.image_size[1], w / cfg.image_size[0]
        self._r0, self._r1 = round(cfg.roi_rows[0] * sy), max(round(cfg.roi_rows[1] * sy), 1)
        self._c0, self._c1 = round(cfg.roi_cols[0] * sx), max(round(cfg.roi_cols[1] * sx), 1)
        self._r1, self._c1 = max(self._r1, self._r0 + cfg.min_rows + 1), max(self._c1, self._c0 + 1)
        self._cal_rows = np.array([(r + 0.5) * sy - 0.5 for r, _ in cfg.calibration])
        self._cal_m = np.array([m for _, m in cfg.calibration])
        lo, hi = cfg.hue
        v = cfg.min_value
        if lo <= hi:
            self._ranges = [((lo, 0, v), (hi, 255, 255))]
        else:  # wraps round red
            self._ranges = [((lo, 0, v), (179, 255, 255)), ((0, 0, v), (hi, 255, 255))]
        self._shape = shape

    @property
    def bottom_m(self) -> float:
        """Distance of the lowest calibrated row: the nearest far edge a frame can show."""
        return float(self.config.calibration[-1][1])

    def tapeness(self, image: np.ndarray) -> np.ndarray:
        """(rows, cols) float32 in [0, 1]: how much each pixel of the region of interest looks like tape.

        The tape's hue (and enough value to trust it), weighted by saturation on a ramp from
        `min_saturation` (0) to `full_saturation` (1): a pixel half on the tape's edge counts about half,
        so the far edge is found to a fraction of a row.
        """
        if self._shape != image.shape[:2]:
            self._fit_to(image.shape[:2])
        cfg = self.config
        roi = image[self._r0 : self._r1, self._c0 : self._c1]
        if cfg.normalise:
            med = np.median(roi[::2, ::2].reshape(-1, 3), axis=0).astype(np.float32)
            gains = np.float32(max(float(med.mean()), 1.0)) / np.maximum(med, np.float32(1.0))
            roi = cv2.transform(roi, np.diag(gains))
        hsv = cv2.cvtColor(roi, cv2.COLOR_RGB2HSV)
        (lo, hi), *rest = self._ranges
        hue_ok = cv2.inRange(hsv, lo, hi)
        for lo, hi in rest:
            hue_ok = cv2.bitwise_or(hue_ok, cv2.inRange(hsv, lo, hi))
        s0, s1 = cfg.min_saturation, cfg.full_saturation
        sat = hsv[..., 1].astype(np.float32)
        weight = np.clip((sat - np.float32(s0)) * np.float32(1.0 / (s1 - s0)), 0.0, 1.0)
        return cv2.copyTo(weight, hue_ok, np.zeros_like(weight))

    def sight(self, image: np.ndarray) -> Sighting:
        """Find the tape in one RGB frame: present or not, and its far edge where it can be measured."""
        cov = cv2.reduce(self.tapeness(image), 1, cv2.REDUCE_AVG)[:, 0]  # (rows,) tape fraction per row
        cfg = self.config
        rows = np.flatnonzero(cov >= cfg.coverage)
        if rows.size < cfg.min_rows:
            return Sighting(False)
        runs = np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1)
        run = next((r for r in runs if r.size >= cfg.min_rows), None)
        if run is None:
            return Sighting(False)
        i = int(run[0])
        if i == 0:  # tape at the top of the region: its far edge lies above it
            return Sighting(True)
        below, above = float(cov[i]), float(cov[i - 1])
        edge = self._r0 + i - 1 + (cfg.coverage - above) / max(below - above, 1e-6)
        if edge > self._cal_rows[-1]:  # nearer than the calibration reaches: about to leave the view
            return Sighting(True, edge)
        return Sighting(True, edge, float(np.interp(edge, self._cal_rows, self._cal_m)))

    # ---- decision -----------------------------------------------------------------------------------------

    def _fit(self) -> tuple[float, float] | None:
        """(distance at the last sighting, speed m/s towards the car) by least squares, or None.

        Over the last sightings while the tape kept coming nearer (at least `min_speed_m_s`): a car that
        stood in front of the line and drove on is timed from when it moved.
        """
        samples = list(self._samples)
        first = len(samples) - 1
        while first > 0:
            (t0, d0), (t1, d1) = samples[first - 1], samples[first]
            if t1 <= t0 or (d0 - d1) / (t1 - t0) < self.config.min_speed_m_s:
                break
            first -= 1
        if len(samples) - first < 2:
            return None
        t = np.array([s[0] for s in samples[first:]])
        d = np.array([s[1] for s in samples[first:]])
        t = t - t[-1]
        if np.ptp(t) <= 0:
            return None
        slope, intercept = np.polyfit(t, d, 1)
        return float(intercept), float(-slope)

    def update(self, image: np.ndarray, capture_time: float, seq: int) -> DetectedLap | None:
        """Look at the next frame; a DetectedLap when the crossing happened before this frame's capture."""
        cfg = self.config
        if self.phase is Phase.REFRACTORY:
            if capture_time < self._quiet_until:
                return None
            self._reset()
        if self.phase is Phase.CROSSING and capture_time > self._cross_time:
            return self._count()
        self._frames.append((seq, capture_time))
        s = self.sight(image)
        if self.phase is Phase.CROSSING:
            if s.distance_m is not None and s.distance_m > self.bottom_m + cfg.exit_slack_m:
                self.phase = Phase.APPROACH  # it came back into view: the car stopped short or backed up
                self._samples.clear()
                self._samples.append((capture_time, s.distance_m))
            return None
        if s.distance_m is not None:
            self._samples.append((capture_time, s.distance_m))
            self._lost = 0
            if self.phase is Phase.IDLE:
                self._streak += 1
                if self._streak >= cfg.enter_frames:
                    self.phase = Phase.APPROACH
            return None
        leaving = not s.present or s.edge_row is not None  # gone, or its far edge below the calibration
        if self.phase is Phase.IDLE:
            if not s.present:
                self._reset()
            return None
        if not leaving:  # seen, far edge above the region: neither lost nor a sample
            return None
        # APPROACH and the tape is leaving the view: through the bottom (a crossing), or not.
        fit = self._fit()
        if fit is not None:
            d_last, speed = fit
            d_now = d_last - speed * (capture_time - self._samples[-1][0])
            if speed >= cfg.min_speed_m_s and d_now <= self.bottom_m + cfg.exit_slack_m:
                self.phase = Phase.CROSSING
                self._cross_speed = speed
                self._cross_time = self._samples[-1][0] + (d_last - cfg.tape_width_m / 2) / speed
                if capture_time > self._cross_time:
                    return self._count()
                return None
        self._lost += 1
        if self._lost > cfg.lost_frames:
            self._reset()
        return None

    def _count(self) -> DetectedLap:
        """The lap, at the last frame captured at or before the crossing time."""
        t = self._cross_time
        seq = next((q for q, tq in reversed(self._frames) if tq <= t), self._frames[0][0])
        self.laps += 1
        lap_time = None if self._last_lap_time is None else t - self._last_lap_time
        self._last_lap_time = t
        self.phase = Phase.REFRACTORY
        self._quiet_until = t + self.config.refractory_s
        return DetectedLap(self.laps, seq, t, lap_time, self._cross_speed)

    def _reset(self) -> None:
        self.phase = Phase.IDLE
        self._samples.clear()
        self._streak = 0
        self._lost = 0


def _describe(detector: LapDetector, image: np.ndarray) -> str:
    """One line for an image: the tape's HSV (median of the masked pixels) and where its far edge is."""
    mask = detector.tapeness(image) >= 0.5
    s = detector.sight(image)
    roi = image[detector._r0 : detector._r1, detector._c0 : detector._c1]
    hsv = cv2.cvtColor(roi, cv2.COLOR_RGB2HSV)
    sat = hsv[..., 1].astype(np.int32)
    pick = mask > 0 if mask.any() else sat >= np.percentile(sat, 90)
    h, sa, v = (int(np.median(hsv[..., k][pick])) for k in range(3))
    where = (
        f"far edge at row {s.edge_row:.2f} -> {s.distance_m:.3f} m"
        if s.edge_row is not None and s.distance_m is not None
        else ("tape seen, far edge not measurable" if s.present else "no tape")
    )
    source = "tape pixels" if mask.any() else "most saturated 10%"
    return f"HSV median of {source}: ({h}, {sa}, {v}); {where}"


def main(argv: list[str] | None = None) -> int:
    """Calibration helper: print the tape's colour and far-edge row for each image (PNG/JPEG)."""
    parser = argparse.ArgumentParser(
        prog="python -m car_agent.detector",
        description="Show what the start-line detector sees in camera images: the tape's HSV colour and "
        "the row of its far edge (for calibration; see docs/lap-detector.md).",
    )
    parser.add_argument("images", nargs="+", type=Path)
    parser.add_argument("--config", type=Path, help="lap-detector TOML (default: the simulated car's)")
    parser.add_argument("--time", action="store_true", help="also time the detector on each image")
    args = parser.parse_args(argv)
    try:
        config = load_detector_config(args.config) if args.config else LapDetectorConfig()
    except DetectorError as exc:
        print(f"car_agent.detector: {exc}", file=sys.stderr)
        return 2
    detector = LapDetector(config)
    code = 0
    for path in args.images:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            print(f"{path}: cannot read the image", file=sys.stderr)
            code = 1
            continue
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        line = f"{path}: {_describe(detector, image)}"
        if args.time:
            t0 = time.perf_counter()
            for i in range(200):
                detector.update(image, i * 0.05, i)
            line += f"; {(time.perf_counter() - t0) / 200 * 1e6:.0f} us per frame"
        print(line)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
