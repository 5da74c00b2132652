// Lap-table hotkeys for the selected car (the card marked "Keyboard and gamepad drive this car"):
// L = the operator's lap crossing, I = an infraction, E = erase the last 5 s of the recording.
// Arrows / WASD drive and Space is the e-stop (driving.js): these keys are not among them.

import { isEditable } from "./driving.js";
import { DRIVE_KEYS } from "./input.js";

export const HOTKEYS = Object.freeze({ KeyL: "lap", KeyI: "infraction", KeyE: "erase" });

/** The action a keydown asks for ("lap" | "infraction" | "erase"), or null when it is not a hotkey here:
 * typed into a field, with a modifier, or a held key's auto-repeat. */
export function hotkeyAction(event) {
  const action = HOTKEYS[event.code];
  if (!action || event.repeat || event.ctrlKey || event.metaKey || event.altKey) return null;
  if (isEditable(event.target)) return null;
  return action;
}

/** Listen on `win` and call onAction(action) for each hotkey press; returns a function that stops it. */
export function installHotkeys(onAction, win = window) {
  const listener = (event) => {
    const action = hotkeyAction(event);
    if (action === null) return;
    event.preventDefault();
    onAction(action);
  };
  win.addEventListener("keydown", listener);
  return () => win.removeEventListener("keydown", listener);
}

// Keep the two key sets apart: a hotkey that also drove would mark laps while steering.
for (const code of Object.keys(HOTKEYS)) {
  if (DRIVE_KEYS.includes(code) || code === "Space") throw new Error(`hotkey ${code} is a driving key`);
}
