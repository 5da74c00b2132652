// One card per car: live camera, telemetry bars and chart, operator controls, e-stop.

import { RollingChart, renderLegend } from "./chart.js";
import { releaseFocusAfterPointer } from "./driving.js";
import { LapPanel } from "./lap_panel.js";
import { RecIndicator } from "./rec_indicator.js";
import { RerunPanel } from "./rerun_panel.js";
import { SpeedControls } from "./speed_controls.js";
import { TrackMap } from "./track_map.js";

/** A number with fixed digits ("–" when unknown); never "-0.00". */
function fmt(v, digits = 2) {
  if (typeof v !== "number" || !Number.isFinite(v)) return "–";
  const text = v.toFixed(digits);
  return Number(text) === 0 ? (0).toFixed(digits) : text;
}

/**
 * Set a centred bar (value in [-1, 1]) as a fill from the middle. Steering bars (class bar-steer) grow to
 * the left for positive values, because steering > 0 turns left.
 */
function setBar(bar, value) {
  const fill = bar.firstElementChild;
  if (typeof value !== "number" || !Number.isFinite(value)) {
    fill.style.width = "0";
    return;
  }
  const v = Math.max(-1, Math.min(1, value));
  const towardsRight = bar.classList.contains("bar-steer") ? v < 0 : v >= 0;
  fill.style.width = `${Math.abs(v) * 50}%`;
  fill.style.left = towardsRight ? "50%" : `${50 - Math.abs(v) * 50}%`;
}

/**
 * actions: command(carId, body) -> Promise, estop(carId) -> Promise, toggleRecording(carId, recording) -> Promise,
 * selectDriveTarget(carId), getSession(sessionId) -> Promise<SessionPublic> (for the REC badge's start time),
 * rest(method, ...args) -> Promise (an ApiClient method; a failure is shown as a red notice),
 * track(carId) -> Promise<TrackOutline> (no notice: a 404 is the card's to explain), notify(text) (a red notice).
 * Each promise rejects with an Error whose message the card shows.
 */
const MAX_EVENTS_SHOWN = 8;

/** One line for an event: kind, the facts it has, and who said so. */
export function describeEvent(ev) {
  const parts = [ev.kind];
  if (Number.isInteger(ev.lap)) parts.push(`lap ${ev.lap}`);
  if (typeof ev.lap_time_s === "number") parts.push(`${ev.lap_time_s.toFixed(2)} s`);
  if (ev.detail) parts.push(ev.detail);
  const data = ev.data && typeof ev.data === "object" ? Object.entries(ev.data) : [];
  if (ev.kind !== "lap" && data.length) parts.push(data.map(([k, v]) => `${k}=${v}`).join(" "));
  return `${parts.join(" · ")} (${ev.source})`;
}

export class CarCard {
  constructor(template, carId, actions) {
    this.carId = carId;
    this.actions = actions;
    this.root = template.content.firstElementChild.cloneNode(true);
    this.root.dataset.carId = carId;
    this.el = {};
    for (const node of this.root.querySelectorAll("[data-role]")) this.el[node.dataset.role] = node;
    this.el["car-id"].textContent = carId;
    this.root.setAttribute("aria-label", `Car ${carId}`);
    this.el.estop.setAttribute("aria-label", `Emergency stop ${carId}`);
    this.el.mode.setAttribute("aria-label", `Mode of ${carId}`);
    this.chart = new RollingChart(this.el.chart);
    renderLegend(this.el["chart-legend"]);
    this.rec = new RecIndicator(this.el.rec, this.el["rec-elapsed"], (id) => this.actions.getSession(id));
    const setStatus = (text, level) => this.setStatus(text, level);
    this.laps = new LapPanel(this.el, carId, actions.rest, setStatus);
    this.speed = new SpeedControls(this.el, carId, {
      send: (control, body, what) => this.send(control, body, what),
      isFree: (control, node) => !this.busy.has(control) && document.activeElement !== node,
      rest: actions.rest,
      setStatus,
    });
    this.map = new TrackMap(this.el["track-map"], this.el["track-caption"]);
    this.rerun = new RerunPanel(this.el, carId, actions.rest); // the live Rerun viewer, on demand
    this.trackFor = null; // the car.track whose outline was asked for (null: ask when the car connects)
    this.trackLoading = false;
    this.car = null;
    this.busy = new Set(); // controls with a command in flight: not overwritten by server state
    this.lastChartSeq = -1;
    this.lastBoot = null;
    this.imageUrl = null;
    this.imageLoading = false;
    this.pendingJpeg = null;
    this.framesShown = 0;
    this.wire();
  }

