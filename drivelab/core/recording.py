"""The on-disk recording session format: one writer and one reader side by side (nobody else parses it).

A session is a folder::

    session.json          SessionMeta, written atomically (tmp + fsync + rename)
    frames-00000.dlrec    append-only data files of frame records; a new file every `file_bytes`
    events.dlrec          append-only event records: laps, infractions, marks, deletions, commands, ...
    deleted.json          format 1 only: deletion marks {"deleted": [...]}, read as the initial set

Each record is ``RECORD_PREFIX`` (magic, header length, payload length, CRC-32) + UTF-8 JSON header + the
payload: for a frame the JPEG bytes exactly as received, for an event nothing. The CRC covers both lengths,
the header and the payload, so a torn or zero-filled tail after ``kill -9`` or a power cut is recognised
and ignored by the reader and truncated when a writer reopens the session; a damaged record in the middle
of a file (a flipped bit) is skipped by resyncing to the next valid record, reported, and never truncated
(``check_session`` / ``repair_session`` report and salvage a damaged session). ``SessionWriter.sync()`` makes
everything appended so far durable (write + fdatasync, frames and events), which lets a server commit a
whole batch with one fsync per file and then acknowledge it.

One record schema: a frame's JSON header is the car's `wire.FrameHeader` as validated on the wire plus the
server's `segment` (car boot) and `wall_time` — `StoredFrame`, a subclass, so a field added to the header
is stored, read and served with no other change. An event is `events.StoredEvent`. Deletion marks are
`delete` / `restore` events; the deleted set is derived by replaying them, so concurrent marks cannot lose
each other (each is one appended record). Format versions: see docs/recording-format.md.

Errors::

    drivelab.core.errors.DrivelabError
    └── RecordingError              500
        ├── SessionExistsError      409  create() on a folder that already holds a session
        ├── SessionNotFoundError    404  no session.json where one was expected
        ├── InvalidRecordError      422  a value that cannot be stored (seq not increasing, bad index, ...)
        └── WriterClosedError       500  append/sync after close()
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import struct
import tempfile
import threading
import time
import zlib
from array import array
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from types import TracebackType, UnionType
from typing import Annotated, Any, NamedTuple, Union, get_args, get_origin

import numpy as np
from pydantic import Field, ValidationError

from drivelab.core.errors import DrivelabError
from drivelab.core.events import (
    Event,
    EventKind,
    EventSource,
    Range,
    StoredEvent,
    chunk_ranges,
    merge_ranges,
    to_ranges,
)
from drivelab.core.wire import FrameHeader

# 1: the first landing (frames only, deletion marks in deleted.json). 2: + events.dlrec, deletion marks as
# events, frame headers are StoredFrame (with "type"). 3: frames may carry battery_v. 4: session.json carries
# name, notes (text), tags, speed_label, teacher_speed_m_s, pipelined and track; the former "notes" object is
# "provenance"; events may be lap_reject / lap_split. 5: frames may carry frame_age_ms; events may be turn
# (the simulator's per-turn excursion margins). A reader reads every version up to its own and refuses newer
# ones (their records may hold fields or event kinds it does not know).
FORMAT_VERSION = 5
META_FILE = "session.json"
DELETED_FILE = "deleted.json"
EVENTS_FILE = "events.dlrec"
DATA_GLOB = "frames-*.dlrec"
RECORD_MAGIC = b"DLR1"
# magic, header length, payload length, CRC-32 of (lengths + header + payload); little-endian.
RECORD_PREFIX = struct.Struct("<4sIII")
MAX_HEADER_BYTES = 64 * 1024
MAX_JPEG_BYTES = 16 * 1024 * 1024
DEFAULT_FILE_BYTES = 512 * 1024 * 1024
_LENGTHS = struct.Struct("<II")


class RecordingError(DrivelabError):
    """Base of every recording-format error."""


class SessionExistsError(RecordingError):
    """The target folder already holds a session."""

    http_status = 409


class SessionNotFoundError(RecordingError):
    """The folder holds no session (no session.json)."""

    http_status = 404


class InvalidRecordError(RecordingError, ValueError):
    """A value that the format cannot store."""

    http_status = 422


class WriterClosedError(RecordingError):
    """The writer was used after close()."""


Segment = Annotated[str, Field(min_length=1, max_length=128)]


class StoredFrame(FrameHeader):
    """A frame as stored: the car's header exactly as validated on the wire, plus the server's facts."""

    segment: Segment  # contiguous-capture segment: car boot id (live) or tub _session_id (import)
    wall_time: Annotated[float, Field(ge=-1e12, le=1e12)]  # unix seconds of capture (car clock + offset)


class FrameRecord(StoredFrame):
    """One stored frame read back: its position in the session, the stored fields and the JPEG."""

    index: int  # position in the session, 0..n-1
    jpeg: bytes = Field(default=b"", repr=False)  # exactly as received; b"" when read without it


def _column_kind(annotation: Any) -> str:
    """How telemetry() stores a StoredFrame field: 'float', 'int', 'pose' (a tuple) or 'object'."""
    options = get_args(annotation) if get_origin(annotation) in (Union, UnionType) else (annotation,)
    base = [get_args(a)[0] if get_origin(a) is Annotated else a for a in options if a is not type(None)]
    if any(get_origin(b) is tuple for b in base):
        return "pose"
    if all(b is float for b in base):
        return "float"
    if all(b is int for b in base):
        return "int"
    return "object"


# Column kinds of the stored fields, derived from the one schema (the literal "type" is left out).
FRAME_COLUMNS: dict[str, str] = {
    name: _column_kind(f.annotation) for name, f in StoredFrame.model_fields.items() if name != "type"
}


# What an operator may write into a session's metadata (REST, the CLI, headless recording), checked wherever
# a SessionMeta is built or read. Tags and speed labels are short identifiers so they can be matched exactly
# (`GET /api/sessions?tag=slow`, `drivelab train --tag slow`); docs/metadata.md is the how-to.
TAG_PATTERN = r"^[a-z0-9][a-z0-9_.:-]{0,31}$"  # lowercase: "Slow" and "slow" would be two tags otherwise
MAX_TAGS = 16
MAX_ID_CHARS = 200  # ids, mode, model id and track name in session.json
MAX_NAME_CHARS = 120
MAX_NOTES_CHARS = 10_000
# The speed labels the paper's tables use; any other label of TAG_PATTERN ("1.2mps", "fast-battery-low") is
# accepted too: `drivelab evaluate` groups runs by whatever label their data had.
SPEED_LABELS: tuple[str, ...] = ("slow", "medium", "fast")
_TAG_RE = re.compile(TAG_PATTERN)
_CONTROL_RE = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # tab and newline are text; other controls are not


def check_tag(value: Any, what: str = "tag") -> str:
    """A tag or speed label as stored, or ValueError saying what is wrong with it."""
    if not isinstance(value, str) or not _TAG_RE.fullmatch(value):
        raise ValueError(
            f"{what} {value!r}: 1-32 characters, lowercase letters, digits and - _ . : (starting with a "
            "letter or digit)"
        )
    return value


def check_tags(values: Iterable[Any]) -> tuple[str, ...]:
    """Tags as stored: each checked, duplicates refused, at most MAX_TAGS (order kept)."""
    if isinstance(values, str):
        raise ValueError("tags is a list of tags, not one string")
    tags = tuple(check_tag(v) for v in values)
    if len(set(tags)) != len(tags):
        raise ValueError(f"tags {list(tags)} lists a tag twice")
    if len(tags) > MAX_TAGS:
        raise ValueError(f"at most {MAX_TAGS} tags, got {len(tags)}")
    return tags


def check_text(value: Any, what: str, max_chars: int, *, one_line: bool = False) -> str:
    """Free text as stored: a string of at most max_chars, without control characters."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be text, got {type(value).__name__}")
    if len(value) > max_chars:
        raise ValueError(f"{what}: at most {max_chars} characters, got {len(value)}")
    if _CONTROL_RE.search(value) or (one_line and ("\n" in value or "\t" in value)):
        raise ValueError(f"{what}: no control characters{' or line breaks' if one_line else ''}")
    return value


