"""The track a car drives, for the dashboard's map: the outline its hello carried."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from drivelab.core.wire import TrackOutline
from server.deps import HubDep, Operator
from server.models import ERROR_RESPONSES

router = APIRouter(prefix="/api/cars", tags=["cars"], dependencies=Operator, responses=ERROR_RESPONSES)


@router.get("/{car_id}/track", response_model=TrackOutline)
async def car_track(car_id: str, hub: HubDep) -> TrackOutline:
    """The car's track outline: its closed centreline (x, y m in the frame of the frames' `pose`, from the
    start/finish line in driving order) and width. 404 for an unknown car, or one whose backend does not
    know its track (a real car: its map is drawn from lap progress instead)."""
    link = hub.cars.get(car_id)
    if link is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")
    if link.track_outline is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"car {car_id} did not send a track outline (its backend has none)"
        )
    return link.track_outline
