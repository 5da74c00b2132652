"""The car side stays light: importing the car agent's modules pulls in no torch, fastapi or rerun."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.extras import laptop_only_imports

ROOT = Path(__file__).resolve().parents[3]

CAR_MODULES = [
    # what a car-only install (`pip install drivelab[car]`) carries besides the agent: the core ...
    "drivelab.core.types",
    "drivelab.core.errors",
    "drivelab.core.events",
    "drivelab.core.wire",
    "drivelab.core.recording",
    "drivelab.core.artifact",
    # ... and the simulated car (`drivelab car --backend sim`, `drivelab sim drive`)
    "drivelab.sim",
    "drivelab.sim.backend",
    "drivelab.sim.world",
    "drivelab.sim.record",  # `drivelab sim record`: the car's pilots and frame encoder, nothing heavier
    "car_agent.link",
    "car_agent.spool",
    "car_agent.agent",
    "car_agent.cli",
    "car_agent.pilots.onnx",
    "car_agent.pilots.modes",
    "car_agent.pilots.remote",
    "car_agent.backends.guard",
    "car_agent.backends.donkey",
    "car_agent.backends.pca9685",
    "car_agent.backends.camera",
]
HEAVY = ["server", "trainer", "study", *laptop_only_imports()]


def test_car_modules_do_not_import_heavy_packages() -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {CAR_MODULES!r}: importlib.import_module(m)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "", f"car modules imported: {out.stdout.strip()}"


def test_car_cli_imports_only_the_standard_library() -> None:
    code = (
        "import sys\nbefore = set(sys.modules)\nimport car_agent.cli\n"
        "new = {m.split('.')[0] for m in set(sys.modules) - before}\n"
        "print(','.join(sorted(new - {'car_agent'} - set(sys.stdlib_module_names))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == ""


# Run in a fresh interpreter where HEAVY cannot be imported, as on a car that never installed them.
CAR_ONLY_RUN = """
import contextlib, io, json, sys

BLOCKED = set(HEAVY_LIST)
attempts = []


class NotInstalled:
    # first on sys.meta_path: these packages are "not installed", exactly as Python reports it
    @staticmethod
    def find_spec(name, path=None, target=None):
        top = name.partition(".")[0]
        if top in BLOCKED:
            attempts.append(top)
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None


already = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
assert not already, f"loaded before the blocker: {already}"
sys.meta_path.insert(0, NotInstalled)

from car_agent.drive import DriveLoop
from drivelab.sim import LapEvent, make_sim

car = make_sim(speed="fast")  # virtual time: the clock steps the physics
loop = DriveLoop(car.backend, car.teacher, car.clock)
first = loop.run(max_frames=200)
driven_m = car.sim.truth().odometer
more = loop.run(max_frames=200)  # 20 s of sim time in all: past the first lap (about 15 s at fast)
laps = [e for e in car.sim.drain_events() if isinstance(e, LapEvent)]

from drivelab import cli

parser_commands = sorted(
    next(a for a in cli.build_parser()._actions if a.dest == "command").choices
)
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        cli.main(["car", "--help"])
        help_code = "no exit"
    except SystemExit as exc:
        help_code = exc.code
car_help = out.getvalue()

out = io.StringIO()
with contextlib.redirect_stdout(out):
    drive_code = cli.main(["sim", "drive", "--laps", "1", "--json", "--quiet"])
sim_drive = json.loads(out.getvalue())

print(json.dumps({
    "frames": [first.frames, more.frames],
    "decisions": [first.decisions, more.decisions],
    "pilot_errors": first.pilot_errors + more.pilot_errors,
    "driven_m": driven_m,
    "laps": [e.lap for e in laps],
    "commands": parser_commands,
    "help_code": help_code,
    "car_help_has_backend": "--backend" in car_help,
    "drive_code": drive_code,
    "sim_drive": sim_drive,
    "blocked_attempts": sorted(set(attempts)),
    "loaded_heavy": sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED),
}))
"""


def test_simulated_car_runs_on_a_car_only_install() -> None:
    code = CAR_ONLY_RUN.replace("HEAVY_LIST", repr(HEAVY))
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT, check=False
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])

    # the drive loop, straight from car_agent.drive on the simulator's virtual clock
    assert got["frames"] == [200, 200] and got["decisions"] == [200, 200]
    assert got["pilot_errors"] == 0
    assert got["driven_m"] > 5.0  # ten seconds of the teacher at `fast` (~1.1 m/s)
    assert got["laps"][:1] == [1], "the teacher did not complete a lap in 20 s of sim time"

    # the command line of a car-only install: server, trainer, study and rrd subcommands are absent, not
    # broken; headless runs and the search need only the simulator and the car's ONNX pilot
    assert got["commands"] == ["car", "check", "repair", "run", "search", "sim"]
    assert got["help_code"] == 0 and got["car_help_has_backend"]
    assert got["drive_code"] == 0
    assert got["sim_drive"]["completed"] is True
    assert [lap["lap"] for lap in got["sim_drive"]["laps"]] == [1]

    # the blocker really stood in the way (drivelab.cli tried server.cli and trainer.cli) and held
    assert {"server", "trainer"} <= set(got["blocked_attempts"])
    assert got["loaded_heavy"] == []
