// REST calls for recorded sessions (the sessions page, the scrubber, the REC badge), on top of ApiClient.
// Every function rejects with ApiError / AuthError (api.js); callers show the message as a notice.

import { ApiError, AuthError } from "./api.js";

const path = (sessionId) => `/api/sessions/${encodeURIComponent(sessionId)}`;

/** SessionPublic of every session, newest first (the trash too when includeDeleted). */
export function listSessions(api, { includeDeleted = false } = {}) {
  return api.request("GET", `/api/sessions${includeDeleted ? "?include_deleted=true" : ""}`);
}

export function getSession(api, sessionId) {
  return api.request("GET", path(sessionId));
}

/** One FramePage: telemetry of frames [offset, offset + limit). */
export function listFrames(api, sessionId, offset, limit) {
  return api.request("GET", `${path(sessionId)}/frames?offset=${offset}&limit=${limit}`);
}

/** One EventPage of the given kinds (e.g. ["lap", "infraction"]). */
export function listEvents(api, sessionId, kinds, offset = 0, limit = 10000) {
  const query = new URLSearchParams({ offset: String(offset), limit: String(limit) });
  for (const kind of kinds) query.append("kind", kind);
  return api.request("GET", `${path(sessionId)}/events?${query}`);
}

/** Mark [start, stop) index ranges deleted (restorable); resolves with {session_id, deleted: [indexes]}. */
export function deleteFrames(api, sessionId, ranges) {
  return api.request("POST", `${path(sessionId)}/frames/delete`, { ranges });
}

/** Take deletion marks of [start, stop) index ranges back; resolves like deleteFrames. */
export function restoreFrames(api, sessionId, ranges) {
  return api.request("POST", `${path(sessionId)}/frames/restore`, { ranges });
}

/** One stored frame's JPEG as a Blob (fetched with the bearer token, which an <img src> cannot send). */
export async function frameJpeg(api, sessionId, index, { signal } = {}) {
  const url = `${api.baseUrl}${path(sessionId)}/frames/${index}.jpg`;
  const token = api.getToken();
  let response;
  try {
    response = await fetch(url, {
      headers: token ? { Authorization: `Bearer ${token}` } : {},
      signal: signal ? AbortSignal.any([signal, AbortSignal.timeout(api.timeoutMs)]) : AbortSignal.timeout(api.timeoutMs),
    });
  } catch (err) {
    if (err.name === "AbortError") throw err; // superseded by a newer frame: not an error
    const why = err.name === "TimeoutError" ? `no answer in ${api.timeoutMs / 1000} s` : err.message;
    throw new ApiError(`GET frame ${index}.jpg: ${why}`);
  }
  if (!response.ok) {
    let detail = response.statusText;
    try {
      detail = (await response.json()).detail || detail;
    } catch {
      // not JSON: keep the status text
    }
    const ErrorClass = response.status === 401 ? AuthError : ApiError;
    throw new ErrorClass(`GET frame ${index}.jpg: ${response.status} ${detail}`, { status: response.status, detail });
  }
  return response.blob();
}
