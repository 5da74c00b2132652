// The viewer websocket's message shapes, mirrored from server/viewer.py.
// tests/unit/web/test_web_protocol.py fails when VIEWER_MESSAGE_TYPES here and in Python drift apart:
// keep this object literal flat, one `NAME: "value"` per entry.

export const VIEWER_MESSAGE_TYPES = Object.freeze({
  CARS: "cars",
  TELEMETRY: "telemetry",
  FRAME: "frame",
  ERROR: "error",
  DRIVE: "drive",
  ESTOP: "estop",
});

// The car's drive modes (BRIEF.md "Modes").
export const MODES = Object.freeze(["user", "teacher", "pilot_steering", "pilot"]);

// Largest binary frame header we accept; the car side caps JPEGs well below this.
export const MAX_FRAME_HEADER_BYTES = 64 * 1024;

/** Raised for a viewer message that does not match the contract. */
export class ProtocolError extends Error {
  constructor(message) {
    super(message);
    this.name = "ProtocolError";
  }
}

const decoder = new TextDecoder("utf-8", { fatal: true });

/**
 * Split a binary frame message (4-byte big-endian header length, UTF-8 JSON header, JPEG bytes).
 * @param {ArrayBuffer} buffer
 * @returns {{header: object, jpeg: Uint8Array}}
 */
export function decodeFrameMessage(buffer) {
  if (!(buffer instanceof ArrayBuffer)) throw new ProtocolError("frame message is not binary");
  if (buffer.byteLength < 4) throw new ProtocolError(`frame message too short (${buffer.byteLength} bytes)`);
  const headerLength = new DataView(buffer).getUint32(0, false);
  if (headerLength === 0 || headerLength > MAX_FRAME_HEADER_BYTES || 4 + headerLength > buffer.byteLength) {
    throw new ProtocolError(`bad frame header length ${headerLength} in a ${buffer.byteLength}-byte message`);
  }
  let header;
  try {
    header = JSON.parse(decoder.decode(new Uint8Array(buffer, 4, headerLength)));
  } catch (err) {
    throw new ProtocolError(`frame header is not UTF-8 JSON: ${err.message}`);
  }
  if (header === null || typeof header !== "object" || header.type !== VIEWER_MESSAGE_TYPES.FRAME) {
    throw new ProtocolError("frame header lacks type \"frame\"");
  }
  if (typeof header.car_id !== "string" || !Number.isInteger(header.seq)) {
    throw new ProtocolError("frame header lacks car_id or an integer seq");
  }
  return { header, jpeg: new Uint8Array(buffer, 4 + headerLength) };
}

/**
 * Parse a text viewer message; unknown types are returned as-is for the caller to ignore.
 * @param {string} text
 * @returns {{type: string}}
 */
export function decodeTextMessage(text) {
  let msg;
  try {
    msg = JSON.parse(text);
  } catch (err) {
    throw new ProtocolError(`viewer message is not JSON: ${err.message}`);
  }
  if (msg === null || typeof msg !== "object" || typeof msg.type !== "string") {
    throw new ProtocolError("viewer message lacks a string type");
  }
  if (msg.type === VIEWER_MESSAGE_TYPES.CARS && !Array.isArray(msg.cars)) {
    throw new ProtocolError("cars message lacks a cars array");
  }
  if (msg.type === VIEWER_MESSAGE_TYPES.TELEMETRY && typeof msg.car_id !== "string") {
    throw new ProtocolError("telemetry message lacks car_id");
  }
  return msg;
}

/** The browser -> server message that drives a car in user mode. */
export function driveMessage(carId, command) {
  return { type: VIEWER_MESSAGE_TYPES.DRIVE, car_id: carId, steering: command.steering, throttle: command.throttle };
}

/** The browser -> server e-stop message. */
export function estopMessage(carId) {
  return { type: VIEWER_MESSAGE_TYPES.ESTOP, car_id: carId };
}
