"""The dashboard websocket `/ws/viewer?token=<operator token>`: latest frames, car lists and events out,
driving and e-stop in (messages: drivelab.core.viewer). A slow viewer skips frames; a car is never blocked
by a viewer. A refused browser message is answered with an `error` message; the socket stays open, so a
dashboard bug never cuts the operator off the e-stop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import deque

from fastapi import WebSocket, WebSocketDisconnect

from drivelab.core import wire
from drivelab.core.errors import AuthError
from drivelab.core.events import Event
from drivelab.core.viewer import (
    VIEWER_MESSAGE_TYPES,
    DriveMessage,
    ErrorMessage,
    EventMessage,
    decode_viewer_message,
    encode_viewer_message,
)
from server.budget import LogLimiter
from server.hub import CarHub, CarNotConnected
from server.live import LiveFrame

log = logging.getLogger(__name__)

__all__ = ["VIEWER_MESSAGE_TYPES", "Viewer", "viewer_endpoint"]

MAX_PENDING_ERRORS = 8
MAX_PENDING_EVENTS = 256


class Viewer:
    """One dashboard connection: per-car latest frame slots plus the latest car list, sent by one task."""

    def __init__(self, ws: WebSocket) -> None:
        self.ws = ws
        self._frames: dict[str, LiveFrame] = {}
        self._cars: str | None = None
        self._errors: deque[str] = deque(maxlen=MAX_PENDING_ERRORS)
        self._events: deque[str] = deque(maxlen=MAX_PENDING_EVENTS)
        self._wake = asyncio.Event()
        self.skipped = 0

    def offer_frame(self, frame: LiveFrame) -> None:
        """Replace the car's pending frame (counting a skip if one was still unsent)."""
        if frame.car_id in self._frames:
            self.skipped += 1
        self._frames[frame.car_id] = frame
        self._wake.set()

    def offer_cars(self, message: str) -> None:
        self._cars = message
        self._wake.set()

    def offer_event(self, car_id: str, event: Event) -> None:
        """Queue a session event for the browser; of a flood, only the latest MAX_PENDING_EVENTS wait."""
        self._events.append(encode_viewer_message(EventMessage(car_id=car_id, event=event)))
        self._wake.set()

    def offer_error(self, detail: str) -> None:
        """Tell the browser why its message was refused (the latest few only: a buggy page may flood)."""
        self._errors.append(encode_viewer_message(ErrorMessage(detail=detail)))
        self._wake.set()

    async def run_sender(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            if self._cars is not None:
                msg, self._cars = self._cars, None
                await self.ws.send_text(msg)
            while self._errors:
                await self.ws.send_text(self._errors.popleft())
            while self._events:
                await self.ws.send_text(self._events.popleft())
            while self._frames:
                car_id = next(iter(self._frames))
                frame = self._frames.pop(car_id)
                await self.ws.send_bytes(frame.viewer_message())


async def viewer_endpoint(ws: WebSocket) -> None:
    """Serve one dashboard viewer until it disconnects."""
    hub: CarHub = ws.app.state.hub
    await ws.accept()
    try:
        ws.app.state.tokens.check_operator(ws.query_params.get("token"))
    except AuthError as exc:
        log.warning("viewer socket refused: %s", exc)
        await ws.close(wire.CLOSE_AUTH, str(exc))
        return
    viewer = Viewer(ws)
    refusals = LogLimiter(log)  # a buggy or hostile page sending junk cannot flood the log
    viewer.offer_cars(hub.cars_message())
    hub.viewers.add(viewer)
    sender = asyncio.create_task(viewer.run_sender())
    try:
        while True:
            event = await ws.receive()
            if event["type"] == "websocket.disconnect":
                break
            try:
                msg = decode_viewer_message(event["bytes"] if event.get("text") is None else event["text"])
            except (wire.WireError, KeyError, TypeError) as exc:
                refusals.warning("viewer message refused: %s", exc)
                viewer.offer_error(str(exc) if isinstance(exc, wire.WireError) else "unreadable message")
                continue  # a dashboard bug must not cut the operator off the e-stop
            if isinstance(msg, DriveMessage):
                hub.drive(msg.car_id, msg.steering, msg.throttle)
            else:
                try:
                    hub.post_command(msg.car_id, wire.EStop())
                except CarNotConnected as exc:
                    viewer.offer_error(f"e-stop not delivered: {exc}")  # the operator must know
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.viewers.discard(viewer)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
