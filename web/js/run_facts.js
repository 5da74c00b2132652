// Pure parts of the runs page: a run's spec and figures as table text, the spec the form builds, and the
// lap-time plot's data for drawChart. Tested in chromium by tests/browser/test_web_models_runs_modules.py.
//
// The records are the server's (drivelab/core/runs.py: RunSpec, RunResult, LapResult, TurnSummary;
// server/run_models.py: RunPublic, RunProgress, CompareRun, SearchPublic). A mean clean lap of null means
// infinity (no clean lap).

import { niceTicks } from "./chart.js";

export const INFINITY_TEXT = "∞";
export const ACTIVE = Object.freeze(["queued", "running"]);
// Colours of the compared runs' traces (the first is the single run's).
export const RUN_COLOURS = Object.freeze(["#2563eb", "#ea580c", "#16a34a", "#9333ea", "#0891b2", "#ca8a04", "#db2777", "#4b5563"]);
export const INFRACTION_COLOUR = "#b91c1c";

/** Default value and input limits of each speed kind (the spec's bounds, drivelab/core/runs.py). */
export const SPEED_KINDS = Object.freeze({
  teacher_speed: { value: 1.2, min: 0.05, max: 6, step: 0.05, unit: "m/s" },
  throttle: { value: 0.35, min: 0.01, max: 1, step: 0.01, unit: "" },
  lap_time: { value: 14, min: 1.01, max: 600, step: 0.1, unit: "s" },
});

/** A lap time in seconds to the millisecond ("8.552"); "–" when unknown. */
export function formatLapTime(s) {
  return Number.isFinite(s) ? s.toFixed(3) : "–";
}

/** A mean clean-lap time: null (no clean lap) is ∞; undefined (no result yet) is "–". */
export function formatMeanClean(s) {
  if (s === null) return INFINITY_TEXT;
  return Number.isFinite(s) ? `${s.toFixed(3)} s` : "–";
}

/** Infractions per 10 laps ("0.0", "16.7"); "–" when no lap was counted. */
export function formatPer10(v) {
  return Number.isFinite(v) ? v.toFixed(1) : "–";
}

export function describePilot(pilot) {
  if (!pilot) return "–";
  if (pilot.kind === "model") return `model ${pilot.model_id}`;
  return pilot.predictive ? "teacher (predictive)" : "teacher";
}

export function describeSpeed(speed) {
  if (!speed) return "–";
  if (speed.kind === "throttle") return `throttle ${speed.throttle}`;
  if (speed.kind === "teacher_speed") return `teacher speed ${speed.m_s} m/s`;
  const start = typeof speed.start === "number" ? `, from ${speed.start}` : "";
  return `lap time ${speed.target_s} s${start}`;
}

export function describeDelay(spec) {
  return `${spec.delay_ms} ms${spec.pipelined ? " pipelined" : ""}`;
}

/** Laps done of the total while a run is active ("1 / 3"); the counted laps of a finished one ("3 / 3"). */
export function describeLaps(run) {
  const total = run.spec.laps;
  const done = run.result ? run.result.laps.length : run.progress ? run.progress.laps_done : 0;
  return `${done} / ${total}`;
}

/** The status cell: status, and while active the phase and what it does now. */
export function describeStatus(run) {
  if (!ACTIVE.includes(run.status)) return run.status;
  const p = run.progress;
  if (!p) return run.status;
  const sim = Number.isFinite(p.sim_time_s) ? `, ${p.sim_time_s.toFixed(0)} s sim` : "";
  return `${run.status}: ${p.phase}${p.detail ? ` (${p.detail})` : ""}${sim}`;
}

/** Share of the laps done (0 … 1) for a progress bar. */
export function progressShare(run) {
  const total = run.spec.laps;
  const done = run.result ? run.result.laps.length : run.progress ? run.progress.laps_done : 0;
  return total > 0 ? Math.min(1, done / total) : 0;
}

function finiteNumber(raw, what) {
  const v = Number(raw);
  if (raw === "" || raw === null || raw === undefined || !Number.isFinite(v)) throw new Error(`${what}: give a number`);
  return v;
}

/**
 * The POST /api/runs body from the form's values (strings as inputs give them). Throws Error with a
 * readable message when a value is not a number; the server checks the ranges (422 in its words).
 * values: {pilot ("teacher" | model id), predictive, speedKind, speedValue, delay, compute, pipelined, laps,
 * track, seed, name, executor, carId}
 */
