// A car card's speed controls (docs/speed.md has the table per mode; docs/dashboard.md "Speed controls"): the constant throttle
// (enabled only where it acts), the simulator teacher's speed and throttle source, the car's max throttle,
// and a target lap time held by the server's tuner (PUT / DELETE /api/cars/{id}/target, CarPublic.target).
//
// What decides a car's throttle now is CarPublic.throttle_source: the remote user, the teacher's speed plan,
// the operator's constant throttle, or the model. The throttle slider acts only at "constant"; elsewhere it
// is disabled and the hint under it says why and what to change instead.

const num = (v) => typeof v === "number" && Number.isFinite(v);

const NO_THROTTLE_EFFECT = Object.freeze({
  user: "no effect in user mode: keyboard and gamepad throttle, capped by the top bar's max drive throttle",
  speed_plan: "no effect now: the teacher follows its speed plan (set the teacher speed, or teacher throttle \"constant\")",
  model: "no effect in pilot mode: the model sets the throttle",
});

/** Whether the constant-throttle control acts for this car now, and a sentence saying why (not). */
export function throttleControl(car) {
  if (!car || !car.connected) return { enabled: false, reason: "the car is offline" };
  const source = car.throttle_source;
  if (source === "constant") {
    const who = car.mode === "teacher" ? "the teacher drives at this throttle" : "the model steers at this throttle";
    return { enabled: true, reason: `in force: ${who}` };
  }
  if (source in NO_THROTTLE_EFFECT) return { enabled: false, reason: NO_THROTTLE_EFFECT[source] };
  // A car that does not say (an older agent): leave the control usable.
  return { enabled: true, reason: "" };
}

/** Whether the teacher-speed control acts now, and a sentence about it. */
export function teacherSpeedControl(car) {
  if (!car || !car.connected) return { enabled: false, reason: "the car is offline" };
  if (!num(car.teacher_speed_m_s) && !car.teacher_throttle) {
    return { enabled: false, reason: "this car has no simulator teacher" };
  }
  if (car.throttle_source === "speed_plan") return { enabled: true, reason: "in force: the teacher drives at this speed" };
  if (car.teacher_throttle === "constant") {
    return { enabled: true, reason: "not in force: the teacher drives at the constant throttle (teacher throttle)" };
  }
  return { enabled: true, reason: "no effect on driving in this mode; in force in teacher mode (speed plan)" };
}

/** The tuner's state (CarPublic.target) in words. */
export function describeTarget(target) {
  if (!target) return "no target: the throttle / teacher speed stay as set";
  const goal = num(target.lap_time_s) ? `${target.lap_time_s.toFixed(2)} s per lap` : `${target.speed_m_s.toFixed(2)} m/s`;
  const band = `±${Math.round(target.tolerance * 100)} %`;
  const parts = [`${target.status}: ${goal} ${band}`];
  if (target.controls) parts.push(`adjusts the ${target.controls === "teacher_speed" ? "teacher speed" : "throttle"}`);
  if (num(target.last_lap_time_s)) {
    const err = num(target.last_error) ? ` (${target.last_error >= 0 ? "+" : ""}${(target.last_error * 100).toFixed(1)} %)` : "";
    parts.push(`last lap ${target.last_lap_time_s.toFixed(2)} s${err}`);
  }
  parts.push(`${target.adjustments} adjustment${target.adjustments === 1 ? "" : "s"}`);
  if (target.reason) parts.push(target.reason);
  return parts.join(" · ");
}

