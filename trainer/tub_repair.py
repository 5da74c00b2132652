"""Check and salvage damaged Donkey tub v2 folders (`drivelab tub check` / `drivelab tub repair`).

`scan_tub` reads a tub leniently, the way donkeycar's own reader does at its most forgiving and then some:
catalogs are read line by line by newline (line_lengths only checked), a line that is not a whole JSON record
is lost but the lines after it are kept, a torn write that merged a cut record with the next one still yields
the whole one, catalogs present on disk but not yet listed in manifest.json are read, and every record's
fields, image name (confined to images/) and JPEG (decoded) are checked. Every problem is listed, each
marked `lost` when it costs a record or the deletion marks. It raises `TubError` only when nothing can be
salvaged: no folder, or no readable inputs and types (manifest.json lines 1-2).

`repair_tub` writes the salvageable records as a new tub (the damaged one is never touched): records are
renumbered 0..n-1, since a tub's _index is its position; where that changes an index the original one is
kept as the ``drivelab/seq`` input, so `tub import` keeps the gap and no training window spans a lost frame.
Deletion marks follow their records. What is lost: records whose line is unreadable or whose fields or JPEG
are bad, including deleted records (a deletion mark is restorable, but not without its data).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.errors import TubError
from trainer.jpeg import decode_rgb
from trainer.tub import (
    ANGLE_KEY,
    DEFAULT_MAX_LEN,
    IMAGE_KEY,
    REQUIRED_INPUTS,
    THROTTLE_KEY,
    TubLayout,
    TubRecord,
    TubRow,
    confined_path,
    plain_name_problem,
    write_tub,
)

SEQ_KEY = "drivelab/seq"
_RECORD_START = b'{"_index":'  # donkeycar writes keys sorted, so every record line starts like this


class _Unreadable:
    pass


UNREADABLE = _Unreadable()


@dataclass(frozen=True)
class TubProblem:
    """One thing wrong with a tub; `lost` when it costs a record (or the deletion marks) in a repair."""

    file: str
    line: int | None  # 1-based line of `file`, where one applies
    index: int | None  # the record's _index, where known
    message: str
    lost: bool

    def __str__(self) -> str:
        where = self.file + (f" line {self.line}" if self.line is not None else "")
        rec = f" record {self.index}:" if self.index is not None else ""
        return f"{where}:{rec} {self.message}{' [lost]' if self.lost else ''}"

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "line": self.line,
            "index": self.index,
            "message": self.message,
            "lost": self.lost,
        }


@dataclass
class TubScan:
    """What a lenient read of a (possibly damaged) tub found: the salvageable records and every problem."""

    path: Path
    inputs: list[str]
    types: list[str]
    metadata: dict[str, Any] = field(default_factory=dict)
    manifest_metadata: dict[str, Any] = field(default_factory=dict)
    max_len: int = DEFAULT_MAX_LEN
    deleted: frozenset[int] = frozenset()  # original _index of salvaged records marked deleted
    records: list[TubRecord] = field(default_factory=list)  # salvageable records, original _index, in order
    jpegs: dict[int, bytes] = field(default_factory=dict)  # _index -> image bytes of each salvaged record
    catalog_lines: int = 0  # record lines found in the catalogs, readable or not
    expected_records: int | None = None  # current_index of manifest.json, when readable
    problems: list[TubProblem] = field(default_factory=list)

    @property
    def intact(self) -> bool:
        return not self.problems

    @property
    def lost(self) -> list[TubProblem]:
        return [p for p in self.problems if p.lost]

    def add(self, file: Path, line: int | None, index: int | None, message: str, lost: bool) -> None:
        self.problems.append(TubProblem(str(file), line, index, message, lost))

    def to_json(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "intact": self.intact,
            "expected_records": self.expected_records,
            "catalog_lines": self.catalog_lines,
            "salvageable_records": len(self.records),
            "salvageable_deleted": len(self.deleted),
            "lost": [p.to_json() for p in self.lost],
            "problems": [p.to_json() for p in self.problems],
        }


def _loads(data: bytes) -> Any:
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return UNREADABLE


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _salvage_line(line: bytes) -> tuple[Any, bool]:
    """(parsed JSON, whole) of one catalog line. A torn write can leave a cut record merged with the next
    one on one line: then the last whole record in it is returned with whole=False. Else UNREADABLE."""
    rec = _loads(line)
    if rec is not UNREADABLE:
        return rec, True
    start = line.rfind(_RECORD_START)
    while start > 0:
        rec = _loads(line[start:])
        if rec is not UNREADABLE:
            return rec, False
        start = line.rfind(_RECORD_START, 0, start)
    return UNREADABLE, False


def _field_problem(rec: Any) -> str | None:
    """Why a parsed catalog line is not a usable record (its index order aside), or None."""
    if not isinstance(rec, dict):
        return "not a JSON object"
    index = _int(rec.get("_index"))
    if index is None or index < 0:
        return f"_index {rec.get('_index')!r} is not a record index"
    if not isinstance(rec.get("_session_id"), str) or _int(rec.get("_timestamp_ms")) is None:
        return "_session_id (str) and _timestamp_ms (int) are required"
    if not isinstance(rec.get(IMAGE_KEY), str):
        return f"{IMAGE_KEY} must name an image file"
    for key in (ANGLE_KEY, THROTTLE_KEY):
        v = rec.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return f"{key} must be a finite number, got {v!r}"
    return None


def _catalog_number(name: str) -> int:
    m = re.fullmatch(r"catalog_(\d+)\.catalog", name)
    return int(m.group(1)) if m else -1


def _read_manifest(scan: TubScan, mpath: Path) -> tuple[list[str], set[int]]:
    """Catalog names to read and the deletion marks; records every manifest problem in `scan`."""
    raw = [ln for ln in mpath.read_bytes().split(b"\n") if ln.strip()]
    parsed = [_loads(ln) for ln in raw[:5]] + [UNREADABLE] * max(0, 5 - len(raw))
    if len(raw) != 5:
        scan.add(mpath, None, None, f"{len(raw)} non-empty lines, expected 5", False)
    metadata, manifest_meta, catalog_meta = parsed[2:5]
    if isinstance(metadata, dict):
        scan.metadata = metadata
    else:
        scan.add(mpath, 3, None, "user metadata unreadable; left empty", False)
    if isinstance(manifest_meta, dict):
        scan.manifest_metadata = manifest_meta
    else:
        scan.add(mpath, 4, None, "manifest metadata unreadable; sessions rebuilt from the records", False)
    root = mpath.parent
    on_disk = sorted((p.name for p in root.glob("catalog_*.catalog")), key=_catalog_number)
    if not (isinstance(catalog_meta, dict) and isinstance(catalog_meta.get("paths"), list)):
        scan.add(mpath, 5, None, f"catalog metadata unreadable: deletion marks lost; {on_disk} read", True)
        return on_disk, set()
    names = []
    for n in catalog_meta["paths"]:
        bad = plain_name_problem(n) if isinstance(n, str) else f"{n!r} is not a file name"
        if bad is None:
            names.append(n)
        else:
            scan.add(mpath, 5, None, f"catalog {bad}; not read", True)
    last = max((_catalog_number(n) for n in names), default=-1)
    for n in on_disk:
        if n not in names and _catalog_number(n) > last:
            scan.add(
                root / n, None, None, "not listed in manifest.json (a catalog begun at a crash); read", False
            )
            names.append(n)
    scan.expected_records = _int(catalog_meta.get("current_index"))
    max_len = _int(catalog_meta.get("max_len"))
    scan.max_len = max_len if max_len is not None and max_len >= 1 else DEFAULT_MAX_LEN
    dels = catalog_meta.get("deleted_indexes")
    if not isinstance(dels, list):
        scan.add(mpath, 5, None, "deleted_indexes unreadable: deletion marks lost", True)
        return names, set()
    marks = {i for i in dels if _int(i) is not None}
    if len(marks) != len(dels):
        scan.add(mpath, 5, None, "deleted_indexes holds entries that are not integers; those dropped", False)
    return names, marks


def _catalog_manifest(scan: TubScan, cpath: Path) -> tuple[list[int] | None, int | None]:
    """(line_lengths, start_index) of a catalog's manifest, each None where unusable."""
    mpath = cpath.with_suffix(".catalog_manifest")
    try:
        manifest = _loads(mpath.read_bytes().strip())
    except OSError:
        manifest = UNREADABLE
    if not isinstance(manifest, dict):
        manifest = {}
    lengths, start = manifest.get("line_lengths"), _int(manifest.get("start_index"))
    if isinstance(lengths, list) and all(_int(x) is not None for x in lengths):
        return lengths, start
    scan.add(mpath, None, None, "missing or unreadable; catalog lines read by newline", False)
    return None, start


