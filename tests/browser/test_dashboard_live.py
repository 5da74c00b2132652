"""The dashboard against a real `drivelab server` with a simulated car (`drivelab car --backend sim`).

Set DRIVELAB_SCREENSHOT_DIR=docs/img to also save the documentation's screenshots there
(dashboard.png from the operator flow, dashboard-two-cars.png from the several-cars test).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from tests.browser.live_stack import LiveStack

pytestmark = [pytest.mark.browser, pytest.mark.slow]

LIVE_TIMEOUT_MS = 15_000


def card_of(page: Any, car_id: str) -> Any:
    return page.get_by_role("article", name=f"Car {car_id}")


def number(locator: Any) -> float:
    return float(locator.inner_text())


def wait_number(
    page: Any, card: Any, testid: str, op: str, value: float, timeout_ms: int = LIVE_TIMEOUT_MS
) -> float:
    """Wait until the card's numeric output `testid` compares (op: > < >= ==) with value; return it."""
    handle = card.get_by_test_id(testid).element_handle()
    page.wait_for_function(
        """([el, op, v]) => {
          const x = Number(el.textContent);
          if (el.textContent.trim() === '' || !Number.isFinite(x)) return false;
          return op === '>' ? x > v : op === '<' ? x < v : op === '>=' ? x >= v : Math.abs(x - v) < 1e-9;
        }""",
        arg=[handle, op, value],
        timeout=timeout_ms,
    )
    return number(card.get_by_test_id(testid))


def save_docs_screenshot(page: Any, name: str, bottom_selector: str = ".help") -> None:
    """With DRIVELAB_SCREENSHOT_DIR set, save the page down to `bottom_selector` as <dir>/<name>."""
    folder = os.environ.get("DRIVELAB_SCREENSHOT_DIR")
    if not folder:
        return
    bottom = page.locator(bottom_selector).bounding_box()
    assert bottom is not None
    clip = {
        "x": 0,
        "y": 0,
        "width": page.viewport_size["width"],
        "height": bottom["y"] + bottom["height"] + 16,
    }
    page.screenshot(path=str(Path(folder) / name), clip=clip)


def open_dashboard(page: Any, stack: LiveStack) -> Any:
    from playwright.sync_api import expect

    page.goto(stack.dashboard_url())
    expect(page.get_by_test_id("ws-state")).to_have_text("live")
    card = card_of(page, stack.car_id)
    expect(card.get_by_test_id("car-link")).to_have_text("car online")
    return card


