"""The car's websocket link to the server: reconnect with backoff, spool replay, heartbeats and clock sync.

The link runs its own asyncio loop on a thread, so nothing in it can block the drive loop: other threads
hand it text messages with `send()` (a bounded queue) and tell it about new spooled frames with
`notify_frames()`. On every connection it sends a hello, then every frame still in the spool in seq order
(the server drops duplicates), then new frames as they come; `frame_ack`s release spooled frames. Events
(`send_event`, numbered by `eseq`) are kept likewise until an `event_ack` covers them and sent again after
a reconnect, so an event the server acknowledged is stored and one it did not is not lost.
`last_heartbeat` (monotonic seconds, or None) is what the car's watchdog reads; a connection that gets no
heartbeat for `dead_after_s` is closed and dialled again.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import quote, urlsplit, urlunsplit

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from car_agent.spool import Spool
from drivelab.core import wire
from drivelab.core.errors import DrivelabError
from drivelab.core.events import Event

log = logging.getLogger(__name__)


class LinkError(DrivelabError, RuntimeError):
    """The link was configured wrongly (bad server URL)."""


def car_ws_url(server: str, token: str) -> str:
    """`http://host:port` (or ws://...) -> `ws://host:port/ws/car?token=...`."""
    parts = urlsplit(server)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise LinkError(f"server URL must be http(s)://host:port or ws(s)://host:port, got {server!r}")
    path = parts.path.rstrip("/")
    if not path.endswith("/ws/car"):
        path += "/ws/car"
    return urlunsplit((scheme, parts.netloc, path, f"token={quote(token, safe='')}", ""))


@dataclass(frozen=True)
class LinkConfig:
    """Where to connect and how patient to be."""

    server: str  # http://host:port of the drivelab server
    token: str
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 5.0
    open_timeout_s: float = 3.0
    dead_after_s: float = 2.0  # no heartbeat this long on an open connection -> reconnect
    ping_interval_s: float = 1.0
    max_in_flight: int = 512  # frames sent but not acknowledged before sending pauses
    max_queued_messages: int = 256
    max_pending_events: int = 1024  # events kept until acknowledged; the oldest go first when full


class ClockEstimator:
    """Car-monotonic -> server-wall offset from ping round trips: the sample with the smallest RTT wins."""

    def __init__(self, keep: int = 16) -> None:
        self._samples: deque[tuple[float, float]] = deque(maxlen=keep)  # (rtt, offset)
        self._lock = threading.Lock()

    def add(self, t0: float, t1: float, server_time: float) -> None:
        if t1 < t0:
            return
        with self._lock:
            self._samples.append((t1 - t0, server_time - (t0 + t1) / 2.0))

    def estimate(self) -> tuple[float, float | None]:
        """(offset_s, rtt_s); without samples, the car's own wall clock and rtt None."""
        with self._lock:
            if not self._samples:
                return time.time() - time.monotonic(), None
            rtt, offset = min(self._samples)
            return offset, rtt


@dataclass
class LinkStats:
    connects: int = 0
    frames_sent: int = 0
    messages_sent: int = 0
    messages_dropped: int = 0
    events_sent: int = 0
    events_dropped: int = 0
    bad_messages: int = 0


class Link:
    """Keeps one websocket to the server up while started; see the module docstring."""

    def __init__(
        self,
        config: LinkConfig,
        spool: Spool,
        *,
        car_id: str,
        boot_id: str,
        hello: Callable[[float, float | None], wire.Hello],
        on_message: Callable[[wire.ServerMessage], None],
        on_state: Callable[[bool], None] = lambda connected: None,
    ) -> None:
        self.config = config
        self.url = car_ws_url(config.server, config.token)
        self.spool = spool
        self.car_id = car_id
        self.boot_id = boot_id
        self._hello = hello
        self._on_message = on_message
        self._on_state = on_state
        self.clock = ClockEstimator()
        self.stats = LinkStats()
        self.connected = False
        self.last_heartbeat: float | None = None
        self._queue: deque[wire.CarTextMessage] = deque()
        self._queue_lock = threading.Lock()
        self._events: OrderedDict[int, Event] = OrderedDict()  # eseq -> event, until an event_ack covers it
        self._eseq = 0  # the last event number of this boot
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._ws: ClientConnection | None = None
        self._connected_at = 0.0
        self._hold_until = 0.0
        self._beat_seen = asyncio.Event()

    # ---- called from any thread -------------------------------------------------------------------------

    def start(self) -> None:
        """Start the link thread (returns at once; the link connects in the background)."""
        ready = threading.Event()
        self._thread = threading.Thread(target=self._thread_main, args=(ready,), name="car-link", daemon=True)
        self._thread.start()
        ready.wait(5.0)

    def close(self, timeout: float = 3.0) -> None:
        """Close the connection and stop the thread."""
        self._stopping.set()
        self._poke()
        if self._thread is not None:
            self._thread.join(timeout)

    def flush(self, timeout: float = 1.0) -> bool:
        """Wait (at most `timeout`) until every spooled frame and event is acknowledged; False if not."""
        deadline = time.monotonic() + timeout
        while self._unacked() and self.connected and time.monotonic() < deadline:
            self._poke()
            time.sleep(0.01)
        return self._unacked() == 0

    def _unacked(self) -> int:
        with self._queue_lock:
            return len(self.spool) + len(self._events)

    def send_event(self, event: Event) -> int:
        """Number an event of this boot (`eseq` 1, 2, ...) and keep it until the server acknowledges it:
        sent at once, and again after a reconnect if no event_ack covered it. Returns its eseq.

        Numbering and queueing happen under one lock, so events from several threads (drive loop,
        watchdog, model loader) are queued in eseq order: the server dedups by the highest eseq seen."""
        with self._queue_lock:
            self._eseq += 1
            self._events[self._eseq] = event.model_copy(update={"eseq": self._eseq})
            while len(self._events) > self.config.max_pending_events:
                self._events.popitem(last=False)
                self.stats.events_dropped += 1
                if self.stats.events_dropped in (1, 10, 100) or self.stats.events_dropped % 1000 == 0:
                    log.warning("link: %d unacknowledged event(s) dropped", self.stats.events_dropped)
            eseq = self._eseq
        self._poke()
        return eseq

    def pending_events(self) -> list[Event]:
        """Events not acknowledged yet, oldest first."""
        with self._queue_lock:
            return list(self._events.values())

    def _ack_events(self, upto: int) -> None:
        with self._queue_lock:
            while self._events and next(iter(self._events)) <= upto:
                self._events.popitem(last=False)

    def send(self, msg: wire.CarTextMessage) -> bool:
        """Queue a text message (kept across reconnects); False when the queue was full and it was dropped."""
        with self._queue_lock:
            if len(self._queue) >= self.config.max_queued_messages:
                self.stats.messages_dropped += 1
                return False
            self._queue.append(msg)
        self._poke()
        return True

    def notify_frames(self) -> None:
        """Tell the link that the spool holds new frames."""
        self._poke()

    def drop_connection(self, hold_s: float = 0.0) -> None:
        """Abort the connection and stay off the air for `hold_s` before dialling again (fault drills)."""
        self._hold_until = time.monotonic() + hold_s
        loop, ws = self._loop, self._ws
        if loop is not None and ws is not None:
            loop.call_soon_threadsafe(lambda: ws.transport.abort())

    def _poke(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # loop closed between the check and the call
                loop.call_soon_threadsafe(wake.set)

    # ---- the link thread --------------------------------------------------------------------------------

    def _thread_main(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._wake = asyncio.Event()
        ready.set()
        try:
            loop.run_until_complete(self._run())
        finally:
            loop.close()

    async def _run(self) -> None:
        backoff = self.config.backoff_initial_s
        while not self._stopping.is_set():
            try:
                async with connect(
                    self.url,
                    open_timeout=self.config.open_timeout_s,
                    max_size=wire.MAX_MESSAGE_BYTES,
                    ping_interval=None,  # the server's heartbeats are the liveness check
                    close_timeout=1.0,
                ) as ws:
                    backoff = self.config.backoff_initial_s
                    await self._session(ws)
            except (OSError, TimeoutError, InvalidHandshake, ConnectionClosed) as exc:
                log.info("link to %s: %s", self.config.server, exc or type(exc).__name__)
            except InvalidURI as exc:
                log.error("link: bad server URL: %s", exc)
                return
            except Exception:  # a bug in a session must not end the link: the car would never reconnect
                log.exception("link: session failed; reconnecting")
            finally:
                self._set_connected(False)
                self._ws = None
            if self._stopping.is_set():
                break
            delay = max(backoff * random.uniform(0.8, 1.2), self._hold_until - time.monotonic())
            backoff = min(backoff * 2.0, self.config.backoff_max_s)
            assert self._wake is not None
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stopped(), delay)

    async def _stopped(self) -> None:
        assert self._wake is not None
        while not self._stopping.is_set():
            await self._wake.wait()
            self._wake.clear()

    async def _session(self, ws: ClientConnection) -> None:
        self._ws = ws
        self._beat_seen = asyncio.Event()
        offset, rtt = self.clock.estimate()
        await ws.send(wire.encode_car_message(self._hello(offset, rtt)))
        self.stats.connects += 1
        # not a heartbeat: only the server's heartbeats feed the watchdog
        self._connected_at = time.monotonic()
        self._set_connected(True)
        log.info("link up: %s (connection %d)", self.config.server, self.stats.connects)
        tasks = [
            asyncio.create_task(self._receiver(ws)),
            asyncio.create_task(self._sender(ws)),
            asyncio.create_task(self._pinger(ws)),
            asyncio.create_task(self._liveness(ws)),
        ]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                exc = task.exception()
                if exc is not None:
                    raise exc
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def _set_connected(self, connected: bool) -> None:
        if connected != self.connected:
            self.connected = connected
            try:
                self._on_state(connected)
            except Exception:
                log.exception("link state callback failed")

    async def _receiver(self, ws: ClientConnection) -> None:
        async for data in ws:
            try:
                msg = wire.decode_server_message(data)
            except wire.WireError as exc:
                self.stats.bad_messages += 1
                log.warning("link: bad message from server (%s): %s", type(exc).__name__, exc)
                await ws.close(exc.close_code, str(exc)[:120])
                return
            now = time.monotonic()
            if isinstance(msg, wire.Heartbeat):
                self.last_heartbeat = now
                self._beat_seen.set()
            elif isinstance(msg, wire.FrameAck):
                if msg.car_id == self.car_id and msg.boot_id == self.boot_id:
                    self.spool.ack(msg.seq)
                    self._poke()
            elif isinstance(msg, wire.EventAck):
                if msg.car_id == self.car_id and msg.boot_id == self.boot_id:
                    self._ack_events(msg.eseq)
            elif isinstance(msg, wire.Pong):
                self.clock.add(msg.t, now, msg.server_time)
            else:
                try:
                    self._on_message(msg)
                except Exception:
                    log.exception("link: handler failed on %s", msg.type)

    async def _sender(self, ws: ClientConnection) -> None:
        assert self._wake is not None
        sent_upto = self.spool.stats().acked_upto  # replay everything not acknowledged
        events_upto = 0  # eseq of the last event sent on this connection (every unacked one goes again)
        # Send nothing but the hello until the server has accepted us with a heartbeat: a server that
        # closes at once (overloaded, restarting) would otherwise swallow queued messages.
        await self._beat_seen.wait()
        while True:
            self._wake.clear()
            if self._stopping.is_set():
                await ws.close(1001, "car agent stopping")
                return
            while True:
                with self._queue_lock:
                    msg = self._queue.popleft() if self._queue else None
                if msg is None:
                    break
                try:
                    await ws.send(wire.encode_car_message(msg))
                except ConnectionClosed:
                    with self._queue_lock:
                        self._queue.appendleft(msg)  # not sent: it goes out on the next connection
                    raise
                self.stats.messages_sent += 1
            for event in [e for e in self.pending_events() if e.eseq is not None and e.eseq > events_upto]:
                await ws.send(wire.encode_car_message(event))
                events_upto = event.eseq or events_upto
                self.stats.events_sent += 1
            acked = self.spool.stats().acked_upto
            room = self.config.max_in_flight - max(0, sent_upto - acked)
            batch = self.spool.after(max(sent_upto, acked), limit=min(64, room)) if room > 0 else []
            for seq, data in batch:
                await ws.send(data)
                sent_upto = seq
                self.stats.frames_sent += 1
            if not batch:
                await self._wake.wait()

    async def _pinger(self, ws: ClientConnection) -> None:
        reported: tuple[float, float] | None = None
        last_report = 0.0
        probes = 0
        while True:
            await ws.send(wire.encode_car_message(wire.Ping(t=time.monotonic())))
            probes += 1
            await asyncio.sleep(0.05 if probes <= 5 else self.config.ping_interval_s)
            offset, rtt = self.clock.estimate()
            if rtt is None:
                continue
            now = time.monotonic()
            if reported is None or abs(offset - reported[0]) > 1e-3 or now - last_report > 10.0:
                report = wire.ClockReport(clock_offset_s=offset, clock_rtt_s=rtt)
                await ws.send(wire.encode_car_message(report))
                reported, last_report = (offset, rtt), now

    async def _liveness(self, ws: ClientConnection) -> None:
        while True:
            await asyncio.sleep(min(0.1, self.config.dead_after_s / 4))
            beat = max(self.last_heartbeat or 0.0, self._connected_at)
            if time.monotonic() - beat > self.config.dead_after_s:
                log.warning("link: no heartbeat for %.1f s; reconnecting", time.monotonic() - beat)
                ws.transport.abort()
                return
