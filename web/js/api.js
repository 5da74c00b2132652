// REST client for the server's /api routes (operator token as a bearer header).
//
// Errors:
//   ApiError          any failed call: HTTP error, network failure, or a command the car did not ack
//   └── AuthError     the server answered 401: the token is missing or wrong

export class ApiError extends Error {
  constructor(message, { status = null, detail = null } = {}) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
  }
}

export class AuthError extends ApiError {
  constructor(message, options) {
    super(message, options);
    this.name = "AuthError";
  }
}

const DEFAULT_TIMEOUT_MS = 5000;

/** Pull a readable message out of a FastAPI error body ({"detail": "..."} or a validation list). */
function describeErrorBody(body) {
  if (body === null || typeof body !== "object") return null;
  const detail = body.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) {
    return detail.map((d) => (d && d.msg ? `${(d.loc || []).join(".")}: ${d.msg}` : JSON.stringify(d))).join("; ");
  }
  return detail === undefined ? null : JSON.stringify(detail);
}

export class ApiClient {
  /** @param {() => string|null} getToken */
  constructor(getToken, { baseUrl = "", timeoutMs = DEFAULT_TIMEOUT_MS } = {}) {
    this.getToken = getToken;
    this.baseUrl = baseUrl;
    this.timeoutMs = timeoutMs;
  }

  /** One JSON request; resolves with the parsed body, rejects with ApiError/AuthError. */
  async request(method, path, body = undefined) {
    const headers = { Accept: "application/json" };
    const token = this.getToken();
    if (token) headers.Authorization = `Bearer ${token}`;
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let response;
    try {
      response = await fetch(`${this.baseUrl}${path}`, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        signal: AbortSignal.timeout(this.timeoutMs),
      });
    } catch (err) {
      const why = err.name === "TimeoutError" ? `no answer in ${this.timeoutMs / 1000} s` : err.message;
      throw new ApiError(`${method} ${path}: ${why}`);
    }
    const text = await response.text();
    let parsed = null;
    if (text) {
      try {
        parsed = JSON.parse(text);
      } catch {
        parsed = null;
      }
    }
    if (!response.ok) {
      const detail = describeErrorBody(parsed) || text.slice(0, 200) || response.statusText;
      const ErrorClass = response.status === 401 ? AuthError : ApiError;
      throw new ErrorClass(`${method} ${path}: ${response.status} ${detail}`, { status: response.status, detail });
    }
    return parsed;
  }

  listCars() {
    return this.request("GET", "/api/cars");
  }

  /** Send a car command and require the car's ack; rejects when it failed or timed out. */
  async command(carId, body) {
    const result = await this.request("POST", `/api/cars/${encodeURIComponent(carId)}/commands`, body);
    return requireAcked(body.kind, result);
  }

  async estop(carId) {
    const result = await this.request("POST", `/api/cars/${encodeURIComponent(carId)}/estop`);
    return requireAcked("estop", result);
  }

  startSession(carId) {
    return this.request("POST", "/api/sessions", { car_id: carId });
  }

  stopSession(sessionId) {
    return this.request("POST", `/api/sessions/${encodeURIComponent(sessionId)}/stop`);
  }

  listSessions() {
    return this.request("GET", "/api/sessions");
  }

  listJobs() {
    return this.request("GET", "/api/jobs");
  }

  /** Queue a training job (body: TrainJobCreate); resolves with the JobPublic. */
  startJob(body) {
    return this.request("POST", "/api/jobs", body);
  }

  cancelJob(jobId) {
    return this.request("POST", `/api/jobs/${encodeURIComponent(jobId)}/cancel`);
  }
}

/** A command result {command_id, status, detail} must say "acked"; anything else is an ApiError. */
export function requireAcked(kind, result) {
  if (result && result.status === "acked") return result;
  const status = result && result.status ? result.status : "no result";
  const detail = result && result.detail ? `: ${result.detail}` : "";
  throw new ApiError(`${kind} ${status}${detail}`, { detail: result ? result.detail : null });
}
