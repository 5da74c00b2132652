"""Recording sessions: start/stop, list, read frames, telemetry and events, mark frames, delete, restore."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status

from drivelab.core import recording as rec
from drivelab.core.events import Event, EventKind, EventSource, to_ranges
from drivelab.core.recording import SessionLabels
from server.db import DELETED, SessionRow
from server.deps import DbDep, HubDep, Operator, ReadersDep, RecorderDep
from server.frame_times import FrameTimes
from server.mark_counts import deleted_count
from server.models import (
    ERROR_RESPONSES,
    EventPage,
    EventPublic,
    FrameMarks,
    FrameMarksPublic,
    FramePage,
    SessionCreate,
    SessionPublic,
    SessionUpdate,
    SpeedLabel,
    Tag,
    TrashPurge,
    TrashPurged,
    frame_public,
)
from server.recorder import AlreadyRecording, NotRecording, SessionBusy, SessionMissing

router = APIRouter(
    prefix="/api/sessions", tags=["sessions"], dependencies=Operator, responses=ERROR_RESPONSES
)


def _row(db: DbDep, session_id: str, *, deleted_ok: bool = False) -> SessionRow:
    row = db.get_session(session_id)
    if row is None or (row.status == DELETED and not deleted_ok):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {session_id}")
    return row


def _public(row: SessionRow, recorder: RecorderDep) -> SessionPublic:
    """The row's public view with live and deleted frame counts (reads the session's marks: a thread's)."""
    active = recorder.active.get(row.car_id)
    frames = active.frames if active is not None and active.session_id == row.id else row.frame_count
    return SessionPublic.from_row(row, frame_count=frames, deleted_frames=deleted_count(row.path, frames))


@router.post("", response_model=SessionPublic, status_code=status.HTTP_201_CREATED)
async def start_session(body: SessionCreate, hub: HubDep, recorder: RecorderDep) -> SessionPublic:
    """Start recording a connected car: every frame from now on is stored and acked once durable."""
    link = hub.cars.get(body.car_id)
    if link is None or not link.connected:
        raise HTTPException(status.HTTP_409_CONFLICT, f"car {body.car_id} is not connected")
    labels = SessionLabels(
        name=body.name, notes=body.notes, tags=tuple(body.tags), speed_label=body.speed_label
    )
    try:
        row = await recorder.start(body.car_id, link.state, track=link.track, labels=labels)
    except AlreadyRecording as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    hub.notify_recording(body.car_id, row.id, True)
    return SessionPublic.from_row(row)


@router.post("/trash/purge", response_model=TrashPurged)
async def purge_trash(body: TrashPurge, recorder: RecorderDep) -> TrashPurged:
    """Delete trashed sessions for good (their folders and rows): all, or those named, if old enough.
    Sessions not in the trash are left alone. This cannot be undone."""
    ids = await asyncio.to_thread(recorder.purge, body.session_ids, body.older_than_s)
    return TrashPurged(purged=ids)


@router.post("/{session_id}/stop", response_model=SessionPublic)
async def stop_session(session_id: str, hub: HubDep, recorder: RecorderDep) -> SessionPublic:
    """Commit and close a recording."""
    try:
        row = await recorder.stop_session(session_id)
    except SessionMissing as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    except NotRecording as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    hub.notify_recording(row.car_id, row.id, False)
    return await asyncio.to_thread(_public, row, recorder)


@router.get("", response_model=list[SessionPublic])
def list_sessions(
    db: DbDep,
    recorder: RecorderDep,
    car_id: str | None = None,
    include_deleted: bool = False,
    tag: Annotated[
        list[Tag] | None, Query(description="only sessions carrying every one of these tags (repeat it)")
    ] = None,
    speed_label: Annotated[SpeedLabel | None, Query(description="only sessions of this speed label")] = None,
) -> list[SessionPublic]:
    """Sessions, newest first; filtered by car, tags (all of them) and speed label."""
    rows = db.list_sessions(
        car_id=car_id, include_deleted=include_deleted, tags=tag or (), speed_label=speed_label
    )
    return [_public(r, recorder) for r in rows]


@router.get("/{session_id}", response_model=SessionPublic)
def get_session(session_id: str, db: DbDep, recorder: RecorderDep) -> SessionPublic:
    return _public(_row(db, session_id, deleted_ok=True), recorder)


@router.patch("/{session_id}", response_model=SessionPublic)
async def edit_session(session_id: str, body: SessionUpdate, recorder: RecorderDep) -> SessionPublic:
    """Edit the operator's metadata (name, notes, tags, speed label) of a session, recording or not:
    session.json is replaced atomically, then the database row. Fields left out keep their value."""
    try:
        row = await recorder.edit_meta(session_id, **body.changes())
    except SessionMissing as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    return await asyncio.to_thread(_public, row, recorder)


@contextmanager
def _reader(db: DbDep, readers: ReadersDep, session_id: str) -> Iterator[rec.SessionReader]:
    """The session's reader, leased for this request."""
    row = _row(db, session_id)
    with ExitStack() as stack:
        try:
            reader = stack.enter_context(readers.use(row.path))
        except rec.RecordingError as exc:
            detail = f"session {session_id}: {exc}"
            raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, detail) from exc
        yield reader


@router.get("/{session_id}/frames", response_model=FramePage)
def list_frames(
    session_id: str,
    db: DbDep,
    readers: ReadersDep,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 500,
) -> FramePage:
    """Telemetry rows of the durable frames [offset, offset+limit)."""
    with _reader(db, readers, session_id) as r:
        n = len(r)
        indexes = range(offset, min(n, offset + limit))
        frames = [frame_public(r.record(i, with_jpeg=False), i in r.deleted) for i in indexes]
    return FramePage(session_id=session_id, total=n, offset=offset, frames=frames)


