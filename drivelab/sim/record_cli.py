"""`drivelab sim record`: record an ordinary session headless, in virtual time, as fast as the CPU allows.

Only the standard library is imported here; the simulator, the car's pilots and OpenCV load when it runs.
Progress goes to stderr (and, with --progress-jsonl, to a JSON-lines file: what the server's record job
reads); the summary goes to stdout. Exit codes: 0 done, 1 not done (stopped by a signal, the sim-time limit
ran out before the laps, or a write failed), 2 bad flags or settings.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

DEFAULT_DATA_DIR = ".drivelab"  # the server's default (ServerSettings.data_dir), also from $DRIVELAB_DATA_DIR


def add_command(
    sub: Any,
    common: Callable[[argparse.ArgumentParser], None],
    world_settings: Callable[[argparse.Namespace, Any], dict[str, Any]],
    world_setup: Callable[[argparse.Namespace], tuple[Any, Any, Any]],
) -> None:
    """Add `record` to the `drivelab sim` subcommands: `common` adds the world and delay flags (those of
    `sim drive`), `world_setup` builds the world, delay and speed plan from them (as for `sim drive`), and
    `world_settings` reports them (stored in the session's provenance)."""
    p = sub.add_parser(
        "record",
        help="record a session (frames, labels, laps and wall hits) headless in virtual time",
        description="Drive the simulated car (the teacher, or an ONNX model with the teacher's steering as "
        "the label) for --laps laps or --seconds of sim time through the car's drive loop, and write an "
        "ordinary session into <data dir>/sessions/<id>/, durable when the command returns. A running "
        "server lists it after POST /api/sessions/adopt (or its next start); a record job registers it "
        "by itself.",
    )
    length = p.add_mutually_exclusive_group(required=True)
    length.add_argument("--laps", type=int, help="laps to drive")
    length.add_argument("--seconds", type=float, help="sim seconds to drive (20 frames a second)")
    common(p)
    p.add_argument(
        "--mode",
        choices=["teacher", "pilot_steering", "pilot"],
        default="teacher",
        help="who drives: the teacher (default), the model's steering at --throttle, or the model",
    )
    p.add_argument("--model", help="model artifact folder or .zip (for pilot_steering and pilot)")
    p.add_argument("--throttle", type=float, default=0.3, help="constant throttle of pilot_steering (0.3)")
    p.add_argument(
        "--data-dir",
        default=os.environ.get("DRIVELAB_DATA_DIR", DEFAULT_DATA_DIR),
        help="the server's data folder; the session goes into its sessions/ (default $DRIVELAB_DATA_DIR "
        f"or {DEFAULT_DATA_DIR})",
    )
    p.add_argument("--session-id", help="the session's id (default: a new s<date>-<time>-<hex> id)")
    p.add_argument("--car-id", default="sim-record", help="car id stored with the session (sim-record)")
    p.add_argument("--name", help="session name (one line)")
    p.add_argument("--notes", default="", help="free-text notes")
    p.add_argument("--tag", action="append", default=[], help="a tag (repeat for more), e.g. --tag slow")
    p.add_argument("--speed-label", help="speed label of the data, e.g. slow or fast")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality (default 90, as the car)")
    p.add_argument(
        "--sync-every", type=int, default=500, help="frames per durable batch (fdatasync; default 500)"
    )
    p.add_argument("--progress-jsonl", help="append machine-readable progress lines to this file")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run_record, world_settings=world_settings, world_setup=world_setup)


