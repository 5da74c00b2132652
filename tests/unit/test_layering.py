"""The shipped packages keep their layering: no import cycles, and each layer imports only what it may.

Every module of drivelab, car_agent, server and trainer is read with `ast` (nothing is imported): module-level
imports, imports inside functions (lazy), imports under `if TYPE_CHECKING:` (type-only), `from x import y`
with relative imports resolved, and `importlib.import_module(...)` calls whose argument is a string literal
(or a loop variable over a module-level tuple of string literals, as in `drivelab.cli`). A computed name such
as `importlib.import_module(f"drivelab.sim.{name}")` (the PEP 562 `__getattr__` of `drivelab.sim`) is no edge.

- Cycles: over every edge that runs (module level and lazy), not over type-only ones, which never execute.
  An edge goes to the module named; the parents a Python import runs first (`drivelab/__init__.py` ...) are
  not added, so a submodule importing its own package's `__init__` is a cycle only if that `__init__`
  really imports it back.
- Layers: `RULES` lists, per importer prefix, the prefixes it must not import (packages of this project and
  heavy third-party packages), with each allowed exception spelled out beside the reason for it. Type-only
  imports count too: a layer should not even name another layer's types.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from itertools import pairwise
from pathlib import Path

import pytest

from tests.extras import laptop_only_imports

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("drivelab", "car_agent", "server", "trainer", "study")  # what pyproject.toml ships
HEAVY = laptop_only_imports()  # never on a car-only install: what only the laptop extras bring


@dataclass(frozen=True)
class Edge:
    importer: str  # dotted module name
    imported: str  # dotted name: a module of PACKAGES (resolved to the module), or a third-party name
    path: str  # the importer's file, relative to the repository root
    line: int
    lazy: bool = False  # inside a function: runs only when it is called
    type_only: bool = False  # under `if TYPE_CHECKING:`: never runs
    dynamic: bool = False  # importlib.import_module / __import__

    @property
    def where(self) -> str:
        kind = ", ".join(
            k
            for k, on in (("lazy", self.lazy), ("type-only", self.type_only), ("importlib", self.dynamic))
            if on
        )
        return f"{self.path}:{self.line} {self.importer} -> {self.imported}" + (f" ({kind})" if kind else "")


def under(name: str, prefix: str) -> bool:
    """`name` is `prefix` or inside it, dot-component-wise (drivelab.sim is not under drivelab.si)."""
    return name == prefix or name.startswith(prefix + ".")


# --- the walker ----------------------------------------------------------------------------------------


@cache
def modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of PACKAGES (a package's `__init__` as the package)."""
    found: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _resolve(name: str) -> str:
    """A name of this project resolves to the longest module it names (`a.b.Class` -> `a.b`)."""
    if name.split(".")[0] not in PACKAGES:
        return name
    known = modules()
    probe = name
    while probe and probe not in known:
        probe = probe.rpartition(".")[0]
    return probe or name


def _strings(node: ast.expr) -> tuple[str, ...] | None:
    """The values of a tuple or list of string literals, else None."""
    if not isinstance(node, ast.Tuple | ast.List):
        return None
    values = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
    return tuple(values) if values and len(values) == len(node.elts) else None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


