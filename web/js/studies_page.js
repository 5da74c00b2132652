// The studies page (studies.html): start one of the paper's studies as a server job, follow it stage by
// stage, stop it (what finished stays cached: starting it again resumes), and open its report: the summary,
// the paper's findings checked here, each table beside the paper's, and the plots (docs/studies.md).
// Everything is polled over REST: every second while a study is queued, running or stopping, every 10 s
// otherwise.

import {
  ACTIVE_STATES,
  buildStudyBody,
  describeConfig,
  describeOutcome,
  describeStage,
  describeState,
  describeSteps,
  formatDuration,
  stageShare,
  tableCells,
  verdictState,
} from "./studies_facts.js";
import { RestPage } from "./topbar.js";

const $ = (testid) => document.querySelector(`[data-testid="${testid}"]`);

const POLL_ACTIVE_MS = 1000;
const POLL_IDLE_MS = 10_000;
const PLOT_TIMEOUT_MS = 30_000;
const studyPath = (id) => `/api/studies/${encodeURIComponent(id)}`;

function el(tag, { text, className, testid, role } = {}) {
  const e = document.createElement(tag);
  if (text !== undefined) e.textContent = text;
  if (className) e.className = className;
  if (testid) e.dataset.testid = testid;
  if (role) e.dataset.role = role;
  return e;
}

/** A table cell with text and a data-role. */
function cell(tr, text, role, title) {
  const td = el("td", { text, role });
  if (title) td.title = title;
  tr.append(td);
  return td;
}

function button(text, label, onClick, testid) {
  const b = el("button", { text, className: "btn btn-small", testid });
  b.type = "button";
  b.setAttribute("aria-label", label);
  b.addEventListener("click", onClick);
  return b;
}

const SIDES = { ours: "Here", paper: "The paper", detail: "Detail" };

/** A report table (StudyTable) as a <table> with a caption; `side` is "ours", "paper" or "detail". */
function reportTable(table, side) {
  const { columns, rows } = tableCells(table);
  const t = el("table", { className: "data-table report-table", testid: `section-${side}` });
  t.setAttribute("aria-label", `${SIDES[side]}: ${table.title}`);
  const caption = el("caption", { text: `${SIDES[side]} — ${table.title}` });
  const head = el("tr");
  for (const c of columns) {
    const th = el("th", { text: c });
    th.scope = "col";
    head.append(th);
  }
  const body = el("tbody");
  for (const r of rows) {
    const tr = el("tr", { testid: "report-row" });
    for (const v of r) tr.append(el("td", { text: v }));
    body.append(tr);
  }
  const thead = el("thead");
  thead.append(head);
  t.append(caption, thead, body);
  return t;
}

class StudiesPage {
  constructor() {
    this.shell = new RestPage({ onToken: () => this.poll() });
    this.api = this.shell.api;
    this.studies = [];
    this.pollTimer = null;
    this.openId = null; // the study whose report is shown
    this.plotUrls = []; // object URLs of the report's plots, revoked when it closes
    this.reportLoad = null; // AbortController of the report being loaded
  }

  run(call) {
    return this.shell.run(call);
  }

  start() {
    $("study-form").addEventListener("submit", (e) => {
      e.preventDefault();
      this.startStudy();
    });
    $("study-quick").addEventListener("change", () => this.syncForm());
    $("study-config").addEventListener("input", () => this.syncForm());
    $("study-kind").addEventListener("change", () => this.syncForm());
    $("studies-refresh").addEventListener("click", () => this.poll());
    $("report-close").addEventListener("click", () => this.closeReport());
    $("report-markdown").addEventListener("click", () => this.downloadMarkdown());
    this.syncForm();
    this.shell.start();
  }

  // ---- the form ----

  syncForm() {
    const own = $("study-config").value.trim() !== "";
    if (own) $("study-quick").checked = false;
    const hints = [];
    if (own) hints.push("own config: quick is off; its kind (when it names one) must be the study chosen");
    else if ($("study-quick").checked) hints.push("quick: every step and table of the study on tiny data (minutes)");
    else hints.push("the paper's full-size config: hours on a workstation (scale it down with Scale)");
    if (this.studies.some((s) => ACTIVE_STATES.includes(s.state))) hints.push("a study is active: one runs at a time");
    $("study-form-hint").textContent = hints.join(" · ");
  }

