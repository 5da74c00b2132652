"""Test doubles for the car side: a fake backend at the hardware seam, and a small real websocket server
that speaks the wire protocol (heartbeats, frame acks, commands) so the link can be tested before and
without the real server."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from drivelab.core import wire
from drivelab.core.types import STOP, Command, Observation

T = TypeVar("T")


class FakeBackend:
    """A camera that makes numbered gray frames and actuators that record what they got, with times."""

    def __init__(self, size: tuple[int, int] = (24, 32)) -> None:
        self.size = size
        self.seq = 0
        self.applied: list[tuple[float, Command]] = []
        self.stops: list[float] = []
        self.closed = False
        self.resets = 0
        self.lock = threading.Lock()

    def read(self) -> Observation:
        self.seq += 1
        img = np.full((*self.size, 3), self.seq % 256, np.uint8)
        return Observation(image=img, capture_time=time.monotonic(), seq=self.seq, speed=0.5)

    def apply(self, command: Command) -> Command:
        with self.lock:
            self.applied.append((time.monotonic(), command))
        return command

    def stop(self) -> None:
        with self.lock:
            self.stops.append(time.monotonic())
            self.applied.append((time.monotonic(), STOP))

    def close(self) -> None:
        self.closed = True

    def reset(self) -> None:
        self.resets += 1

    def last(self) -> Command:
        with self.lock:
            return self.applied[-1][1] if self.applied else STOP


@dataclass
class ServerLog:
    hellos: list[wire.Hello] = field(default_factory=list)
    frames: list[wire.Frame] = field(default_factory=list)
    texts: list[wire.CarTextMessage] = field(default_factory=list)
    connections: int = 0


class WireServer:
    """A protocol-speaking websocket server on 127.0.0.1:<ephemeral>, run on its own thread.

    It sends heartbeats every `heartbeat_s` while `beating` is set, acks every frame it receives when
    `acking` is set, answers pings, and lets the test send commands and wait for their acks.
    """

    def __init__(self, heartbeat_s: float = 0.1) -> None:
        self.heartbeat_s = heartbeat_s
        self.log = ServerLog()
        self.beating = threading.Event()
        self.beating.set()
        self.acking = threading.Event()
        self.acking.set()
        self.refusing = threading.Event()  # close every new connection at once (server "down")
        self.files: dict[str, bytes] = {}  # plain HTTP GETs of these paths are answered (model downloads)
        self.file_token = ""
        self.port = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Server | None = None
        self._conns: set[ServerConnection] = set()
        self._thread = threading.Thread(target=self._main, daemon=True)
        self._ready = threading.Event()
        self._cond = threading.Condition()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> WireServer:
        self._thread.start()
        assert self._ready.wait(5.0)
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._loop is not None
        self._loop.call_soon_threadsafe(self._shutdown)
        self._thread.join(5.0)

    def _shutdown(self) -> None:
        for ws in list(self._conns):
            ws.transport.abort()
        if self._server is not None:
            self._server.close()

    def _main(self) -> None:
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        async with serve(
            self._handle,
            "127.0.0.1",
            0,
            max_size=wire.MAX_MESSAGE_BYTES,
            close_timeout=0.2,
            process_request=self._http,
        ) as server:
            self._server = server
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await server.wait_closed()

    def _http(self, conn: ServerConnection, request: Request) -> Response | None:
        """Serve `files` to plain GETs with the right bearer token; let websocket upgrades through."""
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return None
        body = self.files.get(request.path)
        if body is None:
            return conn.respond(404, "not found")
        if request.headers.get("Authorization") != f"Bearer {self.file_token}":
            return conn.respond(401, "bad token")
        return Response(200, "OK", Headers([("Content-Length", str(len(body)))]), body)

    async def _handle(self, ws: ServerConnection) -> None:
        if self.refusing.is_set():
            await ws.close(1013, "try again later")
            return
        self._conns.add(ws)
        self.log.connections += 1
        beat = asyncio.create_task(self._beat(ws))
        with contextlib.suppress(ConnectionClosed):
            await self._receive(ws)
        beat.cancel()
        self._conns.discard(ws)

    async def _receive(self, ws: ServerConnection) -> None:
        async for data in ws:
            try:
                msg = wire.decode_car_message(data)
            except wire.WireError as exc:
                await ws.close(exc.close_code, str(exc)[:100])
                return
            with self._cond:
                if isinstance(msg, wire.Frame):
                    self.log.frames.append(msg)
                elif isinstance(msg, wire.Hello):
                    self.log.hellos.append(msg)
                else:
                    self.log.texts.append(msg)
                self._cond.notify_all()
            if isinstance(msg, wire.Frame) and self.acking.is_set():
                hello = self.log.hellos[-1]
                ack = wire.FrameAck(car_id=hello.car_id, boot_id=hello.boot_id, seq=msg.header.seq)
                await ws.send(wire.encode_server_message(ack))
            elif isinstance(msg, wire.Ping):
                await ws.send(wire.encode_server_message(wire.Pong(t=msg.t, server_time=time.time())))

    async def _beat(self, ws: ServerConnection) -> None:
        with contextlib.suppress(Exception):
            while True:
                if self.beating.is_set():
                    await ws.send(wire.encode_server_message(wire.Heartbeat(server_time=time.time())))
                await asyncio.sleep(self.heartbeat_s)

    # ---- test API (any thread) --------------------------------------------------------------------------

    def send(self, msg: wire.ServerMessage) -> None:
        """Send a message to every connected car."""
        self.send_raw(wire.encode_server_message(msg))

    def send_raw(self, text: str) -> None:
        """Send text as it is (e.g. a malformed message) to every connected car."""
        assert self._loop is not None

        async def go() -> None:
            for ws in list(self._conns):
                with contextlib.suppress(Exception):
                    await ws.send(text)

        asyncio.run_coroutine_threadsafe(go(), self._loop).result(5.0)

    def command(self, body: wire.AnyCommand, cid: str, timeout: float = 5.0) -> wire.Ack:
        """Send a command and wait for its ack."""
        self.send(wire.CommandMessage(id=cid, command=body))
        return self.wait_for(lambda: self._ack(cid), timeout, f"ack of {cid}")

    def _ack(self, cid: str) -> wire.Ack | None:
        for m in self.log.texts:
            if isinstance(m, wire.Ack) and m.command_id == cid:
                return m
        return None

    def drop_all(self) -> None:
        """Abort every connection (as if the Wi-Fi dropped)."""
        assert self._loop is not None
        for ws in list(self._conns):
            self._loop.call_soon_threadsafe(ws.transport.abort)

    def wait_for(self, pred: Callable[[], T | None], timeout: float = 5.0, what: str = "condition") -> T:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                got = pred()
                if got:
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what}")
                self._cond.wait(min(left, 0.05))