class _Walker(ast.NodeVisitor):
    def __init__(self, module: str, path: Path, is_package: bool) -> None:
        self.module = module
        self.rel = path.relative_to(ROOT).as_posix()
        self.package = module if is_package else module.rpartition(".")[0]
        self.edges: list[Edge] = []
        self._depth = 0  # function nesting
        self._type_only = 0
        self._constants: dict[str, tuple[str, ...]] = {}  # module-level NAME = ("a", "b")
        self._loop_values: list[dict[str, tuple[str, ...]]] = []

    def _add(self, name: str, node: ast.AST, *, dynamic: bool = False) -> None:
        self.edges.append(
            Edge(
                self.module,
                _resolve(name),
                self.rel,
                getattr(node, "lineno", 0),
                lazy=self._depth > 0,
                type_only=self._type_only > 0,
                dynamic=dynamic,
            )
        )

    def _absolute(self, module: str | None, level: int) -> str:
        if level == 0:
            return module or ""
        base = self.package.split(".")
        if level > 1:
            base = base[: -(level - 1)]
        return ".".join([*base, *([module] if module else [])])

    # scopes
    def visit_Module(self, node: ast.Module) -> None:
        for stmt in node.body:
            if isinstance(stmt, ast.Assign) and (values := _strings(stmt.value)) is not None:
                for target in stmt.targets:
                    if isinstance(target, ast.Name):
                        self._constants[target.id] = values
        self.generic_visit(node)

    def _function(self, node: ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda) -> None:
        self._depth += 1
        self.generic_visit(node)
        self._depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_If(self, node: ast.If) -> None:
        if not _is_type_checking(node.test):
            self.generic_visit(node)
            return
        self._type_only += 1
        for stmt in node.body:
            self.visit(stmt)
        self._type_only -= 1
        for stmt in node.orelse:
            self.visit(stmt)

    def visit_For(self, node: ast.For) -> None:
        bound: dict[str, tuple[str, ...]] = {}
        if isinstance(node.target, ast.Name):
            if isinstance(node.iter, ast.Name) and node.iter.id in self._constants:
                bound[node.target.id] = self._constants[node.iter.id]
            elif (values := _strings(node.iter)) is not None:
                bound[node.target.id] = values
        self._loop_values.append(bound)
        self.generic_visit(node)
        self._loop_values.pop()

    # imports
    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self._add(alias.name, node)

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = self._absolute(node.module, node.level)
        for alias in node.names:
            candidate = f"{base}.{alias.name}"
            # `from pkg import submodule` imports the submodule; `from mod import name` imports mod.
            self._add(candidate if alias.name != "*" and candidate in modules() else base, node)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        is_import = (isinstance(func, ast.Attribute) and func.attr == "import_module") or (
            isinstance(func, ast.Name) and func.id in ("import_module", "__import__")
        )
        if is_import and node.args:
            for name in self._literal_names(node.args[0]):
                if name.startswith("."):
                    level = len(name) - len(name.lstrip("."))
                    name = self._absolute(name[level:] or None, level)
                self._add(name, node, dynamic=True)
        self.generic_visit(node)

    def _literal_names(self, arg: ast.expr) -> tuple[str, ...]:
        if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
            return (arg.value,)
        if isinstance(arg, ast.Name):
            for bound in reversed(self._loop_values):
                if arg.id in bound:
                    return bound[arg.id]
        return ()  # computed at run time (an f-string, a parameter): not an edge


@cache
def all_edges() -> tuple[Edge, ...]:
    edges: list[Edge] = []
    for module, path in modules().items():
        walker = _Walker(module, path, path.name == "__init__.py")
        walker.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        edges.extend(walker.edges)
    return tuple(dict.fromkeys(edges))  # `from m import a, b` gives one edge per line, not per name


def internal(edges: Iterable[Edge]) -> list[Edge]:
    return [e for e in edges if e.imported.split(".")[0] in PACKAGES]


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm, iterative; returns the components with more than one module (or a self-loop)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    nodes = sorted(set(graph) | {m for targets in graph.values() for m in targets})
    for root in nodes:
        if root in index:
            continue
        work: list[tuple[str, Iterator[str]]] = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component: list[str] = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1 or node in graph.get(node, ()):
                    found.append(sorted(component))
    return found


def _cycle_path(component: list[str], graph: dict[str, set[str]]) -> list[str]:
    """One concrete cycle through the component's first module, for the failure message."""
    members = set(component)
    start = component[0]
    parents: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt: list[str] = []
        for node in frontier:
            for child in sorted(graph.get(node, set()) & members):
                if child == start:
                    path = [start]
                    while node != start:
                        path.append(node)
                        node = parents[node]
                    return [start, *reversed(path[1:]), start]
                if child not in parents:
                    parents[child] = node
                    nxt.append(child)
        frontier = nxt
    return component


# --- the walker finds what is there (so nothing below passes vacuously) -----------------------------------