def _image(images: Path, name: str) -> tuple[bytes | None, str | None]:
    path, bad = confined_path(images, name)
    if bad is not None:
        return None, f"image {bad}"
    try:
        data = path.read_bytes()
    except OSError:
        return None, f"image {path} is missing or unreadable"
    problem = decode_rgb(data)[1]
    return (data, None) if problem is None else (None, f"image {path} is {problem}")


def _read_catalog(scan: TubScan, cpath: Path) -> None:
    lengths, start_index = _catalog_manifest(scan, cpath)
    try:
        data = cpath.read_bytes()
    except OSError as exc:
        count = f"its {len(lengths)} records" if lengths is not None else "its records"
        scan.add(cpath, None, None, f"unreadable ({exc.strerror or exc}): {count}", True)
        return
    lines = data.split(b"\n")
    cut_last = lines[-1] != b""  # donkeycar ends every line with a newline
    if not cut_last:
        lines.pop()
    if lengths is not None:
        found = [len(ln) + 1 for ln in lines]
        differ = [
            k + 1 for k in range(max(len(found), len(lengths))) if found[k : k + 1] != lengths[k : k + 1]
        ]
        if cut_last and differ == [len(lines)]:
            differ = []  # only the cut last line, reported below
        if differ:
            scan.add(
                cpath.with_suffix(".catalog_manifest"),
                None,
                None,
                f"line_lengths ({len(lengths)} listed) disagree with the catalog's {len(lines)} lines at "
                f"line(s) {differ[:10]}; lines read by newline",
                False,
            )
    for k, line in enumerate(lines):
        lineno, last = k + 1, cut_last and k == len(lines) - 1
        if not line.strip():
            scan.add(cpath, lineno, None, "blank line; skipped", False)
            continue
        scan.catalog_lines += 1
        rec, whole = _salvage_line(line)
        why: str | None
        by_position = None if start_index is None else start_index + k  # the record a whole catalog has here
        at = "" if by_position is None else " (its index, by position in the catalog)"
        if rec is UNREADABLE:
            why = "last line cut off (partial write)" if last else "not a JSON record (cut or garbled line)"
            scan.add(cpath, lineno, by_position, why + at, True)
            continue
        if not whole:
            scan.catalog_lines += 1
            scan.add(
                cpath, lineno, by_position, "a cut record merged with the next one (torn write)" + at, True
            )
        index = _int(rec.get("_index")) if isinstance(rec, dict) else None
        why = _field_problem(rec)
        if why is None and scan.records and index is not None and index <= scan.records[-1].index:
            why = f"_index {index} is not after {scan.records[-1].index} (duplicate or out of order)"
        jpeg = None
        if why is None:
            jpeg, why = _image(scan.path / "images", rec[IMAGE_KEY])
        if why is not None or index is None or jpeg is None:
            scan.add(cpath, lineno, index, why or "unusable", True)
            continue
        if last:
            scan.add(cpath, lineno, index, "last line has no newline; kept", False)
        values = {key: v for key, v in rec.items() if not key.startswith("_")}
        scan.records.append(TubRecord(index, rec["_session_id"], rec["_timestamp_ms"], values))
        scan.jpegs[index] = jpeg


