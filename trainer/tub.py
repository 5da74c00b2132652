"""Donkey Car tub v2 folders, read and written exactly as donkeycar 5.x's `datastore_v2` lays them out.

A tub is ``manifest.json`` (five JSON lines: inputs, types, user metadata, manifest metadata with
``created_at`` and ``sessions``, catalog metadata with ``paths``, ``current_index``, ``max_len`` and
``deleted_indexes``), pairs ``catalog_N.catalog`` (one JSON record per line, keys sorted) +
``catalog_N.catalog_manifest`` (one JSON line: ``created_at``, ``line_lengths`` counting the newline,
``path``, ``start_index``), a new pair every ``max_len`` records, and ``images/{index}_cam_image_array_.jpg``.
Deletion only lists indexes in ``deleted_indexes``. Anything else is a `TubError` naming the file and line.
Catalog and image names are plain file names: a name with a folder part (``../../x``, ``/etc/x``) or one that
resolves outside the tub (a symlink) is refused, so nothing outside the tub folder is ever read.

`read_tub` is strict (the first problem is a `TubError`). `scan_tub` reads a damaged tub leniently and
lists every problem (`drivelab tub check`); `repair_tub` writes what it salvaged as a new tub
(`drivelab tub repair`).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.errors import TubError

IMAGE_KEY = "cam/image_array"
ANGLE_KEY = "user/angle"
THROTTLE_KEY = "user/throttle"
MODE_KEY = "user/mode"
REQUIRED_INPUTS = {IMAGE_KEY: "image_array", ANGLE_KEY: "float", THROTTLE_KEY: "float"}
SESSION_ID_RE = re.compile(r"^\d\d-\d\d-\d\d_\d+$")
DEFAULT_MAX_LEN = 1000  # donkeycar's Tub default


def image_name(index: int, key: str = IMAGE_KEY) -> str:
    """Donkey's image name: '_'.join([index, key with '/' -> '_', '.jpg']), hence the trailing underscore."""
    return "_".join([str(index), key.replace("/", "_"), ".jpg"])


def plain_name_problem(name: str) -> str | None:
    """Why `name` is not a plain file name inside its folder (no folder part, not absolute), or None."""
    if not name or name in (".", "..") or "\x00" in name:
        return f"{name!r} is not a file name"
    if "/" in name or "\\" in name or Path(name).is_absolute():
        return f"{name!r} is not a plain file name (a folder part or an absolute path would leave the tub)"
    return None


def confined_path(folder: Path, name: str) -> tuple[Path, str | None]:
    """(folder / name, None), or the path and why it is refused: not a plain name, or it resolves outside."""
    problem = plain_name_problem(name)
    path = folder / name if problem is None else folder
    if problem is None and path.resolve().parent != folder.resolve():
        problem = f"{name!r} resolves outside {folder} (a symlink?)"
    return path, problem


@dataclass(frozen=True)
class TubRecord:
    """One catalog line. `values` holds every input key present in the line (`user/angle`, ...)."""

    index: int
    session_id: str
    timestamp_ms: int
    values: dict[str, Any]

    @property
    def image(self) -> str:
        return str(self.values[IMAGE_KEY])


@dataclass(frozen=True)
class Tub:
    """A parsed tub: manifest fields plus every record (deleted ones included; see `deleted`)."""

    path: Path
    inputs: list[str]
    types: list[str]
    metadata: dict[str, Any]
    manifest_metadata: dict[str, Any]
    max_len: int
    deleted: frozenset[int]
    records: list[TubRecord]

    @property
    def sessions(self) -> list[str]:
        """Tub session ids in recording order (from the manifest, else from the records)."""
        listed = self.manifest_metadata.get("sessions", {}).get("all_full_ids")
        if isinstance(listed, list) and listed:
            return [str(s) for s in listed]
        return list(dict.fromkeys(r.session_id for r in self.records))

    def jpeg(self, record: TubRecord) -> bytes:
        """The image bytes of a record, exactly as stored; never reads outside the tub's images/ folder."""
        p, problem = confined_path(self.path / "images", record.image)
        if problem is not None:
            raise TubError(f"{self.path}: image of record {record.index} refused: {problem}")
        try:
            return p.read_bytes()
        except OSError as exc:
            raise TubError(f"{p}: image of record {record.index} is unreadable: {exc}") from exc


def _json_line(text: str, where: str) -> Any:
    try:
        return json.loads(text)
    except ValueError as exc:
        raise TubError(f"{where}: not valid JSON ({exc})") from exc
    except RecursionError:
        raise TubError(f"{where}: JSON nested too deeply") from None


