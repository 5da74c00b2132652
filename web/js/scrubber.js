// The session scrubber: one session's frames on a timeline (steering / throttle / label traces drawn by
// chart.js's drawChart), laps and infractions marked, deleted frames shaded, the frame image at the cursor,
// range selection with mark-deleted and restore. Frames are fetched in pages and kept in typed arrays, so a
// 58k-frame session stays light; the time axis is seconds from the frames' capture times.

import { TRACES, drawChart, renderLegend } from "./chart.js";
import { isEditable } from "./driving.js";
import {
  deleteFrames,
  frameJpeg,
  getSession,
  listEvents,
  listFrames,
  restoreFrames,
} from "./sessions_api.js";
import { FrameClock, eventFrameIndexes, formatSeconds, nearestIndex, runsOf, selectionRange } from "./timeline.js";

export const FRAME_PAGE = 5000;
const EVENT_KINDS = ["lap", "infraction"];
const DRAG_PX = 4; // a pointer that moves less than this between down and up is a click
const MIN_VIEW_S = 0.5;

const $ = (testid) => document.querySelector(`[data-testid="${testid}"]`);

/** The scrubber's frame store: typed columns for n of total frames, filled page by page. */
class FrameColumns {
  constructor(total) {
    this.total = total;
    this.n = 0;
    this.t = new Float64Array(total);
    this.columns = {};
    for (const trace of TRACES) this.columns[trace.key] = new Float32Array(total).fill(NaN);
    this.deleted = new Uint8Array(total);
    this.seq = new Array(total);
    this.segment = new Array(total);
    this.mode = new Array(total);
    this.clock = new FrameClock();
  }

  append(frames) {
    for (const f of frames) {
      const i = this.n;
      if (i >= this.total || f.index !== i) break; // the page does not continue where the last ended
      this.t[i] = this.clock.next(f);
      for (const trace of TRACES) {
        const v = f[trace.key];
        this.columns[trace.key][i] = typeof v === "number" ? v : NaN;
      }
      this.deleted[i] = f.deleted ? 1 : 0;
      this.seq[i] = f.seq;
      this.segment[i] = f.segment;
      this.mode[i] = f.mode;
      this.n = i + 1;
    }
  }

  /** Views of the loaded part, for drawChart. */
  view() {
    const columns = {};
    for (const [key, values] of Object.entries(this.columns)) columns[key] = values.subarray(0, this.n);
    return { t: this.t.subarray(0, this.n), columns };
  }

  deletedCount() {
    let count = 0;
    for (let i = 0; i < this.total; i++) count += this.deleted[i];
    return count;
  }
}

export class Scrubber {
  /**
   * @param {import("./api.js").ApiClient} api
   * @param {(call: () => Promise<any>) => Promise<any>} run  runs a REST call, showing its error as a notice
   * @param {(session: object) => void} onSession  a fresh SessionPublic of the open session (after a change)
   */
  constructor(api, run, onSession) {
    this.api = api;
    this.run = run;
    this.onSession = onSession;
    this.section = $("scrubber");
    this.canvas = $("timeline");
    this.image = $("scrub-image");
    this.sessionId = null;
    this.generation = 0; // bumped on every open: late pages of an older session are dropped
    this.frames = null;
    this.events = [];
    this.eventIndexes = [];
    this.view = { t0: 0, t1: 1 };
    this.cursor = -1;
    this.selection = null; // {a, b}: frame indexes, both included
    this.pointer = null; // {x, index, dragging} while a button is down on the timeline
    this.busy = false;
    this.imageUrl = null;
    this.imageInFlight = false;
    this.imageWanted = -1;
    this.drawPending = false;
    renderLegend($("timeline-legend"));
    this.wire();
  }

