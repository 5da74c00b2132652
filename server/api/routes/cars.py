"""Cars: live state, commands with acks, the fast e-stop path, and per-car tokens."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, HTTPException, status

from drivelab.core import wire
from server.deps import HubDep, Operator, TokensDep
from server.hub import CarNotConnected
from server.models import ERROR_RESPONSES, CarPublic, CarTokenPublic, CommandPublic, car_public

router = APIRouter(prefix="/api/cars", tags=["cars"], dependencies=Operator, responses=ERROR_RESPONSES)

_EXAMPLES: dict[str, Any] = {
    "set_mode": {"value": {"kind": "set_mode", "mode": "user"}},
    "set_throttle": {"value": {"kind": "set_throttle", "throttle": 0.3}},
    "set_trim": {"value": {"kind": "set_trim", "steering_trim": 0.02}},
    "set_delay": {"value": {"kind": "set_delay", "artificial_delay_ms": 100}},
    "estop": {"value": {"kind": "estop"}},
    "arm": {"value": {"kind": "arm"}},
    "reset": {"value": {"kind": "reset"}},
}


# The two reads are async: the hub's dicts change on the event loop, so a pool thread must not iterate them.
@router.get("", response_model=list[CarPublic])
async def list_cars(hub: HubDep) -> list[CarPublic]:
    """Every car seen since the server started, connected or not."""
    return [car_public(hub, link) for link in hub.cars.values()]


@router.get("/{car_id}", response_model=CarPublic)
async def get_car(car_id: str, hub: HubDep) -> CarPublic:
    link = hub.cars.get(car_id)
    if link is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")
    return car_public(hub, link)


async def _send(hub: HubDep, car_id: str, command: wire.AnyCommand) -> CommandPublic:
    try:
        result = await hub.command(car_id, command)
    except CarNotConnected as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return CommandPublic(command_id=result.command_id, status=result.status, detail=result.detail)  # type: ignore[arg-type]


@router.post("/{car_id}/commands", response_model=CommandPublic)
async def post_command(
    car_id: str,
    hub: HubDep,
    body: dict[str, Any] = Body(..., openapi_examples=_EXAMPLES),  # noqa: B008
) -> CommandPublic:
    """Send a command (validated like the car validates it) and wait up to ~2 s for the car's ack.

    Body: {"kind": one of wire.COMMAND_KINDS, ...fields}. Recording goes through /api/sessions.
    """
    try:
        command = wire.parse_command_body(body)
    except wire.WireError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
    if isinstance(command, wire.Record):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, "start and stop recording with POST /api/sessions"
        )
    return await _send(hub, car_id, command)


@router.post("/{car_id}/estop", response_model=CommandPublic)
async def estop(car_id: str, hub: HubDep) -> CommandPublic:
    """Emergency stop: throttle 0, steering centred, disarmed until an `arm` command."""
    return await _send(hub, car_id, wire.EStop())


@router.post("/{car_id}/token", response_model=CarTokenPublic)
def car_token(car_id: str, tokens: TokensDep) -> CarTokenPublic:
    """The car's websocket token (generated on first request); give it to `drivelab car --token`."""
    try:
        return CarTokenPublic(car_id=car_id, token=tokens.car_token(car_id))
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from exc
