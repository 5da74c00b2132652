"""Donkey tub v2 <-> recorded session: import a tub as a session, export a session as a tub.

Mapping (tub -> session): ``_session_id`` -> segment, ``_index`` -> seq, ``_timestamp_ms`` -> wall and
capture time (Donkey stamps after inference, so this is the best a tub offers), ``user/angle`` ->
steering, ``user/throttle`` -> throttle, ``user/mode`` -> mode (Donkey's local_angle / local become
pilot_steering / pilot), ``pilot/angle``/``pilot/throttle`` -> pilot outputs, ``deleted_indexes`` ->
deletion marks, tub sessions and user metadata -> session provenance. Every record is validated as a frame
header, and every image as a whole, decodable JPEG, before anything is written: a bad one fails the import
with a `TubError` naming the record and file (`drivelab tub check` lists them all, `drivelab tub repair`
salvages the rest) rather than being skipped, since a silently skipped frame would change the runs a
dataset is cut into.
Exported tubs carry every other frame field as a ``drivelab/<field>`` input (derived from the frame schema:
segment, seq, capture time, label, compute and latency, speed, pose, battery voltage, ...) and the
session's events in ``drivelab_events.jsonl`` beside the catalogs, so an exported session re-imports
identically; donkeycar ignores inputs its models do not use and files it does not know."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from drivelab.core.events import Event, EventKind, StoredEvent
from drivelab.core.recording import FRAME_COLUMNS, SessionMeta, SessionReader, SessionWriter, mark_deleted
from drivelab.core.wire import FrameHeader, Mode
from trainer.errors import TubError
from trainer.jpeg import decode_rgb
from trainer.tub import (
    ANGLE_KEY,
    IMAGE_KEY,
    MODE_KEY,
    SESSION_ID_RE,
    THROTTLE_KEY,
    Tub,
    TubLayout,
    TubRow,
    read_tub,
    write_tub,
)

# Donkey's drive modes as ours; our own names (in tubs we exported) pass through.
DONKEY_MODES: dict[str, Mode] = {
    "user": "user",
    "local_angle": "pilot_steering",
    "local": "pilot",
    "teacher": "teacher",
    "pilot_steering": "pilot_steering",
    "pilot": "pilot",
}

# The frame fields Donkey knows, under Donkey's keys. Every other StoredFrame field travels as
# "drivelab/<field>" (derived from the schema, so a field added to the frame header exports and re-imports
# with no change here); wall_time is the tub's own _timestamp_ms.
DONKEY_KEYS: dict[str, str] = {
    "steering": ANGLE_KEY,
    "throttle": THROTTLE_KEY,
    "mode": MODE_KEY,
    "pilot_steering": "pilot/angle",
    "pilot_throttle": "pilot/throttle",
}
_NOT_EXPORTED = ("type", "wall_time")
_DONKEY_TYPES = {"float": "float", "int": "int", "pose": "vector", "object": "str"}
# The session's events (laps, infractions, commands, ...) beside the catalogs: donkeycar ignores the file.
EVENTS_FILE = "drivelab_events.jsonl"


def tub_key(field: str) -> str:
    """The tub input key of a StoredFrame field."""
    return DONKEY_KEYS.get(field, f"drivelab/{field}")


def exported_inputs() -> dict[str, str]:
    """Tub input key -> donkey type of every exported frame field beside the image, angle and throttle."""
    return {
        tub_key(f): _DONKEY_TYPES[kind]
        for f, kind in FRAME_COLUMNS.items()
        if f not in _NOT_EXPORTED and tub_key(f) not in (ANGLE_KEY, THROTTLE_KEY)
    }


@dataclass(frozen=True)
class ImportReport:
    """What a tub import wrote."""

    session_path: Path
    records: int
    deleted: list[int]
    sessions: list[str]

    def to_json(self) -> dict[str, Any]:
        return {
            "session_path": str(self.session_path),
            "records": self.records,
            "deleted": self.deleted,
            "sessions": self.sessions,
        }


def import_tub(tub_path: str | Path, session_path: str | Path, *, car_id: str = "donkey") -> ImportReport:
    """Write the tub as a new session at `session_path` (deletions kept as marks); raises TubError."""
    tub = read_tub(tub_path)
    created = tub.manifest_metadata.get("created_at")
    meta = SessionMeta(
        session_id=Path(session_path).name,
        car_id=car_id,
        created_at=float(created) if isinstance(created, (int, float)) else time.time(),
        source="tub-import",
        provenance={
            "tub": {"path": str(Path(tub_path).resolve()), "metadata": tub.metadata, "sessions": tub.sessions}
        },
    )
    rows = []  # every record is checked before the session is created: a bad tub leaves nothing behind
    last_seq: dict[str, int] = {}
    for r in tub.records:
        v = r.values
        wall = r.timestamp_ms / 1000.0
        fields = {
            f: v[tub_key(f)]
            for f in FrameHeader.model_fields
            if f != "type" and v.get(tub_key(f)) is not None
        }
        fields.setdefault("seq", r.index)  # a tub written by donkeycar: its index, its timestamp
        fields.setdefault("capture_time", wall)
        fields["mode"] = DONKEY_MODES.get(str(v.get(MODE_KEY, "user")), "user")
        try:
            header = FrameHeader.model_validate(fields)
        except (ValidationError, TypeError, ValueError) as exc:
            raise TubError(f"{tub_path}: record {r.index} cannot be stored: {exc}") from exc
        segment = str(v.get(tub_key("segment"), r.session_id))
        if segment in last_seq and header.seq <= last_seq[segment]:
            raise TubError(
                f"{tub_path}: record {r.index}: seq {header.seq} is not after {last_seq[segment]} in "
                f"session {segment!r} (records must be in capture order)"
            )
        last_seq[segment] = header.seq
        rows.append((r, header, segment, wall))
    _check_images(tub_path, tub)
    events = _read_events(Path(tub_path))
    with SessionWriter.create(session_path, meta) as writer:
        for r, header, segment, wall in rows:
            jpeg = tub.jpeg(r) if (tub.path / "images" / r.image).is_file() else b""
            writer.append(header, jpeg, segment=segment, wall_time=wall)
        for ev in events:
            writer.append_event(
                Event.model_validate(ev.model_dump(exclude={"wall_time", "segment"})),
                wall_time=ev.wall_time,
                segment=ev.segment,
            )
    if tub.deleted:
        mark_deleted(session_path, tub.deleted)
    return ImportReport(Path(session_path), len(tub.records), sorted(tub.deleted), tub.sessions)


def _read_events(tub_path: Path) -> list[StoredEvent]:
    """The events a drivelab export put beside the catalogs (none for a tub donkeycar wrote)."""
    path = tub_path / EVENTS_FILE
    if not path.is_file():
        return []
    events = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        try:
            events.append(StoredEvent.model_validate_json(line))
        except ValidationError as exc:
            raise TubError(
                f"{path}:{n}: not a session event: {exc.errors(include_url=False)[0]['msg']}"
            ) from exc
    return events


def _check_images(tub_path: str | Path, tub: Tub) -> None:
    """Raise TubError naming every record whose image is not a whole JPEG (a deleted one may have none)."""
    bad = []
    for r in tub.records:
        image = tub.path / "images" / r.image
        if r.index in tub.deleted and not image.is_file():
            continue
        problem = decode_rgb(tub.jpeg(r))[1]
        if problem is not None:
            bad.append(f"record {r.index} ({image}): {problem}")
    if bad:
        more = f"; and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise TubError(
            f"{tub_path}: {len(bad)} image(s) are not whole JPEGs: {'; '.join(bad[:5])}{more}. "
            "`drivelab tub check` lists every problem; `drivelab tub repair TUB --out NEW` salvages the rest"
        )


def _session_ids(segments: list[str], created_at: float) -> dict[str, str]:
    """Keep Donkey-style segment names; otherwise number the segments 'YY-MM-DD_N' in order of appearance."""
    if all(SESSION_ID_RE.match(s) for s in segments):
        return {s: s for s in segments}
    date = time.strftime("%y-%m-%d", time.localtime(created_at))
    return {s: f"{date}_{n}" for n, s in enumerate(segments)}


def export_session(session_path: str | Path, tub_path: str | Path, *, max_len: int = 1000) -> Path:
    """Write a session as a Donkey tub v2 folder (deletion marks -> deleted_indexes); returns its path."""
    with SessionReader(session_path) as reader:
        records = list(reader)
        meta, deleted, events = reader.meta, sorted(reader.deleted), reader.events()
    if any(not r.jpeg for r in records if r.index not in reader.deleted):
        raise TubError(f"{session_path}: a kept frame has no image, so it cannot be exported")
    ids = _session_ids(list(dict.fromkeys(r.segment for r in records)), meta.created_at)
    rows = [
        TubRow(
            session_id=ids[r.segment],
            timestamp_ms=round(r.wall_time * 1000),
            values={
                tub_key(f): (list(value) if isinstance(value, tuple) else value)
                for f in FRAME_COLUMNS
                if f not in _NOT_EXPORTED and (value := getattr(r, f)) is not None
            },
            jpeg=r.jpeg,
        )
        for r in records
    ]
    extra = exported_inputs()
    inputs = [IMAGE_KEY, ANGLE_KEY, THROTTLE_KEY, *extra]
    types = ["image_array", "float", "float", *extra.values()]
    tub_notes = meta.provenance.get("tub", {}) if isinstance(meta.provenance.get("tub"), dict) else {}
    metadata = dict(tub_notes.get("metadata", {}))
    layout = TubLayout(
        inputs=inputs, types=types, metadata=metadata, max_len=max_len, created_at=meta.created_at
    )
    out = write_tub(tub_path, rows, layout, deleted)
    marks = (EventKind.DELETE, EventKind.RESTORE)  # the tub's deleted_indexes hold their outcome
    lines = [e.model_dump_json(exclude_none=True) + "\n" for e in events if e.kind not in marks]
    if lines:
        (out / EVENTS_FILE).write_text("".join(lines), encoding="utf-8")
    return out