  async startStudy() {
    let body;
    try {
      body = buildStudyBody({
        kind: $("study-kind").value,
        quick: $("study-quick").checked,
        scale: $("study-scale").value,
        workers: $("study-workers").value,
        configText: $("study-config").value,
      });
    } catch (err) {
      this.shell.notices.error(`study not started: ${err.message}`);
      return;
    }
    const startButton = $("study-start");
    startButton.disabled = true;
    try {
      const created = await this.run(() => this.api.request("POST", "/api/studies", body));
      this.shell.notices.info(`started ${created.job_id} (${created.kind}, folder ${created.name})`);
      await this.poll();
    } catch {
      // shown by run(): a 409 (a study is active) or a 422 naming the config field, in the server's words
    } finally {
      startButton.disabled = false;
    }
  }

  // ---- polling and the list ----

  async poll() {
    clearTimeout(this.pollTimer);
    try {
      this.studies = await this.run(() => this.api.request("GET", "/api/studies"));
      this.render();
    } catch {
      // shown by run()
    }
    const active = this.studies.some((s) => ACTIVE_STATES.includes(s.state));
    this.pollTimer = setTimeout(() => this.poll(), active ? POLL_ACTIVE_MS : POLL_IDLE_MS);
  }

  render() {
    $("studies-list").replaceChildren(...this.studies.map((s) => this.row(s)));
    $("no-studies").hidden = this.studies.length > 0;
    $("studies-table").hidden = this.studies.length === 0;
    this.syncForm();
    const open = this.studies.find((s) => s.job_id === this.openId);
    if (this.openId && (!open || open.state !== "succeeded")) this.closeReport();
  }

  row(s) {
    const tr = el("tr", { testid: "study-row" });
    tr.dataset.jobId = s.job_id;
    tr.dataset.state = s.state;
    tr.classList.toggle("is-open", s.job_id === this.openId);
    const title = cell(tr, "", "study");
    title.append(el("strong", { text: `${s.kind} study` }), el("br"), el("code", { text: s.job_id }));
    cell(tr, `${describeConfig(s)} · folder ${s.name}`, "config");
    const state = cell(tr, describeState(s), "state", s.error || "");
    state.dataset.state = s.state;
    const stages = cell(tr, "", "stages");
    for (const st of s.progress.stages) {
      const line = el("div", { className: "stage", testid: "study-stage" });
      line.dataset.stage = st.name;
      const label = el("span", { text: describeStage(st), className: "stage-label", role: "stage-label" });
      const bar = el("progress");
      bar.max = 1;
      bar.value = stageShare(st);
      bar.setAttribute("aria-label", `${s.job_id} ${st.name}: ${st.done} of ${st.total} steps done`);
      if (Number.isFinite(st.mean_step_s)) line.title = `${st.mean_step_s.toFixed(1)} s per step`;
      line.append(bar, label);
      stages.append(line);
    }
    if (s.progress.stages.length === 0) stages.textContent = s.progress.phase;
    cell(tr, describeSteps(s), "steps", s.progress.last_step ? `last done: ${s.progress.last_step}` : "");
    const eta = s.state === "running" ? formatDuration(s.progress.eta_s) : "–";
    cell(tr, eta, "eta", Number.isFinite(s.progress.elapsed_s) ? `${formatDuration(s.progress.elapsed_s)} so far` : "");
    cell(tr, describeOutcome(s), "outcome");
    const actions = cell(tr, "", "actions");
    if (ACTIVE_STATES.includes(s.state) && s.state !== "stopping") {
      actions.append(button("Stop", `Stop ${s.job_id}`, () => this.cancel(s.job_id), "study-cancel"));
    }
    if (s.state === "succeeded") {
      actions.append(button("Report", `Open the report of ${s.job_id}`, () => this.openReport(s.job_id), "study-open-report"));
    }
    return tr;
  }

  async cancel(jobId) {
    try {
      await this.run(() => this.api.request("POST", `${studyPath(jobId)}/cancel`));
      this.shell.notices.info(`stopping ${jobId}: what finished stays cached`);
    } catch {
      return;
    }
    this.poll();
  }

  // ---- the report ----

