"""Benchmark: headless recording in virtual time (`drivelab sim record`), frames per second on one core.

Recording = the car's DriveLoop under a VirtualClock (200 Hz physics, the teacher, the camera renderer with
every effect on), each frame's header and JPEG (quality 90, as the live car) into a SessionWriter, synced
every 500 frames and closed (fdatasync) before the run counts as done; the session folder is then renamed
into place. Every repeat's session is read back (SessionReader: frame and event counts, labels, decoded
JPEGs) and the benchmark fails if anything is missing. Beside it, in the same run and interleaved: the same
loop without recording (what recording costs), and JPEG encoding alone. Figures are medians over repeats.
Last line: one JSON object.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from car_agent.drive import DelayConfig, DriveLoop  # noqa: E402
from car_agent.frames import encode_jpeg  # noqa: E402
from drivelab.core.recording import SessionReader  # noqa: E402
from drivelab.sim import SimConfig, make_sim  # noqa: E402
from drivelab.sim.record import RecordPlan, RecordResult, record_session  # noqa: E402

HZ = 20.0
PAPER_FRAMES = 58_000  # the paper's dataset; recorded in real time it took 48 min


class ReadBackError(AssertionError):
    """What was stored is not what the recording said it wrote."""


def record_once(root: Path, frames: int, speed: str, seed: int, quality: int) -> RecordResult:
    """One recording of `frames` frames (frames / 20 Hz sim seconds), durable when it returns."""
    plan = RecordPlan(seconds=frames / HZ, jpeg_quality=quality)
    return record_session(root, plan, config=SimConfig(seed=seed), speed=speed)


def read_back(result: RecordResult, expected_frames: int) -> dict[str, float]:
    """Open the stored session and check it: counts, labels, JPEGs; ReadBackError otherwise."""
    t0 = time.perf_counter()
    with SessionReader(result.path) as r:
        n, events = len(r), r.events()
        if n != expected_frames or result.frames != expected_frames:
            raise ReadBackError(
                f"{result.path}: {n} frames stored, {result.frames} recorded, {expected_frames} asked"
            )
        if len(events) != result.events:
            raise ReadBackError(f"{result.path}: {len(events)} events stored, {result.events} recorded")
        if r.damaged or r.torn:
            raise ReadBackError(f"{result.path}: damaged {r.damaged}, torn {r.torn}")
        t = r.telemetry()
        if np.isnan(t["label"]).any() or not np.array_equal(t["seq"], np.arange(1, n + 1)):
            raise ReadBackError(f"{result.path}: labels missing or seq not 1..{n}")
        for i in np.linspace(0, n - 1, 20).astype(int):
            image = cv2.imdecode(np.frombuffer(r.jpeg(int(i)), np.uint8), cv2.IMREAD_COLOR)
            if image is None or image.shape != (120, 160, 3):
                raise ReadBackError(f"{result.path}: frame {i} is not a 160x120 JPEG")
    return {"read_s": time.perf_counter() - t0, "events": len(events)}


def loop_only(frames: int, speed: str, seed: int) -> tuple[float, float]:
    """Frames per wall second and per CPU second of the same drive loop with nothing recorded."""
    car = make_sim(SimConfig(seed=seed), speed=speed)
    loop = DriveLoop(car.backend, car.teacher, car.clock, hz=HZ, delay=DelayConfig(compute="nominal"))
    t0, c0 = time.perf_counter(), time.process_time()
    stats = loop.run(max_frames=frames)  # the textures are built on the first frame, as when recording
    return stats.frames / (time.perf_counter() - t0), stats.frames / (time.process_time() - c0)


def jpeg_us(frames: int, quality: int) -> float:
    """Microseconds per JPEG encode of rendered camera frames."""
    car = make_sim(SimConfig(seed=0))
    images = []
    for _ in range(50):
        car.sim.step(1.0 / HZ)
        images.append(car.sim.render())
    t0 = time.perf_counter()
    for i in range(frames):
        encode_jpeg(images[i % len(images)], quality)
    return (time.perf_counter() - t0) / frames * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats (well under a minute)")
    parser.add_argument("--speed", default="fast", help="teacher regime: slow, fast, expert or m/s")
    parser.add_argument(
        "--frames", type=int, default=0, help="frames per repeat (default 2000 quick / 10000)"
    )
    parser.add_argument("--repeats", type=int, default=0, help="repeats (default 3 quick / 5)")
    parser.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality (default 90, as the car)")
    parser.add_argument(
        "--dir", help="where to write (default: a new temporary folder; give one on the disk you record to)"
    )
    parser.add_argument("--keep", action="store_true", help="keep the recorded sessions")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    frames = args.frames or (2000 if args.quick else 10_000)
    repeats = args.repeats or (3 if args.quick else 5)
    root = Path(args.dir) / f"bench-record-{os.getpid()}" if args.dir else Path(tempfile.mkdtemp())
    root.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    recorded, plain, wall, sim_s, events, recorded_cpu, plain_cpu = [], [], [], [], [], [], []
    try:
        for seed in range(repeats):  # interleaved, so a busy moment of the machine hits both alike
            c0 = time.process_time()
            result = record_once(root / f"r{seed}", frames, args.speed, seed, args.jpeg_quality)
            recorded_cpu.append(result.frames / (time.process_time() - c0))
            check = read_back(result, frames)
            recorded.append(result.frames_per_s)
            wall.append(result.wall_time_s)
            sim_s.append(result.sim_time_s)
            events.append(check["events"])
            wall_fps, cpu_fps = loop_only(frames, args.speed, seed)
            plain.append(wall_fps)
            plain_cpu.append(cpu_fps)
        jpeg = jpeg_us(min(frames, 2000), args.jpeg_quality)
        size = statistics.median(r.stat().st_size for r in root.rglob("frames-*.dlrec")) / frames
    except ReadBackError as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    fps, loop_fps = statistics.median(recorded), statistics.median(plain)
    cpu_fps, loop_cpu_fps = statistics.median(recorded_cpu), statistics.median(plain_cpu)
    realtime = statistics.median(s / w for s, w in zip(sim_s, wall, strict=True))
    per_frame_us = 1e6 / fps
    recording_us = per_frame_us - 1e6 / loop_fps
    cpu_storing_us = 1e6 / cpu_fps - 1e6 / loop_cpu_fps
    print(
        f"record benchmark: one core, {frames} frames x {repeats} repeats, teacher {args.speed!r}, "
        f"{HZ:g} Hz, JPEG quality {args.jpeg_quality}, load average {load:.2f} at start"
    )
    print(f"{'what':58s} {'frames/s':>10} {'x real time':>12} {'min..max':>16} {'per CPU s':>10}")
    rows = [
        ("recording (loop + header + JPEG + durable writes)", fps, recorded, cpu_fps),
        ("the same loop, nothing recorded", loop_fps, plain, loop_cpu_fps),
    ]
    for name, median, values, cpu in rows:
        spread = f"{min(values):7.0f}..{max(values):<7.0f}"
        print(f"{name:58s} {median:10.0f} {median / HZ:12.1f} {spread:>16} {cpu:10.0f}")
    print(
        f"per frame: {per_frame_us:.0f} us recording = {1e6 / loop_fps:.0f} us loop + {recording_us:.0f} us "
        f"storing (CPU time: {cpu_storing_us:.0f} us storing; JPEG encode alone {jpeg:.0f} us); "
        f"{size / 1024:.1f} KiB per stored frame"
    )
    if load > 1.5:
        print(f"note: load average {load:.1f}: wall-clock rates include waiting for a core; see per CPU s")
    print(
        f"the paper's {PAPER_FRAMES} frames: {PAPER_FRAMES / fps:.0f} s at this rate (target < 60 s, i.e. "
        f">= 1000 frames/s: {fps / 1000:.2f}x target); {statistics.median(events)} events per repeat"
    )
    figures = {
        "frames_per_s": round(fps, 1),
        "realtime_factor": round(realtime, 1),
        "frames_per_cpu_s": round(cpu_fps, 1),
        "loop_only_frames_per_s": round(loop_fps, 1),
        "loop_only_frames_per_cpu_s": round(loop_cpu_fps, 1),
        "storing_us_per_frame": round(recording_us, 1),
        "jpeg_us_per_frame": round(jpeg, 1),
        "bytes_per_frame": round(size),
        "paper_dataset_s": round(PAPER_FRAMES / fps, 1),
        "jpeg_quality": args.jpeg_quality,
        "speed": args.speed,
        "frames": frames,
        "repeats": repeats,
        "load_average": round(load, 2),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
