// Keyboard and gamepad driving at ~20 Hz, and the e-stop shortcuts (space bar, gamepad B).

import { DRIVE_KEYS, gamepadCommand, gamepadEstopPressed, keyboardCommand } from "./input.js";

export const DRIVE_HZ = 20;
// After the last input is released, keep sending a centred, zero-throttle command this many ticks
// so the car stops at once instead of waiting for its own 0.5 s drive timeout.
const RELEASE_TICKS = 5;

// Inputs where the arrow keys do not edit anything: driving keeps them while one has the focus.
const NON_TEXT_INPUTS = new Set(["radio", "checkbox", "button", "submit", "reset"]);

/** Whether arrow keys pressed on `target` belong to it (text, number, range, select) rather than driving. */
export function isEditable(target) {
  if (!(target instanceof Element)) return false;
  if (target.tagName === "INPUT") return !NON_TEXT_INPUTS.has(target.type);
  return target.tagName === "SELECT" || target.tagName === "TEXTAREA" || target.isContentEditable;
}

/**
 * After a mouse or touch adjustment, give the focus back to the page so the arrow keys drive again
 * instead of nudging the control; keyboard users keep the focus where they put it.
 */
export function releaseFocusAfterPointer(element) {
  element.addEventListener("pointerup", () => element.blur());
}

export function isEstopKey(event) {
  return event.code === "Space" || event.key === " ";
}

/**
 * options: getTarget() -> car id or null, canDrive(carId) -> bool (the car is in user mode),
 * sendDrive(carId, {steering, throttle}), estopAll(source), getMaxThrottle() -> number,
 * onInputState(text).
 */
export class DriveController {
  constructor(options, { win = window, nav = window.navigator } = {}) {
    this.options = options;
    this.win = win;
    this.nav = nav;
    this.held = new Set();
    this.steering = 0;
    this.releaseTicks = 0;
    this.lastTick = performance.now();
    this.padEstopDown = new Map();
    this.timer = null;
    this.onKeyDown = this.onKeyDown.bind(this);
    this.onKeyUp = this.onKeyUp.bind(this);
    this.onBlur = () => this.held.clear();
    // A hidden tab gets its timers slowed to ~1 Hz: stop driving rather than send stale keys.
    this.onVisibility = () => {
      if (this.win.document && this.win.document.hidden) this.held.clear();
    };
    this.onPadChange = () => this.reportInput();
  }

  start() {
    // Capture phase on window: the space bar reaches us before any focused input, select or button.
    this.win.addEventListener("keydown", this.onKeyDown, { capture: true });
    this.win.addEventListener("keyup", this.onKeyUp, { capture: true });
    this.win.addEventListener("blur", this.onBlur);
    this.win.document?.addEventListener("visibilitychange", this.onVisibility);
    this.win.addEventListener("gamepadconnected", this.onPadChange);
    this.win.addEventListener("gamepaddisconnected", this.onPadChange);
    this.timer = setInterval(() => this.tick(), 1000 / DRIVE_HZ);
    this.reportInput();
  }

  stop() {
    clearInterval(this.timer);
    this.win.removeEventListener("keydown", this.onKeyDown, { capture: true });
    this.win.removeEventListener("keyup", this.onKeyUp, { capture: true });
    this.win.removeEventListener("blur", this.onBlur);
    this.win.document?.removeEventListener("visibilitychange", this.onVisibility);
    this.win.removeEventListener("gamepadconnected", this.onPadChange);
    this.win.removeEventListener("gamepaddisconnected", this.onPadChange);
  }

  onKeyDown(event) {
    if (isEstopKey(event)) {
      event.preventDefault();
      event.stopPropagation();
      if (!event.repeat) this.options.estopAll("space bar");
      return;
    }
    if (!DRIVE_KEYS.includes(event.code) || isEditable(event.target)) return;
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    event.preventDefault();
    this.held.add(event.code);
  }

  onKeyUp(event) {
    if (isEstopKey(event)) {
      // A focused button would otherwise "click" on space release.
      event.preventDefault();
      event.stopPropagation();
      return;
    }
    this.held.delete(event.code);
  }

  pads() {
    if (typeof this.nav.getGamepads !== "function") return [];
    return Array.from(this.nav.getGamepads()).filter((p) => p && p.connected);
  }

  reportInput() {
    const pads = this.pads();
    this.options.onInputState(pads.length ? `gamepad: ${pads[0].id.slice(0, 40)}` : "keyboard");
  }

  /** One 20 Hz step: read inputs, send a drive command while any is active (and briefly after). */
  tick() {
    const now = performance.now();
    const dtS = Math.min(0.2, (now - this.lastTick) / 1000);
    this.lastTick = now;
    const maxThrottle = this.options.getMaxThrottle();

    let command = null;
    for (const pad of this.pads()) {
      const down = gamepadEstopPressed(pad);
      if (down && !this.padEstopDown.get(pad.index)) this.options.estopAll(`gamepad ${pad.index}`);
      this.padEstopDown.set(pad.index, down);
      command = command || gamepadCommand(pad, maxThrottle);
    }
    if (command === null && this.held.size > 0) {
      command = keyboardCommand(this.held, this.steering, dtS, maxThrottle);
    }

    if (command !== null) {
      this.releaseTicks = RELEASE_TICKS;
    } else if (this.releaseTicks > 0) {
      this.releaseTicks -= 1;
      command = { steering: 0, throttle: 0 };
    } else {
      this.steering = 0;
      return;
    }
    this.steering = command.steering;
    const carId = this.options.getTarget();
    if (carId !== null && this.options.canDrive(carId)) this.options.sendDrive(carId, command);
  }
}
