"""The car card's lap table, hotkeys, erase, speed controls and track map against a real server with a
simulated car (`drivelab car --backend sim`). Each result is read back over REST.

Set DRIVELAB_SCREENSHOT_DIR=docs/img to also save docs/img/dashboard-laps.png (the map after a wall hit).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from pathlib import Path
from typing import Any

import pytest

from tests.browser.live_stack import LiveStack
from tests.browser.test_dashboard_live import LIVE_TIMEOUT_MS, open_dashboard

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def start_recording(stack: LiveStack) -> str:
    return str(stack.post("/api/sessions", {"car_id": stack.car_id})["session_id"])


def stop_recording(stack: LiveStack, sid: str) -> None:
    stack.post(f"/api/sessions/{sid}/stop")


def focus_page(page: Any) -> None:
    """Take the focus off any field, so keys go to the page (hotkeys, driving)."""
    page.locator(".help").click()


def test_lap_and_infraction_hotkeys_update_the_lap_table(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    # A recording gives the car a fresh live table (its session's); standing still, the sim adds no laps.
    sid = start_recording(stack)
    try:
        card = open_dashboard(page, stack)
        table = card.get_by_test_id("lap-table")
        expect(table).to_have_attribute("data-laps", "0")
        focus_page(page)
        page.keyboard.press("l")  # the start line: starts the operator's clock
        expect(card.get_by_test_id("lap-flash")).to_contain_text("start line marked")
        time.sleep(0.6)
        page.keyboard.press("l")
        expect(table).to_have_attribute("data-laps", "1")
        page.keyboard.press("i")
        expect(table).to_have_attribute("data-infractions", "1")
        row = card.get_by_test_id("lap-rows").locator("tr").first
        expect(row).to_have_attribute("data-source", "operator")
        expect(row.locator(".lap-state")).to_have_text("clean")
        expect(card.get_by_test_id("lap-flash")).to_contain_text("infraction marked in lap 2")
        expect(card.get_by_test_id("lap-stats")).to_contain_text("1 lap (1 valid, 1 clean)")
        expect(card.get_by_test_id("lap-stats")).to_contain_text("1 infraction")

        # The buttons do the same: an infraction in lap 2, then lap 2 ends with it (not clean).
        card.get_by_test_id("lap-button").click()
        expect(table).to_have_attribute("data-laps", "2")
        newest = card.get_by_test_id("lap-rows").locator("tr").first
        expect(newest).to_have_attribute("data-lap", "2")
        expect(newest.locator(".lap-state")).to_have_text("1 infraction")
        card.get_by_test_id("reject-button").click()
        expect(newest.locator(".lap-state")).to_contain_text("invalid: rejected")

        # Stored with source operator: the car's table over REST, and the session's events.
        laps = stack.get(f"/api/cars/{stack.car_id}/laps")
        assert laps["source"] == "operator" and laps["crossings"]["operator"] == 3
        assert [lap["source"] for lap in laps["laps"]] == ["operator", "operator"]
        assert 0.5 < laps["laps"][0]["lap_time_s"] < 10
        assert [(i["source"], i["lap"]) for i in laps["infractions"]] == [("operator", 2)]
        assert laps["laps"][1]["valid"] is False
        events = stack.get(f"/api/sessions/{sid}/events?kind=lap&kind=infraction")["events"]
        assert [(e["kind"], e["source"]) for e in events] == [("lap", "operator")] * 2 + [
            ("infraction", "operator"),
            ("lap", "operator"),
        ]
    finally:
        stop_recording(stack, sid)


def test_erase_last_5_s_marks_frames_and_undo_restores_them(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    card = open_dashboard(page, stack)
    erase = card.get_by_test_id("erase-button")
    expect(erase).to_be_disabled()  # nothing to erase without a recording
    card.get_by_test_id("record-toggle").click()
    expect(erase).to_be_enabled()
    rec = card.get_by_test_id("rec-indicator")
    expect(rec).to_have_attribute("data-session-id", re.compile(r".+"))
    sid = rec.get_attribute("data-session-id")
    assert sid
    time.sleep(1.5)
    focus_page(page)
    page.keyboard.press("e")
    confirm = card.get_by_test_id("erase-confirm")
    expect(confirm).to_have_attribute("data-state", "erased")
    ranges = json.loads(confirm.get_attribute("data-ranges"))
    marked = sum(b - a for a, b in ranges)
    assert marked > 10
    expect(confirm).to_contain_text(f"{marked} frames")
    session = stack.get(f"/api/sessions/{sid}")
    assert session["deleted_frames"] == marked
    deleted = [
        f["index"]
        for f in stack.get(f"/api/sessions/{sid}/frames?offset=0&limit=10000")["frames"]
        if f["deleted"]
    ]
    assert deleted == [i for a, b in ranges for i in range(a, b)]

    confirm.get_by_role("button", name="Undo").click()
    expect(confirm).to_have_attribute("data-state", "restored")
    expect(confirm).to_contain_text(f"restored the {marked} erased frames")
    assert stack.get(f"/api/sessions/{sid}")["deleted_frames"] == 0
    card.get_by_test_id("record-toggle").click()
    expect(erase).to_be_disabled()


def distance_to_centreline(point: tuple[float, float], centreline: list[list[float]]) -> float:
    """Distance (m) from a point to a closed polyline."""
    best = math.inf
    n = len(centreline)
    for i in range(n):
        (ax, ay), (bx, by) = centreline[i], centreline[(i + 1) % n]
        dx, dy = bx - ax, by - ay
        t = max(0.0, min(1.0, ((point[0] - ax) * dx + (point[1] - ay) * dy) / (dx * dx + dy * dy or 1.0)))
        best = min(best, math.hypot(point[0] - ax - t * dx, point[1] - ay - t * dy))
    return best


def drawn_pose(track_map: Any) -> tuple[int, list[float]]:
    seq = int(track_map.get_attribute("data-car-seq"))
    return seq, [float(v) for v in track_map.get_attribute("data-car").split()]


def test_the_track_map_shows_the_simulated_car_moving_and_a_wall_hit_where_it_happened(
    page: Any, stack: LiveStack
) -> None:
    from playwright.sync_api import expect

    outline = stack.get(f"/api/cars/{stack.car_id}/track")
    card = open_dashboard(page, stack)
    track_map = card.get_by_test_id("track-map")
    expect(track_map).to_have_attribute("data-view", "track")
    expect(card.get_by_test_id("track-caption")).to_contain_text(outline["name"])
    sid = start_recording(stack)  # the frames' poses and the infraction, stored, to compare the map with
    try:
        expect(track_map).to_have_attribute("data-car-seq", re.compile(r"\d+"))
        page.get_by_test_id("max-drive-throttle").fill("0.6")
        focus_page(page)
        page.keyboard.down("ArrowUp")  # straight ahead in user mode: into the next wall
        try:
            seq0, pose0 = drawn_pose(track_map)
            page.wait_for_function(
                "([el, seq]) => Number(el.dataset.carSeq) > seq + 10",
                arg=[track_map.element_handle(), seq0],
                timeout=LIVE_TIMEOUT_MS,
            )
            seq1, pose1 = drawn_pose(track_map)
            expect(track_map).not_to_have_attribute("data-wall-hits", "[]", timeout=LIVE_TIMEOUT_MS)
        finally:
            page.keyboard.up("ArrowUp")
        hits = json.loads(track_map.get_attribute("data-wall-hits"))
    finally:
        stop_recording(stack, sid)

    # The car moved, and the map drew each frame's own pose.
    assert math.hypot(pose1[0] - pose0[0], pose1[1] - pose0[1]) > 0.05
    frames = {f["seq"]: f for f in stack.get(f"/api/sessions/{sid}/frames?offset=0&limit=10000")["frames"]}
    for seq, pose in ((seq0, pose0), (seq1, pose1)):
        if seq in frames:  # seq0 may predate the recording's first frame
            assert frames[seq]["pose"] == pytest.approx(pose, abs=2e-3)
    assert seq1 in frames
    assert distance_to_centreline((pose1[0], pose1[1]), outline["centreline"]) < outline["width_m"] / 2

    # The wall hit is marked where the simulator says it happened: at the track's edge.
    infractions = stack.get(f"/api/sessions/{sid}/events?kind=infraction")["events"]
    assert infractions and infractions[0]["source"] == "sim"
    assert hits[0] == pytest.approx(infractions[0]["position"], abs=1e-6)
    edge = distance_to_centreline((hits[0][0], hits[0][1]), outline["centreline"])
    assert outline["width_m"] / 2 - 0.2 < edge < outline["width_m"] / 2 + 0.2
    paths = [int(n) for n in track_map.get_attribute("data-paths").split()]
    assert sum(paths) > 5
    save_laps_screenshot(page, stack, card)


def save_laps_screenshot(page: Any, stack: LiveStack, card: Any) -> None:
    """With DRIVELAB_SCREENSHOT_DIR set: two fast teacher laps after the wall hit, then the map and table."""
    from playwright.sync_api import expect

    folder = os.environ.get("DRIVELAB_SCREENSHOT_DIR")
    if not folder:
        return
    stack.command({"kind": "set_pilot_options", "teacher_speed_m_s": 2.0})
    stack.command({"kind": "set_mode", "mode": "teacher"})
    try:
        expect(card.get_by_test_id("lap-table")).to_have_attribute("data-laps", "2", timeout=60_000)
        card.locator(".car-laps").screenshot(path=str(Path(folder) / "dashboard-laps.png"))
    finally:
        stack.command({"kind": "set_mode", "mode": "user"})
        stack.command({"kind": "set_pilot_options", "teacher_speed_m_s": 1.14})


def test_teacher_speed_set_in_the_dashboard_shows_in_cars_and_the_sessions_metadata(
    page: Any, stack: LiveStack
) -> None:
    from playwright.sync_api import expect

    stack.command({"kind": "set_mode", "mode": "teacher"})
    card = open_dashboard(page, stack)
    status = card.get_by_test_id("command-status")
    slider = card.get_by_test_id("throttle-slider")
    expect(slider).to_be_disabled()  # the teacher follows its speed plan: the throttle has no effect
    expect(card.get_by_test_id("throttle-hint")).to_contain_text("speed plan")
    speed = card.get_by_test_id("teacher-speed")
    expect(card.get_by_test_id("teacher-speed-hint")).to_contain_text("in force")
    speed.fill("0.8")
    speed.press("Tab")
    expect(status).to_have_text("teacher speed 0.8 m/s: acked")
    assert stack.car()["teacher_speed_m_s"] == pytest.approx(0.8)
    card.get_by_test_id("record-toggle").click()
    rec = card.get_by_test_id("rec-indicator")
    expect(rec).to_have_attribute("data-session-id", re.compile(r".+"))
    sid = rec.get_attribute("data-session-id")
    try:
        assert sid
        assert stack.get(f"/api/sessions/{sid}")["teacher_speed_m_s"] == pytest.approx(0.8)
    finally:
        card.get_by_test_id("record-toggle").click()
        expect(card.get_by_test_id("record-toggle")).to_have_attribute("aria-pressed", "false")

    # Max throttle, and a target lap time the server's tuner holds (its state shown from CarPublic.target).
    cap = card.get_by_test_id("max-throttle")
    cap.fill("0.9")
    cap.press("Tab")
    expect(status).to_have_text("max throttle 0.9: acked")
    assert stack.car()["max_throttle"] == pytest.approx(0.9)
    card.get_by_test_id("target-lap-time").fill("20")
    card.get_by_test_id("target-set").click()
    expect(card.get_by_test_id("target-state")).to_contain_text("20.00 s per lap ±3 %")
    assert stack.car()["target"]["lap_time_s"] == 20
    card.get_by_test_id("target-clear").click()
    expect(card.get_by_test_id("target-state")).to_contain_text("no target")
    expect(card.get_by_test_id("target-clear")).to_be_disabled()
    assert stack.car()["target"] is None
    stack.command({"kind": "set_pilot_options", "teacher_speed_m_s": 1.14})
    stack.command({"kind": "set_max_throttle", "max_throttle": 1.0})


def test_a_car_without_a_track_outline_gets_lap_progress_and_failures_are_shown(
    page: Any, stack: LiveStack
) -> None:
    from playwright.sync_api import expect

    # As for a real car's backend: GET .../track answers 404 (faked here: every simulated car has a track).
    def no_outline(route: Any) -> None:
        route.fulfill(status=404, content_type="application/json", body='{"detail": "no outline (test)"}')

    page.route("**/api/cars/*/track", no_outline)
    card = open_dashboard(page, stack)
    track_map = card.get_by_test_id("track-map")
    expect(track_map).to_have_attribute("data-view", "progress")
    expect(card.get_by_test_id("track-caption")).to_contain_text("Lap progress from the car's lap events")
    expect(page.get_by_test_id("error-notice")).to_have_count(0)  # an expected state, not a failure

    # A refused REST call is a red notice and a line on the card (the server owns the limits: 1-600 s).
    card.get_by_test_id("target-lap-time").fill("0.5")
    card.get_by_test_id("target-set").click()
    expect(page.get_by_test_id("error-notice").first).to_contain_text("422")
    expect(card.get_by_test_id("command-status")).to_contain_text("target lap time 0.5 s failed")
    expect(card.get_by_test_id("target-set")).to_be_enabled()
    assert stack.car()["target"] is None