  wire() {
    const c = this.canvas;
    c.addEventListener("pointerdown", (e) => this.onPointerDown(e));
    c.addEventListener("pointermove", (e) => this.onPointerMove(e));
    c.addEventListener("pointerup", (e) => this.onPointerUp(e));
    c.addEventListener("wheel", (e) => this.onWheel(e), { passive: false });
    window.addEventListener("keydown", (e) => this.onKey(e));
    window.addEventListener("resize", () => this.requestDraw());
    $("mark-deleted").addEventListener("click", () => this.mark("delete"));
    $("mark-restored").addEventListener("click", () => this.mark("restore"));
    $("clear-selection").addEventListener("click", () => this.setSelection(null));
    $("scrub-reload").addEventListener("click", () => this.sessionId && this.open(this.sessionId));
    $("scrub-close").addEventListener("click", () => {
      window.location.hash = "";
    });
  }

  /** Load a session's frames (page by page) and events, and show its first frame. */
  async open(sessionId) {
    const generation = ++this.generation;
    this.sessionId = sessionId;
    this.section.hidden = false;
    $("scrub-session").textContent = sessionId;
    this.frames = null;
    this.events = [];
    this.eventIndexes = [];
    this.cursor = -1;
    this.selection = null;
    this.updateControls();
    this.setLoading("loading…");
    const current = () => generation === this.generation;
    try {
      const eventsDone = this.loadEvents(sessionId, current);
      eventsDone.catch(() => {}); // awaited below; its error is a notice already, also when frames fail first
      let page = await this.run(() => listFrames(this.api, sessionId, 0, FRAME_PAGE));
      if (!current()) return;
      this.frames = new FrameColumns(page.total);
      for (;;) {
        this.frames.append(page.frames);
        if (this.cursor < 0 && this.frames.n > 0) this.setCursor(0);
        this.resetView();
        this.showCounts();
        this.setLoading(this.frames.n < this.frames.total ? `loading ${this.frames.n} / ${this.frames.total}…` : "");
        if (this.frames.n >= this.frames.total || page.frames.length === 0) break;
        const offset = this.frames.n;
        page = await this.run(() => listFrames(this.api, sessionId, offset, FRAME_PAGE));
        if (!current()) return;
      }
      await eventsDone;
      if (!current()) return;
      this.placeEvents();
      this.section.dataset.loaded = "true";
      this.setLoading(this.frames.n < this.frames.total ? `only ${this.frames.n} of ${this.frames.total} frames loaded` : "");
    } catch (err) {
      if (current()) this.setLoading(`loading failed: ${err.message}`); // the notice is already shown
    }
  }

  async loadEvents(sessionId, current) {
    const events = [];
    for (;;) {
      const page = await this.run(() => listEvents(this.api, sessionId, EVENT_KINDS, events.length));
      if (!current()) return;
      events.push(...page.events);
      if (page.events.length === 0 || events.length >= page.total) break;
    }
    this.events = events;
  }

  close() {
    this.generation += 1;
    this.sessionId = null;
    this.section.hidden = true;
    this.section.dataset.loaded = "false";
  }

  setLoading(text) {
    $("scrub-loading").textContent = text;
    if (text) this.section.dataset.loaded = "false";
  }

  resetView() {
    const f = this.frames;
    const t1 = f && f.n > 0 ? f.t[f.n - 1] : 1;
    this.view = { t0: 0, t1: Math.max(t1, MIN_VIEW_S) };
    this.requestDraw();
  }

  /** Counts from the frames' deleted flags (which follow the server's answers). */
  showCounts() {
    const f = this.frames;
    if (!f) return;
    const deleted = f.deletedCount();
    $("scrub-total").textContent = String(f.total);
    $("scrub-deleted").textContent = String(deleted);
    $("scrub-live").textContent = String(f.total - deleted);
  }

