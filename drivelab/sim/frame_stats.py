"""Frame statistics of the simulated camera: the paper's mean squared difference of consecutive frames.

The paper: "The average mean squared difference between the pixels of consecutive frames is 22.4 in the slow
data and 38.2 in the fast data." Measured here the way the paper's data would give it: the teacher drives one
lap at the slow or fast regime (`REGIMES`) through the car's own DriveLoop (20 Hz, one frame at a time, the
paper's nominal 24 ms compute), every frame is stored as the recorder stores it (`car_agent.frames.
encode_jpeg` at the recording quality, then decoded), and the MSD (8-bit levels squared, over pixels and
channels) of each pair of consecutive frames is averaged, after a warm-up that leaves out the start from rest.

`frame_msd(speed, ...)` is what the docs generator and `benchmarks/sim.py` call; `contributions(...)` turns
the camera's effects off one at a time; `reference_frames(...)` renders frames the slow, straightforward way
(supersampled, the exposure integrated over many poses), which the fast renderer is checked against;
`python -m drivelab.sim.frame_stats` prints the table.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from car_agent.drive import DelayConfig, DriveLoop, StepRecord
from car_agent.frames import encode_jpeg
from drivelab.sim.backend import make_sim
from drivelab.sim.camera import CameraParams
from drivelab.sim.config import SimConfig
from drivelab.sim.errors import SimConfigError
from drivelab.sim.render import Renderer
from drivelab.sim.teacher import REGIMES
from drivelab.sim.track import Track

PAPER_MSD = {"slow": 22.4, "fast": 38.2}  # the paper's consecutive-frame MSD, slow and fast data
RECORD_JPEG_QUALITY = 90  # what the car sends and the recorder stores (AgentConfig / RecordPlan.jpeg_quality)
HZ = 20.0
WARMUP_S = 3.0  # the teacher's start from rest, left out (the paper's data is laps at speed)


@dataclass(frozen=True)
class FrameStats:
    """Consecutive-frame differences of one drive: mean, spread over pairs, and the frame ages seen."""

    speed: str
    seed: int
    pairs: int
    msd: float  # mean over consecutive pairs of the mean squared pixel difference, 8-bit levels^2
    msd_p10: float
    msd_p50: float
    msd_p90: float
    frame_age_ms_mean: float
    frame_age_ms_max: float


def _decoded(image: np.ndarray, quality: int | None) -> np.ndarray:
    if quality is None:
        return image.astype(np.float32)
    decoded = cv2.imdecode(np.frombuffer(encode_jpeg(image, quality), np.uint8), cv2.IMREAD_COLOR)
    if decoded is None:
        raise SimConfigError("a frame's JPEG did not decode")
    return decoded.astype(np.float32)  # BGR: the MSD does not care


def measure(
    speed: str = "slow",
    *,
    seed: int = 0,
    laps: float = 1.0,
    config: SimConfig | None = None,
    jpeg_quality: int | None = RECORD_JPEG_QUALITY,
    warmup_s: float = WARMUP_S,
) -> FrameStats:
    """Drive `laps` laps (after the warm-up) at the regime `speed` and measure consecutive-frame MSDs.

    `config` (its seed replaced by `seed`) sets the camera and the world; `jpeg_quality` None compares the
    rendered frames themselves."""
    if speed not in REGIMES:
        raise SimConfigError(f"speed must be one of {', '.join(REGIMES)}, got {speed!r}")
    if not (0.05 <= laps <= 100.0 and 0.0 <= warmup_s <= 60.0):
        raise SimConfigError(
            f"laps must be within [0.05, 100] and warmup_s within [0, 60], got {laps}, {warmup_s}"
        )
    cfg = replace(config or SimConfig(), seed=seed)
    car = make_sim(cfg, speed=speed)
    seconds = warmup_s + laps * car.sim.track.length / REGIMES[speed].speed
    prev: list[np.ndarray] = []
    msds: list[float] = []
    ages: list[float] = []

    def sink(record: StepRecord) -> None:
        if record.obs.capture_time < warmup_s:
            return
        img = _decoded(record.obs.image, jpeg_quality)
        if prev:
            msds.append(float(np.mean(np.square(img - prev[0]))))
        prev[:] = [img]
        ages.append(record.frame_age_s * 1e3)

    loop = DriveLoop(
        car.backend, car.teacher, car.clock, hz=HZ, delay=DelayConfig(compute="nominal"), sinks=[sink]
    )
    loop.run(until=seconds)
    if not msds:
        raise SimConfigError("no consecutive frames were measured: drive longer")
    p10, p50, p90 = np.percentile(msds, [10, 50, 90])
    return FrameStats(
        speed=speed,
        seed=seed,
        pairs=len(msds),
        msd=float(np.mean(msds)),
        msd_p10=float(p10),
        msd_p50=float(p50),
        msd_p90=float(p90),
        frame_age_ms_mean=float(np.mean(ages)),
        frame_age_ms_max=float(np.max(ages)),
    )


def frame_msd(
    speed: str = "slow",
    *,
    seeds: Sequence[int] = (0,),
    laps: float = 1.0,
    config: SimConfig | None = None,
    jpeg_quality: int | None = RECORD_JPEG_QUALITY,
) -> float:
    """The consecutive-frame MSD at the regime `speed` (slow or fast), the mean over `seeds`, a lap each."""
    return statistics.fmean(
        measure(speed, seed=s, laps=laps, config=config, jpeg_quality=jpeg_quality).msd for s in seeds
    )


def contributions(
    *, seeds: Sequence[int] = (0,), laps: float = 1.0, config: SimConfig | None = None
) -> dict[str, tuple[float, float]]:
    """(slow, fast) MSD with everything on, and with each of the camera's effects off in turn.

    Each effect's contribution is the drop when it is turned off (the effects do not add exactly: JPEG and
    blur each remove some of the noise)."""
    base = config or SimConfig()
    cam = base.camera
    variants: dict[str, tuple[SimConfig, int | None]] = {
        "all effects": (base, RECORD_JPEG_QUALITY),
        "no sensor noise": (replace(base, camera=replace(cam, noise=False)), RECORD_JPEG_QUALITY),
        "no motion blur": (replace(base, camera=replace(cam, motion_blur=False)), RECORD_JPEG_QUALITY),
        "no antialiasing (one texel a pixel)": (
            replace(base, camera=replace(cam, antialias=False)),
            RECORD_JPEG_QUALITY,
        ),
        "no auto exposure (white near 255)": (
            replace(base, camera=replace(cam, ae_target=None)),
            RECORD_JPEG_QUALITY,
        ),
        "no exposure drift": (replace(base, camera=replace(cam, lighting=False)), RECORD_JPEG_QUALITY),
        "no room lighting variance": (
            replace(base, variance=replace(base.variance, lighting=False)),
            RECORD_JPEG_QUALITY,
        ),
        "no JPEG (frames as rendered)": (base, None),
        "none of these (no effects, no JPEG)": (
            replace(
                base.with_effects(False),
                camera=replace(base.with_effects(False).camera, antialias=False, ae_target=None),
                variance=replace(base.variance, lighting=False),
            ),
            None,
        ),
    }
    out = {}
    for name, (cfg, quality) in variants.items():
        out[name] = (
            frame_msd("slow", seeds=seeds, laps=laps, config=cfg, jpeg_quality=quality),
            frame_msd("fast", seeds=seeds, laps=laps, config=cfg, jpeg_quality=quality),
        )
    return out


def reference_frames(
    track: Track,
    cam: CameraParams,
    states: Sequence[tuple[float, float, float, float, float]],
    *,
    scale: int = 4,
    taps: int = 12,
    seed: int = 0,
) -> list[np.ndarray]:
    """A slow, straightforward rendering of frames, to check the fast renderer against: each state (x, y, yaw,
    speed, yaw rate) rendered `scale` times finer and area-averaged down (what a sensor downscaled to the
    frame's size does), at `taps` poses spread over the exposure (motion blur as the integral it is). No
    noise, no light drift, the fast renderer's auto exposure; (H, W, 3) float32 frames in 8-bit levels."""
    if not (1 <= scale <= 8 and 1 <= taps <= 64):
        raise SimConfigError(f"scale must be within [1, 8] and taps within [1, 64], got {scale}, {taps}")
    fine = replace(
        cam,
        width=cam.width * scale,
        height=cam.height * scale,
        noise=False,
        lighting=False,
        motion_blur=False,
    )
    renderer = Renderer(track, fine, seed)
    gain = Renderer(track, replace(cam, noise=False, lighting=False), seed).exposure / renderer.exposure
    out = []
    for x, y, yaw, speed, yaw_rate in states:
        acc = np.zeros((fine.height, fine.width, 3), np.float64)
        n = taps if cam.motion_blur else 1
        for k in range(n):
            tau = ((k + 0.5) / n - 0.5) * cam.exposure_s if n > 1 else 0.0
            heading = yaw + yaw_rate * tau / 2  # the mean heading over the arc driven in tau
            px, py = x + speed * tau * math.cos(heading), y + speed * tau * math.sin(heading)
            acc += renderer.render(px, py, yaw + yaw_rate * tau, 0.0, 0.0, 0.0)
        img = (acc / n * gain).astype(np.float32)
        out.append(cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drivelab.sim.frame_stats",
        description="Consecutive-frame mean squared difference of the simulated camera, beside the paper's.",
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1, one lap each (default 3)")
    parser.add_argument("--laps", type=float, default=1.0, help="laps per seed and regime (default 1)")
    parser.add_argument("--contributions", action="store_true", help="also each effect turned off in turn")
    args = parser.parse_args(argv)
    if not 1 <= args.seeds <= 100:
        parser.error("--seeds must be within [1, 100]")
    cv2.setNumThreads(1)
    seeds = tuple(range(args.seeds))
    print(
        f"consecutive-frame MSD (8-bit levels^2), JPEG q{RECORD_JPEG_QUALITY}, 20 Hz, "
        f"seeds {seeds[0]}..{seeds[-1]}"
    )
    print(
        f"{'regime':8s} {'m/s':>5s} {'MSD':>7s} {'sd over seeds':>14s} {'p10..p90 of pairs':>18s} "
        f"{'paper':>6s} {'ratio to paper':>15s} {'frame age ms':>13s}"
    )
    means = {}
    for speed in ("slow", "fast"):
        stats = [measure(speed, seed=s, laps=args.laps) for s in seeds]
        msd = statistics.fmean(st.msd for st in stats)
        means[speed] = msd
        sd = statistics.stdev(st.msd for st in stats) if len(stats) > 1 else 0.0
        p10 = statistics.fmean(st.msd_p10 for st in stats)
        p90 = statistics.fmean(st.msd_p90 for st in stats)
        age = statistics.fmean(st.frame_age_ms_mean for st in stats)
        print(
            f"{speed:8s} {REGIMES[speed].speed:5.2f} {msd:7.1f} {sd:14.1f} {p10:8.1f}..{p90:<8.1f} "
            f"{PAPER_MSD[speed]:6.1f} {msd / PAPER_MSD[speed]:15.2f} {age:13.1f}"
        )
    print(
        f"fast/slow ratio {means['fast'] / means['slow']:.2f} "
        f"(paper {PAPER_MSD['fast'] / PAPER_MSD['slow']:.2f})"
    )
    if args.contributions:
        print()
        print(f"{'what':34s} {'slow':>7s} {'fast':>7s} {'fast/slow':>10s}")
        for name, (slow, fast) in contributions(seeds=seeds, laps=args.laps).items():
            print(f"{name:34s} {slow:7.1f} {fast:7.1f} {fast / slow:10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
