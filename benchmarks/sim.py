"""Benchmark: frames per second of the simulated car's full loop on one core, and its ratio to real time.

Full loop = the car agent's DriveLoop under a VirtualClock: 200 Hz physics, the expert teacher, and the camera
renderer with every effect on (sensor noise, motion blur, auto exposure and its drift, the room's lighting
variance, mip-mapped textures), 20 Hz decisions, 24 ms nominal compute (the paper's Raspberry Pi 4). Also
timed: the renderer alone, physics + teacher without frames, and the full loop with the predictive teacher
(100 ms delay, pipelined). Also measured (not timed): the camera's consecutive-frame mean squared difference
at the paper's slow and fast regimes (drivelab/sim/frame_stats.py; the paper: 22.4 and 38.2), and the expert
teacher's lap-time spread over 10 laps with the lab's variance on (the paper's human expert: sd 0.414 s).
Figures are medians over repeats, measured in this one run. Last line: one JSON object.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from car_agent.drive import DelayConfig, DriveLoop  # noqa: E402
from drivelab.core.types import Observation  # noqa: E402
from drivelab.sim import SimConfig, make_sim  # noqa: E402
from drivelab.sim.frame_stats import frame_msd  # noqa: E402
from drivelab.sim.variance import lab_delay  # noqa: E402

HZ = 20.0


def full_loop(frames: int, speed: str, seed: int, predictive: bool = False) -> float:
    """Frames per second of DriveLoop + VirtualClock + SimBackend (all effects) + teacher."""
    delay = DelayConfig(
        compute="nominal", artificial_delay_s=0.1 if predictive else 0.0, pipelined=predictive
    )
    car = make_sim(
        SimConfig(seed=seed), speed=speed, predictive=predictive, latency_s=0.124 if predictive else 0.024
    )
    car.sim.renderer  # build the textures before timing  # noqa: B018
    loop = DriveLoop(car.backend, car.teacher, car.clock, hz=HZ, delay=delay)
    t0 = time.perf_counter()
    stats = loop.run(max_frames=frames)
    wall = time.perf_counter() - t0
    if car.sim.infractions:
        print(f"warning: {car.sim.infractions} infractions during the benchmark", file=sys.stderr)
    return stats.frames / wall


def render_only(frames: int, seed: int) -> float:
    car = make_sim(SimConfig(seed=seed))
    renderer = car.sim.renderer
    poses = [car.sim.track.pose_at(0.017 * i) for i in range(frames)]
    t0 = time.perf_counter()
    for i, (x, y, h) in enumerate(poses):
        renderer.render(x, y, h, 1.2, 0.8, i / HZ, i)
    return frames / (time.perf_counter() - t0)


def expert_lap_sd(laps: int, seed: int) -> tuple[float, float, int]:
    """(sd, mean) of the expert's lap times over `laps` laps after the out lap, lab variance on; wall hits."""
    config = SimConfig(seed=seed)
    car = make_sim(config, speed="expert")
    delay = lab_delay(DelayConfig(compute="nominal"), config)
    loop = DriveLoop(car.backend, car.teacher, car.clock, hz=HZ, delay=delay)
    stop = threading.Event()
    loop.sinks.append(lambda _: stop.set() if len(car.sim.laps) > laps else None)
    loop.run(stop, until=(laps + 1) * 30.0)
    times = [lap.lap_time for lap in car.sim.laps[1 : laps + 1]]
    if len(times) < 2:
        return float("nan"), float("nan"), car.sim.infractions
    return statistics.stdev(times), statistics.fmean(times), car.sim.infractions


def physics_and_teacher(frames: int, speed: str, seed: int) -> float:
    car = make_sim(SimConfig(seed=seed), speed=speed)
    sim, teacher = car.sim, car.teacher
    blank = np.zeros((1, 1, 3), np.uint8)
    t0 = time.perf_counter()
    for i in range(frames):
        sim.actuate(teacher(Observation(blank, sim.time, i)))
        sim.step(1.0 / HZ)
    return frames / (time.perf_counter() - t0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats (well under a minute)")
    parser.add_argument("--speed", default="fast", help="teacher regime: slow, fast, expert or m/s")
    parser.add_argument("--frames", type=int, default=0, help="frames per repeat (default 2000 quick / 8000)")
    parser.add_argument("--repeats", type=int, default=0, help="repeats (default 3 quick / 5)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    frames = args.frames or (2000 if args.quick else 8000)
    repeats = args.repeats or (3 if args.quick else 5)
    full = [full_loop(frames, args.speed, seed) for seed in range(repeats)]
    render = [render_only(frames // 2, seed) for seed in range(repeats)]
    physics = [physics_and_teacher(frames // 2, args.speed, seed) for seed in range(repeats)]
    predictive = [full_loop(frames // 2, args.speed, seed, predictive=True) for seed in range(repeats)]
    msd_seeds = (0,) if args.quick else (0, 1, 2)
    msd_slow = frame_msd("slow", seeds=msd_seeds)
    msd_fast = frame_msd("fast", seeds=msd_seeds)
    lap_sd, lap_mean, lap_hits = expert_lap_sd(10, 0)
    fps = statistics.median(full)
    rows = [
        ("full loop (physics 200 Hz + teacher + render, all effects)", fps, full),
        ("render alone (all effects)", statistics.median(render), render),
        ("physics + teacher (no frames)", statistics.median(physics), physics),
        ("full loop, predictive teacher, 100 ms delay, pipelined", statistics.median(predictive), predictive),
    ]
    print(f"sim benchmark: one core, {frames} frames x {repeats} repeats, teacher {args.speed!r}, {HZ:g} Hz")
    print(f"{'what':62s} {'frames/s':>10} {'x real time':>12} {'min..max':>16}")
    for name, median, values in rows:
        print(f"{name:62s} {median:10.0f} {median / HZ:12.1f} {min(values):7.0f}..{max(values):<7.0f}")
    print(
        f"target >= 1000 frames/s (50x real time; prototype 600-690): full loop at {fps / 1000:.2f}x target"
    )
    print(
        f"consecutive-frame MSD (JPEG q90, seeds {msd_seeds[0]}..{msd_seeds[-1]}): slow {msd_slow:.1f}, fast "
        f"{msd_fast:.1f}, ratio {msd_fast / msd_slow:.2f} (paper 22.4, 38.2, 1.71; target within x1.5, ratio "
        "1.5-1.9)"
    )
    print(
        f"expert teacher, 10 laps, lab variance on: lap time {lap_mean:.2f} s, sd {lap_sd:.3f} s, "
        f"{lap_hits} wall hits (the paper's human expert: 8.33 s, sd 0.414 s)"
    )
    figures = {
        "frames_per_s": round(fps, 1),
        "realtime_factor": round(fps / HZ, 1),
        "render_frames_per_s": round(statistics.median(render), 1),
        "physics_teacher_frames_per_s": round(statistics.median(physics), 1),
        "predictive_frames_per_s": round(statistics.median(predictive), 1),
        "frame_msd_slow": round(msd_slow, 2),
        "frame_msd_fast": round(msd_fast, 2),
        "lap_sd_expert_s": round(lap_sd, 4),
        "physics_hz": 200,
        "speed": args.speed,
        "frames": frames,
        "repeats": repeats,
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