def test_operator_flow_live_frames_mode_recording_estop(page: Any, stack: LiveStack, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    # The token left the address bar for localStorage.
    expect(page).to_have_url(f"{stack.base_url}/")

    # Live camera: the frame counter climbs and the image is replaced by a fresh Blob URL each time.
    camera = card.get_by_test_id("camera")
    first_seq = wait_number(page, card, "frame-seq", ">=", 0)
    first_src = camera.get_attribute("src")
    assert first_src is not None and first_src.startswith("blob:")
    wait_number(page, card, "frame-seq", ">", first_seq + 5)
    expect(camera).not_to_have_attribute("src", first_src)
    assert camera.evaluate("img => img.complete && img.naturalWidth > 0")
    # Replaced frames do not pile up in memory: their Blob URLs are revoked.
    assert page.evaluate("u => fetch(u).then(() => 'alive', () => 'revoked')", first_src) == "revoked"

    # Teacher mode: the simulated expert drives and the car picks up speed. The constant throttle acts only
    # where it decides the throttle (the teacher at "constant"): disabled before, enabled after.
    slider = card.get_by_test_id("throttle-slider")
    expect(slider).to_be_disabled()
    card.get_by_role("combobox", name=f"Mode of {stack.car_id}").select_option("teacher")
    expect(card.get_by_test_id("command-status")).to_have_text("mode teacher: acked")
    expect(card.get_by_test_id("reported-mode")).to_have_text("teacher")
    card.get_by_test_id("teacher-throttle").select_option("constant")
    expect(card.get_by_test_id("command-status")).to_have_text("teacher throttle constant: acked")
    expect(slider).to_be_enabled()
    slider.fill("0.4")
    expect(card.get_by_test_id("command-status")).to_have_text("throttle: acked")
    wait_number(page, card, "speed", ">", 0.1)

    # Recording: the button shows it is on and the frame count grows.
    record = card.get_by_test_id("record-toggle")
    record.click()
    expect(record).to_have_attribute("aria-pressed", "true")
    frames = wait_number(page, card, "record-frames", ">", 0)
    wait_number(page, card, "record-frames", ">", frames + 10)
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 10_000
    save_docs_screenshot(page, "dashboard.png")
    session_id = stack.car()["recording"]["session_id"]
    record.click()
    expect(record).to_have_attribute("aria-pressed", "false")
    assert stack.get(f"/api/sessions/{session_id}")["frame_count"] > frames

    # E-STOP: the car reports the e-stopped state, zero applied throttle, and comes to rest.
    card.get_by_role("button", name=f"Emergency stop {stack.car_id}").click()
    expect(card.get_by_test_id("estop-state")).to_have_text("E-STOPPED")
    expect(card.get_by_test_id("command-status")).to_have_text("e-stop (button): acked")
    expect(card.get_by_test_id("applied-throttle")).to_have_text("0.00")
    expect(card.get_by_test_id("speed")).to_have_text("0.00", timeout=LIVE_TIMEOUT_MS)
    assert stack.car()["estopped"] is True

    # Re-arm clears it.
    card.get_by_test_id("arm").click()
    expect(card.get_by_test_id("estop-state")).to_have_text("armed")


def test_space_bar_estops_even_while_typing_in_a_field(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    delay = card.get_by_test_id("delay-input")
    delay.focus()
    page.keyboard.press("Space")
    expect(card.get_by_test_id("estop-state")).to_have_text("E-STOPPED")
    expect(delay).to_be_focused()
    assert stack.car()["estopped"] is True


def test_keyboard_drives_the_car_in_user_mode(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    expect(card.get_by_test_id("reported-mode")).to_have_text("user")
    page.get_by_test_id("max-drive-throttle").fill("0.5")
    page.locator("body").click(position={"x": 5, "y": 5})  # focus off any field
    page.keyboard.down("ArrowUp")
    page.keyboard.down("ArrowLeft")
    try:
        wait_number(page, card, "applied-throttle", ">", 0.2)
        wait_number(page, card, "applied-steering", ">", 0.5)  # steering > 0 is left
        wait_number(page, card, "speed", ">", 0.05)
    finally:
        page.keyboard.up("ArrowLeft")
        page.keyboard.up("ArrowUp")
    # Releasing the keys centres and zeroes the command.
    expect(card.get_by_test_id("applied-throttle")).to_have_text("0.00")
    expect(card.get_by_test_id("applied-steering")).to_have_text("0.00")


def test_a_refused_token_asks_again_and_the_right_one_connects(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    page.goto(stack.dashboard_url(token="not-the-operator-token"))
    dialog = page.get_by_role("dialog", name="Operator token")
    expect(dialog).to_be_visible()
    expect(dialog.get_by_role("alert")).to_contain_text("refused")
    dialog.get_by_label("Token").fill(stack.operator_token)
    dialog.get_by_role("button", name="Connect").click()
    expect(dialog).to_be_hidden()
    expect(page.get_by_test_id("ws-state")).to_have_text("live")
    expect(card_of(page, stack.car_id).get_by_test_id("car-link")).to_have_text("car online")
    assert page.evaluate("localStorage.getItem('drivelab.operatorToken')") == stack.operator_token


def test_rest_errors_are_shown_to_the_operator(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    # The server owns the limits (drivelab.core.wire: at most 5000 ms); its refusal must reach the operator.
    delay = card.get_by_test_id("delay-input")
    delay.fill("6000")
    delay.press("Tab")
    expect(page.get_by_test_id("error-notice").first).to_contain_text("422")
    expect(card.get_by_test_id("command-status")).to_contain_text("delay 6000 ms failed")
    # The field goes back to what the car reports.
    expect(delay).to_have_value("0")
    assert stack.car()["artificial_delay_ms"] == 0
    # A command the car refuses (pilot mode needs a model) comes back as a 409 with the car's reason.
    card.get_by_role("combobox", name=f"Mode of {stack.car_id}").select_option("pilot")
    refused = page.get_by_test_id("error-notice").filter(has_text=f"set_mode refused by {stack.car_id}")
    expect(refused).to_be_visible()
    expect(card.get_by_test_id("command-status")).to_contain_text("mode pilot failed")
    expect(card.get_by_test_id("command-status")).to_contain_text("model")
    assert stack.car()["mode"] != "pilot"


def test_several_cars_get_one_card_each_and_estop_all_stops_every_one(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    page.set_viewport_size({"width": 1500, "height": 900})
    open_dashboard(page, stack)
    second = stack.start_car("sim-2")
    try:
        cards = page.get_by_test_id("car-card")
        expect(cards).to_have_count(2)
        expect(cards.nth(0)).to_have_attribute("data-car-id", stack.car_id)
        expect(cards.nth(1)).to_have_attribute("data-car-id", "sim-2")
        sim2 = card_of(page, "sim-2")
        wait_number(page, sim2, "frame-seq", ">", 0)
        page.get_by_role("button", name="E-STOP ALL").click()
        for car_id in (stack.car_id, "sim-2"):
            expect(card_of(page, car_id).get_by_test_id("estop-state")).to_have_text("E-STOPPED")
            assert stack.car(car_id)["estopped"] is True
        save_docs_screenshot(page, "dashboard-two-cars.png")
    finally:
        stack.stop_car(second)
    # The server keeps the card of a car that went away, marked offline.
    expect(sim2.get_by_test_id("car-link")).to_have_text("car offline")
    expect(card_of(page, stack.car_id).get_by_test_id("car-link")).to_have_text("car online")


# The Gamepad API is the hardware seam: this stands in for a Logitech F710 (XInput, standard mapping).
FAKE_GAMEPAD_JS = """
window.__pad = {
  id: 'Logitech Gamepad F710 (STANDARD GAMEPAD Vendor: 046d Product: c21f)', index: 0, connected: true,
  mapping: 'standard', timestamp: 0, axes: [0, 0, 0, 0],
  buttons: Array.from({ length: 17 }, () => ({ pressed: false, touched: false, value: 0 })),
};
Object.defineProperty(Navigator.prototype, 'getGamepads', { value: () => [window.__pad, null, null, null] });
"""


def test_gamepad_drives_in_user_mode_and_b_stops(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    page.add_init_script(FAKE_GAMEPAD_JS)
    card = open_dashboard(page, stack)
    expect(page.get_by_test_id("input-state")).to_contain_text("gamepad: Logitech Gamepad F710")
    page.get_by_test_id("max-drive-throttle").fill("0.5")
    # Left stick hard left, right trigger fully pressed.
    page.evaluate("window.__pad.axes[0] = -1; window.__pad.buttons[7].value = 1")
    wait_number(page, card, "applied-steering", ">", 0.9)
    wait_number(page, card, "applied-throttle", ">", 0.4)
    page.evaluate("window.__pad.buttons[1].pressed = true; window.__pad.buttons[1].value = 1")
    expect(card.get_by_test_id("estop-state")).to_have_text("E-STOPPED")
    expect(card.get_by_test_id("applied-throttle")).to_have_text("0.00")
    assert stack.car()["estopped"] is True


def test_dashboard_reconnects_after_a_server_restart(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    stack.stop_server()
    try:
        expect(page.get_by_test_id("ws-state")).to_have_text("reconnecting")
    finally:
        stack.start_server()
    expect(page.get_by_test_id("ws-state")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
    # The car comes back too (its own link reconnects) and frames flow to the same card again.
    expect(card.get_by_test_id("car-link")).to_have_text("car online", timeout=LIVE_TIMEOUT_MS)
    seq = wait_number(page, card, "frame-seq", ">=", 0)
    wait_number(page, card, "frame-seq", ">", seq)


def test_the_chart_goes_on_after_the_car_restarts(page: Any, stack: LiveStack) -> None:
    """A restarted car counts frames from 1 again; the chart used to freeze until seq caught up."""
    card = open_dashboard(page, stack)
    chart = card.get_by_test_id("chart")
    wait_number(page, card, "frame-seq", ">", 30)
    before = int(chart.get_attribute("data-last-seq") or "0")
    assert before > 30
    stack.stop_car(stack.procs[1])  # the stack's car process (procs[0] is the server)
    stack.start_car(stack.car_id)  # a new boot of the same car id: its seqs restart from 1; it stays on
    page.wait_for_function(
        "([el, before]) => { const s = Number(el.dataset.lastSeq); return s > 0 && s < before; }",
        arg=[chart.element_handle(), before],
        timeout=LIVE_TIMEOUT_MS,
    )
