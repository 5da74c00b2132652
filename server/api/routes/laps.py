"""Laps, infractions and erasing the last seconds: lap tables of sessions and live cars, the operator's lap,
infraction, reject and split, and erase-last-N (docs/laps.md).

Everything an operator does here is an event (kinds lap, infraction, lap_reject, lap_split, delete; source
operator): recorded in the car's session when it records (durable before the answer), sent to every viewer
as an EventMessage (a dashboard refetches the table on lap, infraction, lap_reject and lap_split events),
and replayed into the tables by server.laps.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, status

from drivelab.core import recording as rec
from drivelab.core.events import Event, EventKind, EventSource
from server.db import DELETED, SessionRow
from server.deps import DbDep, HubDep, Operator, ReadersDep, RecorderDep
from server.frame_times import FrameTimes, SessionFrames
from server.hub import CarHub
from server.lap_models import (
    EraseLast,
    ErasePublic,
    InfractionCreate,
    LapReject,
    LapSourceName,
    LapSplit,
    OperatorLapCreate,
    SessionErase,
)
from server.lap_tracker import LIVE_LAPS_LISTED, LapTracker, Placement
from server.laps import LapSettings, LapTable, TableCache, derive_laps, event_segment, lap_identity
from server.mark_counts import deleted_count
from server.models import ERROR_RESPONSES
from server.recorder import Recorder
from server.sessions_store import SessionReaders

router = APIRouter(tags=["laps"], dependencies=Operator, responses=ERROR_RESPONSES)

SourceQuery = Annotated[
    LapSourceName | None,
    Query(description="the lap source of the table (default: sim, else detector, else operator)"),
]


def _tracker(request: Request) -> LapTracker:
    tracker: LapTracker = request.app.state.laps
    return tracker


def _frame_times(request: Request) -> FrameTimes:
    frame_times: FrameTimes = request.app.state.frame_times
    return frame_times


def _source(name: LapSourceName | None) -> EventSource | None:
    return EventSource(name) if name is not None else None


def _session_row(db: DbDep, session_id: str) -> SessionRow:
    row = db.get_session(session_id)
    if row is None or row.status == DELETED:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {session_id}")
    return row


def _meta_settings(meta: rec.SessionMeta) -> LapSettings:
    return LapSettings(
        mode=meta.mode,
        model_id=meta.model_id,
        throttle=meta.throttle,
        teacher_speed_m_s=meta.teacher_speed_m_s,
        artificial_delay_ms=meta.artificial_delay_ms,
    )


SESSION_LAPS_LISTED = 1000  # a session of the paper's size has ~150 laps
MAX_LAPS_LISTED = 5000
LimitQuery = Annotated[
    int, Query(ge=1, le=MAX_LAPS_LISTED, description="list the newest this many laps and infractions")
]


def _session_table(
    row: SessionRow,
    readers: SessionReaders,
    frame_times: FrameTimes,
    tables: TableCache,
    source: EventSource | None,
    limit: int,
) -> LapTable:
    """The session's lap table from its durable events and frames (blocking: run in a thread); derived once
    per (events, frames, source, limit) of the session."""
    with readers.use(row.path) as r, frame_times.use(r) as frames:
        return tables.get(
            (row.path, r.event_count, len(r), source, limit),
            lambda: derive_laps(
                r.events(), initial=_meta_settings(r.meta), frames=frames.at_seq, source=source, limit=limit
            ),
        )


@router.get("/api/sessions/{session_id}/laps", response_model=LapTable)
async def session_laps(
    session_id: str,
    request: Request,
    db: DbDep,
    readers: ReadersDep,
    source: SourceQuery = None,
    limit: LimitQuery = SESSION_LAPS_LISTED,
) -> LapTable:
    """A session's lap table, derived from its stored events: laps with their times, infractions,
    validity and settings, the session's infractions, and mean ± sd, best and best 3 consecutive clean
    laps. The newest `limit` laps are listed; the statistics cover all."""
    row = await asyncio.to_thread(_session_row, db, session_id)
    tables: TableCache = request.app.state.session_laps
    return await asyncio.to_thread(
        _session_table, row, readers, _frame_times(request), tables, _source(source), limit
    )


MIN_SPLIT_LAP_S = 1.0  # each half of a split lap: a cut a hair after the start would make a 0.1 ms best lap


def _known_car(hub: CarHub, car_id: str) -> None:
    if car_id not in hub.cars:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no car {car_id}")


def _placed(hub: CarHub, tracker: LapTracker, car_id: str) -> Placement | None:
    """A connected car's latest frame, where the operator's event goes (409 when the car is not connected)."""
    _known_car(hub, car_id)
    if not hub.cars[car_id].connected:
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {car_id} is not connected")
    return tracker.placement(car_id)


def _event(kind: EventKind, where: Placement | None, *, lap: int, detail: str) -> Event:
    """An operator's event about a car, placed at its latest frame (time, seq, position, boot) when known."""
    placed: dict[str, object] = {}
    if where is not None:
        placed = {"time": where.time, "seq": where.seq, "position": where.position}
        placed["data"] = {"segment": where.segment}
    return Event.model_validate(
        {"kind": kind, "source": EventSource.OPERATOR, "lap": lap, "detail": detail, **placed}
    )


