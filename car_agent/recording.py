"""The on-disk recording session format: one writer and one reader side by side (nobody else parses it).

A session is a folder::

    session.json          SessionMeta, written atomically (tmp + fsync + rename)
    frames-00000.dlrec    append-only data files of records; a new file every `file_bytes`
    deleted.json          deletion marks {"deleted": [index, ...]}, written atomically; absent = none

Each record is ``RECORD_PREFIX`` (magic, header length, JPEG length, CRC-32) + UTF-8 JSON header + the JPEG
bytes exactly as received. The CRC covers both lengths, the header and the JPEG, so a torn or zero-filled
tail after ``kill -9`` or a power cut is recognised and ignored by the reader and truncated when a writer
reopens the session. ``SessionWriter.sync()`` makes everything appended so far durable (write + fdatasync),
which lets a server commit a whole batch of frames with one fsync and then acknowledge them all.
See docs/recording-format.md.

Errors::

    RecordingError
    ├── SessionExistsError      create() on a folder that already holds a session
    ├── SessionNotFoundError    no session.json where one was expected
    ├── InvalidRecordError      a value that cannot be stored (NaN, wrong type, seq not increasing, ...)
    └── WriterClosedError       append/sync after close()
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import struct
import threading
import zlib
from array import array
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

FORMAT_VERSION = 1
META_FILE = "session.json"
DELETED_FILE = "deleted.json"
DATA_GLOB = "frames-*.dlrec"
RECORD_MAGIC = b"DLR1"
# magic, header length, JPEG length, CRC-32 of (lengths + header + jpeg); little-endian.
RECORD_PREFIX = struct.Struct("<4sIII")
MAX_HEADER_BYTES = 64 * 1024
MAX_JPEG_BYTES = 16 * 1024 * 1024
DEFAULT_FILE_BYTES = 512 * 1024 * 1024
_LENGTHS = struct.Struct("<II")


class RecordingError(Exception):
    """Base of every recording-format error."""


class SessionExistsError(RecordingError):
    """The target folder already holds a session."""


class SessionNotFoundError(RecordingError):
    """The folder holds no session (no session.json)."""


class InvalidRecordError(RecordingError, ValueError):
    """A value that the format cannot store."""


class WriterClosedError(RecordingError):
    """The writer was used after close()."""


@dataclass(frozen=True)
class SessionMeta:
    """Session metadata, stored as session.json."""

    session_id: str
    car_id: str
    created_at: float  # unix seconds
    source: str  # "live" | "tub-import" | "sim"
    mode: str | None = None
    model_id: str | None = None
    throttle: float | None = None
    artificial_delay_ms: float | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, **asdict(self)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SessionMeta:
        """Parse session.json content; raises RecordingError on missing or ill-typed fields."""
        try:
            return cls(
                session_id=str(data["session_id"]),
                car_id=str(data["car_id"]),
                created_at=float(data["created_at"]),
                source=str(data["source"]),
                mode=data.get("mode"),
                model_id=data.get("model_id"),
                throttle=_opt_float(data.get("throttle")),
                artificial_delay_ms=_opt_float(data.get("artificial_delay_ms")),
                notes=dict(data.get("notes") or {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"invalid session.json: {exc!r}") from exc


@dataclass(frozen=True)
class FrameRecord:
    """One stored frame: telemetry plus the JPEG exactly as received."""

    index: int  # position in the session, 0..n-1
    segment: str  # contiguous-capture segment: car boot id (live) or tub _session_id (import)
    seq: int  # car frame sequence number, strictly increasing within a segment
    capture_time: float  # seconds on the car's monotonic clock
    wall_time: float  # unix seconds of capture
    steering: float
    throttle: float
    pilot_steering: float | None
    pilot_throttle: float | None
    label: float | None
    mode: str
    compute_ms: float | None
    speed: float | None
    pose: tuple[float, float, float] | None
    jpeg: bytes
    latency_ms: float | None = None  # capture -> command applied, as the car measured it


def _opt_float(v: Any) -> float | None:
    return None if v is None else float(v)


def _check_float(name: str, v: Any, *, optional: bool) -> float | None:
    if v is None:
        if optional:
            return None
        raise InvalidRecordError(f"{name} is required")
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise InvalidRecordError(f"{name} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise InvalidRecordError(f"{name} must be finite, got {f}")
    return f


def _atomic_write_json(path: Path, data: Any) -> None:
    """Write JSON via tmp + fsync + rename + dir fsync: readers see the old or the new file, never half."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(json.dumps(data, indent=1, sort_keys=True).encode())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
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


@dataclass
class _Scan:
    """Valid records of one data file: offsets and lengths, plus where the valid part ends."""

    offsets: array = field(default_factory=lambda: array("q"))
    header_lens: array = field(default_factory=lambda: array("I"))
    jpeg_lens: array = field(default_factory=lambda: array("I"))
    end: int = 0  # byte offset just past the last valid record