def _read_manifest(path: Path) -> tuple[list[str], list[str], dict[str, Any], dict[str, Any], dict[str, Any]]:
    mpath = path / "manifest.json"
    if not path.is_dir():
        raise TubError(f"{path}: not a folder (a tub is a folder holding manifest.json)")
    try:
        lines = mpath.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError as exc:
        raise TubError(f"{path}: no manifest.json, so this is not a Donkey tub v2 folder") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise TubError(f"{mpath}: unreadable ({exc})") from exc
    lines = [ln for ln in lines if ln.strip()]
    if len(lines) != 5:
        raise TubError(
            f"{mpath}: expected 5 JSON lines (inputs, types, metadata, manifest, catalogs), got {len(lines)}"
        )
    parsed = [_json_line(ln, f"{mpath} line {i + 1}") for i, ln in enumerate(lines)]
    inputs, types, metadata, manifest_meta, catalog_meta = parsed
    if not (isinstance(inputs, list) and isinstance(types, list) and len(inputs) == len(types)):
        raise TubError(f"{mpath}: lines 1-2 must be equally long lists of input names and types")
    for name, typ in REQUIRED_INPUTS.items():
        if name not in inputs or types[inputs.index(name)] != typ:
            raise TubError(f"{mpath}: input {name!r} of type {typ!r} is required for driving data")
    if not isinstance(metadata, dict) or not isinstance(manifest_meta, dict):
        raise TubError(f"{mpath}: lines 3-4 must be JSON objects")
    if not isinstance(catalog_meta, dict) or not {
        "paths",
        "current_index",
        "max_len",
        "deleted_indexes",
    } <= set(catalog_meta):
        raise TubError(f"{mpath} line 5: needs paths, current_index, max_len and deleted_indexes")
    return inputs, types, metadata, manifest_meta, catalog_meta


