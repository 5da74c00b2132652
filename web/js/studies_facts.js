// What the studies page (studies_page.js) shows of a study job and its report, as pure functions of the
// server's records (StudyPublic, StudyReport; server/study_models.py): the start body, states, stage progress,
// table cells and verdicts. No DOM here, so the browser tests call each one directly.

/** The states in which a study still changes (polled fast, cancellable). */
export const ACTIVE_STATES = Object.freeze(["queued", "running", "stopping"]);

/** The three verdicts a finding can have, and the pill state each is shown with. */
export const VERDICTS = Object.freeze({ holds: "ok", "does not hold": "bad", undecided: "warn" });

/**
 * The POST /api/studies body (StudyCreate) from the form's values: `kind`, `quick` (a checkbox), `scale` and
 * `workers` (text, empty: the server's default), `configText` (JSON of a whole config, empty: none). Throws an
 * Error saying what is wrong in words; the server validates it again (422 naming the field).
 */
export function buildStudyBody({ kind, quick, scale, workers, configText }) {
  if (kind !== "speed" && kind !== "delay") throw new Error(`unknown study kind ${kind}`);
  const body = { kind, quick: Boolean(quick) };
  const text = (configText || "").trim();
  if (text) {
    if (body.quick) throw new Error("give an own config or quick, not both");
    let config;
    try {
      config = JSON.parse(text);
    } catch (err) {
      throw new Error(`the config is not JSON: ${err.message}`);
    }
    if (config === null || typeof config !== "object" || Array.isArray(config)) {
      throw new Error("the config is a JSON object of study fields");
    }
    body.config = config;
  }
  if (String(scale ?? "").trim() !== "") {
    const s = Number(scale);
    if (!Number.isFinite(s) || s <= 0 || s > 10) throw new Error("scale is a number above 0, at most 10");
    body.scale = s;
  }
  if (String(workers ?? "").trim() !== "") {
    const w = Number(workers);
    if (!Number.isInteger(w) || w < 1 || w > 256) throw new Error("workers is a whole number from 1 to 256");
    body.workers = w;
  }
  return body;
}

/** "quick", "scale 0.1", "own config", "paper's config": what a study job runs, in a few words. */
export function describeConfig(study) {
  const p = study.params || {};
  const parts = [p.config ? "own config" : p.quick ? "quick" : "paper's config"];
  if (p.scale !== null && p.scale !== undefined) parts.push(`scale ${p.scale}`);
  if (p.workers !== null && p.workers !== undefined) parts.push(`${p.workers} workers`);
  return parts.join(", ");
}

/** The state cell: the study's state, with the queue position while queued. */
export function describeState(study) {
  if (study.state === "queued" && Number.isInteger(study.queue_position)) return `queued (#${study.queue_position + 1})`;
  return study.state;
}

/** "1 h 02 m", "3 m 05 s", "42 s"; "–" when unknown. */
export function formatDuration(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds) || seconds < 0) return "–";
  const s = Math.round(seconds);
  if (s < 60) return `${s} s`;
  if (s < 3600) return `${Math.floor(s / 60)} m ${String(s % 60).padStart(2, "0")} s`;
  return `${Math.floor(s / 3600)} h ${String(Math.floor((s % 3600) / 60)).padStart(2, "0")} m`;
}

/** One stage's line: "train 3 / 10 (2 cached)", failed and skipped steps named. */
export function describeStage(stage) {
  const extra = [];
  if (stage.cached) extra.push(`${stage.cached} cached`);
  if (stage.failed) extra.push(`${stage.failed} failed`);
  if (stage.skipped) extra.push(`${stage.skipped} skipped`);
  return `${stage.name} ${stage.done} / ${stage.total}` + (extra.length ? ` (${extra.join(", ")})` : "");
}

/** A stage's share done, 0..1 (a stage without steps counts as done). */
export function stageShare(stage) {
  return stage.total > 0 ? Math.min(1, stage.done / stage.total) : 1;
}

/** The steps cell: "12 / 40 steps (8 cached, 4 computed)", or the phase before the study has counted them. */
export function describeSteps(study) {
  const p = study.progress || {};
  if (!Number.isInteger(p.steps_total)) return p.phase === "queued" ? "queued" : p.phase || "–";
  const parts = [`${p.steps_cached} cached`, `${p.steps_computed} computed`];
  if (p.steps_failed) parts.push(`${p.steps_failed} failed`);
  return `${p.steps_done} / ${p.steps_total} steps (${parts.join(", ")})`;
}

/** The outcome cell: the findings' tally once it succeeded, else the error (or nothing). */
export function describeOutcome(study) {
  if (study.state === "succeeded" && study.result) {
    const tally = { holds: 0, "does not hold": 0, undecided: 0 };
    for (const f of study.result.findings) tally[f.verdict] = (tally[f.verdict] || 0) + 1;
    return `${tally.holds} hold, ${tally["does not hold"]} do not, ${tally.undecided} undecided`;
  }
  return study.error || "";
}

/** A report cell as text: numbers rounded as the report's console text does (4 decimals below 10, else 2),
 * without trailing zeros (the paper's 8.5 stays 8.5); lists space-separated; null empty. */
export function formatCell(value) {
  if (value === null || value === undefined) return "";
  if (typeof value === "number") {
    if (!Number.isFinite(value)) return "∞";
    if (Number.isInteger(value)) return String(value);
    const fixed = Math.abs(value) < 10 ? value.toFixed(4) : value.toFixed(2);
    return fixed.replace(/0+$/, "").replace(/\.$/, "");
  }
  if (typeof value === "boolean") return value ? "yes" : "no";
  if (Array.isArray(value)) return value.map(formatCell).join(" ");
  if (typeof value === "object") return JSON.stringify(value);
  return String(value);
}

/** A table (StudyTable) as its header and rows of cell texts. */
export function tableCells(table) {
  return {
    columns: [...table.columns],
    rows: table.rows.map((row) => table.columns.map((c) => formatCell(row[c]))),
  };
}

/** The pill state of a verdict ("ok", "bad", "warn"). */
export function verdictState(verdict) {
  return VERDICTS[verdict] || "warn";
}
