"""docs/sim.md's generated blocks match their generators: the cheap ones on every run (no driving)."""

from __future__ import annotations

from drivelab.sim import docgen
from drivelab.sim.docgen_core import block_names, stale


def test_every_block_has_a_generator_and_every_generator_a_block() -> None:
    names = block_names(docgen.DOC.read_text(encoding="utf-8"))
    assert sorted(names) == sorted(docgen.GENERATORS)
    assert set(names) >= docgen.CHEAP


def test_the_tables_computed_from_the_code_are_current() -> None:
    text = docgen.DOC.read_text(encoding="utf-8")
    assert stale(text, docgen.GENERATORS, only=set(docgen.CHEAP)) == [], "run `make sim-docs`"


def test_the_parameter_table_is_the_code() -> None:
    body = docgen.params_block()
    for name in ("mu", "cornering_stiffness_front", "servo_tau", "max_steer_deg"):
        assert f"| `{name}` |" in body
    assert "| `mu` | 0.9 |" in body and "f1tenth" in body


def test_the_track_table_is_current() -> None:
    from drivelab.sim import track_plot

    assert track_plot.main(["--check", "--docs", str(docgen.ROOT / "docs")]) == 0, "run `make sim-docs`"