def _scan_file(f: Any, start: int = 0, scan: _Scan | None = None) -> _Scan:
    """Read records from `start` until EOF or the first torn/corrupt one; extends `scan` in place."""
    scan = scan or _Scan()
    f.seek(start)
    pos = start
    psize = RECORD_PREFIX.size
    while True:
        prefix = f.read(psize)
        if len(prefix) < psize:
            break
        magic, hl, jl, crc = RECORD_PREFIX.unpack(prefix)
        if magic != RECORD_MAGIC or hl > MAX_HEADER_BYTES or jl > MAX_JPEG_BYTES:
            break
        body = f.read(hl + jl)
        if len(body) < hl + jl or zlib.crc32(body, zlib.crc32(prefix[4:12])) != crc:
            break
        scan.offsets.append(pos)
        scan.header_lens.append(hl)
        scan.jpeg_lens.append(jl)
        pos += psize + hl + jl
    scan.end = pos
    return scan


def read_deleted(path: str | os.PathLike[str]) -> frozenset[int]:
    """The deletion marks of a session (empty when it has none)."""
    p = Path(path) / DELETED_FILE
    try:
        data = json.loads(p.read_bytes())
    except FileNotFoundError:
        return frozenset()
    except (OSError, ValueError) as exc:
        raise RecordingError(f"unreadable {p}: {exc}") from exc
    marks = data.get("deleted") if isinstance(data, dict) else None
    if not isinstance(marks, list) or not all(isinstance(i, int) for i in marks):
        raise RecordingError(f"{p}: 'deleted' must be a list of integers")
    return frozenset(marks)


def _check_indexes(path: Path, indexes: Iterable[int]) -> set[int]:
    out = set()
    with SessionReader(path) as reader:
        n = len(reader)
    for i in indexes:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < n:
            raise InvalidRecordError(f"frame index {i!r} is not in 0..{n - 1}")
        out.add(int(i))
    return out


def mark_deleted(path: str | os.PathLike[str], indexes: Iterable[int]) -> frozenset[int]:
    """Mark frames deleted (restorable; the data stays); atomic. Returns the full set of marks."""
    p = Path(path)
    marks = read_deleted(p) | _check_indexes(p, indexes)
    _atomic_write_json(p / DELETED_FILE, {"deleted": sorted(marks)})
    return frozenset(marks)


def restore(path: str | os.PathLike[str], indexes: Iterable[int]) -> frozenset[int]:
    """Remove deletion marks; atomic. Returns the remaining set of marks."""
    p = Path(path)
    marks = read_deleted(p) - _check_indexes(p, indexes)
    _atomic_write_json(p / DELETED_FILE, {"deleted": sorted(marks)})
    return frozenset(marks)


def read_meta(path: str | os.PathLike[str]) -> SessionMeta:
    """Read session.json of a session folder."""
    p = Path(path) / META_FILE
    try:
        return SessionMeta.from_json(json.loads(p.read_bytes()))
    except FileNotFoundError as exc:
        raise SessionNotFoundError(f"no session at {p.parent} (missing {META_FILE})") from exc
    except ValueError as exc:
        raise RecordingError(f"unreadable {p}: {exc}") from exc


def write_meta(path: str | os.PathLike[str], meta: SessionMeta) -> None:
    """Replace session.json atomically (e.g. to record the final mode or notes)."""
    p = Path(path)
    if not (p / META_FILE).exists():
        raise SessionNotFoundError(f"no session at {p}")
    _atomic_write_json(p / META_FILE, meta.to_json())


_FLOAT_FIELDS = ("capture_time", "wall_time", "steering", "throttle")
_OPT_FLOAT_FIELDS = ("pilot_steering", "pilot_throttle", "label", "compute_ms", "speed", "latency_ms")