  placeEvents() {
    const f = this.frames;
    this.eventIndexes = eventFrameIndexes(this.events, f, f.n);
    const list = $("scrub-events");
    list.replaceChildren();
    this.events.forEach((ev, k) => {
      const index = this.eventIndexes[k];
      const item = document.createElement("li");
      item.dataset.kind = ev.kind;
      const parts = [ev.kind === "lap" && Number.isInteger(ev.lap) ? `lap ${ev.lap}` : ev.kind];
      if (typeof ev.lap_time_s === "number") parts.push(`${ev.lap_time_s.toFixed(2)} s lap time`);
      if (ev.detail) parts.push(ev.detail);
      parts.push(`(${ev.source})`);
      if (index === null) {
        item.textContent = `${parts.join(" · ")} — frame not in this session`;
      } else {
        const button = document.createElement("button");
        button.type = "button";
        button.className = "link-button";
        button.textContent = `${formatSeconds(f.t[index])} · ${parts.join(" · ")}`;
        button.addEventListener("click", () => this.setCursor(index));
        item.append(button);
      }
      list.append(item);
    });
    $("scrub-no-events").hidden = this.events.length > 0;
    const placed = (kind) => this.events.filter((ev, k) => ev.kind === kind && this.eventIndexes[k] !== null).length;
    this.canvas.dataset.laps = String(placed("lap"));
    this.canvas.dataset.infractions = String(placed("infraction"));
    this.requestDraw();
  }

  // ---- cursor, selection, view --------------------------------------------------------------------------

  setCursor(index) {
    const f = this.frames;
    if (!f || f.n === 0) return;
    const i = Math.max(0, Math.min(f.n - 1, index));
    this.cursor = i;
    const t = f.t[i];
    const span = this.view.t1 - this.view.t0;
    if (t < this.view.t0) this.view = { t0: t, t1: t + span };
    else if (t > this.view.t1) this.view = { t0: t - span, t1: t };
    this.canvas.dataset.cursor = String(i);
    this.showFacts();
    this.showImage(i);
    this.requestDraw();
  }

  setSelection(selection) {
    this.selection = selection;
    this.updateControls();
    this.requestDraw();
  }

  updateControls() {
    const f = this.frames;
    const out = $("selection");
    if (this.selection && f) {
      const [start, stop] = selectionRange(this.selection.a, this.selection.b);
      const seconds = f.t[stop - 1] - f.t[start];
      out.textContent = `frames ${start}–${stop - 1} (${stop - start} frames, ${formatSeconds(f.t[start])} – ${formatSeconds(f.t[stop - 1])}, ${formatSeconds(seconds)})`;
      out.dataset.start = String(start);
      out.dataset.stop = String(stop);
    } else {
      out.textContent = "no selection";
      delete out.dataset.start;
      delete out.dataset.stop;
    }
    const none = !this.selection || this.busy;
    $("mark-deleted").disabled = none;
    $("mark-restored").disabled = none;
    $("clear-selection").disabled = !this.selection;
  }

  showFacts() {
    const f = this.frames;
    const i = this.cursor;
    const num = (key) => {
      const v = f.columns[key][i];
      return Number.isFinite(v) ? v.toFixed(2) : "–";
    };
    const parts = [
      `frame ${i}`,
      formatSeconds(f.t[i]),
      `seq ${f.seq[i]}`,
      `steering ${num("steering")}`,
      `throttle ${num("throttle")}`,
      `label ${num("label")}`,
      `mode ${f.mode[i]}`,
    ];
    if (f.deleted[i]) parts.push("deleted");
    const facts = $("scrub-facts");
    facts.textContent = parts.join(" · ");
    facts.dataset.index = String(i);
    $("scrub-deleted-badge").hidden = !f.deleted[i];
  }

  /** Show frame i's JPEG; while one downloads only the newest wanted frame waits (fast scrubbing skips). */
  async showImage(i) {
    this.imageWanted = i;
    if (this.imageInFlight) return;
    this.imageInFlight = true;
    const sessionId = this.sessionId;
    try {
      while (this.imageWanted >= 0 && sessionId === this.sessionId) {
        const index = this.imageWanted;
        this.imageWanted = -1;
        let blob;
        try {
          blob = await this.run(() => frameJpeg(this.api, sessionId, index));
        } catch {
          continue; // shown as a notice
        }
        if (sessionId !== this.sessionId) break;
        const url = URL.createObjectURL(blob);
        if (this.imageUrl) URL.revokeObjectURL(this.imageUrl);
        this.imageUrl = url;
        this.image.src = url;
        this.image.dataset.index = String(index);
        this.image.alt = `Frame ${index} of session ${sessionId}`;
      }
    } finally {
      this.imageInFlight = false;
    }
  }