async def _record(hub: CarHub, recorder: Recorder, car_id: str, event: Event) -> None:
    """Record an operator's event about a car: into its session when it records (durable before this
    returns), to the viewers and to the lap tracker."""
    hub.record_event(car_id, event)
    active = recorder.active.get(car_id)
    if active is None:
        return
    try:
        await asyncio.to_thread(active.writer.sync)
    except rec.WriterClosedError:
        pass  # stopped meanwhile: close() synced it
    except OSError as exc:
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, f"event not durable: {exc}") from exc


@router.get("/api/cars/{car_id}/laps", response_model=LapTable)
async def car_laps(
    car_id: str,
    request: Request,
    hub: HubDep,
    source: SourceQuery = None,
    limit: LimitQuery = LIVE_LAPS_LISTED,
) -> LapTable:
    """A car's live lap table: its recording session's laps while it records, else those since it last
    stopped recording (or since the server started). The newest `limit` laps are listed."""
    _known_car(hub, car_id)
    return _tracker(request).table(car_id, _source(source), limit)


@router.post("/api/cars/{car_id}/laps", response_model=LapTable, status_code=status.HTTP_201_CREATED)
async def operator_lap(
    car_id: str, body: OperatorLapCreate, request: Request, hub: HubDep, recorder: RecorderDep
) -> LapTable:
    """The operator's lap: the car crossed the start/finish line now (at its latest frame). Answers the
    car's live table (its `operator` table when no automatic source reports laps)."""
    tracker = _tracker(request)
    where = _placed(hub, tracker, car_id)
    mine = tracker.table(car_id, EventSource.OPERATOR)
    started = mine.crossings.get(EventSource.OPERATOR, 0) > 0
    lap = mine.stats.laps + 1 if started else 0  # the lap this crossing completes (0: the start line)
    await _record(hub, recorder, car_id, _event(EventKind.LAP, where, lap=lap, detail=body.detail))
    return tracker.table(car_id)


@router.post("/api/cars/{car_id}/infractions", response_model=LapTable, status_code=status.HTTP_201_CREATED)
async def operator_infraction(
    car_id: str, body: InfractionCreate, request: Request, hub: HubDep, recorder: RecorderDep
) -> LapTable:
    """The operator's infraction (a wall hit, a cone): now, at the car's latest frame and position, in the
    lap being driven. Answers the car's live table."""
    tracker = _tracker(request)
    where = _placed(hub, tracker, car_id)
    lap = tracker.table(car_id).current_lap
    await _record(hub, recorder, car_id, _event(EventKind.INFRACTION, where, lap=lap, detail=body.detail))
    return tracker.table(car_id)


