"""Server ingest as the cars and the operator feel it: many cars at 20 Hz, recording, plus one flooding car.

The server runs as its own process (`python -m server.cli`, own GIL); this process plays the cars (WireCar
from tests/wire_car.py) and one dashboard viewer, all on one machine, so every latency below is a difference
of the shared monotonic clock. What is measured, per car count (a "level"):

- **Loss.** Every frame has distinct bytes (a pooled JPEG with a COM segment naming car and seq right after
  the SOI marker). After the level every car's session is stopped and read back from the server's data dir
  with `SessionReader`, frame by frame by seq, and compared byte for byte with what was sent: missing or
  different frames are lost; a record that was never sent (or stored twice) is extra.
- **Car -> dashboard latency.** Capture time is stamped before the frame is built and sent (as a car
  stamps it before encoding); a viewer websocket decodes each live frame (`decode_viewer_frame`) and takes
  receive time minus capture time over every frame it was shown (p50/p99), and counts the ones it skipped.
- **Heartbeat gap**, per car: the time between consecutive server heartbeats the car received (and from the
  last one to the end of sending). A real car's watchdog stops it at 500 ms; a gap over that is a "trip".
- **Ack latency**: a frame's send -> the arrival of the `frame_ack` that covers it (acks are cumulative).
- **E-stop latency**: the viewer's `estop` message -> the car receives the `estop` command, ~10 a second.

**Hold rule.** A level holds only when nothing is lost (every frame sent is acknowledged and read back
identical, nothing extra stored, no live frame shown with other bytes), no car saw a heartbeat gap over
250 ms, and the dashboard p99 is at most 50 ms. Levels step up (25, 50, 100, 150, 200; `--quick`: 25, 50
and shorter) and stop at the first that fails (in the full run, a level that failed only on latency or
heartbeat gap is retried once: CPU noise); the largest level that held is `max_cars_zero_loss`, and the
latencies reported are that level's.

**Flood.** A fresh server, 20 honest cars recording at 20 Hz and one abusive car (its own process, so its
CPU is not ours) that, for a few seconds, sends pings, events (protocol 2, increasing eseq) and 1 MiB frames
(`wire.MAX_JPEG_BYTES`), 0.25 s of each in turn, as fast as its socket takes them, while never reading its
socket. Its writes wait for the socket's bounded buffer (websockets' write limit), so it holds at most one
message beyond that, and at the end its connection is aborted.
Reported: the honest cars' heartbeat gap max and how many of them would have tripped (gap > 500 ms), their
ack p99 during the flood, their loss, dashboard and e-stop latency, and the server's memory growth. With
repeats (full run: 3), the JSON has the median of each trial's figure.

Also printed: the server's CPU (share of one core), this process's CPU and its own event-loop lag (a large
lag means the load generator, not the server, delayed what the cars saw).

    python benchmarks/ingest.py [--quick] [--levels 25,50,100] [--seconds 8] [--flood-seconds 4]

The table comes first; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import hashlib
import itertools
import json
import os
import random
import resource
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from drivelab.core import wire  # noqa: E402
from drivelab.core.recording import SessionReader  # noqa: E402
from drivelab.core.viewer import EStopMessage, decode_viewer_frame, encode_viewer_message  # noqa: E402
from server.cli import stop_process  # noqa: E402
from tests.wire_car import WireCar  # noqa: E402

HZ = 20.0
LATENCY_LIMIT_MS = 50.0  # dashboard p99
GAP_LIMIT_MS = 250.0  # heartbeat gap a level may show (half the watchdog)
WATCHDOG_MS = 500.0  # a real car stops when no heartbeat came for this long
FLOOD_HONEST_CARS = 20
FLOOD_CAR = "flood-car"
FLOOD_SLICE_S = 0.25  # the flooding car sends each kind (pings, events, 1 MiB frames) for this long in turn
CONNECT_BATCH = 25


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def rounded(x: float | None, nd: int = 2) -> float | None:
    return None if x is None or x != x else round(x, nd)  # NaN -> None (JSON has no NaN)


# ---- frames: distinct bytes for every (car, seq) ------------------------------------------------------


def jpeg_pool(n: int = 8) -> list[bytes]:
    """n different 160x120 camera-like JPEGs (gradient floor + noise), ~5-8 KB like the simulator's."""
    y, x = np.mgrid[0:120, 0:160]
    floor = np.stack([x, y, (x + y) // 2], axis=-1).astype(np.float32)
    pool = []
    for i in range(n):
        img = floor + np.random.default_rng(i).normal(0, 12, (120, 160, 3))
        ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        pool.append(buf.tobytes())
    return pool


def frame_jpeg(pool: list[bytes], car_id: str, seq: int) -> bytes:
    """The JPEG of this car's frame `seq`: SOI, a COM segment naming car and seq, then a pooled image."""
    tag = f"drivelab-bench {car_id} {seq}".encode()
    return b"\xff\xd8\xff\xfe" + struct.pack(">H", len(tag) + 2) + tag + pool[seq % len(pool)][2:]


# ---- the server process ---------------------------------------------------------------------------------


class ServerProc:
    """`python -m server.cli` on 127.0.0.1 and an ephemeral port, with its own data dir and log."""

    def __init__(self, data_dir: Path) -> None:
        self.data_dir = data_dir
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.base = f"http://127.0.0.1:{port}"
        self.ws = f"ws://127.0.0.1:{port}"
        self.log_path = data_dir.parent / "server.log"
        cmd = [sys.executable, "-m", "server.cli", "--host", "127.0.0.1", "--port", str(port)]
        cmd += ["--data-dir", str(data_dir)]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{self.base}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"server did not start:\n{self.log_path.read_text()[-3000:]}")
            time.sleep(0.05)
        self.token = json.loads((data_dir / "tokens.json").read_text())["operator"]
        self.headers = {"Authorization": f"Bearer {self.token}"}

    def cpu_s(self) -> float:
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self) -> None:
        stop_process(self.proc, 20.0)


