"""Donkey tub v2 <-> recorded session: import a tub as a session, export a session as a tub.

Mapping (tub -> session): ``_session_id`` -> segment, ``_index`` -> seq, ``_timestamp_ms`` -> wall and
capture time (Donkey stamps after inference, so this is the best a tub offers), ``user/angle`` ->
steering, ``user/throttle`` -> throttle, ``user/mode`` -> mode (Donkey's local_angle / local become
pilot_steering / pilot), ``pilot/angle``/``pilot/throttle`` -> pilot outputs, ``deleted_indexes`` ->
deletion marks, tub sessions and user metadata -> session notes. Every record is validated as a frame
header, and every image as a whole, decodable JPEG, before anything is written: a bad one fails the import
with a `TubError` naming the record and file (`drivelab tub check` lists them all, `drivelab tub repair`
salvages the rest) rather than being skipped, since a silently skipped frame would change the runs a
dataset is cut into.
Exported tubs carry extra ``drivelab/*`` inputs (segment, seq, capture time, label) so that an exported
session re-imports identically; donkeycar ignores inputs its models do not use."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from drivelab.core.recording import SessionMeta, SessionReader, SessionWriter, mark_deleted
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

# Extra inputs of exported tubs, in manifest order, with their donkey types.
EXTRA_INPUTS = {
    MODE_KEY: "str",
    "pilot/angle": "float",
    "pilot/throttle": "float",
    "drivelab/segment": "str",
    "drivelab/seq": "int",
    "drivelab/capture_time": "float",
    "drivelab/label": "float",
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


def _opt(values: dict[str, Any], key: str) -> float | None:
    v = values.get(key)
    return None if v is None else float(v)


def import_tub(tub_path: str | Path, session_path: str | Path, *, car_id: str = "donkey") -> ImportReport:
    """Write the tub as a new session at `session_path` (deletions kept as marks); raises TubError."""
    tub = read_tub(tub_path)
    created = tub.manifest_metadata.get("created_at")
    meta = SessionMeta(
        session_id=Path(session_path).name,
        car_id=car_id,
        created_at=float(created) if isinstance(created, (int, float)) else time.time(),
        source="tub-import",
        notes={
            "tub": {"path": str(Path(tub_path).resolve()), "metadata": tub.metadata, "sessions": tub.sessions}
        },
    )
    rows = []  # every record is checked before the session is created: a bad tub leaves nothing behind
    last_seq: dict[str, int] = {}
    for r in tub.records:
        v = r.values
        wall = r.timestamp_ms / 1000.0
        capture = v.get("drivelab/capture_time")
        try:
            header = FrameHeader(
                seq=int(v.get("drivelab/seq", r.index)),
                capture_time=float(capture) if capture is not None else wall,
                steering=float(v[ANGLE_KEY]),
                throttle=float(v[THROTTLE_KEY]),
                mode=DONKEY_MODES.get(str(v.get(MODE_KEY, "user")), "user"),
                pilot_steering=_opt(v, "pilot/angle"),
                pilot_throttle=_opt(v, "pilot/throttle"),
                label=_opt(v, "drivelab/label"),
            )
        except (ValidationError, TypeError, ValueError) as exc:
            raise TubError(f"{tub_path}: record {r.index} cannot be stored: {exc}") from exc
        segment = str(v.get("drivelab/segment", r.session_id))
        if segment in last_seq and header.seq <= last_seq[segment]:
            raise TubError(
                f"{tub_path}: record {r.index}: seq {header.seq} is not after {last_seq[segment]} in "
                f"session {segment!r} (records must be in capture order)"
            )
        last_seq[segment] = header.seq
        rows.append((r, header, segment, wall))
    _check_images(tub_path, tub)
    with SessionWriter.create(session_path, meta) as writer:
        for r, header, segment, wall in rows:
            jpeg = tub.jpeg(r) if (tub.path / "images" / r.image).is_file() else b""
            writer.append(header, jpeg, segment=segment, wall_time=wall)
    if tub.deleted:
        mark_deleted(session_path, tub.deleted)
    return ImportReport(Path(session_path), len(tub.records), sorted(tub.deleted), tub.sessions)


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
        meta, deleted = reader.meta, sorted(reader.deleted)
    if any(not r.jpeg for r in records if r.index not in reader.deleted):
        raise TubError(f"{session_path}: a kept frame has no image, so it cannot be exported")
    ids = _session_ids(list(dict.fromkeys(r.segment for r in records)), meta.created_at)
    rows = [
        TubRow(
            session_id=ids[r.segment],
            timestamp_ms=round(r.wall_time * 1000),
            values={
                ANGLE_KEY: r.steering,
                THROTTLE_KEY: r.throttle,
                MODE_KEY: r.mode,
                "pilot/angle": r.pilot_steering,
                "pilot/throttle": r.pilot_throttle,
                "drivelab/segment": r.segment,
                "drivelab/seq": r.seq,
                "drivelab/capture_time": r.capture_time,
                "drivelab/label": r.label,
            },
            jpeg=r.jpeg,
        )
        for r in records
    ]
    inputs = [IMAGE_KEY, ANGLE_KEY, THROTTLE_KEY, *EXTRA_INPUTS]
    types = ["image_array", "float", "float", *EXTRA_INPUTS.values()]
    tub_notes = meta.notes.get("tub", {}) if isinstance(meta.notes.get("tub"), dict) else {}
    metadata = dict(tub_notes.get("metadata", {}))
    layout = TubLayout(
        inputs=inputs, types=types, metadata=metadata, max_len=max_len, created_at=meta.created_at
    )
    return write_tub(tub_path, rows, layout, deleted)