  wire() {
    const { el } = this;
    el.mode.addEventListener("change", () =>
      this.send("mode", { kind: "set_mode", mode: el.mode.value }, `mode ${el.mode.value}`),
    );
    el.throttle.addEventListener("input", () => {
      el["throttle-value"].textContent = fmt(Number(el.throttle.value));
    });
    el.throttle.addEventListener("change", () =>
      this.send("throttle", { kind: "set_throttle", throttle: Number(el.throttle.value) }, "throttle"),
    );
    el.delay.addEventListener("change", () => {
      // Only "is it a number" here: the server owns the limits and its refusal is shown.
      const ms = el.delay.value === "" ? NaN : Number(el.delay.value);
      if (!Number.isFinite(ms)) {
        this.setStatus("delay must be a number of milliseconds", "error");
        this.syncControls();
        return;
      }
      this.send("delay", { kind: "set_delay", artificial_delay_ms: ms }, `delay ${ms} ms`);
    });
    el.trim.addEventListener("change", () => {
      const trim = el.trim.value === "" ? NaN : Number(el.trim.value);
      if (!Number.isFinite(trim)) {
        this.setStatus("trim must be a number", "error");
        this.syncControls();
        return;
      }
      this.send("trim", { kind: "set_trim", steering_trim: trim }, `trim ${trim}`);
    });
    el.arm.addEventListener("click", () => this.send("arm", { kind: "arm" }, "re-arm"));
    el.reset.addEventListener("click", () => this.send("reset", { kind: "reset" }, "reset"));
    el.estop.addEventListener("click", () => this.actions.estop(this.carId));
    el.record.addEventListener("click", () => this.toggleRecording());
    el["drive-target"].addEventListener("change", () => this.actions.selectDriveTarget(this.carId));
    releaseFocusAfterPointer(el.throttle);
    el.camera.addEventListener("load", () => this.imageSettled());
    el.camera.addEventListener("error", () => this.imageSettled());
  }

  /** Run one command for a control; the control is left alone by server updates until it settles. */
  async send(control, body, what) {
    this.busy.add(control);
    this.setStatus(`${what}…`, "pending");
    try {
      await this.actions.command(this.carId, body);
      this.setStatus(`${what}: acked`, "ok");
    } catch (err) {
      this.setStatus(`${what} failed: ${err.message}`, "error");
    } finally {
      this.busy.delete(control);
      this.syncControls();
    }
  }

  async toggleRecording() {
    const recording = this.car ? this.car.recording : null;
    this.busy.add("record");
    this.el.record.disabled = true;
    const what = recording ? "stop recording" : "start recording";
    this.setStatus(`${what}…`, "pending");
    try {
      const session = await this.actions.toggleRecording(this.carId, recording);
      if (this.car) {
        // Reflect at once; the next `cars` message from the server confirms it.
        this.car = { ...this.car, recording: recording ? null : { session_id: session.session_id, frames: 0 } };
      }
      this.setStatus(recording ? `recording stopped (${recording.session_id})` : `recording ${session.session_id}`, "ok");
    } catch (err) {
      this.setStatus(`${what} failed: ${err.message}`, "error");
    } finally {
      this.busy.delete("record");
      this.el.record.disabled = false;
      this.syncControls();
    }
  }

  setStatus(text, level) {
    this.el.status.textContent = text;
    this.el.status.dataset.level = level;
  }

  setDriveTarget(selected) {
    this.el["drive-target"].checked = selected;
    this.root.classList.toggle("is-drive-target", selected);
  }