async def car_tokens(client: httpx.AsyncClient, ids: list[str], tokens: dict[str, str]) -> None:
    for car_id in ids:
        if car_id not in tokens:
            r = await client.post(f"/api/cars/{car_id}/token")
            r.raise_for_status()
            tokens[car_id] = r.json()["token"]


# ---- one measured car -----------------------------------------------------------------------------------


class BenchCar:
    """A WireCar that notes what its driver would feel: heartbeat gaps, ack latency, e-stop arrival."""

    def __init__(self, ws_base: str, token: str, car_id: str) -> None:
        self.car_id = car_id
        self.link = WireCar(f"{ws_base}/ws/car?token={token}", car_id, on_message=self._on_message)
        self.sent_at: list[float] = []  # by seq: monotonic time the frame was handed to the socket
        self.acks: list[tuple[float, float]] = []  # (sent_at, ack latency s) of every acknowledged frame
        self._acked = -1
        self.measuring = False
        self.hb_last: float | None = None
        self.hb_gaps: list[float] = []  # seconds, while measuring
        self.estop_waiter: asyncio.Future[float] | None = None

    def _on_message(self, msg: wire.ServerMessage, t: float) -> None:
        if isinstance(msg, wire.Heartbeat):
            if self.measuring and self.hb_last is not None:
                self.hb_gaps.append(t - self.hb_last)
            self.hb_last = t
        elif isinstance(msg, wire.FrameAck) and msg.boot_id == self.link.boot_id:
            for s in range(self._acked + 1, min(msg.seq, len(self.sent_at) - 1) + 1):
                self.acks.append((self.sent_at[s], t - self.sent_at[s]))
            self._acked = max(self._acked, msg.seq)
        elif isinstance(msg, wire.CommandMessage) and isinstance(msg.command, wire.EStop):
            waiter = self.estop_waiter
            if waiter is not None and not waiter.done():
                waiter.set_result(t)

    def start_measuring(self) -> None:
        self.measuring = True

    def stop_measuring(self, t: float) -> None:
        """End the window; the time since the last heartbeat counts as a gap too (a stall at the end)."""
        if self.measuring and self.hb_last is not None:
            self.hb_gaps.append(t - self.hb_last)
        self.measuring = False

    @property
    def gap_max_ms(self) -> float:
        return max(self.hb_gaps, default=float("inf")) * 1e3  # no heartbeat at all: an infinite gap

    async def drive(self, pool: list[bytes], t_end: float, rng: random.Random) -> None:
        """Frames at HZ until t_end (random phase). Capture is stamped first, then the frame is built and
        sent; a car that falls behind sends its next frame at once rather than a burst."""
        period = 1.0 / HZ
        t = time.monotonic() + rng.random() * period
        seq = 0
        while t < t_end:
            delay = t - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            capture = time.monotonic()
            jpeg = frame_jpeg(pool, self.car_id, seq)
            self.sent_at.append(time.monotonic())
            await self.link.send_frame(seq, jpeg, capture_time=capture)
            seq += 1
            t = max(t + period, time.monotonic())

    @property
    def last_seq(self) -> int:
        return len(self.sent_at) - 1


