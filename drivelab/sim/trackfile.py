"""Track specs and JSON track files: parsing and validation, with errors naming the file and the field."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from drivelab.sim.errors import TrackError
from drivelab.sim.track import Segment, StartTape, Track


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


def _colour(raw: Any, at: str) -> tuple[int, int, int]:
    """An RGB colour from [r, g, b] (integers 0-255) or "#rrggbb"."""
    if isinstance(raw, str) and len(raw) == 7 and raw[0] == "#":
        try:
            return (int(raw[1:3], 16), int(raw[3:5], 16), int(raw[5:7], 16))
        except ValueError:
            pass
    elif (
        isinstance(raw, list)
        and len(raw) == 3
        and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in raw)
    ):
        return (raw[0], raw[1], raw[2])
    raise TrackError(f"{at}: 'colour' must be [r, g, b] with integers 0-255 or \"#rrggbb\", got {raw!r}")


def parse_start_tape(raw: Any, where: str) -> StartTape:
    """The validated `start_tape` object; missing fields take StartTape's defaults."""
    at = f"{where}: start_tape"
    if not isinstance(raw, dict):
        raise TrackError(f"{at} must be an object, got {type(raw).__name__}")
    extra = set(raw) - {"colour", "width", "progress"}
    if extra:
        raise TrackError(f"{at}: unknown field(s) {sorted(extra)} (allowed: colour, width, progress)")
    default = StartTape()
    colour = _colour(raw["colour"], at) if "colour" in raw else default.colour
    hi, lo = max(colour), min(colour)
    if hi < 60 or (hi - lo) / hi < 0.35:
        raise TrackError(
            f"{at}: 'colour' {list(colour)} is too grey or dark: a detector finds the tape by its hue, and "
            "a white or grey tape looks like the edge tape (use a saturated colour, e.g. [28, 94, 196])"
        )
    width = _num(raw, "width", at) if "width" in raw else default.width
    if not 0.01 <= width <= 0.3:
        raise TrackError(f"{at}: 'width' must be within [0.01, 0.3] m, got {width}")
    progress = _num(raw, "progress", at, positive=False) if "progress" in raw else default.progress
    if progress < 0:
        raise TrackError(f"{at}: 'progress' must be >= 0 m, got {progress}")
    return StartTape(colour, width, progress)


def track_from_spec(spec: Any, where: str = "track spec") -> Track:
    """Build a Track from a spec dict; every problem raises TrackError naming the field."""
    if not isinstance(spec, dict):
        raise TrackError(f"{where}: must be a JSON object, got {type(spec).__name__}")
    extra = set(spec) - {"name", "width", "segments", "room_margin", "description", "start_tape"}
    if extra:
        raise TrackError(f"{where}: unknown field(s) {sorted(extra)}")
    name = spec.get("name")
    if not isinstance(name, str) or not name.strip():
        raise TrackError(f"{where}: 'name' must be a non-empty string")
    width = _num(spec, "width", where)
    margin = _num(spec, "room_margin", where) if "room_margin" in spec else 1.0
    tape = parse_start_tape(spec["start_tape"], where) if "start_tape" in spec else None
    return Track(name, width, parse_segments(spec.get("segments"), where), margin, where, tape)


def load_track_file(path: str | Path) -> Track:
    """Load a track JSON file (schema in docs/tracks.md); errors name the file and the field."""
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
