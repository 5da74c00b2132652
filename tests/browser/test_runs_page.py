"""The runs page against a real server (`drivelab server`, headless runs as `drivelab run` job processes in
virtual time): start a short teacher run from the form, follow its progress, and read its results table, its
per-lap table and its lap-time plot, each equal to the API's; compare two runs; a small fastest-safe-lap
search with its steps.

Set DRIVELAB_SCREENSHOT_DIR=docs/img to also save docs/img/runs.png.
"""

from __future__ import annotations

import time
from typing import Any

import pytest

from tests.browser.live_stack import LiveStack
from tests.browser.test_dashboard_live import save_docs_screenshot

pytestmark = [pytest.mark.browser, pytest.mark.slow]

RUN_TIMEOUT_MS = 60_000

# Every status and laps text the runs table shows, as the page changes it (progress is polled every second).
WATCH_ROWS = """() => {
  window.seenRows = [];
  const body = document.querySelector('[data-testid="runs-list"]');
  new MutationObserver(() => {
    for (const tr of body.querySelectorAll('[data-testid="run-row"]')) {
      const get = (role) => tr.querySelector(`[data-role="${role}"]`)?.textContent ?? '';
      window.seenRows.push([tr.dataset.runId, get('status'), get('laps')]);
    }
  }).observe(body, {childList: true, subtree: true});
}"""