async def connect_cars(cars: list[BenchCar]) -> None:
    for i in range(0, len(cars), CONNECT_BATCH):
        batch = cars[i : i + CONNECT_BATCH]
        await asyncio.gather(*(c.link.connect() for c in batch))
        await asyncio.gather(*(c.link.wait_registered() for c in batch))


async def close_cars(cars: list[BenchCar]) -> None:
    for i in range(0, len(cars), CONNECT_BATCH):
        await asyncio.gather(*(c.link.close() for c in cars[i : i + CONNECT_BATCH]))


async def wait_all_acked(cars: list[BenchCar], timeout_s: float = 15.0) -> bool:
    try:
        await asyncio.gather(*(c.link.wait_acked(c.last_seq, timeout_s) for c in cars if c.last_seq >= 0))
    except TimeoutError:
        return False
    return True


# ---- the dashboard viewer -------------------------------------------------------------------------------


class Viewer:
    """A dashboard client: latency of every live frame it is shown, which it checks against what was sent;
    it also sends the e-stops."""

    def __init__(self, url: str, pool: list[bytes], car_ids: set[str]) -> None:
        self.url = url
        self.pool = pool
        self.car_ids = car_ids  # frames of other cars (the flooder) are shown but not measured
        self.measuring = False
        self.latencies_ms: list[float] = []
        self.shown = 0
        self.wrong = 0  # shown bytes that differ from what the car sent for that seq
        self.ws: ClientConnection | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        self.ws = await connect(self.url, compression=None, max_size=None, open_timeout=10)
        self._task = asyncio.create_task(self._receive())

    async def _receive(self) -> None:
        assert self.ws is not None
        try:
            async for msg in self.ws:
                if not isinstance(msg, bytes):
                    continue  # car lists, events
                now = time.monotonic()
                head, jpeg = decode_viewer_frame(msg)
                if self.measuring and head.car_id in self.car_ids:
                    self.shown += 1
                    self.latencies_ms.append((now - head.capture_time) * 1e3)
                    self.wrong += jpeg != frame_jpeg(self.pool, head.car_id, head.seq)
        except ConnectionClosed:
            pass

    async def estop_loop(self, cars: list[BenchCar], t_end: float, rng: random.Random) -> list[float]:
        """Every 0.1 s, e-stop a random car from the dashboard; the times until it got the command (ms).
        One that does not arrive within 2 s counts as 2000 ms."""
        assert self.ws is not None
        out: list[float] = []
        while time.monotonic() < t_end:
            car = rng.choice(cars)
            car.estop_waiter = asyncio.get_running_loop().create_future()
            t0 = time.monotonic()
            await self.ws.send(encode_viewer_message(EStopMessage(car_id=car.car_id)))
            try:
                out.append((await asyncio.wait_for(car.estop_waiter, 2.0) - t0) * 1e3)
            except TimeoutError:
                out.append(2000.0)
            car.estop_waiter = None
            await asyncio.sleep(0.1)
        return out

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._task is not None:
            await self._task


class LagProbe:
    """This process's own event-loop lag: how late a 5 ms sleep wakes (the load generator's share)."""

    def __init__(self) -> None:
        self.lags_ms: list[float] = []
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            t = time.monotonic()
            await asyncio.sleep(0.005)
            self.lags_ms.append((time.monotonic() - t - 0.005) * 1e3)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    def stop(self) -> float:
        if self._task is not None:
            self._task.cancel()
        return max(self.lags_ms, default=0.0)


# ---- recording: start, stop, read back ------------------------------------------------------------------


async def start_sessions(client: httpx.AsyncClient, car_ids: list[str]) -> dict[str, str]:
    sids: dict[str, str] = {}
    for i in range(0, len(car_ids), CONNECT_BATCH):
        batch = car_ids[i : i + CONNECT_BATCH]
        rs = await asyncio.gather(*(client.post("/api/sessions", json={"car_id": c}) for c in batch))
        for car_id, r in zip(batch, rs, strict=True):
            r.raise_for_status()
            sids[car_id] = r.json()["session_id"]
    return sids


