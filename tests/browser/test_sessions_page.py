"""The sessions page and the car card's chart and REC badge against a real server with a simulated car.

Set DRIVELAB_SCREENSHOT_DIR=docs/img to also save docs/img/sessions.png (the scrubber with a range marked).
"""

from __future__ import annotations

import json
import re
import time
from typing import Any

import pytest

from tests.browser.live_stack import LiveStack
from tests.browser.test_dashboard_live import open_dashboard, save_docs_screenshot

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def record(stack: LiveStack, seconds: float, **metadata: Any) -> str:
    """Record the simulated car (teacher driving) for about `seconds`; returns the stopped session's id."""
    stack.command({"kind": "set_mode", "mode": "teacher"})
    sid = str(stack.post("/api/sessions", {"car_id": stack.car_id, **metadata})["session_id"])
    time.sleep(seconds)
    stack.post(f"/api/sessions/{sid}/stop")
    stack.command({"kind": "set_mode", "mode": "user"})
    return sid


def frames_of(stack: LiveStack, sid: str) -> list[dict[str, Any]]:
    frames: list[dict[str, Any]] = stack.get(f"/api/sessions/{sid}/frames?offset=0&limit=10000")["frames"]
    return frames


def open_scrubber(page: Any, stack: LiveStack, sid: str) -> Any:
    from playwright.sync_api import expect

    page.goto(f"{stack.base_url}/sessions.html#token={stack.operator_token}&session={sid}")
    scrubber = page.get_by_test_id("scrubber")
    expect(scrubber).to_have_attribute("data-loaded", "true")
    return scrubber


def drag(page: Any, canvas: Any, start: float, stop: float) -> None:
    """Drag across the timeline from `start` to `stop` (fractions of its width)."""
    box = canvas.bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + box["width"] * start, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * stop, y, steps=6)
    page.mouse.up()


def test_sessions_list_shows_a_recorded_session_with_its_metadata_and_filters(
    page: Any, stack: LiveStack
) -> None:
    from playwright.sync_api import expect

    sid = record(stack, 1.0, tags=["slow"], name="slow laps")
    session = stack.get(f"/api/sessions/{sid}")
    page.goto(f"{stack.base_url}/sessions.html#token={stack.operator_token}")
    row = page.locator(f'[data-testid="session-row"][data-session-id="{sid}"]')
    expect(row).to_be_visible()
    expect(row.locator('[data-role="session"]')).to_contain_text("slow laps")
    expect(row.locator('[data-role="car"]')).to_have_text(stack.car_id)
    expect(row.locator('[data-role="status"]')).to_have_text("stopped")
    expect(row.locator('[data-role="frames"]')).to_contain_text(str(session["frame_count"]))
    expect(row.locator('[data-role="settings"]')).to_contain_text("mode: teacher")
    expect(row.locator('[data-role="labels"]')).to_contain_text("tags: slow")

    filters = page.get_by_role("form", name="Filter sessions")
    filters.get_by_label("Tag").select_option("slow")
    expect(row).to_be_visible()
    filters.get_by_label("Status").select_option("recording")
    expect(row).to_be_hidden()
    expect(page.get_by_test_id("no-sessions")).to_be_visible()
    filters.get_by_label("Status").select_option("")
    filters.get_by_label("Car").select_option(stack.car_id)
    expect(row).to_be_visible()

    row.get_by_role("link", name=f"Open {sid}").click()
    expect(page.get_by_test_id("scrubber")).to_have_attribute("data-loaded", "true")
    expect(page.get_by_test_id("scrub-total")).to_have_text(str(session["frame_count"]))


