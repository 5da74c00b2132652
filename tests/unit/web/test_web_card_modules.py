"""The car card's lap panel, speed controls and track map refer only to markup the card template has, and
the dashboard's client offers the lap, erase, track and target routes the server serves."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

WEB = Path(__file__).resolve().parents[3] / "web"


def template_roles() -> set[str]:
    html = (WEB / "index.html").read_text(encoding="utf-8")
    template = re.search(r'<template id="car-card-template">(.*?)</template>', html, flags=re.DOTALL)
    assert template is not None
    return set(re.findall(r'data-role="([a-z-]+)"', template[1]))


@pytest.mark.parametrize("module", ["lap_panel.js", "speed_controls.js"])
def test_roles_used_by_a_card_module_exist_in_the_template(module: str) -> None:
    source = (WEB / "js" / module).read_text(encoding="utf-8")
    used = set(re.findall(r'\bel\["([a-z-]+)"\]', source)) | set(re.findall(r"\bel\.([a-z]+)\b", source))
    assert len(used) > 5, f"{module} uses few roles: the parser is out of date"
    assert used <= template_roles(), (
        f"{module} uses roles missing from the template: {sorted(used - template_roles())}"
    )


def test_the_client_calls_routes_the_server_serves(tmp_path: Path) -> None:
    from server.app import create_app
    from server.settings import ServerSettings

    source = (WEB / "js" / "api.js").read_text(encoding="utf-8")
    calls = set(re.findall(r'request\("([A-Z]+)", `\$\{carPath\(carId\)\}([^`]*)`', source))
    assert {("GET", "/laps"), ("POST", "/erase-last"), ("GET", "/track"), ("PUT", "/target")} <= calls
    paths = create_app(ServerSettings.model_validate({"data_dir": tmp_path})).openapi()["paths"]
    prefix = "/api/cars/{car_id}"
    served = {
        (method.upper(), path.removeprefix(prefix))
        for path, ops in paths.items()
        if path.startswith(prefix)
        for method in ops
    }
    assert calls <= served, f"api.js calls routes the server does not serve: {sorted(calls - served)}"