async def stop_sessions(client: httpx.AsyncClient, sids: list[str]) -> None:
    for i in range(0, len(sids), CONNECT_BATCH):
        batch = sids[i : i + CONNECT_BATCH]
        for r in await asyncio.gather(*(client.post(f"/api/sessions/{s}/stop") for s in batch)):
            r.raise_for_status()


def read_back(sessions_dir: Path, sids: dict[str, str], cars: list[BenchCar], pool: list[bytes]) -> dict:
    """Every sent frame looked up by seq in the car's stopped session and compared byte for byte."""
    missing = different = extra = 0
    for car in cars:
        stored: dict[int, bytes] = {}
        with SessionReader(sessions_dir / sids[car.car_id]) as reader:
            for i in range(len(reader)):
                h = reader.header(i)
                if h.get("segment") != car.link.boot_id or h["seq"] in stored or h["seq"] > car.last_seq:
                    extra += 1
                    continue
                stored[h["seq"]] = reader.jpeg(i)
        for seq in range(car.last_seq + 1):
            got = stored.get(seq)
            if got is None:
                missing += 1
            elif got != frame_jpeg(pool, car.car_id, seq):
                different += 1
    return {"missing": missing, "different": different, "extra": extra, "lost": missing + different}


# ---- what a run of cars felt ----------------------------------------------------------------------------


def car_figures(cars: list[BenchCar], viewer: Viewer, estop_ms: list[float], since: float = 0.0) -> dict:
    """Heartbeat gaps, acks (of frames sent at or after `since`), dashboard and e-stop latency."""
    gaps = [g * 1e3 for c in cars for g in c.hb_gaps]
    gap_max = [c.gap_max_ms for c in cars]
    acks = [lat * 1e3 for c in cars for sent, lat in c.acks if sent >= since]
    sent = sum(c.last_seq + 1 for c in cars)
    return {
        "sent": sent,
        "shown": viewer.shown,
        "skipped": sent - viewer.shown,
        "viewer_wrong": viewer.wrong,
        "p50_ms": pct(viewer.latencies_ms, 50),
        "p99_ms": pct(viewer.latencies_ms, 99),
        "gap_p99_ms": pct(gaps, 99),
        "gap_max_ms": max(gap_max, default=float("nan")),
        "cars_over_gap_limit": sum(g > GAP_LIMIT_MS for g in gap_max),
        "watchdog_trips": sum(g > WATCHDOG_MS for g in gap_max),
        "ack_p50_ms": pct(acks, 50),
        "ack_p99_ms": pct(acks, 99),
        "ack_max_ms": max(acks, default=float("nan")),
        "estop_p50_ms": pct(estop_ms, 50),
        "estop_p99_ms": pct(estop_ms, 99),
        "estops": len(estop_ms),
    }


# ---- one level of the ramp ------------------------------------------------------------------------------


async def run_level(server: ServerProc, k: int, seconds: float, pool: list[bytes], tokens: dict) -> dict:
    rng = random.Random(k)
    ids = [f"bench-{i:03d}" for i in range(k)]
    async with httpx.AsyncClient(base_url=server.base, headers=server.headers, timeout=30) as client:
        await car_tokens(client, ids, tokens)
        cars = [BenchCar(server.ws, tokens[c], c) for c in ids]
        await connect_cars(cars)
        viewer = Viewer(f"{server.ws}/ws/viewer?token={server.token}", pool, set(ids))
        await viewer.start()
        sids = await start_sessions(client, ids)
        await asyncio.sleep(0.3)  # the record commands reach the cars

        probe = LagProbe()
        probe.start()
        cpu0, wall0, load0 = server.cpu_s(), time.monotonic(), time.process_time()
        viewer.measuring = True
        for c in cars:
            c.start_measuring()
        t_end = time.monotonic() + seconds
        async with asyncio.timeout(seconds + 30):  # a send blocked for good ends the level, not the run
            drivers = asyncio.gather(*(c.drive(pool, t_end, rng) for c in cars))
            await asyncio.sleep(0.5)
            estop_ms = await viewer.estop_loop(cars, t_end - 0.3, rng)
            await drivers
        t_stop = time.monotonic()
        for c in cars:
            c.stop_measuring(t_stop)
        cpu, wall, load = server.cpu_s() - cpu0, t_stop - wall0, time.process_time() - load0
        lag_max = probe.stop()

        acked_all = await wait_all_acked(cars)
        viewer.measuring = False  # acks come after frames reached the viewer: every shown frame is in
        await stop_sessions(client, list(sids.values()))
        await viewer.close()
        await close_cars(cars)
    loss = read_back(server.data_dir / "sessions", sids, cars, pool)
    return {
        "cars": k,
        "fps": sum(c.last_seq + 1 for c in cars) / seconds,
        "acked_all": acked_all,
        **loss,
        **car_figures(cars, viewer, estop_ms),
        "server_cpu": cpu / wall,
        "load_cpu": load / wall,
        "load_lag_max_ms": lag_max,
    }