def check_labels(name: Any, notes: Any, tags: Iterable[Any], speed_label: Any) -> None:
    """The operator's metadata of a session (name, notes, tags, speed label); ValueError names the field."""
    check_tags(tags)
    if speed_label is not None:
        check_tag(speed_label, "speed label")
    if name is not None:
        check_text(name, "name", MAX_NAME_CHARS, one_line=True)
    check_text(notes, "notes", MAX_NOTES_CHARS)


@dataclass(frozen=True)
class SessionMeta:
    """Session metadata, stored as session.json: the durable truth that travels with the folder (the
    server's database mirrors it for queries).

    The settings in force when recording started (mode, model, throttle, teacher speed, delay, pipelined,
    track) are facts of the car; name, notes, tags and speed label are the operator's and may be edited
    later (`update_meta`). `provenance` holds machine-written facts about where the data came from (a tub
    import's manifest, a repair); before format 4 it was called `notes`."""

    session_id: str
    car_id: str
    created_at: float  # unix seconds
    source: str  # "live" | "tub-import" | "sim"
    mode: str | None = None
    model_id: str | None = None
    throttle: float | None = None
    artificial_delay_ms: float | None = None
    teacher_speed_m_s: float | None = None  # the simulator teacher's target speed, when it had one
    pipelined: bool | None = None  # commands in a delay line at full frame rate (None: not known)
    track: str | None = None  # the track the car said it drives (the simulator's track name)
    name: str | None = None  # a short title (one line)
    notes: str = ""  # the operator's free text
    tags: tuple[str, ...] = ()  # see TAG_PATTERN
    speed_label: str | None = None  # e.g. "slow", "fast" (SPEED_LABELS, or any label of TAG_PATTERN)
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_labels(self.name, self.notes, self.tags, self.speed_label)
        if self.pipelined is not None and not isinstance(self.pipelined, bool):
            raise ValueError(f"pipelined must be true, false or null, got {self.pipelined!r}")
        for field_name in ("session_id", "car_id", "source"):
            check_text(getattr(self, field_name), field_name, MAX_ID_CHARS, one_line=True)
        for field_name in ("mode", "model_id", "track"):
            value = getattr(self, field_name)
            if value is not None:
                check_text(value, field_name, MAX_ID_CHARS, one_line=True)
        limits = {
            "created_at": (0.0, 1e11),
            "throttle": (-1.0, 1.0),
            "artificial_delay_ms": (0.0, 600_000.0),
            "teacher_speed_m_s": (0.0, 100.0),
        }
        for field_name, (low, high) in limits.items():
            value = getattr(self, field_name)
            if value is None and field_name != "created_at":
                continue
            if not (isinstance(value, float | int) and not isinstance(value, bool) and low <= value <= high):
                raise ValueError(f"{field_name} must be a number in [{low:g}, {high:g}], got {value!r}")
        if not isinstance(self.provenance, dict):
            raise ValueError(f"provenance must be an object, got {type(self.provenance).__name__}")

    def to_json(self) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, **asdict(self), "tags": list(self.tags)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SessionMeta:
        """Parse session.json content; raises RecordingError on missing or ill-typed fields."""
        version = data.get("format_version", 1)
        if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
            raise RecordingError(
                f"session format {version!r}: this drivelab reads formats 1 to {FORMAT_VERSION} "
                "(a newer drivelab wrote it?)"
            )
        try:
            if version < 4:  # the machine-written facts were "notes" (an object); there was no free text
                provenance, notes = data.get("notes") or {}, ""
            else:
                provenance, notes = data.get("provenance") or {}, data.get("notes", "")
            tags = data.get("tags") or []
            if not isinstance(tags, list):
                raise TypeError(f"tags must be a list, got {type(tags).__name__}")
            name, speed_label, track = data.get("name"), data.get("speed_label"), data.get("track")
            return cls(
                session_id=data["session_id"],
                car_id=data["car_id"],
                created_at=data["created_at"],
                source=data["source"],
                mode=data.get("mode"),
                model_id=data.get("model_id"),
                throttle=_opt_float(data.get("throttle")),
                artificial_delay_ms=_opt_float(data.get("artificial_delay_ms")),
                teacher_speed_m_s=_opt_float(data.get("teacher_speed_m_s")),
                pipelined=data.get("pipelined"),
                track=track,
                name=name,
                notes=notes,
                tags=tuple(tags),
                speed_label=speed_label,
                provenance=provenance if isinstance(provenance, dict) else _not_an_object(provenance),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"invalid session.json: {exc}") from exc


@dataclass(frozen=True)
class SessionLabels:
    """The operator's metadata of a new session (name, notes, tags, speed label), checked by the rules
    SessionMeta applies, so a bad label is refused before anything is recorded; ValueError names the field."""

    name: str | None = None
    notes: str = ""
    tags: tuple[str, ...] = ()
    speed_label: str | None = None

    def __post_init__(self) -> None:
        check_labels(self.name, self.notes, self.tags, self.speed_label)


def _not_an_object(value: Any) -> dict[str, Any]:
    raise TypeError(f"provenance must be an object, got {type(value).__name__}")


def _opt_float(v: Any) -> float | None:
    """A JSON number (or null) as a float; "0.3", true and NaN are refused (ValueError)."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, float | int) or not math.isfinite(v):
        raise ValueError(f"expected a finite number or null, got {v!r}")
    return float(v)


def _atomic_write_json(path: Path, data: Any) -> None:
    """Write JSON via tmp + fsync + rename + dir fsync: readers see the old or the new file, never half.

    The temporary file has a unique name (mkstemp), so two writers never write into each other's."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with open(fd, "wb") as f:
            f.write(json.dumps(data, indent=1, sort_keys=True).encode())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    """fsync a directory: a rename or a new file in it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_fdatasync = getattr(os, "fdatasync", os.fsync)


def _data_files(path: Path) -> list[Path]:
    return sorted(path.glob(DATA_GLOB))


def _open_append(path: Path) -> int:
    return os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)


def _data_name(n: int) -> str:
    return f"frames-{n:05d}.dlrec"


def _pack(header: dict[str, Any], payload: bytes = b"") -> bytes:
    """One record: prefix + compact JSON header + payload."""
    try:  # UTF-8, not \u escapes: a lone surrogate (which no reader accepts back) fails here, not on read
        hb = json.dumps(header, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode()
    except UnicodeEncodeError as exc:
        raise InvalidRecordError(f"a text field is not valid Unicode: {exc.reason}") from None
    if len(hb) > MAX_HEADER_BYTES:
        raise InvalidRecordError(f"header of {len(hb)} bytes exceeds {MAX_HEADER_BYTES}")
    lengths = _LENGTHS.pack(len(hb), len(payload))
    crc = zlib.crc32(payload, zlib.crc32(hb, zlib.crc32(lengths)))
    return RECORD_MAGIC + lengths + crc.to_bytes(4, "little") + hb + payload


# One lock per events file, shared by a session's writer and by append_events(): whoever writes holds it,
# so a failed write can cut its own partial record off without cutting anyone else's. _EVENT_ENDS holds,
# per file, the size after the last whole write made under the lock: a file of that size has no torn tail,
# so append_events() scans (framing only) just when a crash may have left one.
_EVENT_LOCKS: dict[str, threading.Lock] = {}
_EVENT_ENDS: dict[str, int] = {}
_EVENT_LOCKS_GUARD = threading.Lock()


def _events_lock(path: Path) -> threading.Lock:
    key = str(path.resolve())
    with _EVENT_LOCKS_GUARD:
        return _EVENT_LOCKS.setdefault(key, threading.Lock())


def _append_events_locked(path: Path, fd: int, data: bytes) -> None:
    """Append whole event records durably; the caller holds the file's lock. A torn tail is cut off first."""
    key = str(path.resolve())
    size = os.fstat(fd).st_size
    if _EVENT_ENDS.get(key) != size:
        with open(path, "rb") as f:
            end = _scan_file(f).end
        if size > end:  # a crash mid-write: records appended after it would never be read
            os.ftruncate(fd, end)
    _write_durably(fd, data)
    _EVENT_ENDS[key] = os.fstat(fd).st_size