def scan_tub(path: str | Path) -> TubScan:
    """Read a tub leniently and list every problem (see the module notes); raises TubError only when
    nothing can be salvaged (no folder, or manifest.json lines 1-2 unreadable)."""
    root = Path(path)
    mpath = root / "manifest.json"
    if not root.is_dir():
        raise TubError(f"{root}: not a folder (a tub is a folder holding manifest.json)")
    try:
        head = [ln for ln in mpath.read_bytes().split(b"\n") if ln.strip()][:2]
    except OSError as exc:
        raise TubError(
            f"{mpath}: unreadable ({exc.strerror or exc}); without inputs and types nothing is salvaged"
        ) from exc
    inputs, types = ([_loads(ln) for ln in head] + [UNREADABLE, UNREADABLE])[:2]
    if not (
        isinstance(inputs, list)
        and isinstance(types, list)
        and len(inputs) == len(types)
        and all(isinstance(x, str) for x in inputs + types)
    ):
        raise TubError(f"{mpath}: lines 1-2 (inputs and types) are unreadable; nothing can be salvaged")
    for name, typ in REQUIRED_INPUTS.items():
        if name not in inputs or types[inputs.index(name)] != typ:
            raise TubError(f"{mpath}: input {name!r} of type {typ!r} is required for driving data")
    scan = TubScan(root, inputs, types)
    names, marks = _read_manifest(scan, mpath)
    for name in names:
        _read_catalog(scan, root / name)
    expected, found = scan.expected_records, scan.catalog_lines
    if expected is not None and expected != found:
        missing = f": {expected - found} records are in no catalog" if expected > found else ""
        scan.add(
            mpath,
            5,
            None,
            f"current_index is {expected}, the catalogs hold {found} lines{missing}",
            expected > found,
        )
    indexes = {r.index for r in scan.records}
    lost_indexes = {p.index for p in scan.problems if p.lost and p.index is not None}
    stray = sorted(i for i in marks if i not in indexes and i not in lost_indexes)
    if expected is not None:
        stray = [i for i in stray if not 0 <= i < expected]
    if stray:
        scan.add(mpath, 5, None, f"deleted_indexes {stray[:10]} match no record; dropped", False)
    scan.deleted = frozenset(marks & indexes)
    return scan


