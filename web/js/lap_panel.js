// A car card's live lap table (GET /api/cars/{id}/laps, docs/laps.md) and the operator's lap, infraction,
// reject, split and erase-last-5-s buttons (the L / I / E hotkeys call the same methods, see hotkeys.js).
//
// The table is refetched when the viewer socket delivers a lap, infraction, lap_reject or lap_split event of
// the car (no polling): one request in flight, and at most one more queued behind it, so a burst of events
// costs two requests. Every REST failure goes through the card's `rest()` (a red notice) and the card's
// status line; buttons are disabled while their own request is in flight.

/** Event kinds after which the car's lap table has changed (a reset makes the lap being driven invalid). */
export const TABLE_EVENT_KINDS = Object.freeze(["lap", "infraction", "lap_reject", "lap_split", "reset"]);
export const ERASE_SECONDS = 5;
const ROWS_SHOWN = 50; // newest first; a long session's table scrolls

const num = (v) => typeof v === "number" && Number.isFinite(v);

/** "14.52 s" (or "–"). */
export function seconds(v, digits = 2) {
  return num(v) ? `${v.toFixed(digits)} s` : "–";
}

/** A lap's marker: "clean", "invalid" (with why) or "N infraction(s)". */
export function lapStatus(lap) {
  if (!lap.valid) return { state: "invalid", text: `invalid${lap.reason ? `: ${lap.reason}` : ""}` };
  if (lap.clean) return { state: "clean", text: "clean" };
  const n = lap.infractions;
  return { state: "hit", text: `${n} infraction${n === 1 ? "" : "s"}` };
}

/** The table's statistics as one line of text with units. */
export function formatStats(stats) {
  if (!stats || stats.laps === 0) return "no laps yet";
  const parts = [`${stats.laps} lap${stats.laps === 1 ? "" : "s"} (${stats.valid_laps} valid, ${stats.clean_laps} clean)`];
  if (num(stats.mean_s)) parts.push(`mean ${stats.mean_s.toFixed(2)}${num(stats.sd_s) ? ` ± ${stats.sd_s.toFixed(2)}` : ""} s`);
  if (num(stats.best_s)) parts.push(`best ${stats.best_s.toFixed(2)} s (lap ${stats.best_lap})`);
  if (num(stats.best_consecutive_s)) {
    const laps = stats.best_consecutive_laps;
    parts.push(`best 3 clean in a row ${stats.best_consecutive_s.toFixed(2)} s (laps ${laps[0]}–${laps[laps.length - 1]})`);
  }
  parts.push(`${stats.infractions} infraction${stats.infractions === 1 ? "" : "s"}`);
  return parts.join(" · ");
}

/** The cells of one lap row, in the table's column order (values with their units). */
export function lapCells(lap) {
  const fmt = (v, digits, unit) => (num(v) ? `${v.toFixed(digits)}${unit}` : "–");
  return [
    String(lap.lap) + (lap.split ? " (split)" : ""),
    seconds(lap.lap_time_s),
    String(lap.infractions),
    null, // the status cell, filled with lapStatus()
    lap.mode || "–",
    lap.model_id || "–",
    fmt(lap.throttle, 2, ""),
    fmt(lap.teacher_speed_m_s, 2, " m/s"),
    fmt(lap.artificial_delay_ms, 0, " ms"),
    fmt(lap.battery_v, 2, " V"),
    lap.source,
  ];
}

/** What an erase marked, in words. */
export function describeErase(result) {
  const span = `${(result.to_time - result.from_time).toFixed(1)} s`;
  const before = result.already_deleted ? ` (${result.already_deleted} deleted before, left so)` : "";
  if (result.frames === 0) return `erase: no frames to mark in the last ${span}${before}`;
  const ranges = result.ranges.map(([a, b]) => (b - a === 1 ? `${a}` : `${a}–${b - 1}`)).join(", ");
  return `erased the last ${span}: ${result.frames} frames (index ${ranges}) of ${result.session_id}${before}`;
}

