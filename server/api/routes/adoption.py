"""Adoption over REST: register the session folders of this server's sessions folder that have no row."""

from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter

from server.adoption import (
    AdoptionError,
    AdoptProblem,
    AlreadyRegistered,
    car_of,
    register_session,
    unregistered,
)
from server.deps import DbDep, Operator, RecorderDep, SettingsDep
from server.models import ERROR_RESPONSES, AdoptProblemPublic, AdoptPublic, SessionPublic

log = logging.getLogger(__name__)

router = APIRouter(
    prefix="/api/sessions", tags=["sessions"], dependencies=Operator, responses=ERROR_RESPONSES
)


@router.post("/adopt", response_model=AdoptPublic)
async def adopt_sessions(db: DbDep, recorder: RecorderDep, settings: SettingsDep) -> AdoptPublic:
    """Register every session folder in <data dir>/sessions/ that has no row (e.g. written by `drivelab sim
    record`) as a stopped session; folders that are not valid sessions are listed under `problems`."""
    folders, problems = await asyncio.to_thread(unregistered, db, settings.sessions_dir)
    adopted = []
    for path in folders:
        try:
            car_id = await asyncio.to_thread(car_of, path) or ""
            # under the car's recording lock: a live recording of that car creates its folder, then its row
            async with recorder.car_lock(car_id):
                adopted.append(await asyncio.to_thread(register_session, db, path))
        except AlreadyRegistered:
            continue
        except AdoptionError as exc:
            problems.append(AdoptProblem(path.name, str(exc)))
        except Exception as exc:  # a hostile folder is reported, and the others are still adopted
            log.exception("sessions/%s: could not be adopted", path.name)
            problems.append(AdoptProblem(path.name, f"could not be adopted: {type(exc).__name__}: {exc}"))
    return AdoptPublic(
        adopted=[SessionPublic.from_row(row) for row in adopted],
        problems=[AdoptProblemPublic(folder=p.folder, detail=p.detail) for p in problems],
    )