  /** Apply the server's CarPublic state. */
  updateCar(car) {
    const wasConnected = this.car ? this.car.connected : false;
    this.car = car;
    if (car.connected && (!wasConnected || car.track !== this.trackFor)) this.loadTrack(car);
    else if (!car.connected && this.trackFor === null) this.el["track-caption"].textContent = "car offline: no track yet";
    this.laps.updateCar(car);
    const { el } = this;
    el.backend.textContent = car.backend ? car.backend : "";
    el.link.textContent = car.connected ? "car online" : "car offline";
    el.link.dataset.state = car.connected ? "ok" : "off";
    el.link.title =
      typeof car.last_seen === "number" ? `last frame ${new Date(car.last_seen * 1000).toLocaleTimeString()}` : "";
    const badge = el["estop-state"];
    if (car.estopped) {
      badge.textContent = "E-STOPPED";
      badge.dataset.state = "estopped";
    } else if (car.armed === null || car.armed === undefined) {
      badge.textContent = "state unknown";
      badge.dataset.state = "off";
    } else {
      // A car disarms itself on a watchdog trip; it moves again only after a re-arm.
      const reason = car.stop_reason ? ` (${car.stop_reason})` : "";
      badge.textContent = car.armed ? "armed" : `disarmed${reason}`;
      badge.dataset.state = car.armed ? "ok" : "warn";
    }
    el.model.textContent = car.model_id ? `model ${car.model_id}` : "no model";
    this.root.classList.toggle("is-estopped", Boolean(car.estopped));
    this.root.classList.toggle("is-offline", !car.connected);
    el.offline.hidden = car.connected && this.framesShown > 0;
    if (!car.connected) el.offline.textContent = "car offline";
    if (car.fps !== null && car.fps !== undefined) el.fps.textContent = fmt(car.fps, 1);
    if (car.latency_ms !== null && car.latency_ms !== undefined) el.latency.textContent = fmt(car.latency_ms, 0);
    el["reported-mode"].textContent = car.mode || "–";
    this.rec.update(car.recording);
    this.syncControls();
  }

  /** Put the controls in line with the last known server state, except those being edited. */
  syncControls() {
    const car = this.car;
    if (!car) return;
    const { el } = this;
    const free = (control, node) => !this.busy.has(control) && document.activeElement !== node;
    if (free("mode", el.mode) && car.mode) el.mode.value = car.mode;
    if (free("throttle", el.throttle) && typeof car.throttle === "number") {
      el.throttle.value = String(car.throttle);
      el["throttle-value"].textContent = fmt(car.throttle);
    }
    if (free("delay", el.delay) && typeof car.artificial_delay_ms === "number") {
      el.delay.value = String(car.artificial_delay_ms);
    }
    if (free("trim", el.trim) && typeof car.steering_trim === "number") el.trim.value = String(car.steering_trim);
    const recording = car.recording;
    el.record.setAttribute("aria-pressed", recording ? "true" : "false");
    el.record.textContent = recording ? "Stop recording" : "Record";
    if (recording && typeof recording.frames === "number") el["record-frames"].textContent = String(recording.frames);
    const disabled = !car.connected;
    for (const control of [el.mode, el.delay, el.trim, el.arm, el.reset]) control.disabled = disabled;
    this.speed.sync(car); // the throttle slider, teacher speed and throttle, max throttle, target lap time
  }

  /** The car's track outline for the map; a car without one (404) gets lap progress instead. */
  async loadTrack(car) {
    if (this.trackLoading) return;
    this.trackLoading = true;
    this.trackFor = car.track;
    try {
      this.map.setOutline(await this.actions.track(this.carId));
    } catch (err) {
      if (err.status === 404) this.map.setNoOutline(`${this.carId} sent no track outline (${err.detail})`);
      else {
        this.actions.notify(err.message);
        this.map.setNoOutline(`the track could not be loaded (${err.message})`);
        this.trackFor = null; // try again when the car reconnects
      }
    } finally {
      this.trackLoading = false;
    }
  }