def run_record(args: argparse.Namespace) -> int:
    """Build the world, the plan and the model from the flags, record, and print the summary."""
    from drivelab.core.recording import SessionLabels
    from drivelab.sim.errors import SimError
    from drivelab.sim.record import RecordPlan, load_model
    from drivelab.sim.tracks import get_track

    progress_file = _open_progress(args.progress_jsonl)
    if progress_file is False:
        return 2
    try:
        plan = RecordPlan(
            laps=args.laps,
            seconds=args.seconds,
            mode=args.mode,
            throttle=args.throttle,
            jpeg_quality=args.jpeg_quality,
            car_id=args.car_id,
            sync_every=args.sync_every,
        )
        config, delay, speed = args.world_setup(args)
        get_track(args.track)  # an unknown track or a bad track file: a bad flag, before anything runs
        if args.mode == "teacher" and args.model:
            raise ValueError("--model drives only in --mode pilot_steering or pilot")
        if args.mode != "teacher" and not args.model:
            raise ValueError(f"--mode {args.mode} needs --model (a model artifact folder or .zip)")
        model = load_model(args.model) if args.model else None
        labels = SessionLabels(
            name=args.name, notes=args.notes, tags=tuple(args.tag), speed_label=args.speed_label
        )
    except (SimError, ValueError) as exc:
        return _fail(progress_file, exc, 2)

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _record(args, progress_file, stop, plan, config, delay, speed, model, labels)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _record(
    args: argparse.Namespace,
    progress_file: IO[str] | bool | None,
    stop: threading.Event,
    plan: Any,
    config: Any,
    delay: Any,
    speed: Any,
    model: Any,
    labels: Any,
) -> int:
    """Record with the checked settings (SIGINT/SIGTERM set `stop`: the frames so far are kept)."""
    from drivelab.sim.errors import SimError
    from drivelab.sim.record import STAGING_PREFIX, RecordProgress, record_session

    target = f"{args.laps} laps" if args.laps else f"{args.seconds:g} s"
    shown_at, shown_laps = 0.0, 0

    def progress(p: RecordProgress) -> None:
        """A line after each lap, and at most one a second otherwise."""
        nonlocal shown_at, shown_laps
        now = time.monotonic()
        if p.laps == shown_laps and now - shown_at < 1.0:
            return
        shown_at, shown_laps = now, p.laps
        line = {
            "event": "progress",
            "frames": p.frames,
            "laps": p.laps,
            "infractions": p.infractions,
            "sim_time_s": round(p.sim_time_s, 3),
            "wall_time_s": round(p.wall_time_s, 3),
            "frames_per_s": round(p.frames / max(p.wall_time_s, 1e-9), 1),
        }
        _emit(progress_file, line)
        if not args.quiet:
            print(
                f"{p.laps} laps / {target}, {p.frames} frames, {p.infractions} wall hits, "
                f"{p.sim_time_s:.1f} s sim in {p.wall_time_s:.1f} s ({line['frames_per_s']:.0f} frames/s)",
                file=sys.stderr,
            )

    settings = {
        **args.world_settings(args, speed),
        "mode": args.mode,
        "model": args.model,
        "throttle": args.throttle if args.mode == "pilot_steering" else None,
        "laps": args.laps,
        "seconds": args.seconds,
        "jpeg_quality": args.jpeg_quality,
    }
    sessions_dir = Path(args.data_dir) / "sessions"
    if args.session_id:  # a taken id is a bad flag (2), found before anything is driven
        sid = args.session_id
        trash = Path(args.data_dir) / "trash"  # the server's trash: a deleted session keeps its id
        for taken in (sessions_dir / sid, sessions_dir / f"{STAGING_PREFIX}{sid}", trash / sid):
            if os.path.lexists(taken):  # a dangling symlink takes the name too
                return _fail(
                    progress_file, ValueError(f"{taken} already exists: choose another session id"), 2
                )
    _emit(progress_file, {"event": "start", "laps": args.laps, "seconds": args.seconds})
    try:
        result = record_session(
            sessions_dir,
            plan,
            config=config,
            speed=speed,
            delay=delay,
            predictive=args.predictive,
            model=model,
            session_id=args.session_id,
            labels=labels,
            settings=settings,
            stop=stop,
            on_progress=progress,
        )
    except (SimError, OSError) as exc:
        return _fail(progress_file, exc, 1)
    out = result.to_dict()
    _emit(progress_file, {"event": "done", **out})
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"session {out['session_id']}: {out['frames']} frames, {out['laps']} laps, "
            f"{out['infractions']} wall hits, {out['events']} events\n"
            f"{out['sim_time_s']:.1f} s sim in {out['wall_time_s']:.2f} s wall: "
            f"{out['frames_per_s']:.0f} frames/s, {out['realtime_factor']:.1f}x real time\n"
            f"folder {out['path']}"
        )
    if not result.completed:
        why = "stopped early" if stop.is_set() else "the sim-time limit ran out before all laps were done"
        print(f"warning: {why}; the frames so far are the session", file=sys.stderr)
        return 1
    return 0


def _open_progress(path: str | None) -> IO[str] | bool | None:
    """The progress file opened for appending (line-buffered), None without one, False if it cannot be."""
    if path is None:
        return None
    try:
        return open(path, "a", buffering=1, encoding="utf-8")
    except OSError as exc:
        print(f"error: --progress-jsonl {path}: {exc}", file=sys.stderr)
        return False


def _emit(f: IO[str] | bool | None, event: dict[str, Any]) -> None:
    if isinstance(f, bool) or f is None:
        return
    f.write(json.dumps(event) + "\n")


def _fail(f: IO[str] | bool | None, exc: BaseException, code: int) -> int:
    _emit(f, {"event": "error", "message": str(exc)})
    print(f"error: {exc}", file=sys.stderr)
    return code