  // ---- input ----------------------------------------------------------------------------------------------

  indexAtEvent(event) {
    const rect = this.canvas.getBoundingClientRect();
    const t = this.layout ? this.layout.timeAt(event.clientX - rect.left) : 0;
    return nearestIndex(this.frames.t, t, this.frames.n);
  }

  onPointerDown(event) {
    if (!this.frames || this.frames.n === 0 || event.button !== 0) return;
    this.canvas.setPointerCapture(event.pointerId);
    this.canvas.focus();
    const index = this.indexAtEvent(event);
    if (event.shiftKey && this.cursor >= 0) {
      this.setSelection({ a: this.selection ? this.selection.a : this.cursor, b: index });
      this.pointer = { x: event.clientX, index: this.selection.a, dragging: true };
    } else {
      this.pointer = { x: event.clientX, index, dragging: false };
    }
    this.setCursor(index);
  }

  onPointerMove(event) {
    if (!this.pointer) return;
    if (!this.pointer.dragging && Math.abs(event.clientX - this.pointer.x) < DRAG_PX) return;
    this.pointer.dragging = true;
    const index = this.indexAtEvent(event);
    this.setSelection({ a: this.pointer.index, b: index });
    this.setCursor(index);
  }

  onPointerUp(event) {
    if (!this.pointer) return;
    this.canvas.releasePointerCapture(event.pointerId);
    this.pointer = null;
  }

  onWheel(event) {
    if (!this.frames || this.frames.n < 2 || !this.layout) return;
    event.preventDefault();
    const rect = this.canvas.getBoundingClientRect();
    const at = this.layout.timeAt(event.clientX - rect.left);
    const factor = event.deltaY > 0 ? 1.25 : 0.8;
    this.zoom(at, factor);
  }

  /** Zoom the view by factor around time `at`, kept inside the session. */
  zoom(at, factor) {
    const end = this.frames.t[this.frames.n - 1];
    const span = Math.min(Math.max(end, MIN_VIEW_S), Math.max(MIN_VIEW_S, (this.view.t1 - this.view.t0) * factor));
    let t0 = at - (at - this.view.t0) * (span / (this.view.t1 - this.view.t0));
    t0 = Math.max(0, Math.min(t0, Math.max(0, end - span)));
    this.view = { t0, t1: t0 + span };
    this.requestDraw();
  }

  onKey(event) {
    if (!this.frames || this.section.hidden || event.defaultPrevented) return;
    if (isEditable(event.target) || event.ctrlKey || event.metaKey || event.altKey) return;
    const f = this.frames;
    const i = this.cursor;
    const stepSeconds = (dir) => {
      const target = nearestIndex(f.t, f.t[i] + dir, f.n);
      return target === i ? i + dir : target; // at least one frame
    };
    let next = null;
    switch (event.key) {
      case "ArrowLeft":
        next = event.shiftKey ? stepSeconds(-1) : i - 1;
        break;
      case "ArrowRight":
        next = event.shiftKey ? stepSeconds(1) : i + 1;
        break;
      case "Home":
        next = 0;
        break;
      case "End":
        next = f.n - 1;
        break;
      case "[":
        this.setSelection({ a: i, b: this.selection ? this.selection.b : i });
        break;
      case "]":
        this.setSelection({ a: this.selection ? this.selection.a : i, b: i });
        break;
      case "Escape":
        this.setSelection(null);
        break;
      case "0":
        this.resetView();
        break;
      default:
        return;
    }
    event.preventDefault();
    if (next !== null) this.setCursor(next);
  }

  // ---- marking ----------------------------------------------------------------------------------------