def _read_catalog(path: Path, name: str) -> list[tuple[int, str]]:
    """(line number, text) of every line of a catalog, checked against its catalog_manifest."""
    cpath = path / name
    mpath = cpath.with_suffix(".catalog_manifest")
    try:
        manifest = _json_line(mpath.read_text(encoding="utf-8").strip(), str(mpath))
        text = cpath.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise TubError(
            f"{path}: {Path(exc.filename or name).name} listed in manifest.json is missing"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise TubError(f"{cpath}: unreadable ({exc})") from exc
    lengths = manifest.get("line_lengths") if isinstance(manifest, dict) else None
    if not isinstance(lengths, list):
        raise TubError(f"{mpath}: no line_lengths list")
    if text and not text.endswith("\n"):
        raise TubError(f"{cpath}: last line is cut off (partial write?)")
    lines = text.splitlines(keepends=True)
    if len(lines) != len(lengths):
        raise TubError(
            f"{cpath}: {len(lines)} lines but its catalog_manifest lists {len(lengths)} (partial tub)"
        )
    for k, (ln, want) in enumerate(zip(lines, lengths, strict=True)):
        if len(ln) != want:
            raise TubError(f"{cpath} line {k + 1}: {len(ln)} characters, catalog_manifest says {want}")
    return [(k + 1, ln.rstrip("\n")) for k, ln in enumerate(lines)]


def _parse_record(line: str, where: str, expect_index: int) -> TubRecord:
    rec = _json_line(line, where)
    if not isinstance(rec, dict):
        raise TubError(f"{where}: a record must be a JSON object")
    index, session, ts = rec.get("_index"), rec.get("_session_id"), rec.get("_timestamp_ms")
    if not isinstance(index, int) or index != expect_index:
        raise TubError(f"{where}: _index {index!r}, expected {expect_index}")
    if not isinstance(session, str) or not isinstance(ts, int):
        raise TubError(f"{where}: _session_id (str) and _timestamp_ms (int) are required")
    if not isinstance(rec.get(IMAGE_KEY), str):
        raise TubError(f"{where}: {IMAGE_KEY} must name an image file")
    bad_name = plain_name_problem(rec[IMAGE_KEY])
    if bad_name is not None:
        raise TubError(f"{where}: record {index}: image {bad_name}; images lie in the tub's images/ folder")
    for key in (ANGLE_KEY, THROTTLE_KEY):
        v = rec.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise TubError(f"{where}: {key} must be a finite number, got {v!r}")
    values = {k: v for k, v in rec.items() if not k.startswith("_")}
    return TubRecord(index=index, session_id=session, timestamp_ms=ts, values=values)


REPAIR_HINT = (
    "`drivelab tub check TUB` lists every problem; `drivelab tub repair TUB --out NEW` salvages the rest"
)


def read_tub(path: str | Path) -> Tub:
    """Parse and check a whole tub (records and image presence); raises TubError with file and line (and,
    for a damaged tub with a readable manifest, the check/repair hint)."""
    root = Path(path)
    inputs, types, metadata, manifest_meta, cat = _read_manifest(root)
    try:
        return _read_records(root, inputs, types, metadata, manifest_meta, cat)
    except TubError as exc:
        raise TubError(f"{exc} ({REPAIR_HINT})") from exc


def _read_records(
    root: Path,
    inputs: list[str],
    types: list[str],
    metadata: dict[str, Any],
    manifest_meta: dict[str, Any],
    cat: dict[str, Any],
) -> Tub:
    paths, current, max_len, deleted = (
        cat["paths"],
        cat["current_index"],
        cat["max_len"],
        cat["deleted_indexes"],
    )
    if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise TubError(f"{root / 'manifest.json'} line 5: paths must be a list of catalog names")
    if not isinstance(deleted, list) or not all(isinstance(i, int) for i in deleted):
        raise TubError(f"{root / 'manifest.json'} line 5: deleted_indexes must be a list of integers")
    for name in paths:
        bad_name = plain_name_problem(name)
        if bad_name is not None:
            raise TubError(f"{root / 'manifest.json'} line 5: catalog {bad_name}")
    records: list[TubRecord] = []
    for name in paths:
        start = len(records)
        for lineno, line in _read_catalog(root, name):
            records.append(_parse_record(line, f"{root / name} line {lineno}", start + lineno - 1))
    if current != len(records):
        raise TubError(
            f"{root}: manifest current_index is {current} but the catalogs hold {len(records)} records"
        )
    bad = [i for i in deleted if not 0 <= i < len(records)]
    if bad:
        raise TubError(f"{root}: deleted_indexes {bad} are outside 0..{len(records) - 1}")
    deleted_set = frozenset(deleted)
    for r in records:
        image, problem = confined_path(root / "images", r.image)
        if problem is not None:
            raise TubError(f"{root}: image of record {r.index} refused: {problem}")
        if r.index not in deleted_set and not image.is_file():
            raise TubError(f"{image}: image of record {r.index} is missing")
    return Tub(root, inputs, types, metadata, manifest_meta, int(max_len), deleted_set, records)


@dataclass(frozen=True)
class TubRow:
    """What `write_tub` stores for one record: session id, wall time in ms, input values and the JPEG."""

    session_id: str
    timestamp_ms: int
    values: dict[str, Any]  # input key -> value; None values are skipped, as donkeycar does
    jpeg: bytes


@dataclass(frozen=True)
class TubLayout:
    """Manifest-level choices of a written tub."""

    inputs: list[str]
    types: list[str]
    metadata: dict[str, Any] = field(default_factory=dict)
    max_len: int = DEFAULT_MAX_LEN
    created_at: float | None = None


def _catalog_manifest_line(created_at: float, lengths: list[int], name: str, start: int) -> str:
    return json.dumps({"created_at": created_at, "line_lengths": lengths, "path": name, "start_index": start})


def write_tub(
    path: str | Path, rows: Sequence[TubRow], layout: TubLayout, deleted: Sequence[int] = ()
) -> Path:
    """Write a new tub folder (must not exist or be empty) that donkeycar 5.x reads; returns its path."""
    root = Path(path)
    if root.exists() and any(root.iterdir()):
        raise TubError(f"{root}: exists and is not empty; a tub is written into a new folder")
    if IMAGE_KEY not in layout.inputs or layout.max_len < 1:
        raise TubError(f"a tub needs the {IMAGE_KEY} input and max_len >= 1")
    if any(not 0 <= i < len(rows) for i in deleted):
        raise TubError(f"deleted indexes must lie in 0..{len(rows) - 1}")
    (root / "images").mkdir(parents=True, exist_ok=True)
    created = time.time() if layout.created_at is None else layout.created_at
    known = set(layout.inputs)
    paths: list[str] = []
    for start in range(0, max(len(rows), 1), layout.max_len):
        name = f"catalog_{len(paths)}.catalog"
        paths.append(name)
        lines: list[str] = []
        for index in range(start, min(start + layout.max_len, len(rows))):
            row = rows[index]
            rec: dict[str, Any] = {k: v for k, v in row.values.items() if v is not None and k in known}
            rec[IMAGE_KEY] = image_name(index)
            rec.update(
                {"_timestamp_ms": int(row.timestamp_ms), "_index": index, "_session_id": row.session_id}
            )
            (root / "images" / rec[IMAGE_KEY]).write_bytes(row.jpeg)
            lines.append(json.dumps(rec, allow_nan=False, sort_keys=True) + "\n")
        (root / name).write_text("".join(lines), encoding="utf-8")
        manifest_line = _catalog_manifest_line(created, [len(ln) for ln in lines], f"{name}_manifest", start)
        (root / f"{name}_manifest").write_text(manifest_line + "\n", encoding="utf-8")
    sessions = list(dict.fromkeys(r.session_id for r in rows))
    last = sessions[-1] if sessions else time.strftime("%y-%m-%d_0", time.localtime(created))
    last_id = int(last.rsplit("_", 1)[1]) if SESSION_ID_RE.match(last) else len(sessions) - 1
    manifest_meta = {
        "created_at": created,
        "sessions": {"all_full_ids": sessions, "last_id": last_id, "last_full_id": last},
    }
    catalog_meta = {
        "paths": paths,
        "current_index": len(rows),
        "max_len": layout.max_len,
        "deleted_indexes": sorted(set(deleted)),
    }
    lines5 = [layout.inputs, layout.types, layout.metadata, manifest_meta, catalog_meta]
    (root / "manifest.json").write_text("".join(json.dumps(x) + "\n" for x in lines5), encoding="utf-8")
    return root