def _write_durably(fd: int, data: bytes) -> None:
    """Append data and fdatasync; on OSError cut the partial write off so the file ends on a whole record."""
    size = os.fstat(fd).st_size
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        _fdatasync(fd)
    except OSError:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, size)
        raise


@dataclass
class _Scan:
    """Valid records of one file: offsets and lengths, the damage skipped, and where the valid part ends."""

    offsets: array = field(default_factory=lambda: array("q"))
    header_lens: array = field(default_factory=lambda: array("I"))
    jpeg_lens: array = field(default_factory=lambda: array("I"))
    damaged: list[tuple[int, int]] = field(default_factory=list)  # (offset, bytes) skipped mid-file
    end: int = 0  # byte offset just past the last valid record
    # (size, mtime) of the file when last scanned: a reader's refresh does not rescan an unchanged torn tail
    stamp: tuple[int, int] = (0, 0)


class Damage(NamedTuple):
    """Bytes a reader skipped: `length` bytes at `offset` of `file` (a file name within the session)."""

    file: str
    offset: int
    length: int


_RESYNC_CHUNK = 1 << 20


def _scan_file(f: Any, start: int = 0, scan: _Scan | None = None, size: int | None = None) -> _Scan:
    """Read records from `start` to `size` (default: the file's size now); extends `scan` in place.

    A record whose magic, lengths or CRC do not check out starts a resync: the next valid record after it is
    searched for byte by byte (`_resync`). If there is one, the bytes up to it are recorded in `scan.damaged`
    and reading goes on from it; if there is none, the rest is a torn tail and `scan.end` stays at the end of
    the last valid record. Nothing past `size` is read, so a reader racing a writer sees a record still being
    written as a torn tail (data below a size the writer has reached is there), never as damage.
    """
    scan = scan or _Scan()
    if size is None:
        size = os.fstat(f.fileno()).st_size
    f.seek(start)
    pos = start
    psize = RECORD_PREFIX.size
    while pos + psize <= size:
        prefix = f.read(psize)
        magic, hl, jl, crc = RECORD_PREFIX.unpack(prefix)
        n = hl + jl
        if (
            magic == RECORD_MAGIC
            and hl <= MAX_HEADER_BYTES
            and jl <= MAX_JPEG_BYTES
            and pos + psize + n <= size
        ):
            body = f.read(n)
            if len(body) == n and zlib.crc32(body, zlib.crc32(prefix[4:12])) == crc:
                scan.offsets.append(pos)
                scan.header_lens.append(hl)
                scan.jpeg_lens.append(jl)
                pos += psize + n
                continue
        # The normal case (no damage) never gets here but at a torn tail, once per file.
        found = _resync(f, pos + 1, size)
        if found is None:
            break  # a torn tail: no valid record after it
        scan.damaged.append((pos, found - pos))
        pos = found
        f.seek(pos)
    scan.end = pos
    return scan


def _resync(f: Any, start: int, size: int) -> int | None:
    """Offset of the first valid record that starts at or after `start` and ends by `size`, else None.

    A candidate is any RECORD_MAGIC; it is taken only if its lengths are within the limits, it fits before
    `size`, its header looks like a JSON object and its CRC-32 over lengths + header + payload checks out.
    Random bytes (a JPEG payload, a zero-filled or garbled region) pass all of that with a chance of about
    2**-32 per magic found, itself about 2**-32 per byte: astronomically unlikely. A record copied whole into
    another record's payload (a car controls its JPEG bytes) would pass, but only ever matters when the
    record around it is damaged, and then yields a record the car could have sent as a frame anyway.
    """
    psize = RECORD_PREFIX.size
    pos = start
    while pos + psize <= size:
        f.seek(pos)
        chunk = f.read(min(_RESYNC_CHUNK, size - pos))
        i = chunk.find(RECORD_MAGIC)
        while i >= 0:
            if _valid_at(f, pos + i, size):
                return pos + i
            i = chunk.find(RECORD_MAGIC, i + 1)
        pos += len(chunk) - (len(RECORD_MAGIC) - 1)  # overlap: a magic across the chunk boundary is found
    return None


def _valid_at(f: Any, pos: int, size: int) -> bool:
    """A whole, CRC-valid record with a plausible header starts at `pos` (the resync's test)."""
    psize = RECORD_PREFIX.size
    f.seek(pos)
    prefix = f.read(psize)
    if len(prefix) < psize:
        return False
    magic, hl, jl, crc = RECORD_PREFIX.unpack(prefix)
    if magic != RECORD_MAGIC or not 2 <= hl <= MAX_HEADER_BYTES or jl > MAX_JPEG_BYTES:
        return False
    if pos + psize + hl + jl > size:
        return False
    body = f.read(hl + jl)
    return len(body) == hl + jl and body[:1] == b"{" and zlib.crc32(body, zlib.crc32(prefix[4:12])) == crc


@dataclass
class _EventsRead:
    """What one read of events.dlrec found from some byte on."""

    events: list[StoredEvent] = field(default_factory=list)
    end: int = 0  # just past the last valid record
    size: int = 0  # the file's size when read
    damaged: list[tuple[int, int]] = field(default_factory=list)  # (offset, bytes) skipped mid-file
    invalid: list[tuple[int, str]] = field(default_factory=list)  # (offset, why): CRC-valid, not an event


def _frame_key(raw: bytes) -> tuple[str, int] | None:
    """(segment, seq) of a stored frame header, or None if the bytes are not one."""
    try:
        h = json.loads(raw)
    except (ValueError, RecursionError):
        return None
    if not isinstance(h, dict):
        return None
    segment, seq = h.get("segment"), h.get("seq")
    if not isinstance(segment, str) or not isinstance(seq, int) or isinstance(seq, bool):
        return None
    return segment, seq


def _read_events_file(path: Path, start: int = 0, *, strict: bool = True) -> _EventsRead:
    """Events of `path` from byte `start` (none if there is no file). A CRC-valid record that is not a
    StoredEvent raises RecordingError when `strict`, else it is listed in `invalid` and left out."""
    if not path.exists():
        return _EventsRead(end=start, size=start)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        scan = _scan_file(f, start, size=size)
        out = _EventsRead(end=scan.end, size=size, damaged=scan.damaged)
        for off, hl in zip(scan.offsets, scan.header_lens, strict=True):
            f.seek(off + RECORD_PREFIX.size)
            raw = f.read(hl)
            try:
                out.events.append(StoredEvent.model_validate_json(raw))
            except ValidationError as exc:  # CRC-valid but not an event: written by something else
                if strict:
                    raise RecordingError(f"{path}: record at byte {off} is not an event: {exc}") from exc
                out.invalid.append((off, _first_error(exc)))
    return out


def _first_error(exc: ValidationError) -> str:
    """A one-line reason from a pydantic error (its first problem)."""
    errors = exc.errors()
    if not errors:
        return str(exc).splitlines()[0]
    e = errors[0]
    where = ".".join(str(x) for x in e.get("loc", ())) or "record"
    return f"{where}: {e.get('msg', 'invalid')}"


