"""The import names a car-only install does not have, derived from pyproject.toml (not a list kept by hand).

Everything the laptop extras (server, trainer, postgres, cluster, dev) bring, minus what the core install
has, plus the big transitive packages of those extras that the car must not need either.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"
LAPTOP_EXTRAS = ("server", "trainer", "postgres", "cluster", "dev")
# Distributions whose import name is not their normalised distribution name.
IMPORT_NAMES = {
    "opencv-python-headless": "cv2",
    "rerun-sdk": "rerun",
    "python-multipart": "multipart",
    "pillow": "PIL",
    "pydantic-settings": "pydantic_settings",
    "pytest-timeout": "pytest_timeout",
}
TRANSITIVE = ("starlette", "torchvision", "onnxscript")  # brought by fastapi, torch, onnx


def _import_name(requirement: str) -> str | None:
    name = re.split(r"[\s\[<>=!~;]", requirement.strip(), maxsplit=1)[0].lower()
    if name == "drivelab":
        return None  # the self-reference "drivelab[server,...]" in dev
    return IMPORT_NAMES.get(name, name.replace("-", "_"))


def laptop_only_imports() -> tuple[str, ...]:
    """Top-level import names that only the laptop extras install."""
    project = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"]
    core = {_import_name(r) for r in project["dependencies"]}
    extra = {_import_name(r) for x in LAPTOP_EXTRAS for r in project["optional-dependencies"][x]}
    return tuple(sorted((extra - core - {None}) | set(TRANSITIVE)))  # type: ignore[arg-type]
