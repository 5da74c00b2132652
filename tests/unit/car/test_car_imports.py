"""The car side stays light: importing the car agent's modules pulls in no torch, fastapi or rerun."""

from __future__ import annotations

import subprocess
import sys

CAR_MODULES = [
    "drivelab.core.wire",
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
HEAVY = ["torch", "fastapi", "rerun", "server", "trainer", "starlette", "sqlalchemy"]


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
