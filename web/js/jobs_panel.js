// The "Training jobs" section: start `drivelab train` on a recorded session, watch progress, cancel.
// Polls GET /api/jobs every 2 s while a job is queued or running, every 15 s otherwise.

const $ = (testid) => document.querySelector(`[data-testid="${testid}"]`);

export const ACTIVE_POLL_MS = 2000;
export const IDLE_POLL_MS = 15000;
const ACTIVE = new Set(["queued", "running"]);

/** "1 m 05 s" / "42 s" for a duration in seconds; "–" when unknown. */
export function formatEta(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds) || seconds < 0) return "–";
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  return `${m} m ${String(s % 60).padStart(2, "0")} s`;
}

/** The progress cell of one job: phase, or epoch / max while training. */
export function formatProgress(job) {
  const p = job.progress || {};
  if (job.status === "queued") return job.queue_position === null ? "queued" : `queued (#${job.queue_position + 1})`;
  if (Number.isInteger(p.epoch)) return `epoch ${p.epoch} / ${p.max_epochs ?? "?"}`;
  if (job.kind === "study" && Number.isInteger(p.steps_total)) return `${p.steps_done} / ${p.steps_total} steps`;
  if (job.kind === "record" && Number.isInteger(p.frames)) {
    const laps = p.laps ?? 0;
    return `${p.frames} frames, ${laps} lap${laps === 1 ? "" : "s"}` + (typeof p.frames_per_s === "number" ? ` (${Math.round(p.frames_per_s)} frames/s)` : "");
  }
  return p.phase === "loading" ? "loading data…" : p.phase || "–";
}

/** What a job works on, in one line: a training run's data, or a recording's plan. */
export function formatJobData(job) {
  const p = job.params;
  if (job.kind === "record") {
    const length = p.laps != null ? `${p.laps} laps` : `${p.seconds} s`;
    return `record ${length}, ${p.mode}, speed ${p.speed}, delay ${p.delay_ms} ms · ${p.track}`;
  }
  if (job.kind === "study") return `${p.kind} study (${p.config ? "own config" : p.quick ? "quick" : "paper's config"})`;
  if (!Array.isArray(p.session_ids)) return job.kind; // run and search jobs: the runs page shows them
  const data = p.session_ids.length ? p.session_ids.join(", ") : "";
  const tags = (p.tags || []).length ? ` tags ${p.tags.join(",")}` : "";
  return `${p.architecture}, shift ${p.label_shift_ms} ms · ${data}${tags}`;
}

export class JobsPanel {
  /**
   * @param {import("./api.js").ApiClient} api
   * @param {(call: () => Promise<any>) => Promise<any>} run  runs a REST call, showing errors to the operator
   * @param {(text: string) => void} showError  for background (polling) errors
   */
  constructor(api, run, showError) {
    this.api = api;
    this.run = run;
    this.showError = showError;
    this.rows = new Map(); // job id -> <tr>
    this.timer = null;
    this.started = false;
  }

  start() {
    if (this.started) return;
    this.started = true;
    $("job-form").addEventListener("submit", (event) => {
      event.preventDefault();
      this.submit();
    });
    $("job-refresh-sessions").addEventListener("click", () => this.refreshSessions());
    this.refreshSessions();
    this.refresh();
  }

  /** Fill the session picker with stopped sessions that have frames (newest first). */
  async refreshSessions() {
    let sessions;
    try {
      sessions = await this.api.listSessions();
    } catch (err) {
      this.showError(`sessions: ${err.message}`);
      return;
    }
    const select = $("job-session");
    const previous = select.value;
    const usable = sessions.filter((s) => s.status === "stopped" && s.frame_count > 0);
    select.replaceChildren(
      ...usable.map((s) => new Option(`${s.session_id} · ${s.car_id} · ${s.frame_count} frames`, s.session_id)),
    );
    if (usable.some((s) => s.session_id === previous)) select.value = previous;
    $("job-no-sessions").hidden = usable.length > 0;
    $("job-start").disabled = usable.length === 0;
  }

