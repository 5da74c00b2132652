// The sessions page (sessions.html): the list of recorded sessions with their metadata, filters by car,
// tag and status, and the scrubber of the session named in the fragment (#session=ID).

import { ApiClient, AuthError } from "./api.js";
import { TokenPrompt, TokenStore } from "./auth.js";
import { isEstopKey } from "./driving.js";
import { Notices } from "./notices.js";
import { Scrubber } from "./scrubber.js";
import { listSessions } from "./sessions_api.js";
import { describeFrames, describeValue, matchesFilters, sessionSettings } from "./session_facts.js";
import { formatSeconds } from "./timeline.js";

const $ = (testid) => document.querySelector(`[data-testid="${testid}"]`);

/** Replace a select's options after its first ("any") one, keeping the selection when still offered. */
function fillSelect(select, values) {
  const keep = select.value;
  while (select.options.length > 1) select.remove(1);
  for (const value of values) select.add(new Option(value, value));
  select.value = values.includes(keep) ? keep : "";
}

class SessionsPage {
  constructor() {
    this.tokens = new TokenStore();
    this.prompt = new TokenPrompt($("token-dialog"));
    this.notices = new Notices($("notices"));
    this.api = new ApiClient(() => this.tokens.get());
    this.sessions = [];
    this.asking = false;
    this.loading = false;
    this.scrubber = new Scrubber(this.api, (call) => this.run(call), (session) => this.sessionChanged(session));
  }

  start() {
    this.tokens.adoptFromLocation();
    for (const id of ["filter-car", "filter-tag", "filter-status"]) $(id).addEventListener("change", () => this.render());
    $("session-filters").addEventListener("submit", (event) => event.preventDefault());
    $("sessions-refresh").addEventListener("click", () => this.refresh());
    $("change-token").addEventListener("click", () => this.askForToken(""));
    $("estop-all").addEventListener("click", () => this.estopAll("button"));
    // As on the dashboard: the space bar stops every car, wherever the focus is.
    window.addEventListener(
      "keydown",
      (event) => {
        if (!isEstopKey(event)) return;
        event.preventDefault();
        event.stopPropagation();
        if (!event.repeat) this.estopAll("space bar");
      },
      { capture: true },
    );
    window.addEventListener("hashchange", () => this.route());
    if (this.tokens.get()) this.load();
    else this.askForToken("");
  }

  async load() {
    await this.refresh();
    this.route();
  }

  async askForToken(reason) {
    if (this.asking) return;
    this.asking = true;
    try {
      this.tokens.set(await this.prompt.ask(reason));
    } finally {
      this.asking = false;
    }
    this.load();
  }

  /** Run a REST call; errors are shown to the operator, then passed on to the caller. */
  async run(call) {
    try {
      return await call();
    } catch (err) {
      if (err.name === "AbortError") throw err;
      this.notices.error(err.message);
      if (err instanceof AuthError) this.askForToken("The server refused the token.");
      throw err;
    }
  }

  /** E-stop every car the server knows, over REST (this page has no viewer websocket). */
  async estopAll(source) {
    let cars;
    try {
      cars = await this.run(() => this.api.listCars());
    } catch {
      return;
    }
    if (cars.length === 0) {
      this.notices.info("E-STOP: no cars to stop");
      return;
    }
    const results = await Promise.allSettled(cars.map((car) => this.run(() => this.api.estop(car.car_id))));
    const stopped = results.filter((r) => r.status === "fulfilled").length;
    this.notices.info(`E-STOP (${source}): ${stopped} of ${cars.length} cars acked`);
  }

  route() {
    const params = new URLSearchParams(window.location.hash.slice(1));
    const id = params.get("session");
    if (id && id !== this.scrubber.sessionId) this.scrubber.open(id);
    else if (!id && this.scrubber.sessionId) this.scrubber.close();
    this.markOpenRow();
  }

  async refresh() {
    const button = $("sessions-refresh");
    button.disabled = true;
    try {
      this.sessions = await this.run(() => listSessions(this.api, { includeDeleted: true }));
    } catch {
      return;
    } finally {
      button.disabled = false;
    }
    const cars = [...new Set(this.sessions.map((s) => s.car_id))].sort();
    const tags = [...new Set(this.sessions.flatMap((s) => (Array.isArray(s.tags) ? s.tags : [])))].sort();
    fillSelect($("filter-car"), cars);
    fillSelect($("filter-tag"), tags);
    $("filter-tag").disabled = tags.length === 0;
    $("filter-tag").title = tags.length === 0 ? "no session has tags yet" : "";
    this.render();
  }

  /** A fresh SessionPublic of the open session (after marking frames): replace its row. */
  sessionChanged(session) {
    const i = this.sessions.findIndex((s) => s.session_id === session.session_id);
    if (i >= 0) this.sessions[i] = session;
    else this.sessions.unshift(session);
    this.render();
  }

  render() {
    const filters = { car: $("filter-car").value, tag: $("filter-tag").value, status: $("filter-status").value };
    const shown = this.sessions.filter((s) => matchesFilters(s, filters));
    const body = $("sessions-list");
    body.replaceChildren(...shown.map((s) => this.row(s)));
    $("no-sessions").hidden = shown.length > 0;
    $("sessions-count").textContent = `${shown.length} of ${this.sessions.length} sessions`;
    this.markOpenRow();
  }

  row(s) {
    const tr = document.createElement("tr");
    tr.dataset.testid = "session-row";
    tr.dataset.sessionId = s.session_id;
    const cell = (text, role) => {
      const td = document.createElement("td");
      if (role) td.dataset.role = role;
      td.textContent = text;
      tr.append(td);
      return td;
    };
    const title = cell("", "session");
    if (s.name) {
      const strong = document.createElement("strong");
      strong.textContent = s.name;
      title.append(strong, document.createElement("br"));
    }
    const code = document.createElement("code");
    code.textContent = s.session_id;
    title.append(code);
    cell(s.car_id, "car");
    const when = (unix) => (typeof unix === "number" ? new Date(unix * 1000).toLocaleString() : null);
    const status = cell(s.status === "deleted" ? "in trash" : s.status, "status");
    status.dataset.state = s.status;
    if (when(s.deleted_at)) status.title = `deleted ${when(s.deleted_at)}`;
    const started = cell(when(s.started_at) ?? "–", "started");
    if (when(s.stopped_at)) started.title = `stopped ${when(s.stopped_at)}`;
    cell(formatSeconds(s.duration_s), "duration");
    cell(describeFrames(s), "frames");
    cell(sessionSettings(s).join(" · ") || "–", "settings");
    const labels = [s.speed_label ? `speed: ${s.speed_label}` : null, describeValue(s.tags) ? `tags: ${describeValue(s.tags)}` : null];
    const notes = describeValue(s.notes);
    cell([...labels, notes].filter(Boolean).join(" · ") || "–", "labels");
    const actions = cell("", "actions");
    if (s.status !== "deleted") {
      const open = document.createElement("a");
      open.className = "btn";
      open.href = `#session=${encodeURIComponent(s.session_id)}`;
      open.textContent = "Open";
      open.setAttribute("aria-label", `Open ${s.session_id}`);
      actions.append(open);
    } else {
      actions.textContent = "in trash";
    }
    return tr;
  }

  markOpenRow() {
    for (const tr of $("sessions-list").children) {
      tr.classList.toggle("is-open", tr.dataset.sessionId === this.scrubber.sessionId);
    }
  }
}

const page = new SessionsPage();
window.drivelab = page; // for the console and the browser tests' diagnostics
page.start();
