// Pure helpers of the sessions list: a SessionPublic's metadata as text, and the list's filters.

// SessionPublic fields that have their own column; every other field goes to "settings" as it is.
const OWN_COLUMNS = new Set([
  "session_id", "name", "car_id", "status", "started_at", "stopped_at", "deleted_at", "duration_s",
  "frame_count", "live_frames", "deleted_frames", "tags", "speed_label", "notes",
]);
// Shorter names and units for some settings; any other field shows as its name with spaces.
const SETTING_NAMES = { teacher_speed_m_s: "teacher speed", artificial_delay_ms: "delay", model_id: "model" };
const SETTING_UNITS = { teacher_speed_m_s: " m/s", artificial_delay_ms: " ms" };

/** A metadata value as text: lists joined, objects as key=value, numbers rounded. */
export function describeValue(value) {
  if (value === null || value === undefined || value === "") return null;
  if (Array.isArray(value)) return value.length ? value.map((v) => describeValue(v) ?? "–").join(", ") : null;
  if (typeof value === "object") {
    const parts = Object.entries(value)
      .map(([k, v]) => [k, describeValue(v)])
      .filter(([, v]) => v !== null)
      .map(([k, v]) => `${k}=${v}`);
    return parts.length ? parts.join(" ") : null;
  }
  if (typeof value === "number") return Number.isInteger(value) ? String(value) : String(Number(value.toFixed(3)));
  return String(value);
}

/** The settings cell: every SessionPublic field without a column of its own, in the server's order. */
export function sessionSettings(session) {
  const parts = [];
  for (const [key, value] of Object.entries(session)) {
    if (OWN_COLUMNS.has(key)) continue;
    const text = describeValue(value);
    if (text !== null) parts.push(`${SETTING_NAMES[key] ?? key.replaceAll("_", " ")}: ${text}${SETTING_UNITS[key] ?? ""}`);
  }
  return parts;
}

/** Whether a session passes the filters {car, tag, status} ("" = any; status "" = any not in the trash). */
export function matchesFilters(session, { car = "", tag = "", status = "" }) {
  if (car && session.car_id !== car) return false;
  if (tag && !(Array.isArray(session.tags) && session.tags.includes(tag))) return false;
  if (status) return session.status === status;
  return session.status !== "deleted";
}

/** The frames cell: "61", or "61 · 45 live · 16 deleted" when the server reports the counts. */
export function describeFrames(session) {
  const parts = [String(session.frame_count ?? 0)];
  if (Number.isInteger(session.live_frames)) parts.push(`${session.live_frames} live`);
  if (Number.isInteger(session.deleted_frames)) parts.push(`${session.deleted_frames} deleted`);
  return parts.join(" · ");
}
