"""`drivelab check` and `drivelab repair`: a recorded session's health, and a clean copy of what it holds.

Only the standard library is imported at module level; the recording module loads when a command runs.
Donkey tubs are `drivelab tub check` / `drivelab tub repair`'s job: given one, these commands say so.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

# Exit codes: 0 healthy (check) or repaired (repair), 1 damaged (check) or a repair that did not verify,
# 2 not a session this command handles (a Donkey tub, a newer format, nothing there) or a refused --out.
HEALTHY, DAMAGED, REFUSED = 0, 1, 2


def add_commands(subparsers: Any) -> None:
    """Add `check` and `repair` to the drivelab command."""
    p = subparsers.add_parser(
        "check",
        help="report a recorded session's health (exit 0 healthy, 1 damaged)",
        description=(
            "Read every record of a session folder and report what does not read: damaged regions (bytes "
            "skipped mid-file, valid records after them), torn tails (no valid record after them; what a "
            "crash mid-write leaves), CRC-valid records that are not valid frames or events, and an "
            "unreadable session.json. Nothing is modified. Exit 0 when healthy, 1 when anything is wrong, "
            "2 when PATH is not a session (for a Donkey tub use `drivelab tub check`)."
        ),
    )
    p.add_argument("path", help="session folder (session.json, frames-*.dlrec, events.dlrec)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=_check)

    p = subparsers.add_parser(
        "repair",
        help="write a clean copy of a damaged session with every frame and event that can be salvaged",
        description=(
            "Write a new session at --out with every frame (JPEG byte for byte) and every event of PATH "
            "that reads, and say what was lost (counts and byte ranges). PATH is never modified. Frame "
            "indexes in the copy are those `drivelab check` and the reader give PATH now. Exit 0 when the "
            "copy is written and reads back clean, 1 if it does not, 2 when PATH is not a session (for a "
            "Donkey tub use `drivelab tub repair`) or --out exists and is not an empty folder."
        ),
    )
    p.add_argument("path", help="the damaged session folder (only read)")
    p.add_argument(
        "--out", required=True, help="folder for the repaired session (must not exist, or be empty)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=_repair)


def _is_tub(path: Path) -> bool:
    return (path / "manifest.json").is_file() and any(path.glob("*.catalog"))


def _not_a_session(path: Path, command: str) -> int | None:
    """REFUSED, with the reason on stderr, when PATH is a Donkey tub or not a folder; else None."""
    if _is_tub(path):
        print(
            f"{path} is a Donkey tub (manifest.json and catalogs): use `drivelab tub {command}` for tubs",
            file=sys.stderr,
        )
        return REFUSED
    if not path.is_dir():
        print(f"error: {path} is not a folder", file=sys.stderr)
        return REFUSED
    return None


def _health_json(health: Any) -> dict[str, Any]:
    return {
        "path": str(health.path),
        "healthy": health.healthy,
        "session_id": health.meta.session_id if health.meta else None,
        "frames": health.frames,
        "records": health.records,
        "events": health.events,
        "lost_bytes": health.lost_bytes,
        "problems": [asdict(p) for p in health.problems],
    }


_KIND = {
    "damaged": "damaged region",
    "torn": "torn tail",
    "invalid": "invalid record",
    "meta": "session.json",
    "deleted": "deleted.json",
}


def _problem_line(p: Any) -> str:
    where = p.file if p.offset is None else f"{p.file}:{p.offset}"
    size = ""
    if p.length is not None and p.offset is not None:
        size = f" bytes {p.offset}..{p.offset + p.length} ({p.length} bytes"
        size += f", ~{p.records} record{'s' if p.records != 1 else ''})" if p.records is not None else ")"
    return f"  {where}  {_KIND.get(p.kind, p.kind)}{size}: {p.detail}"


def _summary(health: Any) -> str:
    counts: dict[str, int] = {}
    for p in health.problems:
        counts[p.kind] = counts.get(p.kind, 0) + 1
    parts = [f"{n} {_KIND.get(k, k)}{'s' if n != 1 and k in ('damaged', 'torn', 'invalid') else ''}"
             for k, n in counts.items()]  # fmt: skip
    return ", ".join(parts)


def _check(args: argparse.Namespace) -> int:
    from drivelab.core.recording import RecordingError, check_session

    path = Path(args.path)
    refused = _not_a_session(path, "check")
    if refused is not None:
        return refused
    try:
        health = check_session(path)
    except (RecordingError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return REFUSED
    if args.json:
        print(json.dumps(_health_json(health)))
        return HEALTHY if health.healthy else DAMAGED
    state = "healthy" if health.healthy else f"DAMAGED ({_summary(health)})"
    print(f"{path}: {state}")
    not_frames = health.records - health.frames
    extra = f" ({health.records} records, {not_frames} not read as frames)" if not_frames else ""
    print(f"  frames: {health.frames}{extra}; events: {health.events}; unreadable bytes: {health.lost_bytes}")
    for p in health.problems:
        print(_problem_line(p))
    if not health.healthy:
        print(f"  `drivelab repair {path} --out NEW` writes a clean copy of what reads", file=sys.stderr)
    return HEALTHY if health.healthy else DAMAGED


def _repair(args: argparse.Namespace) -> int:
    from drivelab.core.recording import RecordingError, check_session, repair_session

    path, out = Path(args.path), Path(args.out)
    refused = _not_a_session(path, "repair")
    if refused is not None:
        return refused
    try:
        report = repair_session(path, out)
        after = check_session(out)
    except (RecordingError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return REFUSED
    health = report.health
    ok = after.healthy and after.frames == report.frames and after.events == report.events
    if args.json:
        print(
            json.dumps(
                {
                    "source": str(path),
                    "out": str(out),
                    "frames": report.frames,
                    "events": report.events,
                    "dropped_events": report.dropped_events,
                    "verified": ok,
                    "source_health": _health_json(health),
                }
            )
        )
        return HEALTHY if ok else DAMAGED
    print(f"repaired {path} -> {out}: {report.frames} frames, {report.events} events written")
    lost = [p for p in health.problems if p.lost]
    if not health.problems:
        print("  nothing was lost: the source was healthy")
    else:
        frames_lost = sum(p.records or 0 for p in lost if p.file != "events.dlrec")
        events_lost = sum(p.records or 0 for p in lost if p.file == "events.dlrec")
        print(
            f"  lost: {health.lost_bytes} unreadable bytes; ~{frames_lost} frame record(s) and "
            f"~{events_lost} event record(s) ({_summary(health)})"
        )
        for p in health.problems:
            print(_problem_line(p))
    if report.dropped_events:
        print(f"  {report.dropped_events} event(s) not copied (resends, or marks of frames left out only)")
    if any(p.kind == "damaged" for p in health.problems if p.file != "events.dlrec"):
        print(
            "  note: deletion marks count frames as numbered when they were made; frames after a damaged "
            "region are numbered lower now, so marks made before the damage may be off for them",
            file=sys.stderr,
        )
    if not ok:
        print(f"error: the repaired session does not read back clean: {_summary(after)}", file=sys.stderr)
        return DAMAGED
    return HEALTHY
