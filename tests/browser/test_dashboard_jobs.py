"""The dashboard's training-jobs panel against a real server: start a job on a recorded session, cancel it."""

from __future__ import annotations

import re
import time
from typing import Any

import pytest

from tests.browser.live_stack import LiveStack

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _record_session(stack: LiveStack, min_frames: int = 40, timeout_s: float = 20.0) -> str:
    """Record the simulated car for at least min_frames frames; returns the stopped session's id."""
    sid = str(stack.post("/api/sessions", {"car_id": stack.car_id})["session_id"])
    deadline = time.monotonic() + timeout_s
    while stack.get(f"/api/sessions/{sid}")["frame_count"] < min_frames:
        assert time.monotonic() < deadline, "the simulated car did not stream enough frames"
        time.sleep(0.1)
    stack.post(f"/api/sessions/{sid}/stop")
    return sid


def test_start_a_training_job_from_the_page_and_cancel_it(page: Any, stack: LiveStack) -> None:
    from playwright.sync_api import expect

    sid = _record_session(stack)
    page.goto(stack.dashboard_url())
    jobs = page.get_by_role("region", name="Training jobs")
    expect(jobs.get_by_test_id("no-jobs")).to_be_visible()
    form = jobs.get_by_role("form", name="Start a training job")
    form.get_by_label("Recorded session").select_option(sid)
    form.get_by_label("Architecture").select_option("linear")
    form.get_by_label("Label shift").select_option("50")
    form.get_by_label("Max epochs").fill("100")
    form.get_by_role("button", name="Start training").click()

    row = jobs.get_by_test_id("job-row")
    expect(row).to_have_count(1)
    expect(row.locator('[data-role="job-status"]')).to_have_text(re.compile("queued|running"))
    expect(row.locator('[data-role="job-data"]')).to_contain_text(f"linear, shift 50 ms · {sid}")
    (job,) = stack.get("/api/jobs")
    assert job["params"]["session_ids"] == [sid] and job["params"]["label_shift_ms"] == 50
    assert job["params"]["epochs"] == 100

    row.get_by_role("button", name=f"Cancel {job['job_id']}").click()
    expect(row.locator('[data-role="job-status"]')).to_have_text("cancelled", timeout=15_000)
    expect(row.locator('[data-role="job-outcome"]')).to_contain_text("cancelled")
    expect(row.get_by_role("button", name=f"Cancel {job['job_id']}")).to_be_hidden()
    assert stack.get(f"/api/jobs/{job['job_id']}")["status"] == "cancelled"