def why_failed(row: dict) -> list[str]:
    """The hold rule; empty when the level holds."""
    why = []
    if row["lost"] or row["extra"] or not row["acked_all"]:
        why.append(f"loss: {row['lost']} lost, {row['extra']} extra, acked_all={row['acked_all']}")
    if row["viewer_wrong"]:
        why.append(f"the dashboard was shown {row['viewer_wrong']} frames with other bytes than sent")
    if not row["gap_max_ms"] <= GAP_LIMIT_MS:
        why.append(f"heartbeat gap {row['gap_max_ms']:.0f} ms > {GAP_LIMIT_MS:.0f}")
    if not row["p99_ms"] <= LATENCY_LIMIT_MS:
        why.append(f"dashboard p99 {row['p99_ms']:.1f} ms > {LATENCY_LIMIT_MS:.0f}")
    return why


LEVEL_HEAD = (
    f"{'cars':>5} {'fps':>6} {'sent':>6} {'lost':>5} {'xtra':>4} {'ack':>4} {'shown':>6} {'skip':>5} "
    f"{'p50':>6} {'p99':>6} {'gap p99':>7} {'gap max':>7} {'>250':>4} {'trip':>4} "
    f"{'ack p50':>7} {'ack p99':>7} {'estop p99':>9} {'srv cpu':>7} {'load cpu':>8} {'lag max':>7}  holds"
)


def format_level(row: dict) -> str:
    why = why_failed(row)
    return (
        f"{row['cars']:>5} {row['fps']:>6.0f} {row['sent']:>6} {row['lost']:>5} {row['extra']:>4} "
        f"{'yes' if row['acked_all'] else 'NO':>4} {row['shown']:>6} {row['skipped']:>5} "
        f"{row['p50_ms']:>6.1f} {row['p99_ms']:>6.1f} {row['gap_p99_ms']:>7.0f} {row['gap_max_ms']:>7.0f} "
        f"{row['cars_over_gap_limit']:>4} {row['watchdog_trips']:>4} {row['ack_p50_ms']:>7.0f} "
        f"{row['ack_p99_ms']:>7.0f} {row['estop_p99_ms']:>9.1f} {row['server_cpu']:>7.0%} "
        f"{row['load_cpu']:>8.0%} {row['load_lag_max_ms']:>7.1f}  "
        + ("yes" if not why else "NO: " + "; ".join(why))
    )


# ---- the flood ------------------------------------------------------------------------------------------


