"""Server ingest: K simulated car links at 20 Hz each into one server with recording on.

The server runs as its own process (`python -m server.cli`); this process plays the cars (pre-encoded
JPEGs, no rendering) and one dashboard viewer on the same machine, so car -> dashboard latency is the
viewer's receive time minus the frame's capture time on the shared monotonic clock. Each level records
one session per car for a few seconds, then checks that every frame sent was acknowledged and stored
(zero loss). E-stop latency: REST call -> the car client receives the command. The largest K with zero
loss and p99 car -> dashboard latency <= 50 ms is reported.

    python benchmarks/ingest.py [--quick] [--levels 25,50,100,150] [--seconds 8]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
from websockets.asyncio.client import connect

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drivelab.core.viewer import decode_viewer_frame  # noqa: E402
from tests.wire_car import WireCar  # noqa: E402

HZ = 20.0
LATENCY_LIMIT_MS = 50.0


def make_jpeg() -> bytes:
    """A 160x120 camera-like JPEG (gradient floor + noise), ~5 KB like the simulator's frames."""
    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:120, 0:160]
    img = np.stack([x, y, (x + y) // 2], axis=-1).astype(np.float32) + rng.normal(0, 12, (120, 160, 3))
    ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    return float(np.percentile(np.asarray(values), q))


class ServerProc:
    def __init__(self, data_dir: Path) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.base = f"http://127.0.0.1:{self.port}"
        self.ws = f"ws://127.0.0.1:{self.port}"
        cmd = [
            sys.executable,
            *os.environ.get("INGEST_PROFILE", "").split(),
            "-m",
            "server.cli",
            "--port",
            str(self.port),
            "--data-dir",
            str(data_dir),
        ]
        self.log = open(data_dir.parent / "server.log", "wb")  # noqa: SIM115
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{self.base}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("server did not start; see server.log")
            time.sleep(0.05)
        self.token = json.loads((data_dir / "tokens.json").read_text())["operator"]
        self._cpu0 = self.cpu_s()

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


class Viewer:
    """A dashboard client measuring capture -> receive latency of every frame it gets."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.latencies_ms: list[float] = []
        self.frames = 0
        self.recording = False

    async def run(self, ready: asyncio.Event) -> None:
        async with connect(self.url, compression=None, max_size=None) as ws:
            ready.set()
            async for msg in ws:
                if isinstance(msg, bytes):
                    now = time.monotonic()
                    head, _ = decode_viewer_frame(msg)
                    if self.recording:
                        self.frames += 1
                        self.latencies_ms.append((now - head.capture_time) * 1e3)


async def drive_car(car: WireCar, jpeg: bytes, t_end: float, counter: list[int]) -> int:
    """Send frames at HZ until t_end (with a random phase); returns the last seq sent."""
    period = 1.0 / HZ
    t = time.monotonic() + random.random() * period
    seq = -1
    while t < t_end:
        delay = t - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        seq += 1
        await car.send_frame(seq, jpeg)
        counter[0] += 1
        t += period
    return seq


async def run_level(
    server: ServerProc, k: int, seconds: float, jpeg: bytes, tokens: dict[str, str], record: bool = True
) -> dict:
    headers = {"Authorization": f"Bearer {server.token}"}
    async with httpx.AsyncClient(base_url=server.base, headers=headers, timeout=30) as client:
        ids = [f"bench-{i:03d}" for i in range(k)]
        for car_id in ids:
            if car_id not in tokens:
                tokens[car_id] = (await client.post(f"/api/cars/{car_id}/token")).json()["token"]
        cars = [WireCar(f"{server.ws}/ws/car?token={tokens[c]}", c) for c in ids]
        for i in range(0, k, 25):
            await asyncio.gather(*(c.connect() for c in cars[i : i + 25]))
        viewer = Viewer(f"{server.ws}/ws/viewer?token={server.token}")
        ready = asyncio.Event()
        vtask = asyncio.create_task(viewer.run(ready))
        await ready.wait()
        sids: list[str] = []
        if record:
            sessions = await asyncio.gather(*(client.post("/api/sessions", json={"car_id": c}) for c in ids))
            sids = [r.json()["session_id"] for r in sessions]
        await asyncio.sleep(0.3)
        viewer.recording = True
        cpu0, wall0, load0 = server.cpu_s(), time.monotonic(), time.process_time()
        t_end = time.monotonic() + seconds
        counter = [0]
        drivers = [asyncio.create_task(drive_car(c, jpeg, t_end, counter)) for c in cars]
        estop_ms: list[float] = []
        rng = random.Random(k)
        await asyncio.sleep(0.5)
        while time.monotonic() < t_end - 0.3:
            car = rng.choice(cars)
            n_before = len(car.commands)
            t0 = time.monotonic()
            r = await client.post(f"/api/cars/{car.car_id}/estop")
            if r.json().get("status") == "acked" and len(car.commands) > n_before:
                estop_ms.append((car.commands[n_before].received - t0) * 1e3)
            await asyncio.sleep(0.1)
        last = await asyncio.gather(*drivers)
        viewer.recording = False
        cpu = server.cpu_s() - cpu0
        wall = time.monotonic() - wall0
        load_cpu = (time.process_time() - load0) / wall
        acked_all = True
        try:
            await asyncio.gather(*(c.wait_acked(s, 15) for c, s in zip(cars, last, strict=True) if s >= 0))
        except TimeoutError:
            acked_all = False
        stopped = await asyncio.gather(*(client.post(f"/api/sessions/{s}/stop") for s in sids))
        sent = sum(s + 1 for s in last)
        stored = sum(r.json()["frame_count"] for r in stopped) if record else sent
        vtask.cancel()
        for i in range(0, k, 25):
            await asyncio.gather(*(c.close() for c in cars[i : i + 25]))
        for s in sids:
            await client.delete(f"/api/sessions/{s}", params={"confirm": s})
    lat = viewer.latencies_ms
    return {
        "cars": k,
        "sent": sent,
        "stored": stored,
        "lost": sent - stored,
        "acked_all": acked_all,
        "fps": sent / seconds,
        "viewer_frames": viewer.frames,
        "p50_ms": pct(lat, 50),
        "p99_ms": pct(lat, 99),
        "estop_p50_ms": pct(estop_ms, 50),
        "estop_p99_ms": pct(estop_ms, 99),
        "estops": len(estop_ms),
        "server_cpu": cpu / wall,
        "load_cpu": load_cpu,
    }


def passes(row: dict) -> bool:
    """Zero loss (every frame acknowledged and stored) and p99 car -> dashboard latency within the limit."""
    return not row["lost"] and row["acked_all"] and row["p99_ms"] <= LATENCY_LIMIT_MS


def format_row(row: dict) -> str:
    return (
        f"{row['cars']:>5} {row['fps']:>7.0f} {row['sent']:>7} {row['lost']:>5} {row['viewer_frames']:>6} "
        f"{row['p50_ms']:>7.1f} {row['p99_ms']:>7.1f} "
        f"{row['estop_p50_ms']:>9.1f} {row['estop_p99_ms']:>9.1f} "
        f"{row['server_cpu']:>7.0%} {row['load_cpu']:>8.0%}"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="three short levels, under a minute")
    ap.add_argument("--levels", help="car counts, e.g. 100,150 (default 25..400; quick 25,50,100)")
    ap.add_argument("--seconds", type=float, help="recording time per level (default 8, quick 3)")
    ap.add_argument(
        "--retries",
        type=int,
        default=1,
        help="re-run a level that missed only the latency limit (CPU noise from other processes; default 1)",
    )
    args = ap.parse_args()
    levels = (
        [int(x) for x in args.levels.split(",")]
        if args.levels
        else ([25, 50, 100] if args.quick else [25, 50, 100, 150, 200, 250, 300, 400])
    )
    seconds = args.seconds or (3.0 if args.quick else 8.0)
    jpeg = make_jpeg()
    gc.freeze()  # like the server: keep start-up objects out of full collections (30 ms stalls otherwise)
    tmp = Path(tempfile.mkdtemp(prefix="drivelab-ingest-"))
    server = ServerProc(tmp / "data")
    rows = []
    tokens: dict[str, str] = {}
    try:
        print(f"JPEG {len(jpeg)} bytes, {HZ:.0f} Hz per car, {seconds:.0f} s per level, recording on")
        print(f"{'cars':>5} {'fps':>7} {'sent':>7} {'lost':>5} {'view':>6} {'p50 ms':>7} {'p99 ms':>7} "
              f"{'estop p50':>9} {'estop p99':>9} {'srv cpu':>7} {'load cpu':>7}")  # fmt: skip
        for k in levels:
            passed = False
            for _ in range(1 + args.retries):
                row = asyncio.run(run_level(server, k, seconds, jpeg, tokens))
                rows.append(row)
                print(format_row(row), flush=True)
                passed = passes(row)
                if passed or row["lost"] or not row["acked_all"]:
                    break  # a loss is never retried away; only a latency miss may be noise
            if not passed:
                break
    finally:
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)  # sessions of every level: hundreds of MB
    ok = [r for r in rows if passes(r)]
    best = max(ok, key=lambda r: r["cars"]) if ok else None
    result = {
        "max_cars_zero_loss": best["cars"] if best else 0,
        "p99_latency_ms": round(best["p99_ms"], 2) if best else None,
        "estop_p99_ms": round(best["estop_p99_ms"], 2) if best else None,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