export function buildRunBody(values) {
  const pilot =
    values.pilot === "teacher" ? { kind: "teacher", predictive: Boolean(values.predictive) } : { kind: "model", model_id: values.pilot };
  const v = finiteNumber(values.speedValue, "speed value");
  const speed =
    values.speedKind === "throttle"
      ? { kind: "throttle", throttle: v }
      : values.speedKind === "teacher_speed"
        ? { kind: "teacher_speed", m_s: v }
        : { kind: "lap_time", target_s: v };
  const spec = {
    pilot,
    speed,
    delay_ms: finiteNumber(values.delay, "delay"),
    compute_ms: String(values.compute).trim() === "" ? null : finiteNumber(values.compute, "compute"),
    pipelined: Boolean(values.pipelined),
    laps: finiteNumber(values.laps, "laps"),
    seed: finiteNumber(values.seed, "seed"),
  };
  const track = String(values.track || "").trim();
  if (track) spec.track = track;
  const name = String(values.name || "").trim();
  if (name) spec.name = name;
  const body = { spec, executor: values.executor };
  if (values.executor === "live") {
    if (!values.carId) throw new Error("a live run needs a connected car: choose one");
    body.car_id = values.carId;
  }
  return body;
}

/** The POST /api/runs/search body from the search form's values (strings as inputs give them). */
export function buildSearchBody(values) {
  const pilot = values.pilot === "teacher" ? { kind: "teacher" } : { kind: "model", model_id: values.pilot };
  const spec = {
    pilot,
    variable: values.variable,
    start: finiteNumber(values.start, "start"),
    step: finiteNumber(values.step, "step"),
    laps_per_step: finiteNumber(values.lapsPerStep, "laps per step"),
    regular_hits: finiteNumber(values.regularHits, "regular hits"),
    final_laps: finiteNumber(values.finalLaps, "final laps"),
    delay_ms: finiteNumber(values.delay, "delay"),
    seed: finiteNumber(values.seed, "seed"),
  };
  if (String(values.limit ?? "").trim() !== "") spec.limit = finiteNumber(values.limit, "limit");
  return { spec };
}

/**
 * The lap-time plot of one or more runs for drawChart: x = flying lap 1 … n, y = lap time (s).
 * series: [{label, laps: [LapResult...]}]. Returns {data, options, marks} where marks lists every point
 * ({series, lap, time, infractions}) for the overlay and the tests.
 */
export function lapPlot(series) {
  const n = Math.max(1, ...series.map((s) => s.laps.length));
  const t = Float64Array.from({ length: n }, (_, i) => i + 1);
  const columns = {};
  const traces = [];
  const marks = [];
  const times = [];
  series.forEach((s, j) => {
    const key = `run${j}`;
    columns[key] = Float64Array.from({ length: n }, (_, i) => (i < s.laps.length ? s.laps[i].lap_time_s : NaN));
    traces.push({ key, label: s.label, colour: RUN_COLOURS[j % RUN_COLOURS.length], dash: [] });
    s.laps.forEach((lap, i) => {
      marks.push({ series: j, lap: i + 1, time: lap.lap_time_s, infractions: lap.infractions, clean: lap.clean });
      times.push(lap.lap_time_s);
    });
  });
  let yMin = 0;
  let yMax = 1;
  if (times.length > 0) {
    const lo = Math.min(...times);
    const hi = Math.max(...times);
    const pad = Math.max((hi - lo) * 0.15, hi * 0.01, 0.05);
    const ticks = niceTicks(lo - pad, hi + pad, 5);
    yMin = ticks.values.length > 1 ? Math.min(ticks.values[0], lo - pad) : lo - pad;
    yMax = ticks.values.length > 1 ? Math.max(ticks.values[ticks.values.length - 1], hi + pad) : hi + pad;
  }
  // Half a lap of margin each side so the first and last markers are not on the frame.
  const options = { t0: 0.5, t1: n + 0.5, yMin, yMax, traces, timeUnit: "lap" };
  return { data: { t, columns }, options, marks };
}

/** "3L" for turn 3, a left turn. */
export function turnName(t) {
  return `${t.turn}${t.direction === "right" ? "R" : "L"}`;
}

/**
 * The per-turn margin table of a run (RunResult.turns, drivelab/core/runs.py TurnSummary): one row per turn,
 * cells as text. Empty for a run without turn events (a real car, an older run). The margin is the closest a
 * body corner came to a track edge (cm, 0 when hit); the excursions are the body centre's, off the centreline.
 */
export function turnMarginRows(result) {
  const turns = result && Array.isArray(result.turns) ? result.turns : [];
  return turns.map((t) => ({
    turn: turnName(t),
    hits: `${t.hits} / ${t.laps}`,
    minMargin: t.min_margin_cm.toFixed(1),
    meanMargin: t.mean_margin_cm.toFixed(1),
    maxInside: t.max_inside_cm.toFixed(1),
    maxOutside: t.max_outside_cm.toFixed(1),
  }));
}

/** The run's closest call for its facts line ("closest turn 3L: 4.2 cm from the edge"), or "" without turns. */
export function describeClosestTurn(result) {
  const turns = result && Array.isArray(result.turns) ? result.turns : [];
  if (turns.length === 0) return "";
  const t = turns.reduce((a, b) => (b.min_margin_cm < a.min_margin_cm ? b : a));
  if (t.hits > 0) return `turn ${turnName(t)}: ${t.hits} of ${t.laps} laps hit`;
  return `closest turn ${turnName(t)}: ${t.min_margin_cm.toFixed(1)} cm from the edge`;
}
