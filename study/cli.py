"""`drivelab study speed|delay` and `drivelab study config KIND`: the paper's studies by one command each.

Standard library only at module level (drivelab.cli's rule); the study itself is imported when one runs.
Exit codes: 0 the report is written; 1 a step failed or the run was stopped (what finished stays cached:
run the same command again to go on); 2 a bad config or flag.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

DEFAULT_DIR = ".drivelab/studies"


def add_commands(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "study",
        help="the paper's speed and delay studies, end to end (docs/studies.md)",
        description="Run one of the paper's studies end to end, resumably, and write its report.",
    )
    sub = p.add_subparsers(dest="study_command", metavar="KIND", required=True)
    for kind, text in (
        ("speed", "task shift between slow and fast driving: the paper's Tables 3-5 and Figure 3"),
        ("delay", "label shifting against compute delay: the paper's Tables 6-7 and its appendix"),
    ):
        q = sub.add_parser(kind, help=text, description=text)
        q.add_argument("--quick", action="store_true", help="the small config: every table, on tiny data")
        q.add_argument(
            "--config", metavar="FILE", help="a config file (JSON or .toml); see `drivelab study config`"
        )
        q.add_argument(
            "--scale", type=float, help="multiply every dataset size and lap count (overrides the config's)"
        )
        q.add_argument(
            "--out",
            metavar="DIR",
            help=f"the study folder (cache and report); default {DEFAULT_DIR}/KIND[-quick]",
        )
        q.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
        q.add_argument("--threads", type=int, help="threads per step (overrides the config's; default 1)")
        q.add_argument(
            "--ray",
            metavar="ADDRESS",
            help="run the steps as Ray tasks: 'local' (a Ray instance here), 'auto' or a cluster address",
        )
        q.add_argument("--progress", metavar="FILE", help="append JSON progress lines to FILE")
        q.add_argument("--no-bars", action="store_true", help="no progress bars on stderr")
        q.add_argument("--json", action="store_true", help="print the run's summary as one JSON line last")
        q.set_defaults(func=cmd_study, kind=kind)
    c = sub.add_parser("config", help="print a study's config (the paper's, or --quick) to start a file from")
    c.add_argument("config_kind", choices=("speed", "delay"), metavar="KIND")
    c.add_argument("--quick", action="store_true")
    c.set_defaults(func=cmd_config)


def cmd_config(args: argparse.Namespace) -> int:
    from study.config import default_config, quick_config

    cfg = quick_config(args.config_kind) if args.quick else default_config(args.config_kind)
    print(json.dumps(cfg.model_dump(mode="json"), indent=1))
    return 0


@contextmanager
def _signals(stop: threading.Event) -> Iterator[None]:
    """SIGTERM (a cancelled server job) sets `stop`, as Ctrl-C does."""
    old = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _config(args: argparse.Namespace) -> Any:
    from study.config import load_config, parse_config, quick_config
    from study.errors import StudyConfigError

    if args.config and args.quick:
        raise StudyConfigError("give --config or --quick, not both")
    cfg = (
        load_config(args.config)
        if args.config
        else quick_config(args.kind)
        if args.quick
        else parse_config({"kind": args.kind})
    )
    if cfg.kind != args.kind:
        raise StudyConfigError(f"{args.config} is a {cfg.kind} study's config, not a {args.kind} study's")
    changes: dict[str, Any] = {}
    if args.scale is not None:
        changes["scale"] = args.scale
    if args.threads is not None:
        changes["threads"] = args.threads
    if changes:
        cfg = parse_config({**cfg.model_dump(mode="json"), **changes})
    return cfg


def _executor(args: argparse.Namespace, threads: int) -> Any:
    from study.errors import StudyConfigError

    if args.workers is not None and args.workers < 1:
        raise StudyConfigError("--workers must be at least 1")
    if args.ray:
        from study.ray_executor import RayExecutor

        return RayExecutor(args.ray, workers=args.workers, threads=threads)
    from study.executors import LocalExecutor

    return LocalExecutor(args.workers, threads=threads)


def cmd_study(args: argparse.Namespace) -> int:
    from study.errors import StudyConfigError, StudyError
    from study.report import console_text
    from study.run import run_study
    from study.runner import ProgressLog

    try:
        log = ProgressLog(args.progress)
    except OSError as exc:
        print(f"drivelab study: --progress {args.progress}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        cfg = _config(args)
        out = Path(args.out or os.path.join(DEFAULT_DIR, args.kind + ("-quick" if args.quick else "")))
        if out.exists() and not out.is_dir():
            raise StudyConfigError(f"--out {out}: not a folder")
        executor = _executor(args, cfg.threads)
    except StudyConfigError as exc:
        log.write("error", error=str(exc))
        log.close()
        print(f"drivelab study: {exc}", file=sys.stderr)
        return 2
    except StudyError as exc:
        log.write("error", error=str(exc))
        log.close()
        print(f"drivelab study: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    print(f"study {cfg.kind} in {out} ({executor.describe()})", file=sys.stderr)
    try:
        with _signals(stop):
            result = run_study(cfg, out, executor, log=log, bars=not args.no_bars, stop=stop)
    except StudyConfigError as exc:  # found once the steps are built (a graph the config cannot make)
        log.write("error", error=str(exc))
        log.close()
        print(f"drivelab study: {exc}", file=sys.stderr)
        return 2
    except StudyError as exc:  # StudyIncomplete too: a failed step, or stopped
        log.write("error", error=str(exc))
        log.close()
        print(f"drivelab study: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C outside the steps' loop (building the steps or the report)
        executor.close(cancel=True)
        msg = "stopped before the report was written: what finished is cached; run the same command again"
        log.write("error", error=msg)
        log.close()
        print(f"drivelab study: {msg}", file=sys.stderr)
        return 1
    finally:
        executor.close()
    print(console_text(result.report))
    print(f"\nreport: {result.report_path}", file=sys.stderr)
    summary = result.to_json()
    log.write("done", **summary)
    log.close()
    if args.json:
        print(json.dumps(summary))
    return 0