export class LapPanel {
  /**
   * @param {object} el    the card's elements by data-role
   * @param {string} carId
   * @param {(method: string, ...args) => Promise} rest  an ApiClient call whose failure is shown as a notice
   * @param {(text: string, level: string) => void} setStatus  the card's status line
   */
  constructor(el, carId, rest, setStatus) {
    this.el = el;
    this.carId = carId;
    this.rest = rest;
    this.setStatus = setStatus;
    this.car = null;
    this.inFlight = false;
    this.again = false;
    this.busy = new Set();
    this.lastErase = null; // ErasePublic of the last erase, until undone or replaced
    this.rendered = 0; // tables rendered (tests read data-version)
    el["lap-button"].addEventListener("click", () => this.lap());
    el["infraction-button"].addEventListener("click", () => this.infraction());
    el["erase-button"].addEventListener("click", () => this.erase());
    el["erase-undo"].addEventListener("click", () => this.undoErase());
    el["reject-button"].addEventListener("click", () => this.reject());
    el["split-button"].addEventListener("click", () => this.split());
  }

  /** Follow the car's state: what is possible (connected, recording) decides what is enabled. */
  updateCar(car) {
    const before = this.car;
    const session = (c) => (c && c.recording ? c.recording.session_id : null);
    this.car = car;
    this.syncButtons();
    // The live table is the recording session's while the car records, a fresh one after it stops.
    if (before === null || (car.connected && !before.connected) || session(car) !== session(before)) this.refresh();
  }

  syncButtons() {
    const { el } = this;
    const car = this.car;
    const online = Boolean(car && car.connected);
    const recording = Boolean(car && car.recording);
    const set = (button, control, enabled, why) => {
      button.disabled = this.busy.has(control) || !enabled;
      button.title = enabled ? button.dataset.help || "" : why;
    };
    set(el["lap-button"], "lap", online, "the car is offline");
    set(el["infraction-button"], "infraction", online, "the car is offline");
    set(el["erase-button"], "erase", online && recording, online ? "erasing needs a recording: press Record first" : "the car is offline");
    const laps = this.table ? this.table.stats.laps : 0;
    set(el["reject-button"], "reject", online && laps > 0, online ? "no lap to reject yet" : "the car is offline");
    set(el["split-button"], "split", online && laps > 0, online ? "no lap to split yet" : "the car is offline");
    el["erase-undo"].disabled = this.busy.has("undo");
  }

  /** A session event of this car, as it happens. */
  event(ev) {
    if (TABLE_EVENT_KINDS.includes(ev.kind)) this.refresh();
  }

  /** Refetch the table; while one request is out, at most one more is queued. */
  async refresh() {
    if (this.inFlight) {
      this.again = true;
      return;
    }
    this.inFlight = true;
    try {
      do {
        this.again = false;
        try {
          this.render(await this.rest("carLaps", this.carId));
        } catch {
          // rest() has shown the notice; the table keeps what it had
          this.el["lap-table"].dataset.error = "true";
        }
      } while (this.again);
    } finally {
      this.inFlight = false;
    }
  }

  /** Run one button's request with the button disabled; resolves with the answer, or null on failure. */
  async act(control, what, call) {
    if (this.busy.has(control)) return null;
    this.busy.add(control);
    this.syncButtons();
    this.setStatus(`${what}…`, "pending");
    try {
      return await call();
    } catch (err) {
      this.setStatus(`${what} failed: ${err.message}`, "error");
      return null;
    } finally {
      this.busy.delete(control);
      this.syncButtons();
    }
  }

  async lap() {
    const table = await this.act("lap", "lap", () => this.rest("operatorLap", this.carId));
    if (!table) return;
    this.render(table);
    const n = table.crossings.operator || 0;
    const text = n <= 1 ? "lap: start line marked (operator; the next L completes lap 1)" : `lap marked (operator crossing ${n})`;
    this.flash(text);
  }

