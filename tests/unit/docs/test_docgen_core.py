"""The generated-block machinery behind `python -m drivelab.sim.docgen`."""

from __future__ import annotations

import pytest

from drivelab.sim.docgen_core import DocGenError, block_names, fill, stale, table

DOC = """# Title

Prose kept by hand.

<!-- generated:alpha -->
old alpha
<!-- /generated:alpha -->

More prose.

<!-- generated:beta -->
old beta
<!-- /generated:beta -->
"""


def test_fill_replaces_only_block_bodies_and_keeps_prose() -> None:
    out = fill(DOC, {"alpha": lambda: "new alpha", "beta": lambda: "new beta\n"})
    assert "Prose kept by hand." in out and "More prose." in out
    assert "<!-- generated:alpha -->\nnew alpha\n<!-- /generated:alpha -->" in out
    assert "<!-- generated:beta -->\nnew beta\n<!-- /generated:beta -->" in out
    assert "old" not in out
    assert block_names(out) == ["alpha", "beta"]


def test_fill_only_some_blocks_leaves_the_others() -> None:
    calls: list[str] = []

    def beta() -> str:
        calls.append("beta")
        return "new beta"

    out = fill(DOC, {"alpha": lambda: "new alpha", "beta": beta}, only={"alpha"})
    assert "new alpha" in out and "old beta" in out and calls == []


def test_stale_names_blocks_that_differ() -> None:
    gens = {"alpha": lambda: "old alpha", "beta": lambda: "changed"}
    assert stale(DOC, gens) == ["beta"]
    assert stale(fill(DOC, gens), gens) == []


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<!-- generated:alpha -->\nx\n", "without a matching close"),
        (DOC + "<!-- generated:alpha -->\ny\n<!-- /generated:alpha -->\n", "more than once"),
    ],
)
def test_malformed_documents_are_refused(text: str, message: str) -> None:
    with pytest.raises(DocGenError, match=message):
        fill(text, {"alpha": lambda: "a", "beta": lambda: "b"})


def test_unknown_and_unused_generators_are_refused() -> None:
    with pytest.raises(DocGenError, match="no generator for block"):
        fill(DOC, {"alpha": lambda: "a"})
    with pytest.raises(DocGenError, match="no block in the document"):
        fill(DOC, {"alpha": lambda: "a", "beta": lambda: "b", "gamma": lambda: "c"})
    with pytest.raises(DocGenError, match="unknown block"):
        fill(DOC, {"alpha": lambda: "a", "beta": lambda: "b"}, only={"delta"})


def test_table_checks_row_width() -> None:
    assert table(["a", "b"], [["1", "2"]]) == "| a | b |\n|---|---|\n| 1 | 2 |\n"
    with pytest.raises(DocGenError, match="cells"):
        table(["a", "b"], [["1"]])
