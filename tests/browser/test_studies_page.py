"""The studies page against a real server (uvicorn on 127.0.0.1, `drivelab study` as its job process): start
a tiny delay study from the form, follow it stage by stage, open its report and read the findings, a table
beside the paper's and the plots, each equal to the API's; stop a running study from the page; a second
study while one is active is refused in the server's words. Also: the page finds its markup and reads only
fields the server serves, and its pure functions (studies_facts.js).

Set DRIVELAB_SCREENSHOT_DIR=docs/img to also save docs/img/studies.png.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.runner import ThreadedServer
from server.settings import ServerSettings
from tests.browser.test_dashboard_live import save_docs_screenshot
from tests.integration.test_study_job import TINY_DELAY
from tests.unit.web.test_web_static import page_test_ids, read

WEB = Path(__file__).resolve().parents[2] / "web"
STUDY_TIMEOUT_MS = 300_000

# Every stage line the studies table shows, as the page changes it (polled every second while active).
WATCH_STAGES = """() => {
  window.seenStages = [];
  const body = document.querySelector('[data-testid="studies-list"]');
  new MutationObserver(() => {
    for (const line of body.querySelectorAll('[data-testid="study-stage"]')) {
      window.seenStages.push(line.querySelector('[data-role="stage-label"]').textContent);
    }
  }).observe(body, {childList: true, subtree: true});
}"""


class Server:
    """A drivelab server in a thread of this process, with its data dir and operator token."""

    def __init__(self, data_dir: Path) -> None:
        self.threaded = ThreadedServer(ServerSettings(host="127.0.0.1", port=0, data_dir=data_dir)).start()
        self.base_url = f"http://127.0.0.1:{self.threaded.port}"
        self.token = self.threaded.app.state.tokens.operator_token
        self.http = httpx.Client(
            base_url=self.base_url, headers={"Authorization": f"Bearer {self.token}"}, timeout=30
        )

    def get(self, path: str) -> Any:
        r = self.http.get(path)
        assert r.status_code == 200, r.text
        return r.json()

    def wait_ended(self, job_id: str, timeout_s: float = 120.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            study: dict[str, Any] = self.get(f"/api/studies/{job_id}")
            if study["state"] in ("succeeded", "stopped", "failed"):
                return study
            assert time.monotonic() < deadline, study
            time.sleep(0.3)

    def close(self) -> None:
        self.http.close()
        self.threaded.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = Server(tmp_path_factory.mktemp("studies-server"))
    try:
        yield s
    finally:
        s.close()


def open_studies(page: Any, server: Server) -> None:
    from playwright.sync_api import expect

    page.goto(f"{server.base_url}/studies.html#token={server.token}")
    nav = page.get_by_role("navigation", name="Pages")
    expect(nav.get_by_role("link", name="Studies")).to_have_attribute("aria-current", "page")
    expect(nav.get_by_role("link")).to_have_text(["Cars", "Sessions", "Models", "Runs", "Studies"])


def cell_text(v: Any) -> str:
    """studies_facts.js formatCell, for the comparison of the page's tables with the API's."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "∞"
        if v.is_integer():
            return str(int(v))
        return (f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}").rstrip("0").rstrip(".")
    if isinstance(v, list):
        return " ".join(cell_text(x) for x in v)
    if isinstance(v, dict):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


