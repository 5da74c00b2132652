"""`drivelab sim calibrate`: a real car's measurements -> a car file for the simulator, and its capability.

Only the standard library is imported here; the simulator is imported when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

PAPER_EXPERT_LAP_S = 8.33  # the paper's expert mean lap on its 17 m track


def add_command(sub: Any) -> None:
    """Add `sim calibrate` under `drivelab sim`."""
    cal = sub.add_parser(
        "calibrate",
        help="turn a real car's measurements (JSON) into simulator parameters (a car file)",
        description="Read a real car's measurements (docs/calibrate.md: turning circles, a coast-down, a "
        "steering step, the servo's rate), print the simulator parameters they give beside the defaults, "
        "write them as a car file for --car, and show the calibrated car's lap-time capability.",
    )
    cal.add_argument("measurements", help="measurements JSON file (docs/calibrate.md)")
    cal.add_argument("-o", "--out", help="write the car file here (use it with `drivelab sim drive --car`)")
    cal.add_argument("--track", default="tartu17", help="track for the capability lap (default tartu17)")
    cal.add_argument("--no-capability", action="store_true", help="skip the capability lap (a few seconds)")
    cal.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    cal.set_defaults(func=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    from drivelab.sim.calibrate import calibrate, parse_measurements
    from drivelab.sim.carfile import changed_fields, save_car_file
    from drivelab.sim.characterize import capability_lap
    from drivelab.sim.errors import SimError

    path = Path(args.measurements)
    try:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            print(f"error: cannot read {path}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            print(f"error: {path} is not JSON: {exc}", file=sys.stderr)
            return 2
        measurements = parse_measurements(doc, str(path))
        result = calibrate(measurements)
        capability = None
        if not args.no_capability:
            if not args.json:
                print(f"driving the capability laps on {args.track} ...", file=sys.stderr)
            capability = capability_lap(args.track, car=result.params)
    except SimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    provenance = {"measurements": str(path), **result.to_dict()}
    if capability is not None:
        provenance["capability_lap_s"] = capability.lap_time_s
    if args.out:
        try:
            save_car_file(args.out, result.params, name=measurements.name, provenance=provenance)
        except OSError as exc:
            print(f"error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    if args.json:
        out = {"name": measurements.name, "params": changed_fields(result.params), **provenance}
        if args.out:
            out["car_file"] = args.out
        print(json.dumps(out))
        return 0
    rows = [(d.name, f"{d.default:.4g}", f"{d.value:.4g}", d.source) for d in result.derived]
    header = ("parameter", "default", "calibrated", "from")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    for r in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip())
    for note in result.notes:
        print(f"note: {note}")
    if capability is not None:
        if capability.lap_time_s == float("inf"):
            print(f"capability: no clean lap on {args.track} with the plans tried")
        elif args.track == "tartu17":  # the paper's track: its expert mean is the bar
            verdict = "faster than" if capability.lap_time_s < PAPER_EXPERT_LAP_S else "slower than"
            print(
                f"capability: fastest clean lap on {args.track} {capability.lap_time_s:.2f} s "
                f"({verdict} the paper's expert mean {PAPER_EXPERT_LAP_S} s)"
            )
        else:
            print(f"capability: fastest clean lap on {args.track} {capability.lap_time_s:.2f} s")
    if args.out:
        print(f"wrote {args.out}: use it with `drivelab sim drive --car {args.out}`")
    return 0