def test_walker_finds_known_edges() -> None:
    edges = {(e.importer, e.imported, e.lazy, e.type_only, e.dynamic) for e in all_edges()}
    assert len(modules()) > 50
    # module level, `from drivelab.core import wire` resolved to the submodule
    assert ("server.hub", "drivelab.core.wire", False, False, False) in edges
    # inside a function
    assert ("car_agent.cli", "drivelab.sim", True, False, False) in edges
    # under `if TYPE_CHECKING:`
    assert ("drivelab.sim", "drivelab.sim.backend", False, True, False) in edges
    # importlib over the module-level COMMAND_MODULES tuple
    assert ("drivelab.cli", "server.cli", True, False, True) in edges
    # third-party names are kept as they are
    assert ("server.app", "fastapi", False, False, False) in edges


def test_walker_resolves_relative_imports_and_literals(tmp_path: Path) -> None:
    source = (
        "import importlib\n"
        "from . import errors\n"
        "from .backend import make_sim\n"
        "from .. import core\n"
        "def f():\n"
        "    importlib.import_module('drivelab.core.wire')\n"
        "    importlib.import_module(f'drivelab.sim.{f}')\n"
    )
    path = ROOT / "drivelab" / "sim" / "_probe.py"  # resolved as if it were there; never written
    walker = _Walker("drivelab.sim._probe", path, is_package=False)
    walker.visit(ast.parse(source))
    got = {(e.imported, e.lazy, e.dynamic) for e in walker.edges}
    assert got == {
        ("importlib", False, False),
        ("drivelab.sim.errors", False, False),
        ("drivelab.sim.backend", False, False),
        ("drivelab.core", False, False),
        ("drivelab.core.wire", True, True),
    }


def test_tarjan_reports_cycles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert sorted(strongly_connected(graph)) == [["a", "b", "c"], ["e"]]
    assert _cycle_path(["a", "b", "c"], graph) == ["a", "b", "c", "a"]


# --- 1. no import cycles ---------------------------------------------------------------------------------


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = defaultdict(set)
    where: dict[tuple[str, str], Edge] = {}
    for edge in internal(all_edges()):
        if edge.type_only or edge.importer == edge.imported:
            continue
        graph[edge.importer].add(edge.imported)
        where.setdefault((edge.importer, edge.imported), edge)
    assert sum(len(t) for t in graph.values()) > 100, "the walker found almost no edges"
    problems = []
    for component in strongly_connected(graph):
        cycle = _cycle_path(component, graph)
        steps = "\n    ".join(where[pair].where for pair in pairwise(cycle))
        problems.append(f"cycle among {', '.join(component)}:\n    {steps}")
    assert not problems, "import cycles:\n" + "\n".join(problems)


# --- 2. layer rules -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Allow:
    importer: str  # module prefix
    imported: str  # module prefix
    lazy_only: bool  # allowed only inside a function


VIZ_HEAVY = tuple(h for h in HEAVY if h != "rerun")  # drivelab.viz is where rerun is imported
# Each package's `cli` modules (the `drivelab` subcommands); `server.models_cli` talks to a running server
# over REST with the standard library only.
COMPOSITION_ROOTS = (
    "car_agent.cli",
    "drivelab.sim.cli",
    "drivelab.sim.run_cli",
    "server.cli",
    "server.models_cli",
    "trainer.cli",
    "study.cli",
    "drivelab.viz.cli",
)

