"""The car websocket `/ws/car?token=<car token>`: hello, then frames/acks/events; bad input closes the link.

Every message goes through drivelab.core.wire; a WireError closes this car's socket with the error's close
code and a log line, and nothing else is affected.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from fastapi import WebSocket, WebSocketDisconnect

from drivelab.core import wire
from drivelab.core.errors import CLOSE_SERVER_ERROR
from server.auth import AuthError
from server.budget import CLOSE_RATE_LIMITED, LogLimiter, RateBudget, RateLimited
from server.hub import CarHub, CarLink

log = logging.getLogger(__name__)

HELLO_TIMEOUT_S = 5.0
_refusals = LogLimiter(log)  # sockets without a valid token: whoever floods them cannot flood the log


def _reason(text: str) -> str:
    """A websocket close reason must fit in 123 bytes."""
    return text.encode()[:120].decode(errors="ignore")


async def _receive(ws: WebSocket) -> bytes | str:
    msg = await ws.receive()
    if msg["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(msg.get("code", 1000))
    data = msg.get("bytes")
    return data if data is not None else msg.get("text") or ""


async def _sender(ws: WebSocket, out: asyncio.Queue[str]) -> None:
    while True:
        await ws.send_text(await out.get())


async def car_endpoint(ws: WebSocket) -> None:
    """Serve one car connection until it closes or misbehaves."""
    hub: CarHub = ws.app.state.hub
    tokens = ws.app.state.tokens
    await ws.accept()
    peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    try:
        token_car = tokens.car_for_token(ws.query_params.get("token"))
    except AuthError as exc:
        _refusals.warning("car socket from %s refused: %s", peer, exc)
        await ws.close(wire.CLOSE_AUTH, _reason(str(exc)))
        return
    link: CarLink | None = None
    out: asyncio.Queue[str] = asyncio.Queue()
    sender: asyncio.Task[None] | None = None
    try:
        # One budget per car, kept across its connections: reconnecting must not refill it.
        budget = hub.budget_for(token_car, ws.app.state.settings.car_budget)
        first = await asyncio.wait_for(_receive(ws), HELLO_TIMEOUT_S)
        wait = budget.charge(len(first))
        if wait > 0:
            await asyncio.sleep(wait)
        hello = wire.decode_car_message(first)
        if not isinstance(hello, wire.Hello):
            raise wire.MalformedMessage("the first message must be hello")
        if hello.car_id != token_car:
            raise AuthError(f"this token belongs to car {token_car}, not {hello.car_id}")
        link = await hub.connect(hello, out, lambda code, reason: ws.close(code, reason))
        sender = asyncio.create_task(_sender(ws, out))
        await _serve(ws, hub, link, out, budget)
    except (wire.WireError, AuthError) as exc:
        who = link.car_id if link else token_car
        hub.car_log(token_car).warning("car %s (%s): closing with %d: %s", who, peer, exc.close_code, exc)
        with contextlib.suppress(Exception):
            await ws.close(exc.close_code, _reason(str(exc)))
    except RateLimited as exc:
        who = link.car_id if link else token_car
        hub.car_log(token_car).warning("car %s (%s): closing with %d: %s", who, peer, CLOSE_RATE_LIMITED, exc)
        with contextlib.suppress(Exception):
            await ws.close(CLOSE_RATE_LIMITED, _reason(str(exc)))
    except TimeoutError:
        hub.car_log(token_car).warning(
            "car %s (%s): no hello within %.0f s", token_car, peer, HELLO_TIMEOUT_S
        )
        with contextlib.suppress(Exception):
            await ws.close(wire.CLOSE_MALFORMED, "no hello")
    except WebSocketDisconnect:
        pass
    except Exception:
        log.exception("car %s (%s): server error, closing the link", token_car, peer)
        with contextlib.suppress(Exception):
            await ws.close(CLOSE_SERVER_ERROR, "server error")
    finally:
        if sender is not None:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
        if link is not None:
            hub.disconnect(link, out)


async def _serve(
    ws: WebSocket, hub: CarHub, link: CarLink, out: asyncio.Queue[str], budget: RateBudget
) -> None:
    while True:
        data = await _receive(ws)
        if link.out is not out:  # a newer connection of this car took over: what we still read is not its
            return
        wait = budget.charge(len(data))
        if wait > 0:  # over budget: this car's socket is not read meanwhile (backpressure on it alone)
            await asyncio.sleep(wait)
            if link.out is not out:
                return
        msg = wire.decode_car_message(data)
        if isinstance(msg, wire.Frame):
            hub.on_frame(link, msg)
            await hub.backpressure(link)
        elif isinstance(msg, wire.Ack):
            hub.on_ack(link, msg)
        elif isinstance(msg, wire.StateReport):
            hub.on_state(link, msg.state)
        elif isinstance(msg, wire.Ping):
            # droppable: a car that floods pings and does not read gets no more than its queue holds
            link.send(wire.encode_server_message(wire.Pong(t=msg.t, server_time=time.time())), droppable=True)
        elif isinstance(msg, wire.ClockReport):
            link.clock_offset_s = msg.clock_offset_s
        elif isinstance(msg, wire.Event):
            hub.on_event(link, msg)
        elif isinstance(msg, wire.Hello):
            raise wire.MalformedMessage("hello may only be sent once per connection")