  async infraction() {
    const table = await this.act("infraction", "infraction", () => this.rest("operatorInfraction", this.carId));
    if (!table) return;
    this.render(table);
    this.flash(`infraction marked in lap ${table.current_lap} (operator)`);
  }

  async reject() {
    const table = await this.act("reject", "reject last lap", () => this.rest("rejectLastLap", this.carId));
    if (!table) return;
    this.render(table);
    this.flash("last lap rejected");
  }

  async split() {
    const table = await this.act("split", "split last lap", () => this.rest("splitLastLap", this.carId));
    if (!table) return;
    this.render(table);
    this.flash("last lap split in two");
  }

  /** Erase the last 5 s of the recording; the confirmation says what was marked and offers Undo. */
  async erase() {
    if (!this.car || !this.car.recording) {
      this.setStatus(`erase: ${this.carId} is not recording, nothing to erase`, "error");
      return false;
    }
    const result = await this.act("erase", `erase last ${ERASE_SECONDS} s`, () =>
      this.rest("eraseLast", this.carId, ERASE_SECONDS),
    );
    if (!result) return false;
    this.lastErase = result;
    const { el } = this;
    el["erase-text"].textContent = describeErase(result);
    el["erase-confirm"].hidden = false;
    el["erase-confirm"].dataset.state = "erased";
    el["erase-confirm"].dataset.ranges = JSON.stringify(result.ranges);
    el["erase-confirm"].dataset.sessionId = result.session_id;
    el["erase-undo"].hidden = result.ranges.length === 0;
    this.setStatus(`erased ${result.frames} frames (${result.live_frames} live, ${result.deleted_frames} deleted)`, "ok");
    return true;
  }

  async undoErase() {
    const erased = this.lastErase;
    if (!erased) return;
    const answer = await this.act("undo", "undo erase", () =>
      this.rest("restoreFrames", erased.session_id, erased.ranges),
    );
    if (!answer) return;
    this.lastErase = null;
    const { el } = this;
    el["erase-text"].textContent = `restored the ${erased.frames} erased frames of ${erased.session_id}`;
    el["erase-confirm"].dataset.state = "restored";
    el["erase-undo"].hidden = true;
    this.setStatus(`restored ${erased.frames} frames`, "ok");
  }

  flash(text) {
    this.setStatus(text, "ok");
    this.el["lap-flash"].textContent = text;
  }

  /** Show a LapTable. */
  render(table) {
    this.table = table;
    const { el } = this;
    const body = el["lap-rows"];
    const rows = [];
    for (const lap of table.laps.slice(-ROWS_SHOWN).reverse()) {
      const tr = document.createElement("tr");
      const status = lapStatus(lap);
      tr.dataset.lap = String(lap.lap);
      tr.dataset.state = status.state;
      tr.dataset.source = lap.source;
      lapCells(lap).forEach((text, i) => {
        const td = document.createElement(i === 0 ? "th" : "td");
        if (i === 0) td.scope = "row";
        if (text === null) {
          td.className = "lap-state";
          td.dataset.state = status.state;
          td.textContent = status.text;
        } else td.textContent = text;
        if (i === 1 && table.stats.best_lap === lap.lap) td.classList.add("is-best");
        tr.append(td);
      });
      rows.push(tr);
    }
    body.replaceChildren(...rows);
    el["lap-empty"].hidden = table.laps.length > 0;
    el["lap-stats"].textContent = formatStats(table.stats);
    const crossings = Object.entries(table.crossings || {}).map(([s, n]) => `${s} ${n}`).join(", ");
    el["lap-source"].textContent = table.source
      ? `source ${table.source} · lap ${table.current_lap} now${crossings ? ` · crossings: ${crossings}` : ""}`
      : "no crossing yet";
    const node = el["lap-table"];
    this.rendered += 1;
    node.dataset.version = String(this.rendered);
    node.dataset.laps = String(table.stats.laps);
    node.dataset.infractions = String(table.stats.infractions);
    node.dataset.source = table.source || "";
    delete node.dataset.error;
    this.syncButtons();
  }
}
