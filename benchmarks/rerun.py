"""Rerun live logging as the server does it: CPU per car-second, and car -> viewer latency at a viewer.

This process runs what the server runs for Rerun (server/rerun_viewer.py: the `rerun --serve-web` process
with the gRPC proxy and the web viewer; server/rerun_bridge.py: the bridge, its bounded queue and its logger
thread, logging each car's frames column-wise through drivelab/viz/layout.py, past the SDK's batcher).
N simulated cars' frames are fed to the bridge at 20 Hz each, exactly as the hub's frame listener hands them
over (header + JPEG; 160x120 JPEGs of a blurred texture, ~5 KB, like the simulator's), so the car -> server
leg (measured by benchmarks/ingest.py) is not in these figures: the clock starts as the server has the frame.
The cars are in step (all N frames of a tick handed over at once) unless `--stagger` spreads each car's frames
over the 50 ms period, as cars that are not synchronised arrive.

- **CPU per car-second**: this process's CPU time (bridge thread, Rerun's own encoder and gRPC threads)
  over the measured seconds, divided by cars x seconds, less the feeder thread's own CPU (building each
  header and pacing 20 Hz is the car's and the hub's work, not logging; its appends to the bridge's queue are
  what the event loop pays for the bridge, and are printed as `feeder`). The viewer process's CPU (the proxy
  relaying to viewers) is printed beside it, and the logger thread's alone.
- **Viewer latency**: a second client subscribes to the proxy as a viewer does (`rerun download` into an
  .rrd file): for every camera row it got, the decode time that Rerun's client stamps on each chunk as it
  receives it (`timestamp_viewer_ipc_decoded`, wall clock; read afterwards with `rerun rrd print -vvv`, so
  printing never holds the client back) minus the time the frame was handed to the bridge. Verified: every
  frame fed must reach the viewer once (counted per car, by seq), or the level fails.

Levels (cars) are interleaved over repeats (full: 1, 10, 50 cars x 3; --quick: 1 and 10 cars x 1, shorter);
medians over repeats. A level *holds* when every frame reached the viewer once and both goals are met
(<= 30 ms CPU per car-second, viewer p50 <= 50 ms). The table comes first; the last line is one JSON object:
`cars` is the largest level that held (0: none) and `cpu_ms_per_car_s`, `viewer_latency_p50_ms` are that
level's (with none, the smallest level's); `goals_met_at_every_level`, `failed_levels` and `levels` (each
level's figures and whether it held) say the rest.

    python benchmarks/rerun.py [--quick] [--levels 1,10,50] [--seconds 8] [--repeats 3] [--stagger]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

# This file is named rerun.py, so a script run from this folder (which puts the folder first on sys.path)
# would import it instead of the rerun package. Its folder leaves sys.path, and when it is imported as `rerun`
# by such a script (benchmarks/rrd_export.py's child) it puts the real package in its place.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
if __name__ == "rerun":
    import importlib

    del sys.modules["rerun"]
    sys.modules["rerun"] = importlib.import_module("rerun")  # what `import rerun` returns to the importer
else:
    sys.path.insert(0, str(_HERE.parent))

HZ = 20.0
GOAL_CPU_MS = 30.0  # CPU per car-second of live logging
GOAL_P50_MS = 50.0  # car (the server having the frame) -> viewer, p50
SEQ_BASE = 10_000_000  # car k's frames are k * SEQ_BASE + i: the viewer's rows say whose they are


def make_jpegs(n: int = 200) -> list[bytes]:
    import cv2
    import numpy as np

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3)).astype(np.uint8), (9, 9), 3)
    return [
        bytes(cv2.imencode(".jpg", base[k * 7 % 120 :][:120, k * 11 % 160 :][:, :160])[1]) for k in range(n)
    ]


@dataclass
class ViewerClient:
    """A viewer's view of the proxy: (frame seq, decode wall time) of each camera row it receives."""

    rows: list[tuple[int, float]] = field(default_factory=list)
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    rerun: Path = Path("rerun")
    folder: Path = Path(".")

    @classmethod
    def start(cls, rerun: Path, grpc_url: str, folder: Path) -> ViewerClient:
        """`rerun download` into folder: it stamps each chunk's decode time as it receives it. A file, not a
        pipe to the printer: a printer falling behind would hold the client back and its stamps with it."""
        client = cls(rerun=rerun, folder=folder)
        client.procs.append(
            subprocess.Popen(
                [str(rerun), "download", "-o", str(folder), grpc_url],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env={**os.environ, "RERUN_ANALYTICS": "0"},
            )
        )
        return client

    def read(self) -> None:
        """After stop: (seq, decode time) of every camera row the client received."""
        env = {**os.environ, "RERUN_ANALYTICS": "0"}
        for path in sorted(self.folder.glob("*.rrd")):
            printer = subprocess.Popen(
                [str(self.rerun), "rrd", "print", "-vvv", "--entity", "/camera", str(path)],
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                env=env,
            )
            self._parse(printer)
            printer.wait(60)

    def _parse(self, printer: subprocess.Popen[bytes]) -> None:
        assert printer.stdout is not None
        decoded: float | None = None
        frame_col: int | None = None
        for raw in printer.stdout:
            line = raw.decode(errors="replace")
            if line.startswith("Chunk("):
                decoded, frame_col = None, None
            elif "timestamp_viewer_ipc_decoded:" in line:
                decoded = float(line.split("timestamp_viewer_ipc_decoded:")[1].strip(" │\n"))
            elif "RowId" in line and "┆" in line:
                cells = [c.strip(" │") for c in line.split("┆")]
                frame_col = next((i for i, c in enumerate(cells) if c.strip() == "frame"), None)
            elif "row_" in line and "┆" in line and decoded is not None and frame_col is not None:
                cells = [c.strip(" │") for c in line.split("┆")]
                with contextlib.suppress(ValueError, IndexError):  # a truncated table line
                    self.rows.append((int(cells[frame_col].strip()), decoded))

    def stop(self) -> None:
        for p in self.procs:
            p.terminate()  # the downloader writes what it has
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def run_level(
    cars: int, seconds: float, jpegs: list[bytes], rerun: Path, work: Path, *, stagger: bool = False
) -> dict[str, float]:
    import psutil

    from drivelab.core.wire import FrameHeader
    from server.rerun_bridge import RerunBridge
    from server.rerun_viewer import RerunViewerProcess

    viewer = RerunViewerProcess("127.0.0.1", 0, 0)
    endpoint = viewer.start()
    assert viewer.proc is not None
    proxy = psutil.Process(viewer.proc.pid)
    folder = Path(tempfile.mkdtemp(dir=work))
    client = ViewerClient.start(rerun, endpoint.grpc_url, folder)
    bridge = RerunBridge(endpoint.grpc_url, lambda car_id: None, queue_frames=max(2000, cars * 40))
    bridge.start()
    handed: dict[int, float] = {}  # seq -> wall time the frame was handed to the bridge
    warmup = 1.0
    period = 1.0 / HZ
    t0 = time.monotonic() + 0.2
    n_ticks = int((warmup + seconds) * HZ)
    cpu0 = proxy0 = bridge0 = feeder0 = None
    for tick in range(n_ticks):
        due = t0 + tick * period
        if (pause := due - time.monotonic()) > 0:
            time.sleep(pause)
        if tick == int(warmup * HZ):
            cpu0, proxy0, bridge0 = time.process_time(), sum(proxy.cpu_times()[:2]), bridge.cpu_s
            feeder0 = time.thread_time()
            measured_from = len(handed)
        for car in range(cars):
            if stagger and car and (pause := due + car * period / cars - time.monotonic()) > 0:
                time.sleep(pause)  # car k's frames k/cars of a period after car 0's
            seq = car * SEQ_BASE + tick + 1
            header = FrameHeader(
                seq=seq, capture_time=due, steering=math.sin(tick / 20), throttle=0.3,
                pilot_steering=math.sin(tick / 19), label=math.sin(tick / 21), mode="pilot_steering",
                compute_ms=1.0, latency_ms=40.0, speed=1.5,
            )  # fmt: skip
            handed[seq] = time.time()
            bridge.offer_frame(f"car-{car}", "boot", header, jpegs[(tick + car) % len(jpegs)])
    assert cpu0 is not None and proxy0 is not None and bridge0 is not None and feeder0 is not None
    feeder_cpu = time.thread_time() - feeder0
    cpu = time.process_time() - cpu0 - feeder_cpu
    proxy_cpu = sum(proxy.cpu_times()[:2]) - proxy0
    bridge_cpu = bridge.cpu_s - bridge0
    bridge.stop()  # logs what is queued and flushes every recording to the proxy
    stats = bridge.stats()
    time.sleep(1.0)  # the proxy relays the last chunks to the client
    client.stop()
    viewer.stop()
    client.read()
    shutil.rmtree(folder, ignore_errors=True)

    seen: dict[int, float] = {}
    duplicates = 0
    for seq, decoded in client.rows:
        if seq in seen:
            duplicates += 1
        seen.setdefault(seq, decoded)
    missing = len(set(handed) - set(seen))
    measured = [seq for i, seq in enumerate(handed) if i >= measured_from]
    lat = sorted((seen[s] - handed[s]) * 1000 for s in measured if s in seen)
    car_seconds = cars * seconds
    return {
        "cars": cars,
        "frames": len(handed),
        "missing": missing,
        "duplicates": duplicates,
        "dropped": stats.dropped_frames,
        "cpu_ms_per_car_s": 1000 * cpu / car_seconds,
        "logger_ms_per_car_s": 1000 * bridge_cpu / car_seconds,
        "feeder_ms_per_car_s": 1000 * feeder_cpu / car_seconds,
        "proxy_ms_per_car_s": 1000 * proxy_cpu / car_seconds,
        "p50_ms": lat[len(lat) // 2] if lat else math.nan,
        "p99_ms": lat[min(len(lat) - 1, int(len(lat) * 0.99))] if lat else math.nan,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 and 10 cars, one repeat, short (under a minute)")
    ap.add_argument("--levels", help="car counts, comma-separated (default 1,10,50; quick 1,10)")
    ap.add_argument("--seconds", type=float, help="measured seconds per run (default 8; quick 4)")
    ap.add_argument("--repeats", type=int, help="interleaved repeats (default 3; quick 1)")
    ap.add_argument(
        "--stagger", action="store_true", help="cars out of step: each car's frames spread over the period"
    )
    args = ap.parse_args()
    levels = [int(x) for x in (args.levels or ("1,10" if args.quick else "1,10,50")).split(",")]
    seconds = args.seconds or (4.0 if args.quick else 8.0)
    repeats = args.repeats or (1 if args.quick else 3)

    import rerun as rr

    from server.rerun_viewer import rerun_cli

    rerun = rerun_cli()
    jpegs = make_jpegs()
    work = Path(tempfile.mkdtemp(prefix="drivelab-rerun-bench-"))
    runs: dict[int, list[dict[str, float]]] = {n: [] for n in levels}
    try:
        for r in range(repeats):
            order = levels[r % len(levels) :] + levels[: r % len(levels)]  # interleaved, rotated
            for cars in order:
                runs[cars].append(run_level(cars, seconds, jpegs, rerun, work, stagger=args.stagger))
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def med(cars: int, key: str) -> float:
        return statistics.median(run[key] for run in runs[cars])

    avg_kb = sum(map(len, jpegs)) / len(jpegs) / 1024
    print(f"Rerun live logging (rerun-sdk {rr.__version__}), {HZ:.0f} Hz per car "
          f"({'staggered' if args.stagger else 'in step'}), JPEG {avg_kb:.1f} KB, "
          f"{seconds:.0f} s x {repeats} interleaved repeat(s), medians")  # fmt: skip
    head = (f"{'cars':>5} {'frames':>7} {'missing':>7} {'dropped':>7} {'cpu ms/car-s':>12} "
            f"{'logger ms':>9} {'feeder ms':>9} {'proxy ms':>8} {'viewer p50':>10} {'p99':>7} "
            f"{'holds':>5}")  # fmt: skip
    print(head)
    print("-" * len(head))
    ok = True
    held: dict[int, bool] = {}
    for cars in levels:
        missing = sum(int(run["missing"]) + int(run["duplicates"]) for run in runs[cars])
        ok &= missing == 0
        held[cars] = (
            missing == 0
            and med(cars, "cpu_ms_per_car_s") <= GOAL_CPU_MS
            and med(cars, "p50_ms") <= GOAL_P50_MS
        )  # a NaN p50 (nothing reached the viewer) holds nothing
        print(
            f"{cars:>5} {int(med(cars, 'frames')):>7} {missing:>7} {int(med(cars, 'dropped')):>7} "
            f"{med(cars, 'cpu_ms_per_car_s'):>12.2f} {med(cars, 'logger_ms_per_car_s'):>9.2f} "
            f"{med(cars, 'feeder_ms_per_car_s'):>9.2f} {med(cars, 'proxy_ms_per_car_s'):>8.2f} "
            f"{med(cars, 'p50_ms'):>7.1f} ms {med(cars, 'p99_ms'):>7.1f} {'yes' if held[cars] else 'no':>5}"
        )
    print("cpu: this process (bridge + Rerun's encoder/gRPC threads), less the feeder; logger: the bridge")
    print("thread alone; feeder: building headers, pacing 20 Hz, appending to the bridge queue (not in cpu);")
    print(
        "proxy: the `rerun --serve-web` process; latency: handed to the bridge -> decoded at a viewer client;"
    )
    print(
        f"holds: every frame reached the viewer once, cpu <= {GOAL_CPU_MS:g} ms and p50 <= {GOAL_P50_MS:g} ms"
    )
    holding = [n for n in levels if held[n]]
    best = max(holding) if holding else 0
    shown = best or min(levels)  # the level whose figures head the JSON line
    result = {
        "cpu_ms_per_car_s": round(med(shown, "cpu_ms_per_car_s"), 2),
        "viewer_latency_p50_ms": round(med(shown, "p50_ms"), 1),
        "viewer_latency_p99_ms": round(med(shown, "p99_ms"), 1),
        "cars": best,
        "goals_met_at_every_level": len(holding) == len(levels),
        "failed_levels": [n for n in levels if not held[n]],
        "every_frame_reached_the_viewer": ok,
        "levels": {str(n): {"holds": held[n],
                            "cpu_ms_per_car_s": round(med(n, "cpu_ms_per_car_s"), 2),
                            "logger_ms_per_car_s": round(med(n, "logger_ms_per_car_s"), 2),
                            "proxy_cpu_ms_per_car_s": round(med(n, "proxy_ms_per_car_s"), 2),
                            "viewer_latency_p50_ms": round(med(n, "p50_ms"), 1),
                            "viewer_latency_p99_ms": round(med(n, "p99_ms"), 1),
                            "dropped": int(med(n, "dropped"))} for n in levels},
        "goals": {"cpu_ms_per_car_s": GOAL_CPU_MS, "viewer_latency_p50_ms": GOAL_P50_MS},
        "cars_staggered": args.stagger,
    }  # fmt: skip
    print(json.dumps(result))


if __name__ == "__main__":
    main()
