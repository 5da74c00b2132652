// The REC badge of a car card: shown while the car records, with the elapsed recording time.
//
// Elapsed = the newest live frame's server_time − the session's started_at (GET /api/sessions/{id}): both
// are the server's clock, so a browser on another machine with a skewed clock still shows the right time,
// and it is the time covered by what was recorded so far (it stops growing when the car stops sending).

/** "0:07", "12:34", "1:02:03" for a duration in seconds. */
export function formatElapsed(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "–";
  const s = Math.max(0, Math.floor(seconds));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const ss = String(s % 60).padStart(2, "0");
  return h > 0 ? `${h}:${String(m).padStart(2, "0")}:${ss}` : `${m}:${ss}`;
}

export class RecIndicator {
  /**
   * @param {HTMLElement} badge  the badge (hidden while not recording)
   * @param {HTMLElement} output where the elapsed time goes
   * @param {(sessionId: string) => Promise<{started_at: number}>} getSession  rejects on failure (shown by the caller)
   */
  constructor(badge, output, getSession) {
    this.badge = badge;
    this.output = output;
    this.getSession = getSession;
    this.sessionId = null;
    this.startedAt = null;
    this.lastServerTime = null;
  }

  /** Follow CarPublic.recording ({session_id, frames} or null). */
  update(recording) {
    const id = recording ? recording.session_id : null;
    this.badge.hidden = id === null;
    if (id === this.sessionId) return;
    this.sessionId = id;
    this.startedAt = null;
    this.badge.dataset.sessionId = id || "";
    this.output.textContent = "–";
    if (id === null) return;
    this.getSession(id).then(
      (session) => {
        if (this.sessionId !== id || typeof session.started_at !== "number") return;
        this.startedAt = session.started_at;
        this.render();
      },
      () => {}, // the caller's run() has shown the error; the badge keeps "–"
    );
  }

  /** A live frame arrived (its header's server_time, unix seconds on the server's clock). */
  frame(serverTime) {
    if (typeof serverTime !== "number") return;
    this.lastServerTime = serverTime;
    this.render();
  }

  render() {
    if (this.sessionId === null || this.startedAt === null || this.lastServerTime === null) return;
    const elapsed = this.lastServerTime - this.startedAt;
    this.output.textContent = formatElapsed(elapsed);
    this.badge.dataset.elapsedS = elapsed.toFixed(2);
  }
}
