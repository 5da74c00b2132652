"""A car's target lap time (or mean speed), held by the server's tuner (server/tuner.py, docs/speed.md)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivelab.core.viewer import TargetPublic
from server.deps import HubDep, Operator
from server.models import ERROR_RESPONSES
from server.tuner import LapTimeTuner

router = APIRouter(prefix="/api/cars", tags=["tuning"], dependencies=Operator, responses=ERROR_RESPONSES)


async def _tuner(request: Request) -> LapTimeTuner:
    return request.app.state.tuner  # type: ignore[no-any-return]


TunerDep = Annotated[LapTimeTuner, Depends(_tuner)]


class TargetSet(BaseModel):
    """A target lap time or a target mean speed (one of them); both null (or `{}`) clears the target."""

    model_config = ConfigDict(extra="forbid", strict=True)
    lap_time_s: Annotated[float, Field(ge=1.0, le=600.0, description="seconds per lap")] | None = None
    speed_m_s: Annotated[float, Field(ge=0.05, le=6.0, description="mean speed over a lap, m/s")] | None = (
        None
    )

    @model_validator(mode="after")
    def _one(self) -> TargetSet:
        if self.lap_time_s is not None and self.speed_m_s is not None:
            raise ValueError("give lap_time_s or speed_m_s, not both")
        return self


@router.get("/{car_id}/target", response_model=TargetPublic | None)
async def get_target(car_id: str, hub: HubDep, tuner: TunerDep) -> TargetPublic | None:
    """The car's target and what the tuner is doing (`status`, `reason`); null when it has none."""
    if car_id not in hub.cars:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")
    return tuner.target(car_id)


@router.put("/{car_id}/target", response_model=TargetPublic | None)
async def put_target(car_id: str, body: TargetSet, hub: HubDep, tuner: TunerDep) -> TargetPublic | None:
    """Hold a target lap time (or mean speed) from the next lap on, within +-3 %, by adjusting the throttle
    (pilot_steering, teacher at "constant") or the teacher's speed (teacher at "speed_plan"), never above the
    car's max throttle; `{"lap_time_s": null, "speed_m_s": null}` stops. 404: unknown car, 409: not connected.
    """
    link = hub.cars.get(car_id)
    if link is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")
    if not link.connected and (body.lap_time_s is not None or body.speed_m_s is not None):
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {car_id} is not connected")
    tuner.set_target(car_id, lap_time_s=body.lap_time_s, speed_m_s=body.speed_m_s)
    return tuner.target(car_id)


@router.delete("/{car_id}/target", response_model=None, status_code=status.HTTP_204_NO_CONTENT)
async def delete_target(car_id: str, hub: HubDep, tuner: TunerDep) -> None:
    """Stop holding the car's target (the throttle or teacher speed stays where the tuner left it)."""
    if car_id not in hub.cars:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")
    tuner.set_target(car_id)