def _wait_run(stack: LiveStack, run_id: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        run: dict[str, Any] = stack.get(f"/api/runs/{run_id}")
        if run["status"] not in ("queued", "running"):
            return run
        assert time.monotonic() < deadline, f"run {run_id} still {run['status']}"
        time.sleep(0.2)


def open_runs(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    page.goto(f"{stack.base_url}/runs.html#token={stack.operator_token}")
    nav = page.get_by_role("navigation", name="Pages")
    expect(nav.get_by_role("link", name="Runs")).to_have_attribute("aria-current", "page")
    expect(nav.get_by_role("link")).to_have_text(["Cars", "Sessions", "Models", "Runs", "Studies"])


def test_a_run_started_from_the_page_shows_its_results(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    open_runs(page, stack)
    page.evaluate(WATCH_ROWS)
    form = page.get_by_role("form", name="Start a run")
    form.get_by_label("Pilot").select_option("teacher")
    form.get_by_label("Speed").select_option("teacher_speed")
    form.get_by_label("Value").fill("2")
    form.get_by_label("Laps").fill("3")
    form.get_by_label("Name").fill("web teacher 2 m/s")
    form.get_by_label("Executor").select_option("headless")
    form.get_by_role("button", name="Start run").click()

    row = page.get_by_test_id("run-row")
    expect(row).to_have_count(1)
    run_id = row.get_attribute("data-run-id")
    assert run_id is not None
    expect(row.locator('[data-role="status"]')).to_have_text("succeeded", timeout=RUN_TIMEOUT_MS)
    run = stack.get(f"/api/runs/{run_id}")
    spec, result = run["spec"], run["result"]
    assert spec["pilot"]["kind"] == "teacher" and spec["speed"] == {"kind": "teacher_speed", "m_s": 2.0}
    assert spec["laps"] == 3 and run["executor"] == "headless" and run["name"] == "web teacher 2 m/s"
    assert result["completed"] and len(result["laps"]) == 3

    # progress: the table showed the run active with fewer laps done before it finished
    seen = page.evaluate("window.seenRows")
    active = [
        laps for rid, status, laps in seen if rid == run_id and status.startswith(("queued", "running"))
    ]
    assert active, f"the run was never shown active: {seen[-3:]}"
    done = [int(laps.split(" / ")[0]) for laps in active]
    assert all(laps.endswith(" / 3") for laps in active) and done == sorted(done), active
    assert min(done) < 3, f"no progress short of the result was shown: {active}"

    # the results table: the API's figures
    expect(row.locator('[data-role="pilot"]')).to_have_text("teacher")
    expect(row.locator('[data-role="speed"]')).to_have_text("teacher speed 2 m/s")
    expect(row.locator('[data-role="delay"]')).to_have_text("0 ms")
    expect(row.locator('[data-role="laps"]')).to_have_text("3 / 3")
    expect(row.locator('[data-role="per10"]')).to_have_text(f"{result['infractions_per_10_laps']:.1f}")
    mean = result["mean_clean_lap_s"]
    expect(row.locator('[data-role="mean-clean"]')).to_have_text("∞" if mean is None else f"{mean:.3f} s")

    # one run: its laps and the lap-time plot
    row.get_by_role("button", name=f"Show {run_id}").click()
    detail = page.get_by_role("region", name=f"Run {run_id}")
    laps = detail.get_by_test_id("lap-row")
    expect(laps).to_have_count(3)
    for i, lap in enumerate(result["laps"]):
        cells = laps.nth(i).locator("td")
        expect(cells).to_have_text(
            [str(i + 1), f"{lap['lap_time_s']:.3f}", str(lap["infractions"]), "✓" if lap["clean"] else "✗"]
        )
    plot = detail.get_by_test_id("run-plot")
    marks = [m.split(":") for m in plot.get_attribute("data-marks").split()]
    assert [(int(lap), float(t), int(n)) for _, lap, t, n in marks] == [
        (i + 1, lap["lap_time_s"], lap["infractions"]) for i, lap in enumerate(result["laps"])
    ]
    assert plot.get_attribute("data-time-unit") == "lap" and plot.get_attribute("data-x-ticks")
    ticks = [float(v) for v in plot.get_attribute("data-y-ticks").split()]
    times = [lap["lap_time_s"] for lap in result["laps"]]
    # round ticks inside the plotted range (chart.niceTicks): they reach every lap time to within one step
    step = ticks[1] - ticks[0] if len(ticks) > 1 else 0.0
    assert ticks and min(ticks) - step <= min(times) and max(times) <= max(ticks) + step
    expect(detail.get_by_test_id("run-out-lap")).to_contain_text(f"{result['out_lap']['lap_time_s']:.3f} s")
    save_docs_screenshot(page, "runs.png", bottom_selector='[data-testid="run-detail"]')

    # a second run (started over REST) and the two compared from the page
    other = stack.post(
        "/api/runs",
        {"spec": {"pilot": {"kind": "teacher"}, "speed": {"kind": "teacher_speed", "m_s": 1.6}, "laps": 2}},
    )
    other_row = page.locator(f'[data-testid="run-row"][data-run-id="{other["run_id"]}"]')
    expect(other_row.locator('[data-role="status"]')).to_have_text("succeeded", timeout=RUN_TIMEOUT_MS)
    page.get_by_role("checkbox", name=f"Compare {run_id}").check()
    page.get_by_role("checkbox", name=f"Compare {other['run_id']}").check()
    page.get_by_role("button", name="Compare 2 runs").click()
    compared = stack.get(f"/api/runs/compare?ids={run_id},{other['run_id']}")
    compare = page.get_by_role("region", name="Compare runs")
    crow = compare.get_by_test_id("compare-row")
    expect(crow).to_have_count(2)
    for i, c in enumerate(compared["runs"]):
        mean_text = "∞" if c["mean_clean_lap_s"] is None else f"{c['mean_clean_lap_s']:.3f} s"
        expect(crow.nth(i).locator('[data-role="mean-clean"]')).to_have_text(mean_text)
        expect(crow.nth(i).locator('[data-role="laps"]')).to_have_text(str(c["laps"]))
    fastest = compare.locator(
        f'[data-testid="compare-row"][data-run-id="{compared["fastest_clean_run_id"]}"]'
    )
    expect(fastest).to_contain_text("fastest clean")
    cmarks = compare.get_by_test_id("compare-plot").get_attribute("data-marks").split()
    assert len(cmarks) == sum(c["laps"] for c in compared["runs"])


def test_a_fastest_safe_lap_search_from_the_page_shows_its_steps(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    open_runs(page, stack)
    form = page.get_by_role("form", name="Start a fastest-safe-lap search")
    form.get_by_label("Raise").select_option("teacher_speed")
    form.get_by_label("Start", exact=True).fill("1.8")
    form.get_by_label("Step", exact=True).fill("0.4")
    form.get_by_label("Limit").fill("2.2")
    form.get_by_label("Laps per step").fill("1")
    form.get_by_label("Final laps").fill("1")
    form.get_by_role("button", name="Start search").click()
    row = page.get_by_test_id("search-row")
    expect(row).to_have_count(1)
    search_id = row.get_attribute("data-search-id")
    expect(row.locator('[data-role="status"]')).to_have_text("succeeded", timeout=RUN_TIMEOUT_MS)
    search = stack.get(f"/api/runs/search/{search_id}")
    result = search["result"]
    row.get_by_role("button", name=f"Show {search_id}").click()
    steps = page.get_by_test_id("search-step-row")
    expect(steps).to_have_count(len(search["steps"]))
    for i, step in enumerate(search["steps"]):
        expect(steps.nth(i).locator('[data-role="value"]')).to_have_text(
            str(step["value"]).removesuffix(".0")
        )
        expect(steps.nth(i).locator('[data-role="verdict"]')).to_have_text(step["verdict"])
        times = ", ".join(f"{t:.3f}" for t in step["lap_times_s"]) or "–"
        expect(steps.nth(i).locator('[data-role="lap-times"]')).to_have_text(times)
    fastest = result["fastest_safe_lap_s"]
    expect(row.locator('[data-role="fastest"]')).to_have_text("∞" if fastest is None else f"{fastest:.3f} s")
    expect(page.get_by_test_id("search-facts")).to_contain_text(result["stop_reason"])

    # E-STOP ALL works on this page too (over REST: it has no live connection)
    page.get_by_role("button", name="E-STOP ALL").click()
    expect(page.get_by_test_id("info-notice").first).to_contain_text("E-STOP (button): 1 of 1 cars acked")
    assert stack.car()["estopped"] is True