  /** Mark the selected range deleted or restore it; the deleted flags follow the server's answer. */
  async mark(action) {
    if (!this.selection || this.busy) return;
    const sessionId = this.sessionId;
    const range = selectionRange(this.selection.a, this.selection.b);
    this.busy = true;
    this.updateControls();
    try {
      const call = action === "delete" ? deleteFrames : restoreFrames;
      const answer = await this.run(() => call(this.api, sessionId, [range]));
      if (sessionId !== this.sessionId) return;
      const f = this.frames;
      f.deleted.fill(0);
      for (const index of answer.deleted) if (index < f.total) f.deleted[index] = 1;
      this.showCounts();
      if (this.cursor >= 0) this.showFacts();
      this.requestDraw();
      const session = await this.run(() => getSession(this.api, sessionId));
      if (sessionId !== this.sessionId) return;
      // The server's own counts, where it reports them (they agree with the answer's list).
      if (Number.isInteger(session.live_frames)) $("scrub-live").textContent = String(session.live_frames);
      if (Number.isInteger(session.deleted_frames)) $("scrub-deleted").textContent = String(session.deleted_frames);
      this.onSession(session);
    } catch {
      // shown as a notice by run()
    } finally {
      this.busy = false;
      this.updateControls();
    }
  }

  // ---- drawing ----------------------------------------------------------------------------------------

  requestDraw() {
    if (this.drawPending) return;
    this.drawPending = true;
    requestAnimationFrame(() => {
      this.drawPending = false;
      this.draw();
    });
  }

  draw() {
    const f = this.frames;
    if (!f || this.section.hidden) return;
    const frameRight = (i) => (i + 1 < f.n ? f.t[i + 1] : f.t[i] + 0.05);
    this.layout = drawChart(this.canvas, f.view(), {
      t0: this.view.t0,
      t1: this.view.t1,
      underlay: (ctx, layout) => {
        const h = layout.plotHeight;
        ctx.fillStyle = "rgba(75, 85, 99, 0.35)";
        const runs = runsOf(f.deleted, f.n);
        for (const [start, stop] of runs) {
          const x0 = layout.x(f.t[start]);
          const x1 = layout.x(frameRight(stop - 1));
          ctx.fillRect(x0, layout.top, Math.max(1, x1 - x0), h);
        }
        this.canvas.dataset.deletedRuns = runs.map(([a, b]) => `${a}-${b}`).join(" ");
        if (this.selection) {
          const [start, stop] = selectionRange(this.selection.a, this.selection.b);
          const x0 = layout.x(f.t[start]);
          const x1 = layout.x(frameRight(stop - 1));
          ctx.fillStyle = "rgba(37, 99, 235, 0.14)";
          ctx.fillRect(x0, layout.top, Math.max(1, x1 - x0), h);
          ctx.strokeStyle = "#2563eb";
          ctx.lineWidth = 1;
          ctx.strokeRect(Math.round(x0) + 0.5, layout.top + 0.5, Math.max(1, Math.round(x1 - x0) - 1), h - 1);
        }
      },
      overlay: (ctx, layout) => {
        ctx.lineWidth = 1.5;
        ctx.font = "10px system-ui, sans-serif";
        ctx.textAlign = "left";
        ctx.textBaseline = "top";
        this.events.forEach((ev, k) => {
          const index = this.eventIndexes[k];
          if (index === null || index === undefined) return;
          const x = Math.round(layout.x(f.t[index])) + 0.5;
          const lap = ev.kind === "lap";
          ctx.strokeStyle = lap ? "#15803d" : "#dc2626";
          ctx.setLineDash(lap ? [] : [3, 2]);
          ctx.beginPath();
          ctx.moveTo(x, layout.top);
          ctx.lineTo(x, layout.top + layout.plotHeight);
          ctx.stroke();
          ctx.fillStyle = ctx.strokeStyle;
          ctx.fillText(lap ? `L${Number.isInteger(ev.lap) ? ev.lap : ""}` : "×", x + 2, layout.top + (lap ? 1 : 12));
        });
        ctx.setLineDash([]);
        if (this.cursor >= 0) {
          const x = Math.round(layout.x(f.t[this.cursor])) + 0.5;
          ctx.strokeStyle = "#111827";
          ctx.lineWidth = 1;
          ctx.beginPath();
          ctx.moveTo(x, layout.top);
          ctx.lineTo(x, layout.top + layout.plotHeight);
          ctx.stroke();
        }
      },
    });
  }
}