  closeReport() {
    if (this.reportLoad) this.reportLoad.abort();
    this.reportLoad = null;
    this.openId = null;
    for (const url of this.plotUrls) URL.revokeObjectURL(url);
    this.plotUrls = [];
    $("report").hidden = true;
    $("report-sections").replaceChildren();
    for (const tr of $("studies-list").children) tr.classList.remove("is-open");
  }

  async openReport(jobId) {
    this.closeReport();
    let report;
    try {
      report = await this.run(() => this.api.request("GET", `${studyPath(jobId)}/report`));
    } catch {
      return;
    }
    this.openId = jobId;
    this.reportLoad = new AbortController();
    for (const tr of $("studies-list").children) tr.classList.toggle("is-open", tr.dataset.jobId === jobId);
    $("report").hidden = false;
    $("report-title").textContent = report.title;
    $("report-study-id").textContent = jobId;
    $("report-summary").textContent = report.summary;
    $("report-findings").replaceChildren(
      ...report.findings.map((f) => {
        const li = el("li", { testid: "finding" });
        li.dataset.verdict = f.verdict;
        const pill = el("span", { text: f.verdict, className: "pill", role: "verdict" });
        pill.dataset.state = verdictState(f.verdict);
        li.append(pill, " ", el("strong", { text: f.claim, role: "claim" }), ": ", el("span", { text: f.detail, role: "detail" }));
        return li;
      }),
    );
    $("report-sections").replaceChildren(...report.sections.map((s) => this.section(jobId, s)));
    $("report").scrollIntoView({ block: "start" });
  }

  section(jobId, s) {
    const box = el("section", { className: "report-section", testid: "report-section" });
    box.dataset.name = s.name;
    box.append(el("h3", { text: s.title, className: "sub-title" }));
    const tables = el("div", { className: "side-by-side" });
    if (s.ours) tables.append(reportTable(s.ours, "ours"));
    if (s.paper) tables.append(reportTable(s.paper, "paper"));
    if (!s.ours && !s.paper && !(s.extra || []).length) {
      tables.append(el("p", { text: "no table in this section", className: "empty" }));
    }
    if (s.text) box.append(el("p", { text: s.text, className: "section-text", testid: "section-text" }));
    box.append(tables);
    if ((s.extra || []).length) {
      const details = el("details", { className: "section-extra", testid: "section-extra" });
      details.append(el("summary", { text: `Detail tables (${s.extra.length})` }));
      for (const t of s.extra) details.append(reportTable(t, "detail"));
      box.append(details);
    }
    if (s.plots.length) {
      const plots = el("div", { className: "plots" });
      for (const name of s.plots) {
        const figure = el("figure", { className: "plot" });
        const img = el("img", { testid: "report-plot" });
        img.alt = `${s.title}: ${name}`;
        img.dataset.name = name;
        figure.append(img, el("figcaption", { text: name }));
        plots.append(figure);
        this.loadPlot(jobId, name, img);
      }
      box.append(plots);
    }
    return box;
  }

  /** A plot needs the bearer header, which an <img src> cannot send: fetched as a blob, shown by its URL. */
  async loadPlot(jobId, name, img) {
    const signal = this.reportLoad ? this.reportLoad.signal : undefined;
    try {
      const response = await this.api.fetchBytes(`${studyPath(jobId)}/plots/${encodeURIComponent(name)}`, {
        signal,
        timeoutMs: PLOT_TIMEOUT_MS,
      });
      const url = URL.createObjectURL(await response.blob());
      if (this.openId !== jobId) {
        URL.revokeObjectURL(url);
        return;
      }
      this.plotUrls.push(url);
      img.src = url;
    } catch (err) {
      if (err.name === "AbortError") return;
      this.shell.notices.error(`plot ${name}: ${err.message}`);
    }
  }

  async downloadMarkdown() {
    const jobId = this.openId;
    if (!jobId) return;
    try {
      const response = await this.run(() => this.api.fetchBytes(`${studyPath(jobId)}/report.md`));
      const url = URL.createObjectURL(await response.blob());
      const a = el("a");
      a.href = url;
      a.download = `${jobId}-README.md`;
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 10_000);
    } catch {
      // shown by run()
    }
  }
}

const page = new StudiesPage();
window.drivelab = page; // for the console and the browser tests' diagnostics
page.start();