  /** Read the form into a TrainJobCreate body (the server validates it again). */
  body() {
    return {
      kind: "train",
      session_ids: [$("job-session").value],
      architecture: $("job-architecture").value,
      label_shift_ms: Number($("job-label-shift").value),
      epochs: Number($("job-epochs").value),
    };
  }

  async submit() {
    const button = $("job-start");
    button.disabled = true;
    try {
      await this.run(() => this.api.startJob(this.body()));
      await this.refresh();
    } catch {
      // run() has shown the error to the operator
    } finally {
      button.disabled = $("job-session").options.length === 0;
    }
  }

  async cancel(jobId) {
    try {
      await this.run(() => this.api.cancelJob(jobId));
    } catch {
      return;
    }
    await this.refresh();
  }

  /** Fetch the job list, render it, and schedule the next poll (fast while any job is active). */
  async refresh() {
    clearTimeout(this.timer);
    let jobs = null;
    try {
      jobs = await this.api.listJobs();
      this.render(jobs);
    } catch (err) {
      this.showError(`training jobs: ${err.message}`);
    }
    const active = jobs !== null && jobs.some((j) => ACTIVE.has(j.status));
    this.timer = setTimeout(() => this.refresh(), active ? ACTIVE_POLL_MS : IDLE_POLL_MS);
  }

  render(jobs) {
    const body = $("jobs-list");
    const seen = new Set();
    jobs.forEach((job, i) => {
      seen.add(job.job_id);
      let row = this.rows.get(job.job_id);
      if (!row) {
        row = this.makeRow(job.job_id);
        this.rows.set(job.job_id, row);
      }
      this.updateRow(row, job);
      if (body.children[i] !== row) body.insertBefore(row, body.children[i] || null);
    });
    for (const [id, row] of this.rows) {
      if (!seen.has(id)) {
        row.remove();
        this.rows.delete(id);
      }
    }
    $("no-jobs").hidden = jobs.length > 0;
    $("jobs-table").hidden = jobs.length === 0;
  }

  makeRow(jobId) {
    const row = document.createElement("tr");
    row.dataset.testid = "job-row";
    row.dataset.jobId = jobId;
    const cells = {};
    for (const name of ["job", "data", "status", "progress", "val-loss", "eta", "outcome", "actions"]) {
      const cell = document.createElement(name === "job" ? "th" : "td");
      if (name === "job") cell.scope = "row";
      cell.dataset.role = `job-${name}`;
      row.append(cell);
      cells[name] = cell;
    }
    const cancel = document.createElement("button");
    cancel.type = "button";
    cancel.className = "btn";
    cancel.textContent = "Cancel";
    cancel.dataset.testid = "job-cancel";
    cancel.setAttribute("aria-label", `Cancel ${jobId}`);
    cancel.addEventListener("click", () => this.cancel(jobId));
    cells.actions.append(cancel);
    row.cells_ = cells;
    row.cancel_ = cancel;
    return row;
  }

  updateRow(row, job) {
    const c = row.cells_;
    const p = job.progress || {};
    row.job = job;
    c.job.textContent = job.job_id;
    c.data.textContent = formatJobData(job);
    c.status.textContent = job.status;
    c.status.dataset.state = job.status;
    c.progress.textContent = formatProgress(job);
    c["val-loss"].textContent = typeof p.val_loss === "number" ? p.val_loss.toFixed(4) : "–";
    c.eta.textContent = ACTIVE.has(job.status) ? formatEta(p.eta_s) : "–";
    if (job.status === "succeeded" && job.result) {
      c.outcome.textContent = job.kind === "record" ? `session ${job.result.session_id}`
        : job.kind === "study" ? "report on the studies page" : `model ${job.result.model_id}`;
    }
    else c.outcome.textContent = job.error || "";
    row.cancel_.hidden = !ACTIVE.has(job.status);
  }
}