  /** A lap-table hotkey (L, I, E) for this car. */
  hotkey(action) {
    if (action === "lap") return this.laps.lap();
    if (action === "infraction") return this.laps.infraction();
    if (action === "erase") return this.laps.erase();
    return null;
  }

  /** Show the telemetry of a live frame's header (the car's frame header plus fps and recording count). */
  telemetry(t) {
    const { el } = this;
    el["applied-steering"].textContent = fmt(t.steering);
    el["applied-throttle"].textContent = fmt(t.throttle);
    el["pilot-steering"].textContent = fmt(t.pilot_steering);
    el["pilot-throttle"].textContent = fmt(t.pilot_throttle);
    el.label.textContent = fmt(t.label);
    setBar(el["bar-steering"], t.steering);
    setBar(el["bar-throttle"], t.throttle);
    setBar(el["bar-pilot-steering"], t.pilot_steering);
    setBar(el["bar-pilot-throttle"], t.pilot_throttle);
    setBar(el["bar-label"], t.label);
    el.speed.textContent = fmt(t.speed);
    if (t.mode) el["reported-mode"].textContent = t.mode;
    if (typeof t.fps === "number") el.fps.textContent = fmt(t.fps, 1);
    if (typeof t.latency_ms === "number") el.latency.textContent = fmt(t.latency_ms, 0);
    if (typeof t.recording_frames === "number") el["record-frames"].textContent = String(t.recording_frames);
    this.rec.frame(t.server_time);
    if (typeof t.boot_id === "string" && t.boot_id !== this.lastBoot) {
      // A new car process counts frames from 1 again: without this the chart froze until seq caught up.
      this.lastBoot = t.boot_id;
      this.lastChartSeq = -1;
      this.chart.clear();
      this.map.reset();
    }
    this.map.frame(t);
    if (Number.isInteger(t.seq) && t.seq > this.lastChartSeq) {
      this.lastChartSeq = t.seq;
      this.el.chart.dataset.lastSeq = String(t.seq); // what the chart shows last (tests read it)
      const sample = { steering: t.steering, pilot_steering: t.pilot_steering, label: t.label, throttle: t.throttle };
      this.chart.push(sample, t.capture_time);
    }
  }

  /** Show a session event as it happens (laps, infractions, the operator's commands), newest first; turn
   * margins only where the car hit the wall. */
  event(ev) {
    this.laps.event(ev);
    this.map.event(ev);
    // The simulator reports every turn's margins (six per lap): only a turn with a wall hit makes the log.
    if (ev.kind === "turn" && !(ev.data && ev.data.hit === true)) return;
    const item = document.createElement("li");
    item.dataset.kind = ev.kind;
    item.textContent = describeEvent(ev);
    const log = this.el["event-log"];
    log.prepend(item);
    while (log.children.length > MAX_EVENTS_SHOWN) log.lastElementChild.remove();
  }

  /** Show a live frame. While the previous JPEG is still decoding only the newest one waits (slow tab skips). */
  frame(header, jpeg) {
    this.telemetry(header);
    this.pendingJpeg = { seq: header.seq, jpeg };
    if (!this.imageLoading) this.showPending();
  }

  showPending() {
    const next = this.pendingJpeg;
    if (next === null) return;
    this.pendingJpeg = null;
    const url = URL.createObjectURL(new Blob([next.jpeg], { type: "image/jpeg" }));
    const previous = this.imageUrl;
    this.imageUrl = url;
    this.imageLoading = true;
    this.el.camera.src = url;
    this.el.camera.dataset.seq = String(next.seq);
    this.el.camera.alt = `Camera of ${this.carId}, frame ${next.seq}`;
    this.el.seq.textContent = String(next.seq);
    // The old picture stays on screen until the new one decodes; its blob is no longer referenced.
    if (previous) URL.revokeObjectURL(previous);
  }

  imageSettled() {
    this.imageLoading = false;
    this.framesShown += 1;
    this.el.offline.hidden = this.car === null || this.car.connected;
    this.showPending();
  }

  destroy() {
    this.rerun.destroy();
    if (this.imageUrl) URL.revokeObjectURL(this.imageUrl);
    this.imageUrl = null;
    this.root.remove();
  }
}