export class SpeedControls {
  /**
   * @param {object} el  the card's elements by data-role
   * @param {object} card  send(control, body, what) -> Promise, isFree(control, node) -> bool,
   *   rest(method, ...args) -> Promise (failures shown as notices), setStatus(text, level)
   */
  constructor(el, carId, card) {
    this.el = el;
    this.carId = carId;
    this.card = card;
    this.car = null;
    this.targetBusy = false;
    const number = (node) => (node.value === "" ? NaN : Number(node.value));
    el["teacher-speed"].addEventListener("change", () => {
      const v = number(el["teacher-speed"]);
      if (!Number.isFinite(v)) return this.refuse("teacher speed must be a number of m/s");
      card.send("teacher-speed", { kind: "set_pilot_options", teacher_speed_m_s: v }, `teacher speed ${v} m/s`);
    });
    el["teacher-throttle"].addEventListener("change", () => {
      const v = el["teacher-throttle"].value;
      card.send("teacher-throttle", { kind: "set_pilot_options", teacher_throttle: v }, `teacher throttle ${v}`);
    });
    el["max-throttle"].addEventListener("change", () => {
      const v = number(el["max-throttle"]);
      if (!Number.isFinite(v)) return this.refuse("max throttle must be a number");
      card.send("max-throttle", { kind: "set_max_throttle", max_throttle: v }, `max throttle ${v}`);
    });
    el["target-form"].addEventListener("submit", (event) => {
      event.preventDefault();
      this.setTarget();
    });
    el["target-clear"].addEventListener("click", () => this.clearTarget());
  }

  refuse(text) {
    this.card.setStatus(text, "error");
    this.sync(this.car);
  }

  async setTarget() {
    const v = this.el["target-lap-time"].value === "" ? NaN : Number(this.el["target-lap-time"].value);
    if (!Number.isFinite(v)) return this.refuse("target lap time must be a number of seconds");
    await this.targetCall(`target lap time ${v} s`, () => this.card.rest("setTargetLapTime", this.carId, v));
  }

  async clearTarget() {
    await this.targetCall("clear target", async () => {
      await this.card.rest("clearTarget", this.carId);
      return null;
    });
  }

  async targetCall(what, call) {
    this.targetBusy = true;
    this.sync(this.car);
    this.card.setStatus(`${what}…`, "pending");
    try {
      const target = await call();
      // Reflect the answer at once; the server's next `cars` message confirms it.
      if (this.car) this.car = { ...this.car, target };
      this.card.setStatus(`${what}: ${target ? target.status : "cleared"}`, "ok");
    } catch (err) {
      this.card.setStatus(`${what} failed: ${err.message}`, "error");
    } finally {
      this.targetBusy = false;
      this.sync(this.car);
    }
  }

  /** Put the controls in line with the car's state (CarPublic), except those being edited or in flight. */
  sync(car) {
    if (!car) return;
    this.car = car;
    const { el, card } = this;
    const throttle = throttleControl(car);
    el.throttle.disabled = !throttle.enabled;
    el["throttle-field"].title = throttle.reason;
    el["throttle-hint"].textContent = throttle.reason;
    el["throttle-hint"].dataset.state = throttle.enabled ? "ok" : "off";

    const speed = teacherSpeedControl(car);
    el["teacher-speed"].disabled = !speed.enabled;
    el["teacher-speed-field"].title = speed.reason;
    el["teacher-speed-hint"].textContent = speed.reason;
    if (card.isFree("teacher-speed", el["teacher-speed"]) && num(car.teacher_speed_m_s)) {
      el["teacher-speed"].value = String(car.teacher_speed_m_s);
    }
    const hasTeacher = Boolean(car.teacher_throttle);
    el["teacher-throttle"].disabled = !car.connected || !hasTeacher;
    const field = el["teacher-throttle-field"];
    if (field.dataset.help === undefined) field.dataset.help = field.title; // the markup's explanation
    field.title = hasTeacher ? field.dataset.help : "this car has no simulator teacher";
    if (card.isFree("teacher-throttle", el["teacher-throttle"]) && hasTeacher) {
      el["teacher-throttle"].value = car.teacher_throttle;
    }
    el["max-throttle"].disabled = !car.connected;
    if (card.isFree("max-throttle", el["max-throttle"]) && num(car.max_throttle)) {
      el["max-throttle"].value = String(car.max_throttle);
    }

    const target = car.target || null;
    el["target-state"].textContent = describeTarget(target);
    el["target-state"].dataset.status = target ? target.status : "none";
    el["target-set"].disabled = this.targetBusy || !car.connected;
    el["target-clear"].disabled = this.targetBusy || !target;
    if (target && num(target.lap_time_s) && document.activeElement !== el["target-lap-time"] && !this.targetBusy) {
      el["target-lap-time"].value = String(target.lap_time_s);
    }
  }
}