def flood_main(url: str, seconds: float) -> int:
    """The abusive car (run as `ingest.py --flood-car URL`, token in DRIVELAB_CAR_TOKEN): connect, say
    'connected', wait for 'go' on stdin, then for `seconds` send, in turns of FLOOD_SLICE_S each, pings,
    events and 1 MiB frames as fast as the socket takes them, never reading it; print what was sent as
    JSON. Every send waits while the socket's write buffer is over its limit (websockets' write_limit),
    so this side holds at most that buffer plus one message."""

    async def flood() -> dict[str, Any]:
        car = WireCar(f"{url}?token={os.environ['DRIVELAB_CAR_TOKEN']}", FLOOD_CAR, reads=False)
        await car.connect()
        print("connected", flush=True)
        await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline), 60)
        ws = car.ws
        assert ws is not None
        big = b"\xff\xd8" + os.urandom(wire.MAX_JPEG_BYTES - 2)
        ping = wire.encode_car_message(wire.Ping(t=1.0))
        event = '{{"type":"event","kind":"info","source":"car","eseq":{},"detail":"flood"}}'
        wire.decode_car_message(event.format(1))  # what the server will parse, checked once here

        def frame(seq: int) -> bytes:
            header = wire.FrameHeader(
                seq=seq, capture_time=time.monotonic(), steering=0, throttle=0, mode="user"
            )
            return wire.encode_frame(header, big)

        makers: dict[str, Callable[[int], str | bytes]] = {
            "pings": lambda n: ping,
            "events": lambda n: event.format(n + 1),
            "frames": frame,
        }
        sent = dict.fromkeys(makers, 0) | {"bytes": 0}
        t0, cpu0 = time.monotonic(), time.process_time()
        deadline = t0 + seconds
        closed = None
        # At the deadline the connection is aborted, which also ends a send waiting on a full buffer.
        asyncio.get_running_loop().call_at(deadline, ws.transport.abort)
        try:
            for kind in itertools.cycle(makers):  # FLOOD_SLICE_S of each kind in turn, until the deadline
                slice_end = min(deadline, time.monotonic() + FLOOD_SLICE_S)
                while time.monotonic() < slice_end:
                    msg = makers[kind](sent[kind])
                    await ws.send(msg)
                    sent[kind] += 1
                    sent["bytes"] += len(msg)
                    if sent[kind] % 100 == 0:
                        await asyncio.sleep(0)  # a send that never has to wait never yields
                if time.monotonic() >= deadline:
                    break
        except ConnectionClosed as exc:
            if time.monotonic() < deadline - 0.05:
                closed = f"closed after {time.monotonic() - t0:.2f} s: {exc}"
        ws.transport.abort()
        use = resource.getrusage(resource.RUSAGE_SELF)
        wall = time.monotonic() - t0
        cpu = (use.ru_utime + use.ru_stime - cpu0) / wall
        return {
            **sent,
            "seconds": wall,
            "closed": closed,
            "max_rss_mb": use.ru_maxrss / 1024,
            "cpu": cpu,
        }

    print(json.dumps(asyncio.run(flood())), flush=True)
    return 0


async def run_flood(seconds: float, pool: list[bytes], trial: int) -> dict:
    """One flood trial on a fresh server: 1 s of honest driving, `seconds` of flood, 1 s after it."""
    rng = random.Random(1000 + trial)
    tmp = Path(tempfile.mkdtemp(prefix="drivelab-ingest-flood-"))
    server = ServerProc(tmp / "data")
    flooder: asyncio.subprocess.Process | None = None
    try:
        ids = [f"honest-{i:02d}" for i in range(FLOOD_HONEST_CARS)]
        tokens: dict[str, str] = {}
        async with httpx.AsyncClient(base_url=server.base, headers=server.headers, timeout=30) as client:
            await car_tokens(client, [*ids, FLOOD_CAR], tokens)
            cars = [BenchCar(server.ws, tokens[c], c) for c in ids]
            await connect_cars(cars)
            viewer = Viewer(f"{server.ws}/ws/viewer?token={server.token}", pool, set(ids))
            await viewer.start()
            argv = [__file__, "--flood-car", f"{server.ws}/ws/car", "--flood-seconds", str(seconds)]
            flooder = await asyncio.create_subprocess_exec(
                sys.executable,
                *argv,
                env={**os.environ, "DRIVELAB_CAR_TOKEN": tokens[FLOOD_CAR]},
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
            )
            assert flooder.stdin is not None and flooder.stdout is not None
            assert (await asyncio.wait_for(flooder.stdout.readline(), 20)).strip() == b"connected"
            async with asyncio.timeout(10):  # the hub has registered the flooder: it can record
                while not (await client.get(f"/api/cars/{FLOOD_CAR}")).json().get("connected"):
                    await asyncio.sleep(0.05)
            sids = await start_sessions(client, [*ids, FLOOD_CAR])
            await asyncio.sleep(0.3)

            rss0 = server.rss_mb()
            rss_peak = [rss0]

            async def sample_rss() -> None:
                while True:
                    rss_peak[0] = max(rss_peak[0], server.rss_mb())
                    await asyncio.sleep(0.1)

            sampler = asyncio.create_task(sample_rss())
            probe = LagProbe()
            probe.start()
            viewer.measuring = True
            for c in cars:
                c.start_measuring()
            t_end = time.monotonic() + 1.0 + seconds + 1.0
            async with asyncio.timeout(seconds + 40):
                drivers = asyncio.gather(*(c.drive(pool, t_end, rng) for c in cars))
                await asyncio.sleep(1.0)
                flooder.stdin.write(b"go\n")
                await flooder.stdin.drain()
                t_flood = time.monotonic()
                estop_ms = await viewer.estop_loop(cars, t_end - 0.3, rng)
                await drivers
            t_stop = time.monotonic()
            for c in cars:
                c.stop_measuring(t_stop)
            lag_max = probe.stop()
            out, _ = await asyncio.wait_for(flooder.communicate(), 20)
            flood_sent = json.loads(out.decode().strip().splitlines()[-1])
            acked_all = await wait_all_acked(cars, 30)
            viewer.measuring = False
            sampler.cancel()
            await stop_sessions(client, list(sids.values()))
            await viewer.close()
            await close_cars(cars)
        loss = read_back(server.data_dir / "sessions", sids, cars, pool)
        during = car_figures(cars, viewer, estop_ms, since=t_flood)
        flood_acks = [lat * 1e3 for c in cars for sent, lat in c.acks if t_flood <= sent < t_flood + seconds]
        return {
            "trial": trial,
            "acked_all": acked_all,
            **loss,
            **during,
            "ack_p99_ms": pct(flood_acks, 99),  # frames sent while the flood ran
            "ack_max_ms": max(flood_acks, default=float("nan")),
            "rss_growth_mb": rss_peak[0] - rss0,
            "server_log_mb": server.log_path.stat().st_size / 2**20,
            "load_lag_max_ms": lag_max,
            "flood": flood_sent,
        }
    finally:
        if flooder is not None and flooder.returncode is None:
            flooder.kill()
            await flooder.wait()
        server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


