"""The dashboard websocket `/ws/viewer?token=<operator token>`: latest frames, telemetry and car lists out,
driving and e-stop in. A slow viewer skips frames; a car is never blocked by a viewer.

Server -> browser: text `cars` and `telemetry` JSON; binary frames = 4-byte big-endian header length +
JSON header {"type": "frame", "car_id", "seq", ...telemetry} + JPEG bytes.
Browser -> server: {"type": "drive", "car_id", "steering", "throttle"} and {"type": "estop", "car_id"}.
A refused browser message is answered with text {"type": "error", "detail"} (the socket stays open).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from typing import Any

from fastapi import WebSocket, WebSocketDisconnect

from drivelab.core import wire
from drivelab.core.errors import DrivelabError
from drivelab.core.events import Event, event_json
from server.auth import AuthError
from server.hub import CarHub, CarNotConnected
from server.live import LiveFrame

log = logging.getLogger(__name__)

# The one list of viewer message types; web/js mirrors it and a test fails if the two drift.
VIEWER_SERVER_TYPES: tuple[str, ...] = ("cars", "telemetry", "frame", "event", "error")
VIEWER_CLIENT_TYPES: tuple[str, ...] = ("drive", "estop")
VIEWER_MESSAGE_TYPES: tuple[str, ...] = VIEWER_SERVER_TYPES + VIEWER_CLIENT_TYPES
MAX_VIEWER_MESSAGE = 4096
MAX_PENDING_ERRORS = 8
MAX_PENDING_EVENTS = 256


class ViewerMessageError(DrivelabError, ValueError):
    """A browser message that cannot be accepted."""


class Viewer:
    """One dashboard connection: per-car latest frame slots plus the latest car list, sent by one task."""

    def __init__(self, ws: WebSocket, telemetry_hz: float) -> None:
        self.ws = ws
        self._frames: dict[str, LiveFrame] = {}
        self._cars: str | None = None
        self._errors: list[str] = []
        self._events: list[str] = []
        self._wake = asyncio.Event()
        self._telemetry_period = 1.0 / telemetry_hz
        self._telemetry_sent: dict[str, float] = {}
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
        """Queue a session event for the browser (the last few hundred: a flood must not grow memory)."""
        if len(self._events) < MAX_PENDING_EVENTS:
            self._events.append(json.dumps({"type": "event", "car_id": car_id, "event": event_json(event)}))
            self._wake.set()

    def offer_error(self, detail: str) -> None:
        """Tell the browser why its message was refused (the last few only: a buggy page may flood)."""
        if len(self._errors) < MAX_PENDING_ERRORS:
            self._errors.append(json.dumps({"type": "error", "detail": detail}))
            self._wake.set()

    async def run_sender(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            if self._cars is not None:
                msg, self._cars = self._cars, None
                await self.ws.send_text(msg)
            while self._errors:
                await self.ws.send_text(self._errors.pop(0))
            while self._events:
                await self.ws.send_text(self._events.pop(0))
            while self._frames:
                car_id = next(iter(self._frames))
                frame = self._frames.pop(car_id)
                await self.ws.send_bytes(frame.viewer_message())
                now = time.monotonic()
                if now - self._telemetry_sent.get(car_id, -math.inf) >= self._telemetry_period:
                    self._telemetry_sent[car_id] = now
                    await self.ws.send_text(json.dumps({"type": "telemetry", **frame.telemetry()}))


def parse_viewer_message(text: str) -> dict[str, Any]:
    """Validate a browser message; raises ViewerMessageError with a reason."""
    if len(text) > MAX_VIEWER_MESSAGE:
        raise ViewerMessageError("message too large")
    try:
        msg = json.loads(text)
    except ValueError as exc:
        raise ViewerMessageError(f"not JSON: {exc}") from exc
    if not isinstance(msg, dict) or msg.get("type") not in VIEWER_CLIENT_TYPES:
        raise ViewerMessageError(
            f"unknown message type {msg.get('type') if isinstance(msg, dict) else msg!r}"
        )
    if not isinstance(msg.get("car_id"), str):
        raise ViewerMessageError("car_id must be a string")
    if msg["type"] == "drive":
        for k in ("steering", "throttle"):
            v = msg.get(k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or abs(v) > 1:
                raise ViewerMessageError(f"{k} must be a finite number in [-1, 1]")
    return msg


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
    viewer = Viewer(ws, ws.app.state.settings.viewer_telemetry_hz)
    viewer.offer_cars(hub.cars_message())
    hub.viewers.add(viewer)
    sender = asyncio.create_task(viewer.run_sender())
    try:
        while True:
            event = await ws.receive()
            if event["type"] == "websocket.disconnect":
                break
            text = event.get("text")
            try:
                if text is None:
                    raise ViewerMessageError("binary messages are not accepted from viewers")
                msg = parse_viewer_message(text)
            except ViewerMessageError as exc:
                log.warning("viewer message refused: %s", exc)
                viewer.offer_error(str(exc))
                continue  # a dashboard bug must not cut the operator off the e-stop
            if msg["type"] == "drive":
                hub.drive(msg["car_id"], float(msg["steering"]), float(msg["throttle"]))
            else:
                try:
                    hub.post_command(msg["car_id"], wire.EStop())
                except CarNotConnected as exc:
                    viewer.offer_error(f"e-stop not delivered: {exc}")  # the operator must know
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.viewers.discard(viewer)
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender
