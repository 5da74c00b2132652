// The viewer websocket: car list, live frames and session events in; drive and e-stop out.
// Reconnects with exponential backoff; never throws into the page on a bad message.

import { decodeFrameMessage, decodeTextMessage, ProtocolError, VIEWER_MESSAGE_TYPES } from "./protocol.js";

// Close codes that mean "your token is not accepted" (4401 from the wire's table; 1008 is policy violation).
export const AUTH_CLOSE_CODES = Object.freeze([4401, 1008]);

const MIN_BACKOFF_MS = 250;
const MAX_BACKOFF_MS = 5000;

/** Websocket URL for the viewer endpoint on the page's own host. */
export function viewerUrl(location, token) {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/ws/viewer?token=${encodeURIComponent(token)}`;
}

/**
 * handlers: onState(state, detail) with state in connecting|open|closed|auth-failed,
 * onCars(cars), onFrame(header, jpeg), onEvent(carId, event), onServerError(detail) (the server refused one of
 * our messages), onProtocolError(error), onUnauthorised(code).
 */
export class ViewerConnection {
  constructor(getToken, handlers, { location = window.location } = {}) {
    this.getToken = getToken;
    this.handlers = handlers;
    this.location = location;
    this.socket = null;
    this.backoffMs = MIN_BACKOFF_MS;
    this.retryTimer = null;
    this.stopped = false;
    this.unknownTypes = new Set();
  }

  start() {
    this.stopped = false;
    this.connect();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.retryTimer);
    if (this.socket) this.socket.close(1000, "dashboard closed");
  }

  /** Drop the current socket (if any) and connect again now, e.g. after a new token was entered. */
  restart() {
    clearTimeout(this.retryTimer);
    this.backoffMs = MIN_BACKOFF_MS;
    if (this.socket) {
      const old = this.socket;
      this.socket = null;
      old.close(1000, "reconnecting");
    }
    this.stopped = false;
    this.connect();
  }

  get isOpen() {
    return this.socket !== null && this.socket.readyState === WebSocket.OPEN;
  }

  /** Send one JSON message; returns false (and sends nothing) when the socket is not open. */
  send(message) {
    if (!this.isOpen) return false;
    try {
      this.socket.send(JSON.stringify(message));
      return true;
    } catch {
      return false;
    }
  }

  connect() {
    const token = this.getToken();
    if (!token) {
      this.handlers.onState("auth-failed", "no token");
      this.handlers.onUnauthorised(null);
      return;
    }
    this.handlers.onState("connecting", "");
    const socket = new WebSocket(viewerUrl(this.location, token));
    socket.binaryType = "arraybuffer";
    this.socket = socket;
    let opened = false;
    socket.addEventListener("open", () => {
      if (socket !== this.socket) return;
      opened = true;
      this.backoffMs = MIN_BACKOFF_MS;
      this.handlers.onState("open", "");
    });
    socket.addEventListener("message", (event) => {
      if (socket === this.socket) this.dispatch(event.data);
    });
    socket.addEventListener("close", (event) => {
      if (socket !== this.socket) return;
      this.socket = null;
      if (AUTH_CLOSE_CODES.includes(event.code)) {
        this.handlers.onState("auth-failed", `closed ${event.code} ${event.reason}`.trim());
        this.handlers.onUnauthorised(event.code);
        return;
      }
      const detail = opened ? `closed (${event.code})` : "could not connect";
      this.handlers.onState("closed", detail);
      if (!opened) this.handlers.onHandshakeFailed?.();
      this.scheduleRetry();
    });
  }

  scheduleRetry() {
    if (this.stopped) return;
    const delay = this.backoffMs;
    this.backoffMs = Math.min(MAX_BACKOFF_MS, this.backoffMs * 2);
    this.retryTimer = setTimeout(() => this.connect(), delay);
  }

  dispatch(data) {
    try {
      if (data instanceof ArrayBuffer) {
        const { header, jpeg } = decodeFrameMessage(data);
        this.handlers.onFrame(header, jpeg);
        return;
      }
      const msg = decodeTextMessage(data);
      switch (msg.type) {
        case VIEWER_MESSAGE_TYPES.CARS:
          this.handlers.onCars(msg.cars);
          break;
        case VIEWER_MESSAGE_TYPES.EVENT:
          this.handlers.onEvent?.(msg.car_id, msg.event);
          break;
        case VIEWER_MESSAGE_TYPES.ERROR:
          this.handlers.onServerError?.(String(msg.detail ?? "message refused"));
          break;
        default:
          if (!this.unknownTypes.has(msg.type)) {
            this.unknownTypes.add(msg.type);
            console.warn(`drivelab: ignoring viewer message type ${JSON.stringify(msg.type)}`);
          }
      }
    } catch (err) {
      if (err instanceof ProtocolError) this.handlers.onProtocolError(err);
      else throw err;
    }
  }
}