class SessionWriter:
    """Appends frames to one session folder.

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
        self._file_size = os.fstat(self._fd).st_size
        self._count = count
        self._durable = count
        self._buf: list[bytes] = []
        self._buf_count = 0
        self._last_seq: dict[str, int] = {}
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
        _fsync_dir(p)
        return writer

    @classmethod
    def open(cls, path: str | os.PathLike[str], *, file_bytes: int = DEFAULT_FILE_BYTES) -> SessionWriter:
        """Resume appending to an existing session, truncating a torn tail left by a crash."""
        p = Path(path)
        meta = read_meta(p)
        files = _data_files(p)
        count = 0
        last_seq: dict[str, int] = {}
        for fp in files:
            with open(fp, "rb") as f:
                scan = _scan_file(f)
                for off, hl in zip(scan.offsets, scan.header_lens, strict=True):
                    f.seek(off + RECORD_PREFIX.size)
                    h = json.loads(f.read(hl))
                    last_seq[h["segment"]] = h["seq"]
            count += len(scan.offsets)
            if fp.stat().st_size > scan.end:
                os.truncate(fp, scan.end)
        file_no = int(files[-1].name[7:12]) if files else 0
        writer = cls(p, meta, file_no, count, file_bytes=file_bytes)
        writer._last_seq = last_seq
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

    def last_seq(self, segment: str) -> int | None:
        """The last seq appended for a segment (None if none): the server's dedup key."""
        return self._last_seq.get(segment)

    def append(
        self,
        *,
        segment: str,
        seq: int,
        capture_time: float,
        wall_time: float,
        steering: float,
        throttle: float,
        mode: str,
        jpeg: bytes,
        pilot_steering: float | None = None,
        pilot_throttle: float | None = None,
        label: float | None = None,
        compute_ms: float | None = None,
        speed: float | None = None,
        pose: tuple[float, float, float] | None = None,
        latency_ms: float | None = None,
    ) -> int:
        """Buffer one frame (not durable until sync()); returns its index. Raises InvalidRecordError."""
        if self._closed:
            raise WriterClosedError(f"writer for {self.path} is closed")
        if not isinstance(segment, str) or not segment:
            raise InvalidRecordError("segment must be a non-empty string")
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)):
            raise InvalidRecordError(f"seq must be an integer, got {type(seq).__name__}")
        seq = int(seq)
        last = self._last_seq.get(segment)
        if last is not None and seq <= last:
            raise InvalidRecordError(f"seq {seq} not increasing in segment {segment!r} (last {last})")
        if not isinstance(mode, str):
            raise InvalidRecordError("mode must be a string")
        if not isinstance(jpeg, (bytes, bytearray, memoryview)):
            raise InvalidRecordError("jpeg must be bytes")
        jpeg = bytes(jpeg)
        if len(jpeg) > MAX_JPEG_BYTES:
            raise InvalidRecordError(f"jpeg of {len(jpeg)} bytes exceeds {MAX_JPEG_BYTES}")
        values = {
            "capture_time": capture_time,
            "wall_time": wall_time,
            "steering": steering,
            "throttle": throttle,
        }
        header: dict[str, Any] = {"segment": segment, "seq": seq, "mode": mode}
        for name, v in values.items():
            header[name] = _check_float(name, v, optional=False)
        opts = {
            "pilot_steering": pilot_steering,
            "pilot_throttle": pilot_throttle,
            "label": label,
            "compute_ms": compute_ms,
            "speed": speed,
            "latency_ms": latency_ms,
        }
        for name, ov in opts.items():
            if ov is not None:
                header[name] = _check_float(name, ov, optional=True)
        if pose is not None:
            if len(pose) != 3:
                raise InvalidRecordError("pose must be (x, y, yaw)")
            header["pose"] = [_check_float("pose", v, optional=False) for v in pose]
        hb = json.dumps(header, separators=(",", ":")).encode()
        if len(hb) > MAX_HEADER_BYTES:
            raise InvalidRecordError(f"header of {len(hb)} bytes exceeds {MAX_HEADER_BYTES}")
        lengths = _LENGTHS.pack(len(hb), len(jpeg))
        crc = zlib.crc32(jpeg, zlib.crc32(hb, zlib.crc32(lengths)))
        rec = RECORD_MAGIC + lengths + crc.to_bytes(4, "little") + hb + jpeg
        with self._buf_lock:
            self._buf.append(rec)
            self._buf_count += 1
            index = self._count
            self._count += 1
            self._last_seq[segment] = seq
        return index

    def sync(self) -> int:
        """Write everything appended so far and fdatasync it; returns `durable` (frames 0..n-1 are safe).

        An OSError (disk full) leaves the file ending on a whole record and the batch buffered for a retry.
        """
        with self._io_lock:
            if self._closed:
                raise WriterClosedError(f"writer for {self.path} is closed")
            with self._buf_lock:
                buf, n = self._buf, self._buf_count
                self._buf, self._buf_count = [], 0
            if buf:
                batch = b"".join(buf)
                try:
                    data = memoryview(batch)
                    while data:
                        written = os.write(self._fd, data)
                        data = data[written:]
                    _fdatasync(self._fd)
                except OSError:
                    # (disk full, I/O error) cut a partly written batch off, so the file still ends on a
                    # whole record and later records stay readable, and keep the batch for the next sync
                    with contextlib.suppress(OSError):
                        os.ftruncate(self._fd, self._file_size)
                    with self._buf_lock:
                        self._buf[:0] = buf
                        self._buf_count += n
                    raise
                self._file_size += len(batch)
                self._durable += n
                if self._file_size >= self.file_bytes:
                    self._roll()
            return self._durable

    def _roll(self) -> None:
        os.close(self._fd)
        self._file_no += 1
        self._fd = _open_append(self.path / _data_name(self._file_no))
        self._file_size = 0
        _fsync_dir(self.path)

    def close(self) -> None:
        """sync() and release the file; safe to call twice."""
        if self._closed:
            return
        self.sync()
        with self._io_lock:
            self._closed = True
            os.close(self._fd)

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SessionReader:
    """Random access to a session's durable frames; ignores (never raises on) a torn tail.

    A reader of a session that is still being written sees the frames synced when it opened; refresh()
    picks up later ones.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.meta = read_meta(self.path)
        self.deleted: frozenset[int] = read_deleted(self.path)
        self._files: list[Path] = []
        self._fds: list[int] = []
        self._scans: list[_Scan] = []
        self._file_of = array("H")
        self._offsets = array("q")
        self._hls = array("I")
        self._jls = array("I")
        self.torn_bytes = 0  # bytes past the valid records (torn tail), summed over the data files
        self.refresh()

    def refresh(self) -> int:
        """Pick up frames synced since opening and re-read the deletion marks; returns len()."""
        self.deleted = read_deleted(self.path)
        for fp in _data_files(self.path)[len(self._files) :]:
            self._files.append(fp)
            self._fds.append(os.open(fp, os.O_RDONLY))
            self._scans.append(_Scan())
        torn = 0
        for k, fp in enumerate(self._files):
            scan = self._scans[k]
            size = os.fstat(self._fds[k]).st_size
            if size > scan.end:
                before = len(scan.offsets)
                with open(fp, "rb") as f:
                    _scan_file(f, scan.end, scan)
                new = len(scan.offsets) - before
                self._file_of.extend([k] * new)
                self._offsets.extend(scan.offsets[before:])
                self._hls.extend(scan.header_lens[before:])
                self._jls.extend(scan.jpeg_lens[before:])
            torn += size - scan.end
        self.torn_bytes = torn
        return len(self._offsets)

    def __len__(self) -> int:
        return len(self._offsets)

    def _index(self, i: int) -> int:
        n = len(self._offsets)
        j = i + n if i < 0 else i
        if not 0 <= j < n:
            raise IndexError(f"frame {i} out of range (session has {n})")
        return j

    def _read(self, j: int, header: bool, jpeg: bool) -> tuple[dict[str, Any], bytes]:
        fd, off, hl, jl = self._fds[self._file_of[j]], self._offsets[j], self._hls[j], self._jls[j]
        start = off + RECORD_PREFIX.size
        h = json.loads(os.pread(fd, hl, start)) if header else {}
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
        return _record(j, h, data)

    def __getitem__(self, i: int) -> FrameRecord:
        return self.record(i)

    def __iter__(self) -> Iterator[FrameRecord]:
        for j in range(len(self._offsets)):
            yield self[j]

    def telemetry(self) -> dict[str, np.ndarray]:
        """Columns of all frames (no JPEG): floats (NaN = unknown), index, seq, segment, mode, deleted."""
        headers = [self._read(j, True, False)[0] for j in range(len(self._offsets))]
        n = len(headers)
        cols: dict[str, np.ndarray] = {
            "index": np.arange(n, dtype=np.int64),
            "seq": np.array([h["seq"] for h in headers], dtype=np.int64),
            "segment": np.array([h["segment"] for h in headers], dtype=object),
            "mode": np.array([h["mode"] for h in headers], dtype=object),
            "deleted": np.array([j in self.deleted for j in range(n)], dtype=bool),
        }
        for name in _FLOAT_FIELDS + _OPT_FLOAT_FIELDS:
            cols[name] = np.array([h.get(name, math.nan) for h in headers], dtype=np.float64)
        pose = np.array([h.get("pose", (math.nan,) * 3) for h in headers], dtype=np.float64).reshape(n, 3)
        cols["pose_x"], cols["pose_y"], cols["pose_yaw"] = pose[:, 0], pose[:, 1], pose[:, 2]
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


def _record(index: int, h: dict[str, Any], jpeg: bytes) -> FrameRecord:
    pose = h.get("pose")
    return FrameRecord(
        index=index,
        segment=h["segment"],
        seq=h["seq"],
        capture_time=h["capture_time"],
        wall_time=h["wall_time"],
        steering=h["steering"],
        throttle=h["throttle"],
        pilot_steering=h.get("pilot_steering"),
        pilot_throttle=h.get("pilot_throttle"),
        label=h.get("label"),
        mode=h["mode"],
        compute_ms=h.get("compute_ms"),
        speed=h.get("speed"),
        pose=None if pose is None else (pose[0], pose[1], pose[2]),
        jpeg=jpeg,
        latency_ms=h.get("latency_ms"),
    )
