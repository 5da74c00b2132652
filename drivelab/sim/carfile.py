"""Car parameter files: a JSON object of `CarParams` fields that differ from the defaults (a calibrated car).

    {"name": "lab car 3", "params": {"max_steer_deg": 24.1, "servo_tau": 0.082, ...}, "provenance": {...}}

`load_car_file(path)` gives the `CarParams` (every field checked by CarParams itself, unknown fields refused
with the file and the field named); `save_car_file` writes one. `drivelab sim calibrate` writes these files
from a real car's measurements (docs/calibrate.md) and every `drivelab sim ...` command takes `--car FILE`.
"""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from drivelab.sim.errors import SimConfigError
from drivelab.sim.physics import CarParams

MAX_BYTES = 1 << 20
FIELDS = {f.name for f in fields(CarParams)}


def car_params_from_dict(params: dict[str, Any], where: str, base: CarParams | None = None) -> CarParams:
    """`base` (the defaults) with `params` fields replaced; SimConfigError naming `where` and the field."""
    if not isinstance(params, dict):
        raise SimConfigError(f"{where}: 'params' must be an object of CarParams fields")
    unknown = sorted(set(params) - FIELDS)
    if unknown:
        raise SimConfigError(f"{where}: unknown car parameter(s) {', '.join(unknown)}")
    for name, value in params.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise SimConfigError(f"{where}: params.{name} must be a finite number, got {value!r}")
    try:
        return replace(base or CarParams(), **{k: float(v) for k, v in params.items()})
    except SimConfigError as exc:
        raise SimConfigError(f"{where}: {exc}") from None


def load_car_file(path: str | Path) -> CarParams:
    """The CarParams of a car file; SimConfigError naming the file when missing, not JSON or invalid."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_BYTES:
            raise SimConfigError(f"{p}: a car file is at most {MAX_BYTES} bytes")
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SimConfigError(f"{p}: cannot read the car file ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SimConfigError(f"{p}: not a JSON car file ({exc})") from None
    if not isinstance(doc, dict) or "params" not in doc:
        raise SimConfigError(f"{p}: a car file is an object with 'params' (CarParams fields)")
    extra = sorted(set(doc) - {"name", "params", "provenance"})
    if extra:
        raise SimConfigError(f"{p}: unknown key(s) {', '.join(extra)} (name, params, provenance)")
    return car_params_from_dict(doc["params"], str(p))


def changed_fields(params: CarParams, base: CarParams | None = None) -> dict[str, float]:
    """The fields of `params` that differ from `base` (the defaults), exactly (a rounded value could leave
    CarParams' range)."""
    ref = base or CarParams()
    return {
        f.name: float(getattr(params, f.name))
        for f in fields(CarParams)
        if getattr(params, f.name) != getattr(ref, f.name)
    }


def save_car_file(path: str | Path, params: CarParams, *, name: str, provenance: dict[str, Any]) -> Path:
    """Write `params` (only the fields that differ from the defaults) as a car file; returns the path."""
    p = Path(path)
    doc = {"name": name, "params": changed_fields(params), "provenance": provenance}
    p.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return p
