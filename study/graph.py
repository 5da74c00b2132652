"""A study as a graph of steps, and the cache that makes it resumable.

A `Step` names a function (``"study.speed_steps:collect"``), its JSON parameters and the steps it depends on.
Its *hash* covers the function's name, its module's ``STEP_VERSION``, the canonical JSON of the parameters
and the hashes of its dependencies, so a changed config (or a changed step implementation, whose author
bumps ``STEP_VERSION``) recomputes exactly the steps downstream of the change and nothing else.

The step function is called as ``fn(params, deps, out) -> dict``: ``deps`` maps each dependency's name to its
`StepOutput` (its folder and its result), ``out`` is an empty folder the step writes its files into, and the
returned dict (JSON) is its result. A step must be a pure function of those: seeded, single-threaded
where threads change numbers, and never reading a dependency's files by an absolute path stored in them
(the Ray executor moves folders between machines).

Cache layout, under the cache root::

    steps/<stage>/<key as a file name>-<hash[:16]>/   the step's files, plus
        step.json                                   what it was: key, fn, params, dependency hashes
        result.json                                 its result; written last: the step is done iff present
    .partial/                                       folders of steps in progress; cleared on every start

A step folder appears by one `os.replace` of a finished folder from ``.partial/``, so a crash or Ctrl-C
leaves either the whole step or nothing.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import os
import re
import shutil
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from study.errors import StudyError

RESULT_FILE = "result.json"
STEP_FILE = "step.json"
PARTIAL_DIR = ".partial"
_KEY = re.compile(r"^[a-z0-9][a-z0-9_.=+-]*(/[a-z0-9][a-z0-9_.=+-]*)*$")

StepFn = Callable[[dict[str, Any], dict[str, "StepOutput"], Path], dict[str, Any]]


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no spaces; floats as Python writes them (1.0 stays 1.0). NaN/inf refused."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True)
class Step:
    """One unit of work: ``fn(params, deps, out)``; `deps` maps a name to another step's key."""

    key: str  # unique in its study: "collect/slow/seed-0"
    stage: str  # the progress bar it counts in: "collect", "train", ...
    fn: str  # "module:function"
    params: Mapping[str, Any] = field(default_factory=dict)
    deps: Mapping[str, str] = field(default_factory=dict)
    weight: float = 1.0  # rough relative cost, for the ETA of its stage

    def __post_init__(self) -> None:
        if not _KEY.match(self.key):
            raise StudyError(f"step key {self.key!r}: lower-case words separated by '/'")
        if ":" not in self.fn:
            raise StudyError(f"step {self.key}: fn must be 'module:function', got {self.fn!r}")
        try:
            canonical_json(dict(self.params))
        except (TypeError, ValueError) as exc:
            raise StudyError(f"step {self.key}: params are not plain JSON: {exc}") from None

    @property
    def folder_name(self) -> str:
        return self.key.replace("/", "__")


@dataclass(frozen=True)
class StepOutput:
    """A finished step: its folder and its result."""

    key: str
    path: Path
    result: dict[str, Any]
    cached: bool = False  # True when this run found it done


def resolve_fn(name: str) -> StepFn:
    """The function a step names; StudyError when it does not exist."""
    module_name, _, attr = name.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise StudyError(f"step function {name}: {exc}") from None
    fn = getattr(module, attr, None)
    if not callable(fn):
        raise StudyError(f"step function {name}: no such function")
    return fn  # type: ignore[no-any-return]


def step_version(name: str) -> str:
    """The ``STEP_VERSION`` of the module a step function lives in ("0" when it has none)."""
    module = importlib.import_module(name.partition(":")[0])
    return str(getattr(module, "STEP_VERSION", "0"))


def order(steps: Sequence[Step]) -> list[Step]:
    """Steps in an order where each comes after its dependencies; StudyError on a duplicate key, a missing
    dependency or a cycle."""
    by_key: dict[str, Step] = {}
    for s in steps:
        if s.key in by_key:
            raise StudyError(f"two steps have the key {s.key}")
        by_key[s.key] = s
    for s in steps:
        for name, dep in s.deps.items():
            if dep not in by_key:
                raise StudyError(f"step {s.key}: its dependency {name!r} = {dep} is not a step of this study")
    out: list[Step] = []
    state: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(s: Step, path: tuple[str, ...]) -> None:
        if state.get(s.key) == 2:
            return
        if state.get(s.key) == 1:
            raise StudyError("the steps depend on each other in a cycle: " + " -> ".join((*path, s.key)))
        state[s.key] = 1
        for dep in s.deps.values():
            visit(by_key[dep], (*path, s.key))
        state[s.key] = 2
        out.append(s)

    for s in steps:
        visit(s, ())
    return out


def hashes(steps: Sequence[Step]) -> dict[str, str]:
    """Each step's hash (module docstring), by key."""
    out: dict[str, str] = {}
    versions: dict[str, str] = {}
    for s in order(steps):
        module = s.fn.partition(":")[0]
        if module not in versions:
            versions[module] = step_version(s.fn)
        body = {
            "fn": s.fn,
            "version": versions[module],
            "params": dict(s.params),
            "deps": {name: out[dep] for name, dep in sorted(s.deps.items())},
        }
        out[s.key] = hashlib.sha256(canonical_json(body).encode()).hexdigest()
    return out


class Cache:
    """Finished steps on disk (module docstring)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def folder(self, step: Step, digest: str) -> Path:
        return self.root / "steps" / step.stage / f"{step.folder_name}-{digest[:16]}"

    def load(self, step: Step, digest: str) -> StepOutput | None:
        """The step's output if it is done, else None (an unreadable result counts as not done)."""
        path = self.folder(step, digest)
        try:
            result = json.loads((path / RESULT_FILE).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(result, dict):
            return None
        return StepOutput(step.key, path, result, cached=True)

    def clear_partial(self) -> None:
        """Remove what steps interrupted by a crash left behind."""
        shutil.rmtree(self.root / PARTIAL_DIR, ignore_errors=True)

    def partial(self, step: Step, digest: str) -> Path:
        """A fresh, empty folder for the step to write into."""
        path = self.root / PARTIAL_DIR / f"{step.folder_name}-{digest[:16]}"
        shutil.rmtree(path, ignore_errors=True)
        path.mkdir(parents=True)
        return path

    def commit(
        self, step: Step, digest: str, partial: Path, result: dict[str, Any], deps: Mapping[str, str]
    ) -> StepOutput:
        """Write step.json and result.json into `partial` and move it into place; the step is then done."""
        info = {
            "key": step.key,
            "stage": step.stage,
            "fn": step.fn,
            "params": dict(step.params),
            "deps": dict(deps),
            "hash": digest,
        }
        (partial / STEP_FILE).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        (partial / RESULT_FILE).write_text(
            json.dumps(_jsonable(result), indent=1, sort_keys=True) + "\n", encoding="utf-8"
        )
        final = self.folder(step, digest)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # a result.json-less leftover of an older layout: replace it
            shutil.rmtree(final)
        os.replace(partial, final)
        return StepOutput(step.key, final, json.loads((final / RESULT_FILE).read_text(encoding="utf-8")))

    def done_keys(self, steps: Iterable[Step], digests: Mapping[str, str]) -> set[str]:
        return {s.key for s in steps if (self.folder(s, digests[s.key]) / RESULT_FILE).is_file()}


def _jsonable(value: Any) -> Any:
    """A step result with non-finite floats as None (infinity is None, as in drivelab.core.runs), so the file
    is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