FLOOD_HEAD = (
    f"{'trial':>5} {'lost':>5} {'ack':>4} {'gap p99':>7} {'gap max':>7} {'>250':>4} {'trip':>4} "
    f"{'ack p99':>7} {'ack max':>7} {'p99':>6} {'estop p99':>9} {'rss +MB':>7} {'log MB':>6} {'lag max':>7}  "
    "flooder sent"
)


def format_flood(row: dict) -> str:
    f = row["flood"]
    sent = (
        f"{f['frames']} x 1 MiB, {f['pings']} pings, {f['events']} events in {f['seconds']:.1f} s "
        f"({f['bytes'] / 2**20 / f['seconds']:.0f} MiB/s; its CPU {f['cpu']:.0%}, "
        f"RSS {f['max_rss_mb']:.0f} MB)" + (f"; {f['closed']}" if f["closed"] else "")
    )
    return (
        f"{row['trial']:>5} {row['lost']:>5} {'yes' if row['acked_all'] else 'NO':>4} "
        f"{row['gap_p99_ms']:>7.0f} {row['gap_max_ms']:>7.0f} {row['cars_over_gap_limit']:>4} "
        f"{row['watchdog_trips']:>4} {row['ack_p99_ms']:>7.0f} {row['ack_max_ms']:>7.0f} "
        f"{row['p99_ms']:>6.1f} {row['estop_p99_ms']:>9.1f} {row['rss_growth_mb']:>7.0f} "
        f"{row['server_log_mb']:>6.1f} {row['load_lag_max_ms']:>7.1f}  {sent}"
    )


# ---- the run --------------------------------------------------------------------------------------------


def ramp(levels: list[int], seconds: float, retries: int, pool: list[bytes]) -> list[dict]:
    """Step the car count up on one server until a level fails; every row run (retries included)."""
    tmp = Path(tempfile.mkdtemp(prefix="drivelab-ingest-"))
    rows: list[dict] = []
    try:
        server = ServerProc(tmp / "data")
        try:
            tokens: dict[str, str] = {}
            for k in levels:
                for _ in range(1 + retries):
                    row = asyncio.run(run_level(server, k, seconds, pool, tokens))
                    row["holds"] = not why_failed(row)
                    rows.append(row)
                    print(format_level(row), flush=True)
                    if (
                        row["holds"]
                        or row["lost"]
                        or row["extra"]
                        or row["viewer_wrong"]
                        or not row["acked_all"]
                    ):
                        break  # a loss is never retried away; only a latency or gap miss may be noise
                if not rows[-1]["holds"]:
                    break
        finally:
            server.stop()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # every level's sessions: hundreds of MB
    return rows


def level_summary(r: dict) -> dict:
    keys = {"p99_ms": 1, "gap_max_ms": 0, "ack_p99_ms": 0}
    return {"cars": r["cars"], "holds": r["holds"], "lost": r["lost"], "skipped": r["skipped"]} | {
        k: rounded(r[k], nd) for k, nd in keys.items()
    }


