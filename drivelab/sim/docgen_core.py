"""Generated blocks in Markdown files: the machinery behind `python -m drivelab.sim.docgen`.

A document keeps its prose by hand and marks each table or figure that code measures with a pair of comments:

    <!-- generated:NAME -->
    ...whatever the generator NAME wrote last time...
    <!-- /generated:NAME -->

`fill(text, generators)` replaces each block's body with what its generator returns now; a block whose
generator is unknown is an error (a typo would otherwise leave a stale table forever), and so is a generator
that no block uses. `stale(text, generators)` names the blocks whose body differs from what the generators
give, for a check that the committed document matches the code.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping

from drivelab.core.errors import DrivelabError

BLOCK = re.compile(
    r"<!-- generated:(?P<name>[a-z0-9_-]+) -->\n(?P<body>.*?)<!-- /generated:(?P=name) -->", re.DOTALL
)
OPEN = re.compile(r"<!-- generated:(?P<name>[a-z0-9_-]+) -->")

Generator = Callable[[], str]


class DocGenError(DrivelabError, ValueError):
    """A document's generated blocks do not match its generators (unknown, missing, unclosed or repeated)."""


def block_names(text: str) -> list[str]:
    """The names of the generated blocks in `text`, in order; DocGenError when one is unclosed or repeated."""
    names = [m.group("name") for m in BLOCK.finditer(text)]
    opened = [m.group("name") for m in OPEN.finditer(text)]
    if opened != names:
        unclosed = [n for n in opened if opened.count(n) > names.count(n)]
        raise DocGenError(f"generated block(s) without a matching close comment: {', '.join(unclosed)}")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise DocGenError(f"generated block(s) used more than once: {', '.join(repeated)}")
    return names


def _check_names(text: str, generators: Mapping[str, Generator], only: set[str] | None) -> list[str]:
    names = block_names(text)
    unknown = [n for n in names if n not in generators]
    if unknown:
        raise DocGenError(f"no generator for block(s): {', '.join(unknown)}")
    unused = [n for n in generators if n not in names]
    if unused:
        raise DocGenError(f"generator(s) with no block in the document: {', '.join(unused)}")
    if only is not None:
        missing = sorted(only - set(names))
        if missing:
            raise DocGenError(f"unknown block(s) asked for: {', '.join(missing)}")
        names = [n for n in names if n in only]
    return names


def _body(generator: Generator) -> str:
    body = generator()
    return body if body.endswith("\n") else body + "\n"


def fill(
    text: str,
    generators: Mapping[str, Generator],
    *,
    only: set[str] | None = None,
    on_block: Callable[[str], None] | None = None,
) -> str:
    """`text` with each generated block's body (or those in `only`) replaced by its generator's output."""
    names = set(_check_names(text, generators, only))
    bodies: dict[str, str] = {}
    for name in [n for n in block_names(text) if n in names]:
        if on_block is not None:
            on_block(name)
        bodies[name] = _body(generators[name])

    def replace(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in bodies:
            return m.group(0)
        return f"<!-- generated:{name} -->\n{bodies[name]}<!-- /generated:{name} -->"

    return BLOCK.sub(replace, text)


def stale(text: str, generators: Mapping[str, Generator], *, only: set[str] | None = None) -> list[str]:
    """Names of the blocks (of `only`, or all) whose body differs from what their generator gives now."""
    names = set(_check_names(text, generators, only))
    out = []
    for m in BLOCK.finditer(text):
        name = m.group("name")
        if name in names and m.group("body") != _body(generators[name]):
            out.append(name)
    return out


def table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table; every row must have the header's width (a `|` inside a cell is escaped)."""
    for row in rows:
        if len(row) != len(header):
            raise DocGenError(f"table row {row!r} has {len(row)} cells, the header {len(header)}")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"
