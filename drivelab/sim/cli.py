"""`drivelab sim drive`, `preview` and `record` (drivelab/sim/record_cli.py): the simulated car, headless, in
virtual time.

Only the standard library is imported here; the simulator is imported when a command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

SPEED_HELP = "slow (~24 s laps), fast (~15 s), expert (~8.3 s, curvature profile capped at 2.2 m/s) or m/s"
VARIANCE_HELP = (
    "a real lab's variance, drawn from the seed: all (default), none, or a comma-separated list of compute, "
    "lighting, start_pose, friction, servo, battery, pace"
)


def add_commands(subparsers: Any) -> None:
    """Add `sim drive`, `sim preview` and `sim record` to the drivelab command."""
    sim = subparsers.add_parser(
        "sim", help="the simulated car: drive the teacher, preview frames and paths, record sessions"
    )
    sub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    sim.set_defaults(func=lambda args: (sim.print_help(), 2)[1])

    drive = sub.add_parser(
        "drive",
        help="drive the expert teacher for N laps and print lap times and infractions",
        description="Drive the expert teacher headless in virtual time through the car agent's drive loop "
        "(delay pipeline included) and print lap times and infractions.",
    )
    _common(drive)
    drive.add_argument("--laps", type=int, default=10, help="laps to drive (default 10)")
    drive.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    drive.add_argument("--quiet", action="store_true", help="no per-lap progress on stderr")
    drive.set_defaults(func=_drive)

    preview = sub.add_parser(
        "preview",
        help="write a contact sheet of camera frames and a top-down path picture (PNG)",
        description="Drive the teacher and write sim-frames.png (camera frames) and sim-path.png (the path "
        "coloured by speed, wall hits marked) into --out.",
    )
    _common(preview)
    preview.add_argument("--out", required=True, help="directory for the PNG files")
    preview.add_argument("--laps", type=int, default=2, help="laps to drive for the path picture (default 2)")
    preview.add_argument("--frames", type=int, default=18, help="frames on the contact sheet (default 18)")
    preview.add_argument("--prefix", default="sim", help="file name prefix (default 'sim')")
    preview.add_argument("--json", action="store_true", help="print the written paths and figures as JSON")
    preview.set_defaults(func=_preview)

    from drivelab.sim import calibrate_cli, record_cli  # standard library only at import, like this module

    record_cli.add_command(sub, _common, _settings, _setup)
    calibrate_cli.add_command(sub)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", default="fast", help=SPEED_HELP + " (default fast)")
    p.add_argument("--delay-ms", type=float, default=0.0, help="artificial delay before each command (ms)")
    p.add_argument("--compute-ms", type=float, default=24.0, help="nominal pilot compute time (default 24)")
    p.add_argument("--measured", action="store_true", help="use the teacher's measured compute time instead")
    p.add_argument("--pipelined", action="store_true", help="keep 20 Hz decisions; only latency grows")
    p.add_argument("--predictive", action="store_true", help="teacher forward-simulates its queued commands")
    p.add_argument("--track", default="tartu17", help="built-in track name or track JSON file")
    p.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    p.add_argument("--variance", default="all", help=VARIANCE_HELP)
    p.add_argument("--car", metavar="FILE", help="car file of calibrated parameters (drivelab sim calibrate)")
    p.add_argument("--penalty-s", type=float, default=1.0, help="hold time after a wall hit (default 1 s)")
    p.add_argument("--no-effects", action="store_true", help="camera noise, blur and lighting drift off")


def _setup(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    from dataclasses import replace

    from car_agent.drive import DelayConfig
    from drivelab.sim.config import SimConfig
    from drivelab.sim.teacher import parse_speed
    from drivelab.sim.variance import parse_variance

    if args.laps is not None and args.laps < 1:
        raise ValueError("--laps must be at least 1")
    variance = parse_variance(args.variance)
    config = SimConfig(track=args.track, seed=args.seed, penalty_s=args.penalty_s, variance=variance)
    if args.car:
        from drivelab.sim.carfile import load_car_file

        config = replace(config, car=load_car_file(args.car))
    if args.no_effects:
        config = config.with_effects(False)
    delay = DelayConfig(
        artificial_delay_s=args.delay_ms / 1000.0,
        compute="measured" if args.measured else "nominal",
        nominal_compute_s=args.compute_ms / 1000.0,
        pipelined=args.pipelined,
    )
    return config, delay, parse_speed(args.speed)


def _drive(args: argparse.Namespace) -> int:
    from drivelab.sim.errors import SimError
    from drivelab.sim.events import LapEvent, SimEvent
    from drivelab.sim.session import drive_laps

    try:
        config, delay, plan = _setup(args)

        def progress(event: SimEvent) -> None:
            if args.quiet:
                return
            if isinstance(event, LapEvent):
                print(
                    f"lap {event.lap}/{args.laps}: {event.lap_time:.2f} s, {event.infractions} infractions",
                    file=sys.stderr,
                )

        result = drive_laps(
            args.laps, config=config, plan=plan, delay=delay, predictive=args.predictive, on_event=progress
        )
    except (SimError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = result.to_dict()
    out["settings"] = _settings(args, plan)
    if args.json:
        print(json.dumps(out))
        return 0 if result.completed else 1
    print(f"{'lap':>4} {'time (s)':>9} {'infractions':>12}")
    for lap in out["laps"]:
        print(f"{lap['lap']:>4} {lap['lap_time_s']:>9.2f} {lap['infractions']:>12}")
    mean = out["lap_time_mean_s"]
    print(
        f"laps {len(out['laps'])}/{args.laps}, mean lap (from lap 2) {mean if mean is not None else '-'} s, "
        f"infractions {out['infractions']}, decisions {out['loop'].get('decision_hz', 0)} Hz, "
        f"latency p50 {out['loop'].get('latency_ms_p50', '-')} ms "
        f"(frame age {out['loop'].get('frame_age_ms_p50', '-')} ms), "
        f"{out['sim_time_s']:.1f} s sim in {out['wall_time_s']:.2f} s ({out['realtime_factor']}x real time)"
    )
    if not result.completed:
        print("warning: the sim-time limit ran out before all laps were done", file=sys.stderr)
        return 1
    return 0


def _settings(args: argparse.Namespace, plan: Any) -> dict[str, Any]:
    from drivelab.core.variance import variance_sources, variance_text

    return {
        "track": args.track,
        "seed": args.seed,
        "variance": variance_text(variance_sources(args.variance)),  # the canonical text
        "speed": args.speed,
        "target_speed_m_s": plan.speed,
        "speed_profile": plan.profile,
        "delay_ms": args.delay_ms,
        "compute": "measured" if args.measured else "nominal",
        "compute_ms": None if args.measured else args.compute_ms,
        "pipelined": args.pipelined,
        "predictive": args.predictive,
        "effects": not args.no_effects,
        "car_file": args.car,
    }


def _preview(args: argparse.Namespace) -> int:
    from pathlib import Path

    from car_agent.drive import StepRecord
    from drivelab.sim.errors import SimError
    from drivelab.sim.preview import contact_sheet, path_map, write_png
    from drivelab.sim.session import drive_laps
    from drivelab.sim.tracks import get_track

    if args.frames < 1:
        print("error: --frames must be at least 1", file=sys.stderr)
        return 2
    frames: list[Any] = []
    labels: list[str] = []
    every = 10  # one contact-sheet frame per half second of 20 Hz decisions

    def grab(record: StepRecord) -> None:
        if len(frames) < args.frames and record.obs.seq % every == 1:
            frames.append(record.obs.image)
            speed = record.obs.speed or 0.0
            labels.append(
                f"t={record.obs.capture_time:5.2f}s {speed:.2f}m/s s={record.applied.steering:+.2f}"
            )

    try:
        config, delay, plan = _setup(args)
        result = drive_laps(
            args.laps,
            config=config,
            plan=plan,
            delay=delay,
            predictive=args.predictive,
            sample_every=1,
            on_frame=grab,
        )
        track = get_track(args.track)
    except (SimError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    title = (
        f"{track.name}: teacher {args.speed}{' predictive' if args.predictive else ''}, "
        f"delay {args.delay_ms:g} ms, {len(result.laps)} laps"
    )
    sheet = write_png(out / f"{args.prefix}-frames.png", contact_sheet(frames, labels, cols=6))
    path = write_png(
        out / f"{args.prefix}-path.png", path_map(track, result.samples, result.infractions, title=title)
    )
    summary = {"frames_png": str(sheet), "path_png": str(path), **result.to_dict()}
    summary.pop("infraction_events")
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {sheet} and {path}: {len(result.laps)} laps, {len(result.infractions)} wall hits")
    return 0