def test_scrubber_marks_a_range_deleted_and_restores_it(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    sid = record(stack, 3.0)
    frames = frames_of(stack, sid)
    total = len(frames)
    open_scrubber(page, stack, sid)
    canvas = page.get_by_test_id("timeline")
    expect(page.get_by_test_id("scrub-total")).to_have_text(str(total))

    # The time axis is seconds of capture time: ~3 s for ~60 frames, not frame indexes.
    ticks = [float(v) for v in canvas.get_attribute("data-x-ticks").split()]
    span = frames[-1]["capture_time"] - frames[0]["capture_time"]
    assert ticks[0] == 0 and span - 1.0 < ticks[-1] <= span and canvas.get_attribute("data-time-unit") == "s"

    # Keyboard: End, Home, one frame, one second (the frame nearest capture time + 1 s).
    image = page.get_by_test_id("scrub-image")
    page.keyboard.press("End")
    expect(image).to_have_attribute("data-index", str(total - 1))
    page.keyboard.press("Home")
    page.keyboard.press("ArrowRight")
    expect(image).to_have_attribute("data-index", "1")
    page.keyboard.press("Shift+ArrowRight")
    t1 = frames[1]["capture_time"] + 1.0
    want = min(range(total), key=lambda i: abs(frames[i]["capture_time"] - t1))
    expect(page.get_by_test_id("scrub-facts")).to_have_attribute("data-index", str(want))
    expect(image).to_have_attribute("data-index", str(want))

    # Drag a range, mark it deleted: the counts follow the server's answer and the refetched session.
    drag(page, canvas, 0.3, 0.6)
    selection = page.get_by_test_id("selection")
    start, stop = int(selection.get_attribute("data-start")), int(selection.get_attribute("data-stop"))
    assert 0 < start < stop < total
    mark = page.get_by_role("button", name="Mark deleted")
    # The button is disabled from the click until the answer arrives.
    click_then_disabled = """() => {
      const button = document.querySelector('[data-testid=mark-deleted]');
      button.click();
      return button.disabled;
    }"""
    assert page.evaluate(click_then_disabled)
    expect(page.get_by_test_id("scrub-deleted")).to_have_text(str(stop - start))
    expect(page.get_by_test_id("scrub-live")).to_have_text(str(total - (stop - start)))
    expect(mark).to_be_enabled()
    expect(canvas).to_have_attribute("data-deleted-runs", f"{start}-{stop}")
    row = page.locator(f'[data-testid="session-row"][data-session-id="{sid}"]')
    expect(row.locator('[data-role="frames"]')).to_contain_text(f"{stop - start} deleted")
    deleted = [f["index"] for f in frames_of(stack, sid) if f["deleted"]]
    assert deleted == list(range(start, stop))
    page.keyboard.press("Escape")  # the grey band of deleted frames shows without the selection over it
    save_docs_screenshot(page, "sessions.png", bottom_selector='[data-testid="scrubber"]')
    drag(page, canvas, 0.3, 0.6)
    expect(selection).to_have_attribute("data-start", str(start))
    expect(selection).to_have_attribute("data-stop", str(stop))

    # Restore the same range: nothing is deleted any more.
    page.get_by_role("button", name="Restore").click()
    expect(page.get_by_test_id("scrub-deleted")).to_have_text("0")
    expect(page.get_by_test_id("scrub-live")).to_have_text(str(total))
    expect(canvas).to_have_attribute("data-deleted-runs", "")
    assert not [f["index"] for f in frames_of(stack, sid) if f["deleted"]]

    # Keyboard selection: [ and ] at the shown frame, then Escape clears it.
    page.keyboard.press("Home")
    page.keyboard.press("[")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("]")
    expect(selection).to_have_attribute("data-start", "0")
    expect(selection).to_have_attribute("data-stop", "3")
    page.keyboard.press("Escape")
    expect(selection).to_have_text("no selection")
    expect(mark).to_be_disabled()


def test_laps_and_infractions_are_marked_on_the_timeline(page: Any, stack: LiveStack) -> None:
    """The session's lap and infraction events, placed at their frames. A few seconds of driving has no lap,
    and there is no REST route to add one yet, so this test answers the events request itself with events
    at real frames of the session (everything else is the real server)."""
    from playwright.sync_api import expect

    sid = record(stack, 1.5)
    frames = frames_of(stack, sid)
    lap, hit = frames[10], frames[20]
    events = [
        {"type": "event", "kind": "lap", "source": "sim", "seq": lap["seq"], "segment": lap["segment"],
         "lap": 1, "lap_time_s": 14.52, "wall_time": lap["wall_time"], "index": 0},
        {"type": "event", "kind": "infraction", "source": "operator", "seq": hit["seq"],
         "segment": hit["segment"], "detail": "wall hit", "wall_time": hit["wall_time"], "index": 1},
    ]  # fmt: skip
    body = json.dumps({"session_id": sid, "total": 2, "offset": 0, "events": events})
    page.route(re.compile(rf".*/api/sessions/{sid}/events\?.*"), lambda route: route.fulfill(body=body,
               content_type="application/json"))  # fmt: skip
    open_scrubber(page, stack, sid)
    canvas = page.get_by_test_id("timeline")
    expect(canvas).to_have_attribute("data-laps", "1")
    expect(canvas).to_have_attribute("data-infractions", "1")
    items = page.get_by_test_id("scrub-events").get_by_role("listitem")
    expect(items).to_have_count(2)
    expect(items.nth(0)).to_contain_text("lap 1 · 14.52 s lap time · (sim)")
    items.nth(1).get_by_role("button").click()
    expect(page.get_by_test_id("scrub-image")).to_have_attribute("data-index", "20")


def test_a_failed_request_shows_a_red_notice(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    page.goto(f"{stack.base_url}/sessions.html#token={stack.operator_token}&session=no-such-session")
    expect(page.get_by_test_id("error-notice").first).to_contain_text("404")
    expect(page.get_by_test_id("scrub-loading")).to_contain_text("loading failed")


def test_car_card_chart_has_axes_and_legend_and_rec_shows_elapsed_time(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    chart = card.get_by_test_id("chart")
    expect(chart).to_have_attribute("data-x-ticks", "-10 -8 -6 -4 -2 0")
    expect(chart).to_have_attribute("data-y-ticks", "-1 -0.5 0 0.5 1")
    expect(chart).to_have_attribute("data-time-unit", "s")
    expect(card.get_by_test_id("chart-legend")).to_have_text(
        re.compile("applied steering.*pilot steering.*label.*applied throttle")
    )

    rec = card.get_by_test_id("rec-indicator")
    expect(rec).to_be_hidden()
    clicked = time.time()
    card.get_by_test_id("record-toggle").click()
    expect(rec).to_be_visible()
    page.wait_for_function(
        "el => Number(el.dataset.elapsedS) >= 1.0", arg=rec.element_handle(), timeout=10_000
    )
    elapsed = float(rec.get_attribute("data-elapsed-s"))
    assert elapsed <= time.time() - clicked + 0.5
    expect(card.get_by_test_id("rec-elapsed")).to_have_text(re.compile(r"^0:0[1-9]$"))
    card.get_by_test_id("record-toggle").click()
    expect(rec).to_be_hidden()