@router.post("/api/cars/{car_id}/laps/last/reject", response_model=LapTable)
async def reject_last_lap(
    car_id: str, body: LapReject, request: Request, hub: HubDep, recorder: RecorderDep
) -> LapTable:
    """Reject the last lap of the car's table (409 when there is none, or it is rejected already): a
    `lap_reject` event; the lap stays listed with valid false and the reason."""
    _known_car(hub, car_id)
    tracker = _tracker(request)
    table = tracker.table(car_id, _source(body.source))
    if not table.laps or table.source is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {car_id} has no lap to reject")
    last = table.laps[-1]
    if last.reason is not None and last.reason.startswith("rejected"):
        raise HTTPException(status.HTTP_409_CONFLICT, f"lap {last.lap} is rejected already")
    event = Event(
        kind=EventKind.LAP_REJECT,
        source=EventSource.OPERATOR,
        lap=last.lap,
        seq=last.end_seq,
        detail=body.reason or "rejected by the operator",
        data={
            "source": str(table.source),
            **lap_identity(last, tracker.event_segment(car_id, last.event_index)),
        },
    )
    await _record(hub, recorder, car_id, event)
    return tracker.table(car_id, table.source)


@router.post("/api/cars/{car_id}/laps/last/split", response_model=LapTable)
async def split_last_lap(
    car_id: str, body: LapSplit, request: Request, hub: HubDep, recorder: RecorderDep
) -> LapTable:
    """Split the last lap of the car's table in two (a missed crossing) `at_s` seconds after its start
    (default: half its time): a `lap_split` event. 409 without a lap whose start and time are known, 422
    when at_s is not inside the lap."""
    _known_car(hub, car_id)
    tracker = _tracker(request)
    table = tracker.table(car_id, _source(body.source))
    if not table.laps or table.source is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {car_id} has no lap to split")
    last = table.laps[-1]
    if last.start_time is None or last.lap_time_s is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"lap {last.lap}: its start is not known")
    at = body.at_s if body.at_s is not None else last.lap_time_s / 2
    if not MIN_SPLIT_LAP_S <= at <= last.lap_time_s - MIN_SPLIT_LAP_S:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"at_s {at} does not leave two laps of at least {MIN_SPLIT_LAP_S:g} s in lap {last.lap} "
            f"({MIN_SPLIT_LAP_S:g} <= at_s <= {last.lap_time_s - MIN_SPLIT_LAP_S:.3f})",
        )
    event = Event(
        kind=EventKind.LAP_SPLIT,
        source=EventSource.OPERATOR,
        lap=last.lap,
        time=last.start_time + at,
        detail=f"split {at:.3f} s into the lap",
        data={
            "source": str(table.source),
            **lap_identity(last, tracker.event_segment(car_id, last.event_index)),
        },
    )
    await _record(hub, recorder, car_id, event)
    return tracker.table(car_id, table.source)


# ---- erase the last N seconds ---------------------------------------------------------------------------


def _window(
    frames: SessionFrames, seconds: float, end: float | None, segment: str | None
) -> tuple[list[int], str, float]:
    """Indexes of the frames captured in [end - seconds, end] of `segment` (default: up to the last frame,
    in its segment); returns them, the segment and the end."""
    last = frames.last()
    if last is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the session has no frames to erase")
    if end is None:
        end = frames.times[last]
    if segment is None:
        segment = frames.segments[last]
    return frames.in_times(end - seconds, end, segment, closed=True), segment, end


