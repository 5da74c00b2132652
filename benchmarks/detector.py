"""Benchmark: the start-line detector's accuracy against the simulator's ground truth and its cost per frame.

Accuracy: the teacher drives N laps at three speeds (slow 0.70 m/s, fast 1.14 m/s, expert up to 2.2 m/s) with
every camera effect on (noise, motion blur, lighting drift); each detected lap is compared with the
simulator's lap event (frame seq and crossing time). Cost: `LapDetector.update` on one lap's frames (one
core: `cv2.setNumThreads(1)`), per frame, against the 50 ms a 20 Hz car has per frame (a Raspberry Pi 4 is
several times slower than this machine). Last line: one JSON object.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from car_agent.detector import DetectedLap, LapDetector  # noqa: E402
from car_agent.drive import StepRecord  # noqa: E402
from drivelab.sim import SimConfig  # noqa: E402
from drivelab.sim.session import drive_laps  # noqa: E402


def accuracy(plan: str, laps: int, seed: int) -> dict[str, float | int]:
    """Seq and time errors of the detected laps against the first `laps` true ones."""
    detector = LapDetector()
    found: list[DetectedLap] = []

    def on_frame(record: StepRecord) -> None:
        lap = detector.update(record.obs.image, record.obs.capture_time, record.obs.seq)
        if lap is not None:
            found.append(lap)

    result = drive_laps(
        laps + 1, config=SimConfig(seed=seed).with_effects(True), plan=plan, on_frame=on_frame
    )
    truth = result.laps[:laps]
    pairs = list(zip(found, truth, strict=False))
    seq_err = [lap.seq - (t.seq or 0) for lap, t in pairs]
    time_err = [(lap.time - t.time) * 1e3 for lap, t in pairs]
    return {
        "laps": len(truth),
        "detected": min(len(found), len(truth)),
        "extra": max(0, len(found) - len(result.laps)),  # more detections than crossings: false laps
        "max_abs_seq_error": max((abs(e) for e in seq_err), default=-1),
        "max_abs_time_error_ms": round(max((abs(e) for e in time_err), default=-1.0), 2),
        "mean_time_error_ms": round(float(np.mean(time_err)), 2) if time_err else 0.0,
        "speed_m_s": round(float(np.median([lap.speed_m_s for lap in found])), 2) if found else 0.0,
    }


def cost(repeats: int) -> dict[str, float]:
    """Per-frame time of update() over one lap of frames (tape in view in a few dozen of them)."""
    frames: list[tuple[np.ndarray, float, int]] = []
    drive_laps(
        1,
        config=SimConfig(seed=0),
        plan="fast",
        on_frame=lambda r: frames.append((r.obs.image, r.obs.capture_time, r.obs.seq)),
    )
    per_frame: list[float] = []
    for _ in range(repeats):
        detector = LapDetector()
        for image, t, seq in frames:
            t0 = time.perf_counter()
            detector.update(image, t, seq)
            per_frame.append(time.perf_counter() - t0)
    us = np.array(per_frame) * 1e6
    return {
        "frames": len(frames),
        "per_frame_us_p50": round(float(np.median(us)), 1),
        "per_frame_us_p99": round(float(np.percentile(us, 99)), 1),
        "per_frame_us_mean": round(float(us.mean()), 1),
        "budget_fraction_20hz": round(float(us.mean()) / 50_000.0, 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 laps per speed, 2 cost repeats")
    parser.add_argument("--laps", type=int, default=10)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    laps = 3 if args.quick else args.laps
    rows = {plan: accuracy(plan, laps, seed) for seed, plan in enumerate(("slow", "fast", "expert"))}
    c = cost(2 if args.quick else 5)
    print(
        f"{'speed':8} {'laps':>5} {'found':>6} {'extra':>6} {'|seq err|':>10} {'|t err| ms':>11} {'m/s':>5}"
    )
    for plan, r in rows.items():
        print(
            f"{plan:8} {r['laps']:>5} {r['detected']:>6} {r['extra']:>6} {r['max_abs_seq_error']:>10} "
            f"{r['max_abs_time_error_ms']:>11} {r['speed_m_s']:>5}"
        )
    print(
        f"cost per frame (one core, {c['frames']} frames of one lap): p50 {c['per_frame_us_p50']} us, "
        f"p99 {c['per_frame_us_p99']} us, mean {c['per_frame_us_mean']} us "
        f"({c['budget_fraction_20hz'] * 100:.2f} % of a 20 Hz frame)"
    )
    total = sum(int(r["laps"]) for r in rows.values())
    summary = {
        "laps": total,
        "detected": sum(int(r["detected"]) for r in rows.values()),
        "false_laps": sum(int(r["extra"]) for r in rows.values()),
        "max_abs_seq_error": max(int(r["max_abs_seq_error"]) for r in rows.values()),
        "max_abs_time_error_ms": max(float(r["max_abs_time_error_ms"]) for r in rows.values()),
        **{k: v for k, v in c.items() if k != "frames"},
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