@router.get(
    "/{session_id}/frames/{index}.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "the JPEG exactly as the car sent it"}},
)
def frame_jpeg(
    session_id: str, index: Annotated[int, Path(ge=0)], db: DbDep, readers: ReadersDep
) -> Response:
    """One stored frame's JPEG; the index counts from 0 (a negative one would wrap to the last frames)."""
    with _reader(db, readers, session_id) as r:
        try:
            data = r.jpeg(index)
        except IndexError as exc:
            raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
    return Response(data, media_type="image/jpeg")


@router.get("/{session_id}/events", response_model=EventPage)
def list_events(
    session_id: str,
    db: DbDep,
    readers: ReadersDep,
    kind: Annotated[
        list[EventKind] | None, Query(description="only these kinds (repeat the parameter)")
    ] = None,
    source: Annotated[list[EventSource] | None, Query(description="only these sources")] = None,
    seq_from: Annotated[
        int | None, Query(ge=0, description="frame seq >= this (events without seq excluded)")
    ] = None,
    seq_to: Annotated[
        int | None, Query(ge=0, description="frame seq <= this (events without seq excluded)")
    ] = None,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
) -> EventPage:
    """The session's durable events in stored order: laps, infractions, marks, deletions, commands, ..."""
    with _reader(db, readers, session_id) as r:
        events = r.events()
    kinds, sources = set(kind or ()), set(source or ())
    matching = [
        (i, e)
        for i, e in enumerate(events)
        if (not kinds or e.kind in kinds)
        and (not sources or e.source in sources)
        and (seq_from is None or (e.seq is not None and e.seq >= seq_from))
        and (seq_to is None or (e.seq is not None and e.seq <= seq_to))
    ]
    page = [EventPublic(**e.model_dump(), index=i) for i, e in matching[offset : offset + limit]]
    return EventPage(session_id=session_id, total=len(matching), offset=offset, events=page)


@router.post("/{session_id}/frames/delete", response_model=FrameMarksPublic)
async def delete_frames(
    session_id: str,
    body: FrameMarks,
    request: Request,
    db: DbDep,
    readers: ReadersDep,
    recorder: RecorderDep,
) -> FrameMarksPublic:
    """Mark frames deleted (restorable: the data stays; POST .../frames/restore undoes it) by index, index
    range or capture-time range. The mark is a durable `delete` event of the session when this answers."""
    return await _marks(
        EventKind.DELETE, session_id, body, request.app.state.frame_times, db, readers, recorder
    )


@router.post("/{session_id}/frames/restore", response_model=FrameMarksPublic)
async def restore_frames(
    session_id: str,
    body: FrameMarks,
    request: Request,
    db: DbDep,
    readers: ReadersDep,
    recorder: RecorderDep,
) -> FrameMarksPublic:
    """Take deletion marks back (a durable `restore` event), by index, index range or capture-time range."""
    return await _marks(
        EventKind.RESTORE, session_id, body, request.app.state.frame_times, db, readers, recorder
    )


async def _marks(
    kind: EventKind,
    session_id: str,
    body: FrameMarks,
    frame_times: FrameTimes,
    db: DbDep,
    readers: ReadersDep,
    recorder: RecorderDep,
) -> FrameMarksPublic:
    row = await asyncio.to_thread(_row, db, session_id)

    def events() -> list[Event]:
        with _reader(db, readers, session_id) as r:
            ranges = list(body.ranges)
            if body.time_ranges:  # capture times (car clock), never frame indexes: see server.frame_times
                with frame_times.use(r) as frames:
                    timed = [frames.in_times(a, b, body.segment) for a, b in body.time_ranges]
                ranges += to_ranges(i for span in timed for i in span)
                if not ranges and not body.indexes:
                    return []  # no frame was captured in those times: nothing to mark
            times = ", ".join(f"[{a}, {b})" for a, b in body.time_ranges)
            detail = f"capture times {times}" if times else ""
            return rec.mark_events(kind, body.indexes, len(r), ranges=ranges, detail=detail[:1000])

    async with recorder.marks_lock(row.id):  # in order with erases, which read the deleted set first
        marks = await asyncio.to_thread(events)
        if marks:
            await recorder.add_events(row, marks)

    def deleted() -> list[int]:
        with _reader(db, readers, session_id) as r:
            return sorted(r.deleted)

    return FrameMarksPublic(session_id=session_id, deleted=await asyncio.to_thread(deleted))


@router.delete("/{session_id}", response_model=SessionPublic)
def delete_session(
    session_id: str,
    db: DbDep,
    recorder: RecorderDep,
    readers: ReadersDep,
    confirm: Annotated[str | None, Query(description="must repeat the session id")] = None,
) -> SessionPublic:
    """Delete a whole session: atomic move to trash, restorable with POST /api/sessions/{id}/restore."""
    if confirm != session_id:
        raise HTTPException(status.HTTP_400_BAD_REQUEST, f"confirm with ?confirm={session_id}")
    row = _row(db, session_id)
    readers.forget(row.path)
    try:
        return _public(recorder.delete_session(session_id), recorder)
    except SessionBusy as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except SessionMissing as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc


@router.post("/{session_id}/restore", response_model=SessionPublic)
def restore_session(session_id: str, recorder: RecorderDep) -> SessionPublic:
    """Bring a deleted session back from trash."""
    try:
        return _public(recorder.restore_session(session_id), recorder)
    except SessionMissing as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from exc