async def _erase(
    row: SessionRow,
    request: Request,
    recorder: Recorder,
    readers: SessionReaders,
    seconds: float,
    *,
    before_event: int | None = None,
    last_infraction: bool = False,
    before_time: float | None = None,
    segment: str | None = None,
) -> ErasePublic:
    """Mark deleted the frames of `seconds` before an event, a capture time or the last frame."""
    active = recorder.active.get(row.car_id)
    if active is not None and active.session_id == row.id:
        with contextlib.suppress(rec.WriterClosedError):  # every frame received so far is in the window
            await asyncio.to_thread(active.writer.sync)
    frame_times = _frame_times(request)

    def plan() -> tuple[list[Event], list[int], int, str, float]:
        with readers.use(row.path) as r, frame_times.use(r) as frames:
            end, seg, what = before_time, segment, "the last frame"
            if before_event is not None or last_infraction:
                events = r.events()
                if last_infraction:
                    hits = [i for i, e in enumerate(events) if e.kind == EventKind.INFRACTION]
                    if not hits:
                        raise HTTPException(status.HTTP_409_CONFLICT, f"session {row.id} has no infraction")
                    index = hits[-1]
                else:
                    assert before_event is not None
                    index = before_event
                if index >= len(events):
                    raise HTTPException(
                        status.HTTP_422_UNPROCESSABLE_CONTENT,
                        f"event {index} is not in the session (it has {len(events)})",
                    )
                ev = events[index]
                if ev.time is None:
                    raise HTTPException(status.HTTP_409_CONFLICT, f"event {index} has no time")
                end, seg, what = ev.time, event_segment(ev), f"{ev.kind} event {index}"
            elif before_time is not None:
                what = f"capture time {before_time}"
            window, seg, end = _window(frames, seconds, end, seg)
            # Only the frames this erase deletes: its ranges are what undoes it, and must not restore frames
            # another mark had deleted.
            indexes = [i for i in window if i not in r.deleted]
            detail = f"erase the {seconds:g} s before {what}"
            marks = rec.mark_events(EventKind.DELETE, indexes, len(r), detail=detail) if indexes else []
            return marks, indexes, len(window) - len(indexes), seg, end

    async with recorder.marks_lock(row.id):  # no other mark between reading the deleted set and this one
        marks, indexes, already, seg, end = await asyncio.to_thread(plan)
        if marks:
            await recorder.add_events(row, marks)

    def counts() -> tuple[int, int]:
        with readers.use(row.path) as r:
            return len(r), deleted_count(row.path, len(r))

    total, deleted = await asyncio.to_thread(counts)
    return ErasePublic(
        session_id=row.id,
        segment=seg,
        from_time=end - seconds,
        to_time=end,
        frames=len(indexes),
        already_deleted=already,
        ranges=[r for m in marks for r in (m.ranges or ())],
        live_frames=total - deleted,
        deleted_frames=deleted,
    )


@router.post("/api/sessions/{session_id}/erase", response_model=ErasePublic)
async def erase_session_frames(
    session_id: str,
    body: SessionErase,
    request: Request,
    db: DbDep,
    readers: ReadersDep,
    recorder: RecorderDep,
) -> ErasePublic:
    """Erase (mark deleted, restorable) the frames captured in the `seconds` before an event (`before_event`,
    e.g. an infraction's index), a capture time, or the session's last frame: a durable `delete` event."""
    row = await asyncio.to_thread(_session_row, db, session_id)
    return await _erase(
        row,
        request,
        recorder,
        readers,
        body.seconds,
        before_event=body.before_event,
        before_time=body.before_time,
        segment=body.segment,
    )


@router.post("/api/cars/{car_id}/erase-last", response_model=ErasePublic)
async def erase_last(
    car_id: str,
    body: EraseLast,
    request: Request,
    hub: HubDep,
    db: DbDep,
    readers: ReadersDep,
    recorder: RecorderDep,
) -> ErasePublic:
    """Erase the last `seconds` (default 5, as Donkey does after a crash) of a recording car: up to its latest
    frame, or up to its session's latest infraction. 409 when the car is not recording."""
    _known_car(hub, car_id)
    active = recorder.active.get(car_id)
    if active is None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {car_id} is not recording")
    row = await asyncio.to_thread(_session_row, db, active.session_id)
    return await _erase(
        row, request, recorder, readers, body.seconds, last_infraction=body.before == "last_infraction"
    )
