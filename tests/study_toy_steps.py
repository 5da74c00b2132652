"""Toy step functions for the executors' tests (tests/unit/study/test_ray_executor.py): small, seeded, and
each reads its dependencies' files, so a test sees whether the files really travelled with the step."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

STEP_VERSION = "1"


def _ledger(params: dict[str, Any], text: str) -> None:
    if params.get("ledger"):
        with open(params["ledger"], "a", encoding="utf-8") as f:
            f.write(text + "\n")


def make(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Write seeded numbers (a binary file in a subfolder, a text file) and return their sum."""
    _ledger(params, params["name"])
    x = np.random.default_rng(int(params["seed"])).normal(size=int(params.get("n", 1000)))
    (out / "sub").mkdir()
    np.save(out / "sub" / "x.npy", x)
    (out / "name.txt").write_text(params["name"], encoding="utf-8")
    print(f"{params['name']}: {len(x)} numbers")
    return {"name": params["name"], "sum": float(x.sum())}


def combine(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Read every dependency's files (not only its result) and write their weighted mix."""
    _ledger(params, params["name"])
    parts = []
    for name in sorted(deps):
        folder = deps[name].path
        x = np.load(folder / "sub" / "x.npy")
        label = (folder / "name.txt").read_text(encoding="utf-8")
        if deps[name].result.get("sum") is not None and not np.isclose(x.sum(), deps[name].result["sum"]):
            raise ValueError(f"{name}: its file does not match its result")
        parts.append((label, x))
    mix = sum(float(params.get("weight", 1.0)) ** i * x for i, (_, x) in enumerate(parts))
    (out / "sub").mkdir()
    np.save(out / "sub" / "x.npy", mix)
    (out / "name.txt").write_text("+".join(label for label, _ in parts), encoding="utf-8")
    return {"name": params["name"], "sum": float(np.sum(mix)), "from": [label for label, _ in parts]}


def threads(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """How many threads this step's torch and OpenMP get, and a small seeded torch computation."""
    import torch

    torch.manual_seed(int(params["seed"]))
    a = torch.randn(64, 64)
    return {
        "torch_threads": torch.get_num_threads(),
        "omp": os.environ.get("OMP_NUM_THREADS"),
        "value": float((a @ a).sum()),
    }


def fail(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Write a file, print, then raise."""
    (out / "partial.txt").write_text("half done", encoding="utf-8")
    print("about to fail")
    raise RuntimeError(f"{params['name']} was asked to fail")


def sleep(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """Note its process id in the ledger, sleep, then note that it finished (a cancelled step never does)."""
    _ledger(params, f"start {params['name']} {os.getpid()}")
    time.sleep(float(params["seconds"]))
    _ledger(params, f"end {params['name']}")
    return {"slept": float(params["seconds"])}


def crash(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """End the worker process at once, as a segfault or the out-of-memory killer would."""
    _ledger(params, params["name"])
    os._exit(3)
