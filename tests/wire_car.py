"""A minimal car speaking drivelab.core.wire with pre-encoded JPEGs: for integration tests and the ingest
benchmark (no drive loop, no rendering). It answers every command with an ack and applies the state
change a real car would report (mode, throttle, e-stop, arm, recording). It sends events numbered like
the car agent's (eseq 1, 2, ... per boot) and records the server's event_ack.

Measurement hooks (the ingest benchmark): `on_message(msg, t)` sees every server message with its arrival
time before the car handles it; `reads=False` makes a car that never reads its socket (a flooding car).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource
from tests.car_states import car_state


@dataclass
class ReceivedCommand:
    command: wire.AnyCommand
    id: str
    received: float  # time.monotonic() when it arrived


@dataclass
class WireCar:
    """One car link; use `async with WireCar(url, car_id) as car:` then `await car.send_frame(...)`."""

    url: str
    car_id: str
    boot_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    auto_ack: bool = True
    # Called with every decoded server message and time.monotonic() at its arrival, before it is handled.
    on_message: Callable[[wire.ServerMessage, float], None] | None = None
    # False: connect() starts no receive task, so nothing is ever read (the socket library stops reading
    # from TCP once a few messages wait); the waits below then never return.
    reads: bool = True
    track: str | None = None  # what the hello says the car drives
    state: wire.CarState = field(default_factory=car_state)
    acked_seq: int | None = None
    acked_eseq: int | None = None  # the highest eseq an event_ack of this boot has covered
    last_eseq: int = 0  # the eseq of the last event this boot numbered (the car agent starts at 1)
    events: dict[int, Event] = field(default_factory=dict)  # eseq -> every event sent, by number
    heartbeats: int = 0
    last_heartbeat: float | None = None
    commands: list[ReceivedCommand] = field(default_factory=list)
    drives: list[wire.Drive] = field(default_factory=list)
    close_code: int | None = None
    close_reason: str = ""
    ws: ClientConnection | None = None
    _rx: asyncio.Task[None] | None = None
    _acked: asyncio.Event = field(default_factory=asyncio.Event)
    _event_acked: asyncio.Event = field(default_factory=asyncio.Event)
    _got_command: asyncio.Event = field(default_factory=asyncio.Event)
    _heartbeat: asyncio.Event = field(default_factory=asyncio.Event)

    async def __aenter__(self) -> WireCar:
        """Connected and registered by the hub (its first heartbeat came), so REST calls find the car."""
        await self.connect()
        await self.wait_registered()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def connect(self) -> None:
        """Open the socket, send hello, start answering the server."""
        self.ws = await connect(self.url, compression=None, max_size=wire.MAX_MESSAGE_BYTES, open_timeout=10)
        hello = wire.Hello(
            protocol_version=wire.PROTOCOL_VERSION,
            car_id=self.car_id,
            boot_id=self.boot_id,
            backend="test",
            clock_offset_s=time.time() - time.monotonic(),
            state=self.state,
            track=self.track,
        )
        await self.ws.send(wire.encode_car_message(hello))
        if self.reads:
            self._rx = asyncio.create_task(self._receive())

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._rx is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._rx

    async def send_frame(
        self, seq: int, jpeg: bytes, *, capture_time: float | None = None, **telemetry: object
    ) -> None:
        """Send one frame; capture_time defaults to now on the monotonic clock (latency measurements)."""
        header = wire.FrameHeader(
            seq=seq,
            capture_time=time.monotonic() if capture_time is None else capture_time,
            steering=telemetry.pop("steering", 0.0),  # type: ignore[arg-type]
            throttle=telemetry.pop("throttle", self.state.throttle),  # type: ignore[arg-type]
            mode=telemetry.pop("mode", self.state.mode),  # type: ignore[arg-type]
            **telemetry,  # type: ignore[arg-type]
        )
        assert self.ws is not None
        await self.ws.send(wire.encode_frame(header, jpeg))

    async def send_event(
        self,
        kind: EventKind | str,
        *,
        source: EventSource | str = EventSource.CAR,
        eseq: int | None = None,
        **fields: object,
    ) -> int:
        """Number (the next eseq of this boot, from 1 like the car agent), build and send one event;
        returns its eseq. `fields` are Event fields (seq, lap, lap_time_s, position, detail, data, ...);
        eseq= sends it under a number given instead (a car's resend), leaving the numbering alone."""
        if eseq is None:
            self.last_eseq += 1
            eseq = self.last_eseq
        event = Event.model_validate({"kind": kind, "source": source, "eseq": eseq, **fields})
        self.events.setdefault(eseq, event)
        await self.send_event_message(event)
        return eseq

    async def send_event_message(self, event: Event) -> None:
        """Send an Event exactly as given (its eseq included): resends, malformed-number tests."""
        assert self.ws is not None
        await self.ws.send(wire.encode_car_message(event))

    async def wait_event_acked(self, eseq: int, timeout_s: float = 10.0) -> None:
        """Until an event_ack of this boot covers eseq (acks are cumulative); raises TimeoutError."""
        async with asyncio.timeout(timeout_s):
            while self.acked_eseq is None or self.acked_eseq < eseq:
                self._event_acked.clear()
                await self._event_acked.wait()

    async def send_raw(self, data: bytes | str) -> None:
        assert self.ws is not None
        await self.ws.send(data)

    async def wait_acked(self, seq: int, timeout_s: float = 10.0) -> None:
        """Until frame_ack covers seq; raises TimeoutError."""
        async with asyncio.timeout(timeout_s):
            while self.acked_seq is None or self.acked_seq < seq:
                self._acked.clear()
                await self._acked.wait()

    async def wait_registered(self, timeout_s: float = 10.0) -> None:
        """Until the server has registered this car (its hub sends the first heartbeat then); TimeoutError."""
        async with asyncio.timeout(timeout_s):
            await self._heartbeat.wait()

    async def wait_command(self, kind: str, timeout_s: float = 5.0) -> ReceivedCommand:
        """The first received command of this kind (waiting for it)."""
        async with asyncio.timeout(timeout_s):
            while True:
                for c in self.commands:
                    if c.command.kind == kind:
                        return c
                self._got_command.clear()
                await self._got_command.wait()

    async def wait_closed(self, timeout_s: float = 5.0) -> int | None:
        """Until the server closes the socket; returns the close code."""
        if self._rx is not None:
            await asyncio.wait_for(asyncio.shield(self._rx), timeout_s)
        return self.close_code

    def _apply(self, c: wire.AnyCommand) -> None:
        s = self.state
        if isinstance(c, wire.SetMode):
            s = s.model_copy(update={"mode": c.mode})
        elif isinstance(c, wire.SetThrottle):
            s = s.model_copy(update={"throttle": c.throttle})
        elif isinstance(c, wire.SetTrim):
            s = s.model_copy(update={"steering_trim": c.steering_trim})
        elif isinstance(c, wire.SetDelay):
            s = s.model_copy(update={"artificial_delay_ms": c.artificial_delay_ms})
        elif isinstance(c, wire.EStop):
            s = s.model_copy(update={"estopped": True, "armed": False, "stop_reason": "estop"})
        elif isinstance(c, wire.Arm):
            s = s.model_copy(update={"estopped": False, "armed": True, "stop_reason": None})
        elif isinstance(c, wire.Record):
            s = s.model_copy(update={"recording": c.on})
        self.state = s

    async def _receive(self) -> None:
        assert self.ws is not None
        try:
            async for data in self.ws:
                msg = wire.decode_server_message(data)
                if self.on_message is not None:
                    self.on_message(msg, time.monotonic())
                if isinstance(msg, wire.Heartbeat):
                    self.heartbeats += 1
                    self.last_heartbeat = time.monotonic()
                    self._heartbeat.set()
                elif isinstance(msg, wire.FrameAck):
                    if msg.boot_id == self.boot_id:
                        self.acked_seq = msg.seq
                        self._acked.set()
                elif isinstance(msg, wire.EventAck):
                    if msg.boot_id == self.boot_id:
                        self.acked_eseq = max(msg.eseq, self.acked_eseq or 0)
                        self._event_acked.set()
                elif isinstance(msg, wire.CommandMessage):
                    self.commands.append(ReceivedCommand(msg.command, msg.id, time.monotonic()))
                    self._got_command.set()
                    if self.auto_ack:
                        self._apply(msg.command)
                        ack = wire.Ack(command_id=msg.id, ok=True, state=self.state)
                        await self.ws.send(wire.encode_car_message(ack))
                elif isinstance(msg, wire.Drive):
                    self.drives.append(msg)
        except ConnectionClosed:
            pass  # the close code says why
        finally:
            rcvd = self.ws.protocol.close_rcvd
            if rcvd is not None:
                self.close_code, self.close_reason = rcvd.code, rcvd.reason