# (importer prefix, forbidden imported prefixes, allowed exceptions). The most specific importer prefix
# applies. A rule holds for module-level, lazy and type-only imports alike, unless its exception is lazy-only.
RULES: tuple[tuple[str, tuple[str, ...], tuple[Allow, ...]], ...] = (
    # The shared core: what the car, the server and the trainer all speak. It sits below everything.
    (
        "drivelab.core",
        ("car_agent", "server", "trainer", "study", "drivelab.sim", "drivelab.viz", "drivelab.cli", *HEAVY),
        (),
    ),
    (
        "drivelab.sim",
        ("car_agent", "server", "trainer", "study", "drivelab.viz", "drivelab.cli", *HEAVY),
        (
            # Batch laps (`drive_laps`, `drivelab sim drive`) run through the car's own drive loop and its
            # delay pipeline, so the simulator measures the loop a real car runs, not a copy of it.
            Allow("drivelab.sim", "car_agent.drive", lazy_only=False),
            # Headless recording (`drivelab sim record`) stores what a live car sends: the car's mode pilot
            # (teacher labels, ONNX models), frame header and JPEG encoder, not a copy of them.
            Allow("drivelab.sim.record", "car_agent.frames", lazy_only=False),
            Allow("drivelab.sim.record", "car_agent.pilots", lazy_only=False),
            # Headless evaluation runs (`drivelab run`, `search`) drive the car's own ONNX pilot.
            Allow("drivelab.sim.run", "car_agent.pilots", lazy_only=False),
            Allow("drivelab.sim.run_cli", "car_agent.pilots", lazy_only=True),
            # The camera's frame statistics are measured on frames stored as the recorder stores them.
            Allow("drivelab.sim.frame_stats", "car_agent.frames", lazy_only=False),
            # The docs generator (`make sim-docs`, a developer's tool the car never runs) measures the drive
            # loop's compute-time distribution and plots with matplotlib, lazily.
            Allow("drivelab.sim.docgen", "car_agent.compute_time", lazy_only=False),
            Allow("drivelab.sim.docgen", "matplotlib", lazy_only=True),
        ),
    ),
    (
        "car_agent",
        ("server", "trainer", "study", "drivelab.sim", "drivelab.viz", "drivelab.cli", *HEAVY),
        (
            # The car process's composition root builds the simulated car for `--backend sim`; lazily, so
            # `drivelab car --backend donkey` never loads the simulator (numpy, OpenCV rendering).
            Allow("car_agent.cli", "drivelab.sim", lazy_only=True),
        ),
    ),
    # The server starts training as a subprocess (no torch here) and speaks to cars only over the wire.
    (
        "server",
        ("trainer", "study", "car_agent", "drivelab.sim", "drivelab.cli", "torch"),
        (
            # A study job's config is validated before it is queued (a 422 naming the field) and names its
            # folder: study.config is pydantic and drivelab.core only; the study itself runs as a subprocess.
            Allow("server.study_job", "study.config", lazy_only=False),
        ),
    ),
    # The trainer reads recordings from disk; it never calls the server (and knows no study).
    ("trainer", ("server", "study", "drivelab.cli"), ()),
    # A study composes the simulator (collection, on-policy runs) and the trainer; the server runs it as a
    # subprocess and never the other way round.
    ("study", ("server", "drivelab.cli"), ()),
    # The command line: each package's `cli` module, imported lazily by name, and nothing else of theirs.
    (
        "drivelab.cli",
        ("car_agent", "server", "trainer", "study", "drivelab.sim", "drivelab.viz", *HEAVY),
        tuple(Allow("drivelab.cli", root, lazy_only=True) for root in COMPOSITION_ROOTS),
    ),
    # Rerun views (layout, .rrd export, replay): laptop-only, so it may import rerun, and of this project only
    # the core; the server and the trainer may import it, the car and the simulator never do (rules above).
    (
        "drivelab.viz",
        ("car_agent", "server", "trainer", "study", "drivelab.sim", "drivelab.cli", *VIZ_HEAVY),
        (),
    ),
    # The typed REST client: a script's view of the server over HTTP only. httpx is its one laptop-only
    # dependency; of this project it reuses the core's wire, event and runs types, never a server module
    # (which imports fastapi), the trainer (torch), the car or the simulator.
    (
        "drivelab.client",
        (
            "car_agent",
            "server",
            "trainer",
            "study",
            "drivelab.sim",
            "drivelab.viz",
            "drivelab.cli",
            *(h for h in HEAVY if h != "httpx"),
        ),
        (),
    ),
    # `drivelab/__init__.py` and `python -m drivelab`: only the command line.
    ("drivelab", ("car_agent", "server", "trainer", "study", "drivelab.sim", *HEAVY), ()),
)