@pytest.mark.browser
@pytest.mark.slow
def test_a_study_started_from_the_page_shows_its_progress_and_report(page: Any, server: Server) -> None:
    from playwright.sync_api import expect

    open_studies(page, server)
    expect(page.get_by_test_id("no-studies")).to_be_visible()
    page.evaluate(WATCH_STAGES)
    form = page.get_by_role("form", name="Start a study")
    form.get_by_role("combobox", name=re.compile("^Study")).select_option("delay")
    form.get_by_text("Own config (JSON)").click()
    config = {k: v for k, v in TINY_DELAY.items() if k != "kind"}
    form.get_by_label("Config").fill(json.dumps(config))
    expect(form.get_by_label("quick")).not_to_be_checked()  # an own config turns quick off
    form.get_by_label("Workers").fill("2")
    form.get_by_role("button", name="Start study").click()

    row = page.get_by_test_id("study-row")
    expect(row).to_have_count(1)
    job_id = row.get_attribute("data-job-id")
    assert job_id is not None
    study = server.get(f"/api/studies/{job_id}")
    assert study["params"]["config"] == config and study["params"]["workers"] == 2

    # one study at a time: a second start is refused, in the server's words
    form.get_by_role("button", name="Start study").click()
    expect(page.get_by_test_id("error-notice").first).to_contain_text("one study at a time")

    expect(row.locator('[data-role="state"]')).to_have_text("succeeded", timeout=STUDY_TIMEOUT_MS)
    study = server.get(f"/api/studies/{job_id}")
    p = study["progress"]
    # the table showed the stages part done on the way, and all done at the end
    seen = page.evaluate("window.seenStages")
    partial = [t for t in seen if (m := re.match(r"\S+ (\d+) / (\d+)", t)) and int(m[1]) < int(m[2])]
    assert partial, seen[-5:]
    lines = row.get_by_test_id("study-stage")
    expect(lines).to_have_count(len(p["stages"]))
    for i, st in enumerate(p["stages"]):
        expect(lines.nth(i).locator('[data-role="stage-label"]')).to_have_text(
            f"{st['name']} {st['total']} / {st['total']}"
        )
        assert lines.nth(i).locator("progress").evaluate("b => b.value") == 1
    expect(row.locator('[data-role="steps"]')).to_have_text(
        f"{p['steps_total']} / {p['steps_total']} steps (0 cached, {p['steps_total']} computed)"
    )

    # the report: findings, each table beside the paper's, the plots
    row.get_by_role("button", name=f"Open the report of {job_id}").click()
    report = server.get(f"/api/studies/{job_id}/report")
    region = page.get_by_role("region", name=re.compile(re.escape(report["title"])))
    expect(region).to_be_visible()
    expect(region.get_by_test_id("report-summary")).to_have_text(report["summary"].strip())
    findings = region.get_by_test_id("finding")
    expect(findings).to_have_count(len(report["findings"]))
    for i, f in enumerate(report["findings"]):
        expect(findings.nth(i).locator('[data-role="verdict"]')).to_have_text(f["verdict"])
        expect(findings.nth(i).locator('[data-role="claim"]')).to_have_text(f["claim"])
    sections = region.get_by_test_id("report-section")
    expect(sections).to_have_count(len(report["sections"]))
    shown = 0
    for i, s in enumerate(report["sections"]):
        box = sections.nth(i)
        expect(box.locator("h3")).to_have_text(s["title"])
        for side in ("ours", "paper"):
            table = s[side]
            if table is None:
                expect(box.get_by_test_id(f"section-{side}")).to_have_count(0)
                continue
            t = box.get_by_test_id(f"section-{side}")
            expect(t.locator("th")).to_have_text(table["columns"])
            rows = t.get_by_test_id("report-row")
            expect(rows).to_have_count(len(table["rows"]))
            for j, r in enumerate(table["rows"]):
                expect(rows.nth(j).locator("td")).to_have_text(
                    [cell_text(r.get(c)) for c in table["columns"]]
                )
            shown += 1
        if s.get("text"):
            expect(box.get_by_test_id("section-text")).to_have_text(s["text"].strip())
        extra = s.get("extra", [])
        expect(box.get_by_test_id("section-detail")).to_have_count(len(extra))
        for j, t in enumerate(extra):
            expect(box.get_by_test_id("section-detail").nth(j).locator("th")).to_have_text(t["columns"])
        plots = box.get_by_test_id("report-plot")
        expect(plots).to_have_count(len(s["plots"]))
        for j, name in enumerate(s["plots"]):
            img = plots.nth(j)
            expect(img).to_have_attribute("data-name", name)
            page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=img.element_handle())
    assert shown >= 2, "at least one table of ours and one of the paper's"
    save_docs_screenshot(page, "studies.png", bottom_selector='[data-testid="report-findings"]')

    # Stop from the page: a bigger study, stopped once it has finished a step, ends `stopped`.
    form.get_by_label("Config").fill(json.dumps({**config, "shifts_ms": [0, 50, 100]}))
    form.get_by_role("button", name="Start study").click()
    second = page.locator(f'[data-testid="study-row"]:not([data-job-id="{job_id}"])')
    expect(second).to_have_count(1)
    second_id = second.get_attribute("data-job-id")
    assert second_id is not None
    deadline = time.monotonic() + 120
    while (server.get(f"/api/studies/{second_id}")["progress"]["steps_computed"] or 0) < 1:
        assert time.monotonic() < deadline
        time.sleep(0.3)
    second.get_by_role("button", name=f"Stop {second_id}").click()
    expect(second.locator('[data-role="state"]')).to_have_text(re.compile("stopping|stopped"))
    expect(second.locator('[data-role="state"]')).to_have_text("stopped", timeout=60_000)
    ended = server.get(f"/api/studies/{second_id}")
    assert ended["state"] == "stopped" and ended["progress"]["steps_done"] < ended["progress"]["steps_total"]
    expect(second.locator('[data-role="outcome"]')).to_have_text(ended["error"])
    expect(second.get_by_role("button", name=f"Stop {second_id}")).to_have_count(0)
    expect(second.get_by_role("button", name=f"Open the report of {second_id}")).to_have_count(0)


