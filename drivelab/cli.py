"""`drivelab` command: each package adds its own subcommands; heavy imports happen only when one runs.

Every package's `cli` module imports nothing but the standard library at module level and exposes
`add_commands(subparsers)`, whose handlers take the parsed args and return an exit code. A car-only
install (no fastapi, torch or rerun) still gets `drivelab car` and `drivelab sim`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

# Order is the order in `drivelab --help`.
COMMAND_MODULES = (
    "car_agent.cli",
    "drivelab.sim.cli",
    "drivelab.sim.run_cli",  # `drivelab run` and `drivelab search`: evaluation runs, headless
    "server.cli",
    "server.models_cli",  # `drivelab models`: the model registry of a running server, over REST
    "trainer.cli",
    "study.cli",  # `drivelab study speed|delay`: the paper's studies (needs the trainer extra)
    "drivelab.repair_cli",
    "drivelab.viz.cli",  # adds `rrd` only where rerun is installed
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drivelab", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue  # that package is not part of this install
            raise
        module.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    return int(func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