def read_v1_deleted(path: str | os.PathLike[str]) -> frozenset[int]:
    """Format 1's deletion marks (deleted.json); empty when there is none (format 2 keeps marks as events)."""
    p = Path(path) / DELETED_FILE
    try:
        data = json.loads(p.read_bytes())
    except FileNotFoundError:
        return frozenset()
    except (OSError, ValueError, RecursionError) as exc:
        raise RecordingError(f"unreadable {p}: {exc}") from exc
    marks = data.get("deleted") if isinstance(data, dict) else None
    if not isinstance(marks, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in marks):
        raise RecordingError(f"{p}: 'deleted' must be a list of integers")
    return frozenset(marks)


def apply_marks(deleted: set[int], events: Iterable[Event], n_frames: int) -> bool:
    """Replay delete/restore events, in order, onto `deleted` (in place), clipped to the session's
    n_frames (a stored range is never expanded beyond the frames that exist); True if any was a mark."""
    changed = False
    for ev in events:
        if ev.kind not in (EventKind.DELETE, EventKind.RESTORE) or not ev.ranges:
            continue
        changed = True
        for a, b in ev.ranges:
            span = range(max(a, 0), min(b, n_frames))
            if ev.kind == EventKind.DELETE:
                deleted.update(span)
            else:
                deleted.difference_update(span)
    return changed


def replay_deleted(events: Iterable[Event], n_frames: int, initial: Iterable[int] = ()) -> frozenset[int]:
    """The deleted frames (< n_frames) after replaying delete/restore events in order over `initial`."""
    deleted = set(initial)
    apply_marks(deleted, events, n_frames)
    return frozenset(i for i in deleted if 0 <= i < n_frames)


def read_events(path: str | os.PathLike[str]) -> list[StoredEvent]:
    """A session's durable events in stored order, without opening its frames (cheap: events.dlrec only)."""
    return _read_events_file(Path(path) / EVENTS_FILE).events


def mark_events(
    kind: EventKind,
    indexes: Iterable[int],
    n_frames: int,
    *,
    ranges: Iterable[tuple[int, int]] = (),
    source: EventSource = EventSource.OPERATOR,
    detail: str = "",
) -> list[Event]:
    """delete / restore events covering `indexes` and [start, stop) `ranges`, each checked against the
    session's 0..n_frames-1 (InvalidRecordError); ranges are merged, never expanded into indexes."""
    if kind not in (EventKind.DELETE, EventKind.RESTORE):
        raise InvalidRecordError(f"mark events are delete or restore, not {kind}")
    checked = []
    for i in indexes:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < n_frames:
            raise InvalidRecordError(f"frame index {i!r} is not in 0..{n_frames - 1}")
        checked.append(int(i))
    spans = list(to_ranges(checked))
    for a, b in ranges:
        if not 0 <= a < b <= n_frames:
            raise InvalidRecordError(f"frame range [{a}, {b}) is not within [0, {n_frames})")
        spans.append((a, b))
    return [
        Event(kind=kind, source=source, ranges=chunk, detail=detail)
        for chunk in chunk_ranges(merge_ranges(spans))
    ]


def append_events(path: str | os.PathLike[str], events: Sequence[Event], *, wall_time: float) -> None:
    """Append events (server-made: no segment) to a session durably, in one write; for sessions no writer
    has open (a stopped session). Safe to call from many threads at once."""
    p = Path(path)
    read_meta(p)  # SessionNotFoundError before creating anything
    data = b"".join(_pack(_stored_event(ev, wall_time, None)) for ev in events)
    target = p / EVENTS_FILE
    with _events_lock(target):
        fd = _open_append(target)
        try:
            _append_events_locked(target, fd, data)
        finally:
            os.close(fd)


def _mark(path: str | os.PathLike[str], kind: EventKind, indexes: Iterable[int]) -> frozenset[int]:
    with SessionReader(path) as reader:
        events = mark_events(kind, indexes, len(reader))

    append_events(path, events, wall_time=time.time())
    with SessionReader(path) as reader:
        return reader.deleted


def mark_deleted(path: str | os.PathLike[str], indexes: Iterable[int]) -> frozenset[int]:
    """Mark frames deleted (restorable; the data stays): one durable event. Returns the full set of marks."""
    return _mark(path, EventKind.DELETE, indexes)


def restore(path: str | os.PathLike[str], indexes: Iterable[int]) -> frozenset[int]:
    """Take deletion marks back: one durable event. Returns the remaining set of marks."""
    return _mark(path, EventKind.RESTORE, indexes)


def _stored_event(ev: Event, wall_time: float, segment: str | None) -> dict[str, Any]:
    if not math.isfinite(wall_time):
        raise InvalidRecordError(f"wall_time must be finite, got {wall_time}")
    out = ev.model_dump(mode="json", exclude_none=True, exclude_defaults=False)
    out["wall_time"] = wall_time
    if segment is not None:
        out["segment"] = segment
    try:  # what a reader will parse it as: an event built with model_copy(update=...) was never checked
        StoredEvent.model_validate(out)
    except ValidationError as exc:
        raise InvalidRecordError(
            f"event cannot be stored: {exc.errors(include_url=False)[0]['msg']}"
        ) from None
    return out


def read_meta(path: str | os.PathLike[str]) -> SessionMeta:
    """Read session.json of a session folder."""
    p = Path(path) / META_FILE
    try:
        return SessionMeta.from_json(json.loads(p.read_bytes()))
    except FileNotFoundError as exc:
        raise SessionNotFoundError(f"no session at {p.parent} (missing {META_FILE})") from exc
    except (ValueError, AttributeError, TypeError) as exc:
        raise RecordingError(f"unreadable {p}: {exc}") from exc
    except RecursionError:  # nested deeper than Python's json parses: hostile, not a session
        raise RecordingError(f"unreadable {p}: JSON nested too deeply") from None


def write_meta(path: str | os.PathLike[str], meta: SessionMeta) -> None:
    """Replace session.json atomically (e.g. to record the final mode or notes)."""
    p = Path(path)
    if not (p / META_FILE).exists():
        raise SessionNotFoundError(f"no session at {p}")
    with _meta_lock(p):
        _atomic_write_json(p / META_FILE, meta.to_json())


# The fields of session.json an operator may edit; the rest are facts of the recording.
EDITABLE_META_FIELDS: tuple[str, ...] = ("name", "notes", "tags", "speed_label")
_META_LOCKS: dict[str, threading.Lock] = {}
_META_LOCKS_GUARD = threading.Lock()


def _meta_lock(path: Path) -> threading.Lock:
    """One lock per session folder in this process: a read-modify-write of session.json is one step."""
    with _META_LOCKS_GUARD:
        return _META_LOCKS.setdefault(str(path.resolve()), threading.Lock())


def update_meta(path: str | os.PathLike[str], **changes: Any) -> SessionMeta:
    """Change the operator's fields of session.json (EDITABLE_META_FIELDS) atomically; returns the new meta.

    Read, change and replace happen under the folder's lock, so concurrent edits in this process cannot
    lose each other; a value that SessionMeta refuses raises InvalidRecordError and changes nothing. Safe
    while a SessionWriter appends to the session: the writer never rewrites session.json after it opened."""
    unknown = set(changes) - set(EDITABLE_META_FIELDS)
    if unknown:
        raise InvalidRecordError(f"not editable: {sorted(unknown)} (editable: {list(EDITABLE_META_FIELDS)})")
    p = Path(path)
    with _meta_lock(p):
        meta = read_meta(p)
        if "tags" in changes:
            changes["tags"] = tuple(changes["tags"])
        try:
            new = replace(meta, **changes)
        except (TypeError, ValueError) as exc:
            raise InvalidRecordError(f"session {meta.session_id}: {exc}") from None
        _atomic_write_json(p / META_FILE, new.to_json())
    return new