@pytest.mark.browser
def test_a_config_that_does_not_validate_is_shown_with_its_field(page: Any, server: Server) -> None:
    from playwright.sync_api import expect

    open_studies(page, server)
    form = page.get_by_role("form", name="Start a study")
    form.get_by_text("Own config (JSON)").click()
    form.get_by_label("Config").fill('{"train_frames": 3}')
    form.get_by_role("button", name="Start study").click()
    expect(page.get_by_test_id("error-notice").first).to_contain_text("config.train_frames")
    form.get_by_label("Config").fill("{not json")
    form.get_by_role("button", name="Start study").click()
    expect(page.get_by_test_id("error-notice").first).to_contain_text("the config is not JSON")
    before = server.get("/api/studies")
    assert all(s["params"]["config"] != {"train_frames": 3} for s in before)


@pytest.mark.browser
def test_the_study_facts_functions(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const f = await import('/js/studies_facts.js');
          const refused = (args) => {
            try { f.buildStudyBody(args); return null; } catch (e) { return e.message; }
          };
          const base = { kind: 'delay', quick: false, scale: '', workers: '', configText: '' };
          return {
            plain: f.buildStudyBody({ ...base, quick: true, scale: '0.5', workers: '3' }),
            own: f.buildStudyBody({ ...base, configText: ' {"train_frames": 300} ' }),
            errors: [
              refused({ ...base, kind: 'walk' }),
              refused({ ...base, quick: true, configText: '{}' }),
              refused({ ...base, configText: '[1]' }),
              refused({ ...base, configText: '{x' }),
              refused({ ...base, scale: '0' }),
              refused({ ...base, workers: '1.5' }),
            ],
            cells: [f.formatCell(null), f.formatCell(3), f.formatCell(0.123456), f.formatCell(12.3456),
                    f.formatCell([1, 0.5]), f.formatCell(true), f.formatCell('x'), f.formatCell(8.5),
            f.formatCell(10.1), f.formatCell(-0.00001)],
            stage: f.describeStage({ name: 'train', done: 3, total: 10, cached: 2, failed: 1, skipped: 4 }),
            share: [f.stageShare({ done: 3, total: 4 }), f.stageShare({ done: 0, total: 0 })],
            durations: [42, 185, 3725, null].map(f.formatDuration),
            verdicts: ['holds', 'does not hold', 'undecided'].map(f.verdictState),
            outcome: f.describeOutcome({ state: 'succeeded', result: { findings: [
              { verdict: 'holds' }, { verdict: 'holds' }, { verdict: 'undecided' }] } }),
            steps: f.describeSteps({ progress: { phase: 'running', steps_total: 8, steps_done: 5,
                                                 steps_cached: 2, steps_computed: 3, steps_failed: 1 } }),
            config: [f.describeConfig({ params: { quick: true, scale: 0.1, workers: null } }),
                     f.describeConfig({ params: { quick: false, config: {}, workers: 4 } })],
          };
        }"""
    )
    assert out["plain"] == {"kind": "delay", "quick": True, "scale": 0.5, "workers": 3}
    assert out["own"] == {"kind": "delay", "quick": False, "config": {"train_frames": 300}}
    assert out["errors"][0] == "unknown study kind walk"
    assert "not both" in out["errors"][1] and "JSON object" in out["errors"][2]
    assert out["errors"][3].startswith("the config is not JSON") and "scale" in out["errors"][4]
    assert "workers" in out["errors"][5]
    values = (None, 3, 0.123456, 12.3456, [1, 0.5], True, "x", 8.5, 10.1, -0.00001)
    assert out["cells"] == [cell_text(v) for v in values]
    assert out["cells"][2:4] + out["cells"][7:9] == ["0.1235", "12.35", "8.5", "10.1"]
    assert out["stage"] == "train 3 / 10 (2 cached, 1 failed, 4 skipped)"
    assert out["share"] == [0.75, 1]
    assert out["durations"] == ["42 s", "3 m 05 s", "1 h 02 m", "–"]
    assert out["verdicts"] == ["ok", "bad", "warn"]
    assert out["outcome"] == "2 hold, 0 do not, 1 undecided"
    assert out["steps"] == "5 / 8 steps (2 cached, 3 computed, 1 failed)"
    assert out["config"] == ["quick, scale 0.1", "own config, 4 workers"]


def test_the_page_finds_its_markup_and_reads_only_served_fields() -> None:
    from server.study_models import (
        StudyCreate,
        StudyFinding,
        StudyProgress,
        StudyPublic,
        StudyReport,
        StudyResult,
        StudySection,
        StudyStage,
        StudyTable,
    )

    page = WEB / "studies.html"
    refs = re.findall(r'\b(?:src|href)="([^"]*)"', read(page))
    assert "js/studies_page.js" in refs and "css/studies.css" in refs
    for ref in refs:
        assert ref.startswith("data:") or ((WEB / ref).is_file() and "//" not in ref), ref
    used = set(re.findall(r'\$\("([a-z0-9-]+)"\)', read(WEB / "js" / "studies_page.js")))
    assert len(used) >= 10 and used <= page_test_ids(page), sorted(used - page_test_ids(page))
    models = (StudyCreate, StudyFinding, StudyProgress, StudyPublic, StudyReport, StudyResult, StudySection,
              StudyStage, StudyTable)  # fmt: skip
    fields = {f for m in models for f in m.model_fields}
    source = read(WEB / "js" / "studies_page.js") + read(WEB / "js" / "studies_facts.js")
    reads = set(re.findall(r"\.([a-z][a-z0-9]*_[a-z0-9_]+)\b", source))
    assert {"job_id", "steps_total", "mean_step_s", "queue_position"} <= reads
    assert reads <= fields, f"the studies page reads fields the server lacks: {sorted(reads - fields)}"


@pytest.mark.browser
def test_the_dashboard_jobs_panel_shows_a_study_job(modules: Any) -> None:
    """The dashboard's jobs panel lists every job of /api/jobs, study (and run) jobs too, without failing."""
    out = modules.evaluate(
        """async () => {
          const { formatJobData, formatProgress } = await import('/js/jobs_panel.js');
          const study = { kind: 'study', status: 'running',
                          params: { kind: 'delay', quick: true, config: null },
                          progress: { phase: 'running', steps_total: 11, steps_done: 4 } };
          const run = { kind: 'run', status: 'running', params: { kind: 'run', run_id: 'r', spec: {} },
                        progress: { phase: 'driving' } };
          return [formatJobData(study), formatProgress(study), formatJobData(run)];
        }"""
    )
    assert out == ["delay study (quick)", "4 / 11 steps", "run"]
