"""Track specs and JSON track files: parsing and validation, with errors naming the file and the field."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from drivelab.sim.errors import TrackError
from drivelab.sim.track import Segment, Track


def _num(spec: dict[str, Any], key: str, where: str, *, positive: bool = True) -> float:
    if key not in spec:
        raise TrackError(f"{where}: missing field {key!r}")
    value = spec[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise TrackError(f"{where}: field {key!r} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise TrackError(f"{where}: field {key!r} must be > 0, got {value!r}")
    return float(value)


def parse_segments(raw: Any, where: str) -> list[Segment]:
    """Validated segments from the spec's `segments` list."""
    if not isinstance(raw, list) or not raw:
        raise TrackError(f"{where}: 'segments' must be a non-empty list")
    segments: list[Segment] = []
    for i, item in enumerate(raw):
        at = f"{where}: segments[{i}]"
        if not isinstance(item, dict):
            raise TrackError(f"{at} must be an object, got {type(item).__name__}")
        kind = item.get("type")
        allowed = {"straight": {"type", "length"}, "arc": {"type", "radius", "angle_deg"}}
        if kind not in allowed:
            raise TrackError(f"{at}: 'type' must be 'straight' or 'arc', got {kind!r}")
        extra = set(item) - allowed[kind]
        if extra:
            raise TrackError(f"{at}: unknown field(s) {sorted(extra)} for a {kind}")
        if kind == "straight":
            segments.append(Segment("straight", _num(item, "length", at)))
        else:
            radius = _num(item, "radius", at)
            angle_deg = _num(item, "angle_deg", at, positive=False)
            if angle_deg == 0 or abs(angle_deg) > 360:
                raise TrackError(f"{at}: 'angle_deg' must be non-zero and within ±360, got {angle_deg}")
            angle = math.radians(angle_deg)
            segments.append(Segment("arc", radius * abs(angle), radius, angle))
    if segments[0].kind != "straight":
        raise TrackError(f"{where}: segments[0] must be a straight (the start/finish line lies on it)")
    return segments


def track_from_spec(spec: Any, where: str = "track spec") -> Track:
    """Build a Track from a spec dict; every problem raises TrackError naming the field."""
    if not isinstance(spec, dict):
        raise TrackError(f"{where}: must be a JSON object, got {type(spec).__name__}")
    extra = set(spec) - {"name", "width", "segments", "room_margin", "description"}
    if extra:
        raise TrackError(f"{where}: unknown field(s) {sorted(extra)}")
    name = spec.get("name")
    if not isinstance(name, str) or not name.strip():
        raise TrackError(f"{where}: 'name' must be a non-empty string")
    width = _num(spec, "width", where)
    margin = _num(spec, "room_margin", where) if "room_margin" in spec else 1.0
    return Track(name, width, parse_segments(spec.get("segments"), where), margin, where)


def load_track_file(path: str | Path) -> Track:
    """Load a track JSON file (schema in docs/sim.md); errors name the file and the field."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise TrackError(f"{p}: cannot read track file: {exc.strerror or exc}") from exc
    try:
        spec = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TrackError(f"{p}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc
    return track_from_spec(spec, str(p))