def set_provenance(path: str | os.PathLike[str], key: str, value: Any) -> SessionMeta:
    """Store one machine-written fact under `key` in session.json's provenance (a live run's result, once
    its session is stopped), atomically and under the folder's lock like `update_meta`; `value` must be
    plain JSON. Returns the new meta."""
    p = Path(path)
    with _meta_lock(p):
        meta = read_meta(p)
        try:
            json.dumps(value, allow_nan=False)
            new = replace(meta, provenance={**meta.provenance, key: value})
        except (TypeError, ValueError) as exc:
            raise InvalidRecordError(f"session {meta.session_id}: provenance {key!r}: {exc}") from None
        _atomic_write_json(p / META_FILE, new.to_json())
    return new


class SessionWriter:
    """Appends frames and events to one session folder.

    Thread-safe for the server's group commit: one thread appends (memory only, no syscall) while another
    calls sync(), which writes the batch and fdatasyncs it. Records appended before a sync() began are
    durable when it returns.
    """

    def __init__(self, path: Path, meta: SessionMeta, file_no: int, count: int, *, file_bytes: int) -> None:
        """Use SessionWriter.create() or SessionWriter.open()."""
        self.path = path
        self.meta = meta
        self.file_bytes = file_bytes
        self._file_no = file_no
        self._fd = _open_append(path / _data_name(file_no))
        self._events_path = path / EVENTS_FILE
        self._events_fd = _open_append(self._events_path)
        self._events_lock = _events_lock(self._events_path)
        self._file_size = os.fstat(self._fd).st_size
        self._count = count
        self._durable = count
        self._buf: list[bytes] = []
        self._buf_count = 0
        self._ebuf: list[bytes] = []
        self._events = 0
        self._last_seq: dict[str, int] = {}
        self.last_segment: str | None = None  # the segment (car boot) of the last frame
        self._last_eseq: dict[str, int] = {}
        self._buf_lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._closed = False

    @classmethod
    def create(
        cls, path: str | os.PathLike[str], meta: SessionMeta, *, file_bytes: int = DEFAULT_FILE_BYTES
    ) -> SessionWriter:
        """Start a new session in `path` (created if missing; must not hold a session already)."""
        p = Path(path)
        if (p / META_FILE).exists():
            raise SessionExistsError(f"{p} already holds a session")
        p.mkdir(parents=True, exist_ok=True)
        _atomic_write_json(p / META_FILE, meta.to_json())
        writer = cls(p, meta, 0, 0, file_bytes=file_bytes)
        fsync_dir(p)
        return writer

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, file_bytes: int = DEFAULT_FILE_BYTES) -> SessionWriter:
        """Resume appending to an existing session after its last valid record.

        Only a torn tail is cut: the bytes after the last valid record of the last data file and of
        events.dlrec (what a crash mid-write leaves; never acknowledged). A damaged region with valid
        records after it stays where it is, and so do those records: readers resync past it. The tail of an
        earlier data file is left as it is too: a file rolls over only after a durable write, so what follows
        its last valid record there is damage, not a crash's, and `drivelab repair` can still look at it.

        An older session is upgraded in place: its session.json says FORMAT_VERSION from now on (older
        frame records read as they are; a format-1 deleted.json stays the initial set of marks)."""
        p = Path(path)
        meta = read_meta(p)
        files = _data_files(p)
        count = 0
        last_seq: dict[str, int] = {}
        last_segment: str | None = None
        for k, fp in enumerate(files):
            with open(fp, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                scan = _scan_file(f, size=size)
                for off, hl in zip(scan.offsets, scan.header_lens, strict=True):
                    f.seek(off + RECORD_PREFIX.size)
                    key = _frame_key(f.read(hl))
                    if key is not None:  # else CRC-valid but not a frame: record() reports it
                        last_seq[key[0]] = key[1]
                        last_segment = key[0]
            count += len(scan.offsets)
            if k == len(files) - 1 and size > scan.end:
                os.truncate(fp, scan.end)
        with _events_lock(p / EVENTS_FILE):  # append_events may be adding a mark meanwhile (a resume races
            read = _read_events_file(p / EVENTS_FILE)  # a REST mark): read and cut the tail as one step
            events = read.events
            if read.size > read.end:
                os.truncate(p / EVENTS_FILE, read.end)
        file_no = int(files[-1].name[7:12]) if files else 0
        with _meta_lock(p):  # upgraded to FORMAT_VERSION; read again: an edit may have landed during the scan
            meta = read_meta(p)
            _atomic_write_json(p / META_FILE, meta.to_json())
        writer = cls(p, meta, file_no, count, file_bytes=file_bytes)
        writer._last_seq = last_seq
        writer.last_segment = last_segment
        writer._events = len(events)
        for ev in events:
            if ev.segment is not None and ev.eseq is not None:
                writer._last_eseq[ev.segment] = max(ev.eseq, writer._last_eseq.get(ev.segment, -1))
        _fdatasync(writer._fd)
        return writer

    @property
    def count(self) -> int:
        """Frames appended so far (durable or not)."""
        return self._count

    @property
    def durable(self) -> int:
        """Frames made durable by sync() so far: indexes 0..durable-1 survive a crash."""
        return self._durable

    @property
    def event_count(self) -> int:
        """Events appended so far by this writer or found when it opened (durable or not)."""
        return self._events

    def last_seq(self, segment: str) -> int | None:
        """The last seq appended for a segment (None if none): the server's dedup key."""
        return self._last_seq.get(segment)

    def last_eseq(self, segment: str) -> int | None:
        """The last car event number appended for a segment (None if none): the events' dedup key."""
        return self._last_eseq.get(segment)

    def append(self, header: FrameHeader, jpeg: bytes, *, segment: str, wall_time: float) -> int:
        """Buffer one frame (not durable until sync()); returns its index. Raises InvalidRecordError."""
        if self._closed:
            raise WriterClosedError(f"writer for {self.path} is closed")
        if not isinstance(header, FrameHeader):
            raise InvalidRecordError(f"a frame is a FrameHeader, not {type(header).__name__}")
        if not isinstance(segment, str) or not 0 < len(segment) <= 128:
            raise InvalidRecordError("segment must be a string of 1 to 128 characters")
        if (
            isinstance(wall_time, bool)
            or not isinstance(wall_time, (int, float))
            or not -1e12 <= wall_time <= 1e12  # StoredFrame's range: never store what no reader accepts
        ):
            raise InvalidRecordError(f"wall_time must be a number within +-1e12 s, got {wall_time!r}")
        if not isinstance(jpeg, (bytes, bytearray, memoryview)):
            raise InvalidRecordError("jpeg must be bytes")
        jpeg = bytes(jpeg)
        if len(jpeg) > MAX_JPEG_BYTES:
            raise InvalidRecordError(f"jpeg of {len(jpeg)} bytes exceeds {MAX_JPEG_BYTES}")
        last = self._last_seq.get(segment)
        if last is not None and header.seq <= last:
            raise InvalidRecordError(f"seq {header.seq} not increasing in segment {segment!r} (last {last})")
        stored = header.model_dump(mode="json", exclude_none=True)
        stored["segment"] = segment
        stored["wall_time"] = float(wall_time)
        rec = _pack(stored, jpeg)
        with self._buf_lock:
            self._buf.append(rec)
            self._buf_count += 1
            index = self._count
            self._count += 1
            self._last_seq[segment] = header.seq
            self.last_segment = segment
        return index

    def append_event(self, event: Event, *, wall_time: float, segment: str | None = None) -> bool:
        """Buffer one event (durable at the next sync()). A car event (segment and eseq given) whose eseq
        is not after the last one of its segment is a resend: it is not stored again and False returned."""
        if self._closed:
            raise WriterClosedError(f"writer for {self.path} is closed")
        if not isinstance(event, Event):
            raise InvalidRecordError(f"an event is an Event, not {type(event).__name__}")
        rec = _pack(_stored_event(event, wall_time, segment))
        with self._buf_lock:
            if segment is not None and event.eseq is not None:
                last = self._last_eseq.get(segment)
                if last is not None and event.eseq <= last:
                    return False
                self._last_eseq[segment] = event.eseq
            self._ebuf.append(rec)
            self._events += 1
        return True

    def sync(self) -> int:
        """Write everything appended so far and fdatasync it; returns `durable` (frames 0..n-1 are safe).

        An OSError (disk full) leaves each file ending on a whole record and the batch buffered for a retry.
        """
        with self._io_lock:
            if self._closed:
                raise WriterClosedError(f"writer for {self.path} is closed")
            with self._buf_lock:
                buf, n, ebuf = self._buf, self._buf_count, self._ebuf
                self._buf, self._buf_count, self._ebuf = [], 0, []
            try:
                if ebuf:
                    with self._events_lock:
                        _append_events_locked(self._events_path, self._events_fd, b"".join(ebuf))
                    ebuf = []
                if buf:
                    batch = b"".join(buf)
                    _write_durably(self._fd, batch)
                    self._file_size += len(batch)
                    self._durable += n
                    buf = []
                    if self._file_size >= self.file_bytes:
                        self._roll()
            except OSError:
                # (disk full, I/O error) keep what was not written for the next sync, in order
                with self._buf_lock:
                    self._buf[:0] = buf
                    self._buf_count += len(buf)
                    self._ebuf[:0] = ebuf
                raise
            return self._durable

    def _roll(self) -> None:
        os.close(self._fd)
        self._file_no += 1
        self._fd = _open_append(self.path / _data_name(self._file_no))
        self._file_size = 0
        fsync_dir(self.path)

    def close(self) -> None:
        """sync() and release the files; safe to call twice."""
        if self._closed:
            return
        self.sync()
        with self._io_lock:
            self._closed = True
            os.close(self._fd)
            os.close(self._events_fd)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SessionReader:
    """Random access to a session's durable frames and its events; never raises on a torn or damaged file.

    A reader of a session that is still being written sees the records synced when it opened; refresh()
    picks up later ones. `deleted` is derived from the events (and a format-1 deleted.json).

    A damaged record (a flipped bit, a garbled block) is skipped: the reader resyncs to the next valid
    record and lists the bytes it skipped in `damaged`; a frame's index is its position among the valid
    records, so the frames after a damaged one are numbered one lower than they were before the damage.
    Torn tails (no valid record after them) are listed in `torn`.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.meta = read_meta(self.path)
        self._marked: set[int] = set(read_v1_deleted(self.path))  # replayed incrementally by refresh()
        self._marked_for = -1  # the frame count `deleted` was derived for
        self.deleted: frozenset[int] = frozenset()
        self._events: list[StoredEvent] = []
        self._events_end = 0
        self._files: list[Path] = []
        self._fds: list[int] = []
        self._scans: list[_Scan] = []
        self._file_of = array("H")
        self._offsets = array("q")
        self._hls = array("I")
        self._jls = array("I")
        self._events_damaged: list[tuple[int, int]] = []
        # Damaged regions skipped mid-file (valid records follow each): (file name, offset, bytes), data files
        # in name order then events.dlrec. Their records are lost; the frames after them are numbered on.
        self.damaged: list[Damage] = []
        self.damaged_bytes = 0
        # Torn tails (no valid record after them; what a crash mid-write leaves), one per file that has one.
        self.torn: list[Damage] = []
        self.torn_bytes = 0  # bytes past the valid records (torn tails), over the data and events files
        self.refresh()

    def refresh(self) -> int:
        """Pick up frames and events synced since opening and re-derive the deletion marks; returns len()."""
        for fp in _data_files(self.path)[len(self._files) :]:
            self._files.append(fp)
            self._fds.append(os.open(fp, os.O_RDONLY))
            self._scans.append(_Scan())
        damaged: list[Damage] = []
        torn: list[Damage] = []
        for k, fp in enumerate(self._files):
            scan = self._scans[k]
            st = os.fstat(self._fds[k])
            size, stamp = st.st_size, (st.st_size, st.st_mtime_ns)
            if size > scan.end and stamp != scan.stamp:  # new bytes (an unchanged torn tail is not rescanned)
                before = len(scan.offsets)
                with open(fp, "rb") as f:
                    _scan_file(f, scan.end, scan, size)
                scan.stamp = stamp
                new = len(scan.offsets) - before
                self._file_of.extend([k] * new)
                self._offsets.extend(scan.offsets[before:])
                self._hls.extend(scan.header_lens[before:])
                self._jls.extend(scan.jpeg_lens[before:])
            damaged.extend(Damage(fp.name, off, n) for off, n in scan.damaged)
            if size > scan.end:
                torn.append(Damage(fp.name, scan.end, size - scan.end))
        read = _read_events_file(self.path / EVENTS_FILE, self._events_end)
        events, self._events_end = read.events, read.end
        self._events.extend(events)
        self._events_damaged.extend(read.damaged)
        damaged.extend(Damage(EVENTS_FILE, off, n) for off, n in self._events_damaged)
        if read.size > read.end:
            torn.append(Damage(EVENTS_FILE, read.end, read.size - read.end))
        self.damaged, self.torn = damaged, torn
        self.damaged_bytes = sum(d.length for d in damaged)
        self.torn_bytes = sum(d.length for d in torn)
        n = len(self._offsets)
        if apply_marks(self._marked, events, n) or n != self._marked_for:  # only new events are replayed
            self.deleted = frozenset(i for i in self._marked if 0 <= i < n)
            self._marked_for = n
        return n

    def __len__(self) -> int:
        return len(self._offsets)

    @property
    def event_count(self) -> int:
        """Events read so far (up to date after refresh())."""
        return len(self._events)

    def events(self) -> list[StoredEvent]:
        """Every durable event of the session, in the order stored."""
        return list(self._events)

    def _index(self, i: int) -> int:
        n = len(self._offsets)
        j = i + n if i < 0 else i
        if not 0 <= j < n:
            raise IndexError(f"frame {i} out of range (session has {n})")
        return j

    def _read(self, j: int, header: bool, jpeg: bool) -> tuple[dict[str, Any], bytes]:
        fd, off, hl, jl = self._fds[self._file_of[j]], self._offsets[j], self._hls[j], self._jls[j]
        start = off + RECORD_PREFIX.size
        h: Any = {}
        if header:
            try:
                h = json.loads(os.pread(fd, hl, start))
            except (UnicodeDecodeError, ValueError, RecursionError) as exc:
                raise RecordingError(f"{self.path}: frame {j}: header is not JSON ({exc})") from None
            if not isinstance(h, dict):
                raise RecordingError(f"{self.path}: frame {j}: header is not a JSON object")
        data = os.pread(fd, jl, start + hl) if jpeg else b""
        return h, data

    def header(self, i: int) -> dict[str, Any]:
        """The stored JSON header of frame i (telemetry without the JPEG)."""
        return self._read(self._index(i), True, False)[0]

    def jpeg(self, i: int) -> bytes:
        """The JPEG bytes of frame i, exactly as received."""
        return self._read(self._index(i), False, True)[1]

    def record(self, i: int, *, with_jpeg: bool = True) -> FrameRecord:
        """Frame i as a FrameRecord; with_jpeg=False reads only its telemetry (jpeg is then b"")."""
        j = self._index(i)
        h, data = self._read(j, True, with_jpeg)
        try:
            return FrameRecord.model_validate({**h, "index": j, "jpeg": data})
        except ValidationError as exc:
            raise RecordingError(f"{self.path}: frame {j} does not fit the schema: {exc}") from exc

    def __getitem__(self, i: int) -> FrameRecord:
        return self.record(i)

    def __iter__(self) -> Iterator[FrameRecord]:
        for j in range(len(self._offsets)):
            yield self[j]

    def telemetry(self) -> dict[str, np.ndarray]:
        """Columns of all frames (no JPEG), one per StoredFrame field: floats (NaN = unknown), ints, objects,
        pose as pose_x / pose_y / pose_yaw; plus index and deleted."""
        headers = [self._read(j, True, False)[0] for j in range(len(self._offsets))]
        try:
            return self._columns(headers)
        except (KeyError, TypeError, ValueError):  # a header that does not fit the schema: say which
            for j in range(len(headers)):
                self.record(j, with_jpeg=False)  # raises RecordingError naming the first bad frame
            raise RecordingError(f"{self.path}: telemetry does not fit the frame schema") from None

    def _columns(self, headers: list[dict[str, Any]]) -> dict[str, np.ndarray]:
        n = len(headers)
        cols: dict[str, np.ndarray] = {
            "index": np.arange(n, dtype=np.int64),
            "deleted": np.array([j in self.deleted for j in range(n)], dtype=bool),
        }
        for name, kind in FRAME_COLUMNS.items():
            if kind == "float":
                cols[name] = np.array([h.get(name, math.nan) for h in headers], dtype=np.float64)
            elif kind == "int":
                cols[name] = np.array([h[name] for h in headers], dtype=np.int64)
            elif kind == "pose":
                nan3 = (math.nan,) * 3
                pose = np.array([h.get(name) or nan3 for h in headers], dtype=np.float64).reshape(n, 3)
                cols[f"{name}_x"], cols[f"{name}_y"], cols[f"{name}_yaw"] = pose[:, 0], pose[:, 1], pose[:, 2]
            else:
                cols[name] = np.array([h.get(name) for h in headers], dtype=object)
        return cols

    def close(self) -> None:
        for fd in self._fds:
            os.close(fd)
        self._fds, self._files, self._scans = [], [], []
        self._file_of, self._offsets, self._hls, self._jls = array("H"), array("q"), array("I"), array("I")

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


# ---- health check and repair ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a session, as check_session() finds it.

    kind: "damaged" (bytes skipped mid-file, valid records after them), "torn" (a tail with no valid record
    after it), "invalid" (a CRC-valid record that is not a valid frame or event, or a frame whose seq is not
    after its segment's last), "meta" (session.json missing or unreadable), "deleted" (an unreadable
    format-1 deleted.json). `file` is a file name within the session; `offset` and `length` are bytes (None
    where they do not apply); `records` is how many records a region held as far as can be told (the record
    magics in it, plus one when the region does not start with one), None where it does not apply.
    """

    kind: str
    file: str
    offset: int | None
    length: int | None
    detail: str
    records: int | None = None

    @property
    def lost(self) -> bool:
        """Records are missing because of it (everything but an unreadable session.json or deleted.json)."""
        return self.kind in ("damaged", "torn", "invalid")


@dataclass
class SessionHealth:
    """What check_session() found: the frames and events that read, and every problem, in file order."""

    path: Path
    meta: SessionMeta | None  # None: session.json missing or unreadable (see problems)
    frames: int = 0  # frame records that read: CRC-valid, a StoredFrame, seq after its segment's last
    events: int = 0  # event records that read: CRC-valid and a StoredEvent
    records: int = 0  # CRC-valid frame records (what SessionReader numbers 0..records-1)
    problems: list[Problem] = field(default_factory=list)

    @property
    def healthy(self) -> bool:
        return not self.problems

    @property
    def lost_bytes(self) -> int:
        """Bytes of damaged regions and torn tails (what no reader reads)."""
        return sum(p.length or 0 for p in self.problems if p.kind in ("damaged", "torn"))


@dataclass
class RepairReport:
    """What repair_session() wrote, and the source's health (which says what was lost)."""

    source: Path
    out: Path
    frames: int  # frames written to `out`
    events: int  # events written to `out` (marks remapped where frames were left out)
    health: SessionHealth
    dropped_events: int = 0  # events not written: resends of a car's event, or marks of frames left out only


def _newer_format(p: Path) -> bool:
    """session.json parses and names a format newer than this code reads."""
    try:
        data = json.loads((p / META_FILE).read_bytes())
    except (OSError, ValueError, RecursionError):
        return False
    version = data.get("format_version") if isinstance(data, dict) else None
    return isinstance(version, int) and not isinstance(version, bool) and version > FORMAT_VERSION


def _meta_or_problem(p: Path) -> tuple[SessionMeta | None, Problem | None]:
    """session.json as SessionMeta, or the problem with it. A newer format raises: it is not damage."""
    try:
        return read_meta(p), None
    except SessionNotFoundError:
        return None, Problem("meta", META_FILE, None, None, "missing")
    except RecordingError as exc:
        if _newer_format(p):
            raise
        return None, Problem("meta", META_FILE, None, None, f"unreadable: {exc}")


def _records_in(f: Any, offset: int, length: int, *, damaged: bool) -> int:
    """How many records a skipped region held, as far as can be told: the record magics in it, plus, for a
    damaged region (which starts where a record failed), one when it does not start with a magic (the
    failed record's own magic was hit)."""
    f.seek(offset)
    first = f.read(min(len(RECORD_MAGIC), length))
    hits, pos, end, carry = 0, offset, offset + length, b""
    while pos < end:
        f.seek(pos)
        data = f.read(min(_RESYNC_CHUNK, end - pos))
        if not data:
            break
        chunk = carry + data  # the magic has no self-overlap: carrying 3 bytes never counts one twice
        hits += chunk.count(RECORD_MAGIC)
        carry = chunk[-(len(RECORD_MAGIC) - 1) :]
        pos += len(data)
    return hits + (1 if damaged and first != RECORD_MAGIC else 0)


_TORN = "no valid record after it: what a crash mid-write leaves (then never acknowledged); a resume cuts it"
_TORN_EARLIER = "no valid record after it in this file: damage (a file rolls over only after a durable write)"


def _frames_of(
    p: Path, problems: list[Problem], *, with_jpeg: bool
) -> Iterator[tuple[int, StoredFrame | None, bytes]]:
    """Every CRC-valid frame record of the session's data files, as (reader index, frame, jpeg or b""), in
    the order SessionReader numbers them; frame is None for a record that is not a valid frame. Damage, torn
    tails and records that are not frames are added to `problems`."""
    psize = RECORD_PREFIX.size
    index = 0
    last_seq: dict[str, int] = {}
    prev: StoredFrame | None = None
    files = _data_files(p)
    for k, fp in enumerate(files):
        with open(fp, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            scan = _scan_file(f, size=size)
            pending = list(reversed(scan.damaged))
            waiting: list[tuple[int, int, int, StoredFrame | None]] = []  # damage before the next frame
            for off, hl, jl in zip(scan.offsets, scan.header_lens, scan.jpeg_lens, strict=True):
                while pending and pending[-1][0] < off:
                    d_off, d_len = pending.pop()
                    waiting.append((d_off, d_len, _records_in(f, d_off, d_len, damaged=True), prev))
                f.seek(off + psize)
                raw = f.read(hl)
                frame: StoredFrame | None = None
                why = ""
                try:
                    frame = StoredFrame.model_validate_json(raw)
                except ValidationError as exc:
                    why = f"CRC-valid but not a frame: {_first_error(exc)}"
                last = last_seq.get(frame.segment) if frame is not None else None
                if frame is not None and last is not None and frame.seq <= last:
                    why = f"seq {frame.seq} not after {last} in segment {frame.segment!r}"
                    frame = None
                if why:
                    problems.append(
                        Problem("invalid", fp.name, off, psize + hl + jl, f"{why} (reader index {index})", 1)
                    )
                if frame is not None:
                    for w in waiting:
                        problems.append(_damage(fp.name, *w, frame))
                    waiting = []
                    last_seq[frame.segment] = frame.seq
                    prev = frame
                    yield index, frame, (f.read(jl) if with_jpeg else b"")
                else:
                    yield index, None, b""
                index += 1
            problems.extend(_damage(fp.name, *w, None) for w in waiting)
            if size > scan.end:
                n = _records_in(f, scan.end, size - scan.end, damaged=False)
                why = _TORN if k == len(files) - 1 else _TORN_EARLIER
                problems.append(Problem("torn", fp.name, scan.end, size - scan.end, why, n))


def _damage(
    name: str, offset: int, length: int, records: int, before: StoredFrame | None, after: StoredFrame | None
) -> Problem:
    where = ""
    if before is not None and after is not None and before.segment == after.segment:
        where = f"; between seq {before.seq} and {after.seq} of segment {before.segment!r}"
    elif after is not None:
        where = f"; before seq {after.seq} of segment {after.segment!r}"
    return Problem("damaged", name, offset, length, f"skipped, valid records follow{where}", records)


def _events_of(p: Path, problems: list[Problem]) -> list[StoredEvent]:
    """Every event of events.dlrec that reads; what does not read is added to `problems`."""
    target = p / EVENTS_FILE
    read = _read_events_file(target, strict=False)
    if not target.exists():
        return []
    with open(target, "rb") as f:
        for off, n in read.damaged:
            lost = _records_in(f, off, n, damaged=True)
            problems.append(Problem("damaged", EVENTS_FILE, off, n, "skipped, valid records follow", lost))
        if read.size > read.end:
            n = read.size - read.end
            lost = _records_in(f, read.end, n, damaged=False)
            problems.append(Problem("torn", EVENTS_FILE, read.end, n, _TORN, lost))
    for off, why in read.invalid:
        problems.append(Problem("invalid", EVENTS_FILE, off, None, f"CRC-valid but not an event: {why}", 1))
    return read.events


def _sorted_problems(p: Path, problems: list[Problem]) -> list[Problem]:
    """In file order: session.json, deleted.json, the data files in name order, events.dlrec; by offset."""
    order = {META_FILE: 0, DELETED_FILE: 1, **{fp.name: 2 + k for k, fp in enumerate(_data_files(p))}}
    return sorted(problems, key=lambda q: (order.get(q.file, len(order) + 2), q.offset or 0))


def check_session(path: str | os.PathLike[str]) -> SessionHealth:
    """Read every record of a session and report its health; never modifies it.

    Raises SessionNotFoundError when the folder holds nothing of a session (no session.json, data file or
    events.dlrec), RecordingError when session.json names a newer format (not damage: this code cannot judge
    it). Everything else wrong is a Problem of the result."""
    p = Path(path)
    meta, meta_problem = _meta_or_problem(p)
    if meta is None and not _data_files(p) and not (p / EVENTS_FILE).exists():
        raise SessionNotFoundError(f"no session at {p} (no {META_FILE}, data files or {EVENTS_FILE})")
    problems = [meta_problem] if meta_problem else []
    try:
        read_v1_deleted(p)
    except RecordingError as exc:
        problems.append(Problem("deleted", DELETED_FILE, None, None, str(exc)))
    health = SessionHealth(p, meta)
    for _, frame, _ in _frames_of(p, problems, with_jpeg=False):
        health.records += 1
        health.frames += frame is not None
    health.events = len(_events_of(p, problems))
    health.problems = _sorted_problems(p, problems)
    return health


_REPAIR_SYNC_BYTES = 32 * 1024 * 1024  # repair syncs its writer every this many JPEG bytes (bounded memory)


def repair_session(
    path: str | os.PathLike[str], out: str | os.PathLike[str], *, file_bytes: int = DEFAULT_FILE_BYTES
) -> RepairReport:
    """Write a new, clean session at `out` with every frame and event of `path` that reads (`path` is
    only read).

    Frames are written through SessionWriter in the order the reader numbers them (JPEGs byte for byte),
    then the events in stored order. Where CRC-valid records that are not frames were left out, the ranges
    of delete / restore events are remapped to the new numbering so every mark stays on its frame; a
    format-1 deleted.json becomes a first `delete` event. An unreadable session.json is replaced by
    a stand-in (session_id: the folder's name, car_id and source "unknown", created_at: the first frame's
    wall_time) and says so in provenance["repaired"]. The session appears at `out` only when complete (it is
    written into a temporary sibling folder, then renamed). Raises RecordingError when `out` exists and is
    not an empty folder, is `path` or lies inside it, or when `path` names a newer format."""
    src, dst = Path(path), Path(out)
    if not src.is_dir():
        raise SessionNotFoundError(f"no session at {src}")
    rsrc, rdst = src.resolve(), dst.resolve()
    if rdst == rsrc or rsrc in rdst.parents:
        raise RecordingError(f"{dst} is (inside) the session being repaired; write the repair elsewhere")
    if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
        raise RecordingError(f"{dst} exists and is not an empty folder")
    meta, meta_problem = _meta_or_problem(src)
    if meta is None and not _data_files(src) and not (src / EVENTS_FILE).exists():
        raise SessionNotFoundError(f"no session at {src} (no {META_FILE}, data files or {EVENTS_FILE})")
    problems = [meta_problem] if meta_problem else []
    try:
        initial = read_v1_deleted(src)
    except RecordingError as exc:
        problems.append(
            Problem("deleted", DELETED_FILE, None, None, f"{exc}; its marks are not carried over")
        )
        initial = frozenset()
    health = SessionHealth(src, meta)
    stand_in = meta or SessionMeta(session_id=src.name, car_id="unknown", created_at=0.0, source="unknown")
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}.repair-", dir=dst.parent))
    try:
        writer = SessionWriter.create(tmp, stand_in, file_bytes=file_bytes)
        new_index: dict[int, int] = {}
        pending_bytes = 0
        first_wall: float | None = None
        for index, frame, jpeg in _frames_of(src, problems, with_jpeg=True):
            health.records += 1
            if frame is None:
                continue
            new_index[index] = writer.append(frame, jpeg, segment=frame.segment, wall_time=frame.wall_time)
            health.frames += 1
            first_wall = frame.wall_time if first_wall is None else first_wall
            pending_bytes += len(jpeg)
            if pending_bytes >= _REPAIR_SYNC_BYTES:
                writer.sync()
                pending_bytes = 0
        identity = len(new_index) == health.records

        def remap(ranges: Iterable[tuple[int, int]]) -> list[Range]:
            if identity:
                return list(ranges)
            n = health.records  # ranges are clipped to the frames present, as replay_deleted does
            return to_ranges(new_index[i] for a, b in ranges for i in range(a, min(b, n)) if i in new_index)

        events = _events_of(src, problems)
        health.events = len(events)
        written = dropped = 0
        if initial:
            kept = [new_index[i] for i in sorted(initial) if i in new_index]
            for ev in mark_events(EventKind.DELETE, kept, health.frames, detail="format-1 deleted.json"):
                writer.append_event(ev, wall_time=stand_in.created_at)
                written += 1
        for ev in events:
            parts: list[Event] = [ev]
            if ev.kind in (EventKind.DELETE, EventKind.RESTORE) and ev.ranges and not identity:
                parts = [ev.model_copy(update={"ranges": c}) for c in chunk_ranges(remap(ev.ranges))]
            if not parts:
                dropped += 1  # a mark of frames that were all left out
            for part in parts:
                if writer.append_event(part, wall_time=ev.wall_time, segment=ev.segment):
                    written += 1
                else:
                    dropped += 1  # a resend of a car's event (its eseq not after the last stored)
        health.problems = _sorted_problems(src, problems)
        report = RepairReport(src, dst, health.frames, written, health, dropped)
        writer.close()
        provenance = {
            **stand_in.provenance,
            "repaired": {
                "from": str(rsrc),
                "at": time.time(),
                "frames": health.frames,
                "events": written,
                "lost_bytes": health.lost_bytes,
                "problems": len(health.problems),
                **({"meta_lost": True} if meta is None else {}),
            },
        }
        created = stand_in.created_at if meta is not None else (first_wall or 0.0)
        write_meta(tmp, replace(stand_in, provenance=provenance, created_at=created))
        if dst.exists():
            dst.rmdir()  # empty (checked above)
        os.rename(tmp, dst)
        fsync_dir(dst.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report
