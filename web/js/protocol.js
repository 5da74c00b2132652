// The viewer websocket's messages, mirrored from drivelab/core/viewer.py (and its binary framing from
// drivelab/core/wire.py). tests/unit/web/test_web_protocol.py fails when VIEWER_MESSAGE_TYPES, the magic or
// the protocol version here and in Python drift apart: keep this object literal flat, one `NAME: "value"`.

export const VIEWER_MESSAGE_TYPES = Object.freeze({
  FRAME: "frame",
  CARS: "cars",
  EVENT: "event",
  ERROR: "error",
  DRIVE: "drive",
  ESTOP: "estop",
});

// Binary messages: magic "DLFR" | protocol version (u8) | header length (u16, big-endian) | JSON | JPEG.
export const FRAME_MAGIC = "DLFR";
export const PROTOCOL_VERSION = 3;
const PREFIX_BYTES = 7;

// The car's drive modes (BRIEF.md "Modes").
export const MODES = Object.freeze(["user", "teacher", "pilot_steering", "pilot"]);

// Largest binary frame header (wire.MAX_HEADER_BYTES).
export const MAX_FRAME_HEADER_BYTES = 4 * 1024;

/** Raised for a viewer message that does not match the contract. */
export class ProtocolError extends Error {
  constructor(message) {
    super(message);
    this.name = "ProtocolError";
  }
}

const decoder = new TextDecoder("utf-8", { fatal: true });

/**
 * Split a binary frame message (the car protocol's framing; header = the car's frame header + car_id, fps,
 * recording_frames, server_time).
 * @param {ArrayBuffer} buffer
 * @returns {{header: object, jpeg: Uint8Array}}
 */
export function decodeFrameMessage(buffer) {
  if (!(buffer instanceof ArrayBuffer)) throw new ProtocolError("frame message is not binary");
  if (buffer.byteLength < PREFIX_BYTES) {
    throw new ProtocolError(`frame message too short (${buffer.byteLength} bytes)`);
  }
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (magic !== FRAME_MAGIC) throw new ProtocolError(`frame message has magic ${JSON.stringify(magic)}`);
  const version = view.getUint8(4);
  if (version !== PROTOCOL_VERSION) {
    throw new ProtocolError(`frame of protocol version ${version}; this dashboard speaks ${PROTOCOL_VERSION}`);
  }
  const headerLength = view.getUint16(5, false);
  if (headerLength === 0 || headerLength > MAX_FRAME_HEADER_BYTES || PREFIX_BYTES + headerLength > buffer.byteLength) {
    throw new ProtocolError(`bad frame header length ${headerLength} in a ${buffer.byteLength}-byte message`);
  }
  let header;
  try {
    header = JSON.parse(decoder.decode(new Uint8Array(buffer, PREFIX_BYTES, headerLength)));
  } catch (err) {
    throw new ProtocolError(`frame header is not UTF-8 JSON: ${err.message}`);
  }
  if (header === null || typeof header !== "object" || header.type !== VIEWER_MESSAGE_TYPES.FRAME) {
    throw new ProtocolError("frame header lacks type \"frame\"");
  }
  if (typeof header.car_id !== "string" || !Number.isInteger(header.seq)) {
    throw new ProtocolError("frame header lacks car_id or an integer seq");
  }
  return { header, jpeg: new Uint8Array(buffer, PREFIX_BYTES + headerLength) };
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
  if (msg.type === VIEWER_MESSAGE_TYPES.EVENT && (typeof msg.car_id !== "string" || typeof msg.event !== "object" || msg.event === null)) {
    throw new ProtocolError("event message lacks car_id or event");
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