def _rule_for(module: str) -> tuple[str, tuple[str, ...], tuple[Allow, ...]] | None:
    matching = [rule for rule in RULES if under(module, rule[0])]
    return max(matching, key=lambda rule: len(rule[0])) if matching else None


def _allowed(edge: Edge, allows: tuple[Allow, ...]) -> Allow | None:
    for allow in allows:
        if under(edge.importer, allow.importer) and under(edge.imported, allow.imported):
            if allow.lazy_only and not (edge.lazy or edge.type_only):
                continue
            return allow
    return None


def is_violation(edge: Edge) -> bool:
    rule = _rule_for(edge.importer)
    if rule is None:
        return False
    _, forbidden, allows = rule
    return any(under(edge.imported, f) for f in forbidden) and _allowed(edge, allows) is None


def layer_violations(prefix: str) -> list[str]:
    return [
        edge.where
        for edge in all_edges()
        if (rule := _rule_for(edge.importer)) is not None and rule[0] == prefix and is_violation(edge)
    ]


def test_rules_catch_what_they_should() -> None:
    def edge(importer: str, imported: str, **kw: bool) -> Edge:
        return Edge(importer, imported, "x.py", 1, **kw)

    assert is_violation(edge("drivelab.core.wire", "server.hub", lazy=True))
    assert is_violation(edge("drivelab.core.recording", "drivelab.sim.world", type_only=True))
    assert is_violation(edge("drivelab.core.types", "torch.nn"))
    assert is_violation(edge("drivelab.sim.session", "car_agent.link"))  # only car_agent.drive is allowed
    assert not is_violation(edge("drivelab.sim.session", "car_agent.drive"))
    assert is_violation(edge("car_agent.cli", "drivelab.sim"))  # at module level
    assert not is_violation(edge("car_agent.cli", "drivelab.sim", lazy=True))
    assert is_violation(edge("car_agent.agent", "drivelab.sim.backend", lazy=True))
    assert is_violation(edge("car_agent.pilots.onnx", "rerun"))
    assert is_violation(edge("server.jobs", "trainer.runs", lazy=True))
    assert not is_violation(edge("server.db", "sqlalchemy"))
    assert is_violation(edge("trainer.runs", "server.models"))
    assert is_violation(edge("drivelab.cli", "server.app", lazy=True, dynamic=True))
    assert not is_violation(edge("drivelab.cli", "server.cli", lazy=True, dynamic=True))
    assert not is_violation(edge("drivelab.client", "httpx"))  # the client's one laptop-only import
    assert is_violation(edge("drivelab.client", "server.models", type_only=True))
    assert is_violation(edge("drivelab.client", "fastapi"))
    # prefixes match by dotted component: drivelab.simulator would fall under `drivelab`, not `drivelab.sim`
    assert not under("drivelab.simulator", "drivelab.sim")
    assert (_rule_for("drivelab.simulator") or ("",))[0] == "drivelab"


def test_every_module_has_a_rule() -> None:
    assert [m for m in modules() if _rule_for(m) is None] == []


@pytest.mark.parametrize("prefix", [rule[0] for rule in RULES])
def test_layer_rules(prefix: str) -> None:
    bad = layer_violations(prefix)
    assert not bad, f"{prefix} imports what its layer must not:\n  " + "\n  ".join(bad)


def test_every_exception_is_still_used() -> None:
    """An exception nobody needs any more is taken out of the table, so the rule tightens again."""
    used = set()
    for edge in all_edges():
        rule = _rule_for(edge.importer)
        if rule is not None and (allow := _allowed(edge, rule[2])) is not None:
            used.add(allow)
    unused = [allow for rule in RULES for allow in rule[2] if allow not in used]
    assert unused == []


def test_package_cli_modules_import_only_lazily() -> None:
    """`drivelab --help` on a car-only install: a package's `cli` imports no other module at module level."""
    eager = [
        e.where
        for e in internal(all_edges())
        if e.importer in COMPOSITION_ROOTS and not (e.lazy or e.type_only)
    ]
    assert eager == []
