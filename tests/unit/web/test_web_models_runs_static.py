"""The models and runs pages: self-contained, in the one top-bar nav, their JS finds its markup, and what they
read and send are the server's records (a renamed field or a new speed kind fails here, not in a browser)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from tests.unit.web.test_web_static import html_resource_refs, markup_test_ids, page_test_ids, read

WEB = Path(__file__).resolve().parents[3] / "web"
PAGES = {
    "cars": "index.html",
    "sessions": "sessions.html",
    "models": "models.html",
    "runs": "runs.html",
    "studies": "studies.html",
}


def topbar_pages() -> list[tuple[str, str]]:
    """(id, href) of every page in topbar.js's PAGES list, in order."""
    return re.findall(r'\{ id: "([a-z]+)", href: "([^"]+)"', read(WEB / "js" / "topbar.js"))


def test_the_nav_lists_every_page_once_and_every_page_renders_it() -> None:
    listed = topbar_pages()
    assert [i for i, _ in listed] == list(PAGES), "topbar.js PAGES: Cars, Sessions, Models, Runs, Studies"
    assert {"topbar-nav", "change-token", "estop-all"} <= markup_test_ids(read(WEB / "js" / "topbar.js"))
    assert {"token-dialog", "token-input", "token-submit"} <= markup_test_ids(read(WEB / "js" / "auth.js"))
    for page_id, href in listed:
        assert (WEB / (PAGES[page_id] if href == "./" else href)).is_file(), href
        html = read(WEB / PAGES[page_id])
        headers = re.findall(r'<header class="topbar"[^>]*>', html)
        assert len(headers) == 1, f"{PAGES[page_id]}: one top bar"
        assert f'data-current="{page_id}"' in headers[0], f"{PAGES[page_id]}: names itself the current page"
        top = html.split(headers[0])[1].split("</header>")[0]
        for tag in ("<a ", "<nav", "<button"):
            assert tag not in top, f"{PAGES[page_id]}: links, Token…, E-STOP ALL come from topbar.js only"
        assert "<dialog" not in html, f"{PAGES[page_id]}: the token dialog comes from auth.js only"


@pytest.mark.parametrize("page", ["models.html", "runs.html"])
def test_the_pages_load_only_local_files(page: str) -> None:
    refs = html_resource_refs(read(WEB / page))
    assert f"js/{page.replace('.html', '_page.js')}" in refs
    for ref in refs:
        if ref.startswith("data:"):
            continue
        assert "//" not in ref, f"{page} loads a remote resource: {ref}"
        assert (WEB / ref).is_file(), f"{page} refers to a missing file: {ref}"


@pytest.mark.parametrize(
    ("module", "page"),
    [
        ("models_page.js", "models.html"),
        ("runs_page.js", "runs.html"),
        ("topbar.js", "models.html"),
        ("topbar.js", "runs.html"),
    ],
)
def test_test_ids_looked_up_by_a_module_exist_in_its_page(module: str, page: str) -> None:
    used = set(re.findall(r'\$\("([a-z0-9-]+)"\)', read(WEB / "js" / module)))
    present = page_test_ids(WEB / page)
    assert len(used) >= 2, f"{module} looks up few elements: the parser is out of date"
    assert used <= present, f"{module} looks up test ids missing from {page}: {sorted(used - present)}"


def _fields(*models: type[BaseModel]) -> set[str]:
    out: set[str] = set()
    for m in models:
        out |= set(m.model_fields)
    return out


def _snake_reads(*modules: str) -> set[str]:
    """Property names with an underscore the modules read (`x.mean_clean_lap_s`): server field names."""
    source = "".join(read(WEB / "js" / m) for m in modules)
    return set(re.findall(r"\.([a-z][a-z0-9]*_[a-z0-9_]+)\b", source))


def test_the_runs_page_reads_only_fields_the_server_serves() -> None:
    from drivelab.core.runs import (
        LapResult,
        RunResult,
        RunSpec,
        SearchResult,
        SearchSpec,
        SearchStep,
        TurnMargin,
        TurnSummary,
    )
    from server.registry_models import ModelPublic
    from server.run_models import (
        CompareRun,
        RunComparePublic,
        RunDeleted,
        RunProgress,
        RunPublic,
        SearchProgress,
        SearchPublic,
    )

    fields = _fields(
        RunPublic, RunSpec, RunResult, LapResult, RunProgress, CompareRun, RunComparePublic, RunDeleted,
        SearchPublic, SearchSpec, SearchStep, SearchResult, SearchProgress, ModelPublic, TurnMargin,
        TurnSummary,
    )  # fmt: skip
    fields |= {"car_id", "model_id", "m_s", "target_s", "lap_time_s"}  # CarPublic, ModelPilot, the speeds
    used = _snake_reads("runs_page.js", "run_facts.js")
    assert {"mean_clean_lap_s", "infractions_per_10_laps", "lap_time_s", "laps_done"} <= used
    assert used <= fields, f"the runs page reads fields the server lacks: {sorted(used - fields)}"


def test_the_models_page_reads_only_fields_the_server_serves() -> None:
    from drivelab.core.viewer import CarPublic, ModelPushPublic
    from server.models import CommandPublic
    from server.registry_models import ModelDetailPublic, ModelInputPublic

    fields = _fields(ModelDetailPublic, ModelInputPublic, ModelPushPublic, CarPublic, CommandPublic)
    used = _snake_reads("models_page.js", "model_facts.js")
    assert {"model_push", "model_id", "sha256", "label_shift_ms", "training_data_ids"} & used
    assert used <= fields, f"the models page reads fields the server lacks: {sorted(used - fields)}"


def _options(page: str, testid: str) -> list[str]:
    m = re.search(rf'data-testid="{testid}">(.*?)</select>', read(WEB / page), flags=re.DOTALL)
    assert m is not None, testid
    return re.findall(r'value="([^"]+)"', m[1])


def test_the_forms_offer_exactly_what_the_specs_accept() -> None:
    from typing import get_args

    from drivelab.core.runs import SearchVariable, SpeedSpec
    from server.run_models import Executor

    (union, _) = get_args(SpeedSpec)
    kinds = {get_args(m.model_fields["kind"].annotation)[0] for m in get_args(union)}
    assert set(_options("runs.html", "run-speed-kind")) == kinds
    assert set(_options("runs.html", "search-variable")) == set(get_args(SearchVariable))
    assert set(_options("runs.html", "run-executor")) == set(get_args(Executor))


def test_the_speed_defaults_are_inside_the_specs_bounds() -> None:
    from drivelab.core.runs import RunSpec

    src = read(WEB / "js" / "run_facts.js")
    defaults: dict[str, Any] = {
        k: float(v) for k, v in re.findall(r"(teacher_speed|throttle|lap_time): \{ value: ([0-9.]+)", src)
    }
    assert set(defaults) == {"teacher_speed", "throttle", "lap_time"}
    body = {"teacher_speed": "m_s", "throttle": "throttle", "lap_time": "target_s"}
    for kind, value in defaults.items():
        RunSpec.model_validate(
            {"pilot": {"kind": "teacher"}, "speed": {"kind": kind, body[kind]: value}, "laps": 1}
        )
