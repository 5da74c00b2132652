// Pure mappings from keyboard keys and gamepad state to a drive command {steering, throttle}.
// Steering > 0 turns left (drivelab/core/types.py Command), throttle < 0 brakes / reverses.

export const STEER_LEFT_KEYS = Object.freeze(["ArrowLeft", "KeyA"]);
export const STEER_RIGHT_KEYS = Object.freeze(["ArrowRight", "KeyD"]);
export const THROTTLE_KEYS = Object.freeze(["ArrowUp", "KeyW"]);
export const BRAKE_KEYS = Object.freeze(["ArrowDown", "KeyS"]);
export const DRIVE_KEYS = Object.freeze([...STEER_LEFT_KEYS, ...STEER_RIGHT_KEYS, ...THROTTLE_KEYS, ...BRAKE_KEYS]);

// Standard Gamepad mapping (https://w3c.github.io/gamepad/#remapping); a Logitech F710 in XInput mode.
export const GAMEPAD = Object.freeze({
  STEER_AXIS: 0, // left stick x, right = +1
  THROTTLE_AXIS: 3, // right stick y, up = -1
  BUTTON_ESTOP: 1, // B
  BUTTON_BRAKE: 6, // left trigger (analogue value)
  BUTTON_THROTTLE: 7, // right trigger (analogue value)
});

export const GAMEPAD_DEADZONE = 0.08;
// Keyboard steering ramps instead of jumping, so a tap gives a small correction (full lock in 0.25 s).
export const KEY_STEER_RATE_PER_S = 4.0;

const clamp = (x, lo, hi) => Math.min(hi, Math.max(lo, x));

/** Zero inside the deadzone, rescaled outside it so the output still reaches ±1. */
export function applyDeadzone(value, deadzone = GAMEPAD_DEADZONE) {
  if (!Number.isFinite(value) || Math.abs(value) <= deadzone) return 0;
  return (Math.sign(value) * (Math.abs(value) - deadzone)) / (1 - deadzone);
}

/** The steering (-1, 0 or +1) and throttle direction (-1, 0, +1) the held keys ask for. */
export function keyTargets(held) {
  const any = (keys) => keys.some((k) => held.has(k));
  const steer = (any(STEER_LEFT_KEYS) ? 1 : 0) - (any(STEER_RIGHT_KEYS) ? 1 : 0);
  const throttle = (any(THROTTLE_KEYS) ? 1 : 0) - (any(BRAKE_KEYS) ? 1 : 0);
  return { steer, throttle };
}

/** Move `current` toward `target` by at most `maxStep`. */
export function stepToward(current, target, maxStep) {
  if (Math.abs(target - current) <= maxStep) return target;
  return current + Math.sign(target - current) * maxStep;
}

/**
 * Next keyboard command from the held keys, the previous steering and the elapsed time.
 * Releasing the steering keys recentres at once (a car should not keep turning with no key down).
 */
export function keyboardCommand(held, previousSteering, dtS, maxThrottle) {
  const { steer, throttle } = keyTargets(held);
  const steering = steer === 0 ? 0 : stepToward(previousSteering, steer, KEY_STEER_RATE_PER_S * dtS);
  return { steering: clamp(steering, -1, 1), throttle: clamp(throttle * maxThrottle, -1, 1) };
}

/**
 * Command from a standard-mapping gamepad: left stick steers, right trigger (or right stick up) throttles,
 * left trigger (or right stick down) brakes. Returns null when every control is at rest.
 */
export function gamepadCommand(pad, maxThrottle) {
  const axis = (i) => (pad.axes.length > i ? applyDeadzone(pad.axes[i]) : 0);
  const button = (i) => (pad.buttons.length > i ? applyDeadzone(pad.buttons[i].value) : 0);
  const steering = -axis(GAMEPAD.STEER_AXIS);
  const stick = -axis(GAMEPAD.THROTTLE_AXIS);
  const triggers = button(GAMEPAD.BUTTON_THROTTLE) - button(GAMEPAD.BUTTON_BRAKE);
  const throttleInput = stick !== 0 ? stick : triggers;
  if (steering === 0 && throttleInput === 0) return null;
  return { steering: clamp(steering, -1, 1), throttle: clamp(throttleInput * maxThrottle, -1, 1) };
}

/** Whether the gamepad's e-stop button is down. */
export function gamepadEstopPressed(pad) {
  const b = pad.buttons[GAMEPAD.BUTTON_ESTOP];
  return Boolean(b && b.pressed);
}
