"""The dashboard's JS mirrors the server's viewer message types and the car's modes; these fail on drift."""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

PROTOCOL_JS = Path(__file__).resolve().parents[3] / "web" / "js" / "protocol.js"


def js_frozen_object(source: str, name: str) -> dict[str, str]:
    """Entries of `export const NAME = Object.freeze({ KEY: "value", ... })` in a JS source."""
    match = re.search(rf"export const {name} = Object\.freeze\(\{{(?P<body>[^}}]*)\}}\);", source)
    if match is None:
        raise AssertionError(f"{name} is not a flat Object.freeze({{...}}) literal in {PROTOCOL_JS}")
    entries = re.findall(r"^\s*([A-Z_]+):\s*\"([a-z_]+)\",?\s*$", match["body"], flags=re.MULTILINE)
    lines = [line for line in match["body"].splitlines() if line.strip()]
    if len(entries) != len(lines):
        raise AssertionError(f"{name} has entries this parser does not understand: {lines}")
    return dict(entries)


def js_frozen_array(source: str, name: str) -> list[str]:
    """Items of `export const NAME = Object.freeze(["a", "b"])` in a JS source."""
    match = re.search(rf"export const {name} = Object\.freeze\(\[(?P<body>[^\]]*)\]\);", source)
    if match is None:
        raise AssertionError(f"{name} is not an Object.freeze([...]) literal in {PROTOCOL_JS}")
    return re.findall(r"\"([a-z_]+)\"", match["body"])


def python_names(value: object) -> set[str]:
    """The message type names of a Python constant: a mapping's values, an enum's values, or a collection."""
    if isinstance(value, Mapping):
        items: Iterable[object] = value.values()
    elif isinstance(value, Iterable) and not isinstance(value, str):
        items = value
    else:
        raise AssertionError(f"cannot read message type names from {value!r}")
    return {str(getattr(item, "value", item)) for item in items}


def test_parser_reads_the_js_constants() -> None:
    source = PROTOCOL_JS.read_text(encoding="utf-8")
    types = js_frozen_object(source, "VIEWER_MESSAGE_TYPES")
    assert types["FRAME"] == "frame"
    assert len(set(types.values())) == len(types), "duplicate message type values"
    assert js_frozen_array(source, "MODES") == ["user", "teacher", "pilot_steering", "pilot"]


def test_parser_rejects_an_unparseable_entry() -> None:
    source = 'export const VIEWER_MESSAGE_TYPES = Object.freeze({\n  CARS: "cars",\n  X: someVar,\n});'
    with pytest.raises(AssertionError, match="does not understand"):
        js_frozen_object(source, "VIEWER_MESSAGE_TYPES")


def test_viewer_message_types_match_the_core_protocol() -> None:
    from drivelab.core import viewer

    js_types = set(js_frozen_object(PROTOCOL_JS.read_text(encoding="utf-8"), "VIEWER_MESSAGE_TYPES").values())
    assert js_types == python_names(viewer.VIEWER_MESSAGE_TYPES)


def test_binary_framing_constants_match_the_wire() -> None:
    from drivelab.core import wire

    source = PROTOCOL_JS.read_text(encoding="utf-8")
    assert re.search(rf'export const FRAME_MAGIC = "{wire.FRAME_MAGIC.decode()}";', source)
    assert re.search(rf"export const PROTOCOL_VERSION = {wire.PROTOCOL_VERSION};", source)
    assert re.search(
        rf"export const MAX_FRAME_HEADER_BYTES = {wire.MAX_HEADER_BYTES // 1024} \* 1024;", source
    )


def test_modes_in_the_mode_select_match_js_modes() -> None:
    html = (PROTOCOL_JS.parents[1] / "index.html").read_text(encoding="utf-8")
    select = re.search(r'<select data-testid="mode-select".*?</select>', html, flags=re.DOTALL)
    assert select is not None
    options = re.findall(r'<option value="([a-z_]+)"', select[0])
    assert options == js_frozen_array(PROTOCOL_JS.read_text(encoding="utf-8"), "MODES")


def test_js_modes_match_the_wire_protocol() -> None:
    from drivelab.core import wire

    assert js_frozen_array(PROTOCOL_JS.read_text(encoding="utf-8"), "MODES") == list(wire.MODES)
