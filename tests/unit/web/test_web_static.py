"""The dashboard is self-contained (no CDN, no build step) and its JS refers only to markup that exists."""

from __future__ import annotations

import re
from pathlib import Path

WEB = Path(__file__).resolve().parents[3] / "web"
INDEX = WEB / "index.html"


def read(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def html_resource_refs(html: str) -> list[str]:
    """Values of src= and href= attributes in an HTML page."""
    return re.findall(r'\b(?:src|href)="([^"]*)"', html)


def js_import_specifiers(source: str) -> list[str]:
    """Module specifiers of static `import ... from "x"` statements."""
    return re.findall(r'^import\s[^;]*?from\s+"([^"]+)";', source, flags=re.MULTILINE)


def test_page_loads_only_local_files() -> None:
    refs = html_resource_refs(read(INDEX))
    assert "js/main.js" in refs and "css/dashboard.css" in refs
    for ref in refs:
        if ref.startswith("data:"):
            continue
        assert "//" not in ref, f"index.html loads a remote resource: {ref}"
        assert (WEB / ref).is_file(), f"index.html refers to a missing file: {ref}"


def test_js_imports_are_relative_and_resolve() -> None:
    modules = sorted((WEB / "js").glob("*.js"))
    assert len(modules) >= 5
    for module in modules:
        for spec in js_import_specifiers(read(module)):
            assert spec.startswith("./") and spec.endswith(".js"), f"{module.name}: bad import {spec}"
            assert (module.parent / spec).is_file(), f"{module.name}: import of a missing module {spec}"


def test_css_has_no_remote_urls() -> None:
    for sheet in WEB.glob("css/*.css"):
        for url in re.findall(r"url\(([^)]*)\)", read(sheet)):
            assert "//" not in url, f"{sheet.name} loads a remote resource: {url}"


def test_test_ids_used_by_main_exist_in_the_page() -> None:
    used = set(re.findall(r'\$\("([a-z0-9-]+)"\)', read(WEB / "js" / "main.js")))
    present = set(re.findall(r'data-testid="([a-z0-9-]+)"', read(INDEX)))
    assert used, "main.js looks up no elements: the parser is out of date"
    assert used <= present, f"main.js looks up test ids missing from index.html: {sorted(used - present)}"


def test_roles_used_by_the_card_exist_in_the_template() -> None:
    template = re.search(r'<template id="car-card-template">(.*?)</template>', read(INDEX), flags=re.DOTALL)
    assert template is not None
    roles = set(re.findall(r'data-role="([a-z-]+)"', template[1]))
    source = read(WEB / "js" / "car_card.js")
    used = set(re.findall(r"\bel\.([a-z]+)\b", source)) | set(re.findall(r'\bel\["([a-z-]+)"\]', source))
    assert len(used) > 20, "car_card.js uses few roles: the parser is out of date"
    assert used <= roles, f"car_card.js uses roles missing from the card template: {sorted(used - roles)}"