def code_sha() -> str:
    """A short hash of the server and core sources this run used (the server changes between runs)."""
    h = hashlib.sha256()
    for f in sorted([*REPO.glob("server/**/*.py"), *REPO.glob("drivelab/core/*.py")]):
        h.update(f.relative_to(REPO).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def median(rows: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in rows]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two short levels, one short flood: under a minute")
    ap.add_argument("--levels", help="car counts, e.g. 100,150 (default 25,50,100,150,200; quick 25,50)")
    ap.add_argument("--seconds", type=float, help="sending time per level (default 8, quick 3)")
    ap.add_argument(
        "--retries", type=int, help="re-runs of a level that missed only latency/gap (1, quick 0)"
    )
    ap.add_argument("--flood-seconds", type=float, help="flood time per trial (default 4, quick 3)")
    ap.add_argument("--flood-trials", type=int, help="flood repeats, medians reported (default 3, quick 1)")
    ap.add_argument("--flood-car", metavar="URL", help=argparse.SUPPRESS)  # internal: be the abusive car
    args = ap.parse_args()
    flood_seconds = args.flood_seconds or (3.0 if args.quick else 4.0)
    if args.flood_car:
        return flood_main(args.flood_car, flood_seconds)
    levels = (
        [int(x) for x in args.levels.split(",")]
        if args.levels
        else ([25, 50] if args.quick else [25, 50, 100, 150, 200])
    )
    seconds = args.seconds or (3.0 if args.quick else 8.0)
    trials = args.flood_trials or (1 if args.quick else 3)
    retries = args.retries if args.retries is not None else (0 if args.quick else 1)
    load_before = os.getloadavg()[0]
    pool = jpeg_pool()
    gc.freeze()  # like the server: keep start-up objects out of full collections (30 ms stalls otherwise)

    print(
        f"ramp: ~{np.mean([len(j) for j in pool]) / 1000:.1f} KB JPEGs (distinct per frame), "
        f"{HZ:.0f} Hz per car, {seconds:.0f} s per level, one session per car, one viewer; ms unless noted"
    )
    print(LEVEL_HEAD)
    rows = ramp(levels, seconds, retries, pool)
    held = [r for r in rows if r["holds"]]
    best = max(held, key=lambda r: r["cars"]) if held else None
    failed = rows[-1] if not rows[-1]["holds"] else None

    print(
        f"\nflood: {FLOOD_HONEST_CARS} honest cars at {HZ:.0f} Hz recording + one car flooding pings, "
        f"events and 1 MiB frames for {flood_seconds:.0f} s, never reading its socket; "
        f"{trials} trial(s), a fresh server each"
    )
    print(FLOOD_HEAD)
    floods = []
    for trial in range(trials):
        floods.append(asyncio.run(run_flood(flood_seconds, pool, trial)))
        print(format_flood(floods[-1]), flush=True)

    result = {
        "max_cars_zero_loss": best["cars"] if best else 0,
        "p99_latency_ms": rounded(best["p99_ms"]) if best else None,
        "heartbeat_gap_max_ms": rounded(best["gap_max_ms"], 1) if best else None,
        "ack_p99_ms": rounded(best["ack_p99_ms"], 1) if best else None,
        "estop_p99_ms": rounded(best["estop_p99_ms"]) if best else None,
        "flood_victim_heartbeat_gap_max_ms": rounded(median(floods, "gap_max_ms"), 1),
        "flood_victim_watchdog_trips": int(median(floods, "watchdog_trips")),
        "flood_victim_ack_p99_ms": rounded(median(floods, "ack_p99_ms"), 1),
        "flood_victim_lost": int(median(floods, "lost")),
        "flood_victim_p99_latency_ms": rounded(median(floods, "p99_ms")),
        "flood_victim_estop_p99_ms": rounded(median(floods, "estop_p99_ms")),
        "flood_server_rss_growth_mb": rounded(median(floods, "rss_growth_mb"), 1),
        "flood_trials": len(floods),
        "server_cpu": rounded(best["server_cpu"]) if best else None,
        "failed_at": {"cars": failed["cars"], "why": why_failed(failed)} if failed else None,
        "levels": [level_summary(r) for r in rows],
        # Other work on this machine moves every figure: the load average (runnable processes) around it.
        "loadavg_1m": [round(load_before, 1), round(os.getloadavg()[0], 1)],
        "cpus": os.cpu_count(),
        "code_sha": code_sha(),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