@dataclass(frozen=True)
class RepairReport:
    """What `repair_tub` salvaged from a damaged tub and what it lost."""

    source: Path
    out: Path
    scan: TubScan
    renumbered: bool  # some _index changed; the original is kept as drivelab/seq

    def to_json(self) -> dict[str, Any]:
        scan = self.scan.to_json()
        return {
            "source": str(self.source),
            "out": str(self.out),
            "records_salvaged": len(self.scan.records),
            "deleted_salvaged": len(self.scan.deleted),
            "records_lost": len(self.scan.lost),
            "renumbered": self.renumbered,
            "lost": scan["lost"],
            "problems": scan["problems"],
            "expected_records": scan["expected_records"],
            "catalog_lines": scan["catalog_lines"],
        }


def repair_tub(path: str | Path, out: str | Path) -> RepairReport:
    """Write every salvageable record of the tub at `path` as a new, valid tub at `out` (see the module
    notes); returns the report. Raises TubError when no record can be salvaged or `out` is not new."""
    scan = scan_tub(path)
    if not scan.records:
        raise TubError(f"{path}: no record could be salvaged ({len(scan.problems)} problems)")
    renumbered = any(r.index != k for k, r in enumerate(scan.records))
    inputs, types = list(scan.inputs), list(scan.types)
    if renumbered and SEQ_KEY not in inputs:
        inputs.append(SEQ_KEY)
        types.append("int")
    rows, deleted = [], []
    for k, r in enumerate(scan.records):
        values = {key: v for key, v in r.values.items() if key != IMAGE_KEY}
        if renumbered:
            values.setdefault(SEQ_KEY, r.index)
        rows.append(TubRow(r.session_id, r.timestamp_ms, values, scan.jpegs[r.index]))
        if r.index in scan.deleted:
            deleted.append(k)
    created = scan.manifest_metadata.get("created_at")
    created_at = (
        float(created) if isinstance(created, (int, float)) and not isinstance(created, bool) else None
    )
    write_tub(out, rows, TubLayout(inputs, types, scan.metadata, scan.max_len, created_at), deleted)
    return RepairReport(Path(path), Path(out), scan, renumbered)
