"""Browser test fixtures: one headless Debian chromium per module, a fresh context per test, and a real
lab stack (`drivelab server` + `drivelab car --backend sim` processes) per test module."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.browser.browser_fixtures import (
    CHROMIUM,
    CHROMIUM_ARGS,
    PageErrors,
    StaticServer,
    start_static_server,
    watch_page,
)
from tests.browser.live_stack import LiveStack, start_stack


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    """Debian's chromium driven by Playwright (headless), per test module.

    Not per session: while Playwright's sync API is open its event loop counts as running in this thread,
    so any later test calling asyncio.run() would fail.
    """
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} is missing: install it: `apt-get install -y chromium`")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=list(CHROMIUM_ARGS)
        )
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture
def page_errors() -> PageErrors:
    """What the test's page reported: uncaught exceptions (which fail the test) and console errors."""
    return PageErrors()


@pytest.fixture
def page(chromium: Any, page_errors: PageErrors) -> Iterator[Any]:
    """A fresh page (own storage) whose uncaught exceptions fail the test."""
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    context.set_default_timeout(10_000)
    page = context.new_page()
    watch_page(page, page_errors)
    try:
        yield page
    finally:
        context.close()
    assert not page_errors.uncaught, f"uncaught exceptions in the page: {page_errors.uncaught}"


@pytest.fixture(scope="module")
def static_web() -> Iterator[StaticServer]:
    """web/ on a plain static server: for the JS modules' own tests (no drivelab server needed)."""
    server = start_static_server()
    try:
        yield server
    finally:
        server.close()


@pytest.fixture(scope="module")
def live_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveStack]:
    """A real server with one simulated car streaming to it (shared by the tests of one module)."""
    stack = start_stack(Path(tmp_path_factory.mktemp("stack")))
    try:
        yield stack
    finally:
        stack.stop()


@pytest.fixture
def stack(live_stack: LiveStack) -> LiveStack:
    """The live stack with its car in a known state: armed, user mode, throttle 0, the teacher on its speed
    plan, no target lap time, not recording."""
    car = live_stack.car()
    if car["recording"] is not None:
        live_stack.post(f"/api/sessions/{car['recording']['session_id']}/stop")
    live_stack.command({"kind": "arm"})
    live_stack.command({"kind": "set_mode", "mode": "user"})
    live_stack.command({"kind": "set_throttle", "throttle": 0.0})
    live_stack.command({"kind": "set_pilot_options", "teacher_throttle": "speed_plan"})
    httpx.delete(f"{live_stack.base_url}/api/cars/{live_stack.car_id}/target", headers=live_stack.headers)
    return live_stack


@pytest.fixture(scope="module")
def modules(chromium: Any, static_web: StaticServer) -> Iterator[Any]:
    """One page on the dashboard's origin where `import('/js/...')` works (the page itself is a listing).

    The modules under test are pure, so the tests of one file share it.
    """
    context = chromium.new_context()
    page = context.new_page()
    errors = PageErrors()
    watch_page(page, errors)
    page.goto(f"{static_web.url}/js/")
    try:
        yield page
    finally:
        context.close()
    assert not errors.uncaught, f"uncaught exceptions in the page: {errors.uncaught}"
