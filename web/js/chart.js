// Steering / throttle traces on a canvas with a time axis (s), a value axis and a legend: one drawing
// function (drawChart) shared by the live 10 s chart of each car card and the session scrubber's timeline.

export const CHART_SECONDS = 10;

/** The traces, in drawing order; the legend is built from this list too. */
export const TRACES = Object.freeze([
  { key: "steering", label: "applied steering", colour: "#2563eb", dash: [] },
  { key: "pilot_steering", label: "pilot steering", colour: "#ea580c", dash: [] },
  { key: "label", label: "label", colour: "#16a34a", dash: [4, 3] },
  { key: "throttle", label: "applied throttle", colour: "#6b7280", dash: [] },
]);

const MARGIN = Object.freeze({ left: 34, right: 8, top: 6, bottom: 18 });
const AXIS_FONT = "10px system-ui, sans-serif";

/**
 * Round tick values covering [min, max] with a step of 1, 2 or 5 × 10^k, at most about maxTicks of them.
 * @returns {{values: number[], step: number}}
 */
export function niceTicks(min, max, maxTicks = 6) {
  if (!Number.isFinite(min) || !Number.isFinite(max) || max <= min || maxTicks < 1) return { values: [], step: 0 };
  const rough = (max - min) / maxTicks;
  const power = 10 ** Math.floor(Math.log10(rough));
  const step = [1, 2, 5, 10].map((m) => m * power).find((s) => s >= rough - 1e-12 * power) || 10 * power;
  const values = [];
  for (let v = Math.ceil(min / step - 1e-9) * step; v <= max + step * 1e-9; v += step) {
    values.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  }
  return { values, step };
}

/** A tick value with the decimals its step needs and no trailing zeros ("0.5", "-10", "1", "0.25"); never "-0". */
export function formatTick(value, step) {
  const digits = step > 0 && step < 1 ? Math.min(6, Math.ceil(-Math.log10(step) - 1e-9) + 1) : 0;
  const rounded = Number(value.toFixed(digits));
  return String(rounded === 0 ? 0 : rounded);
}

/** First index i with t[i] >= value in an ascending array (t.length when none). */
export function lowerBound(t, value, lo = 0, hi = t.length) {
  while (lo < hi) {
    const mid = (lo + hi) >>> 1;
    if (t[mid] < value) lo = mid + 1;
    else hi = mid;
  }
  return lo;
}

/**
 * The polylines to draw for values v over ascending times t within [t0, t1] on `columns` pixel columns.
 * Up to 2 points per column are drawn as they are; beyond that each column keeps its first, lowest,
 * highest and last value (in index order), so peaks survive decimation. Non-finite values (unknown)
 * break the line. Returns [[t, v], ...] polylines.
 */
export function decimate(t, v, t0, t1, columns) {
  const start = Math.max(0, lowerBound(t, t0) - 1);
  const stop = Math.min(t.length, lowerBound(t, t1) + 1);
  const lines = [];
  let line = [];
  const flush = () => {
    if (line.length > 0) lines.push(line);
    line = [];
  };
  if (stop - start <= 2 * columns) {
    for (let i = start; i < stop; i++) {
      if (Number.isFinite(v[i])) line.push([t[i], v[i]]);
      else flush();
    }
    flush();
    return lines;
  }
  const width = (t1 - t0) / columns;
  let col = null;
  let picks = []; // indexes of first, min, max, last in the current column
  const emit = () => {
    const unique = [...new Set(picks)].sort((a, b) => a - b);
    for (const i of unique) line.push([t[i], v[i]]);
    picks = [];
  };
  let first = -1;
  let lo = -1;
  let hi = -1;
  let last = -1;
  for (let i = start; i < stop; i++) {
    if (!Number.isFinite(v[i])) {
      if (first >= 0) {
        picks = [first, lo, hi, last];
        emit();
      }
      first = -1;
      flush();
      continue;
    }
    const c = Math.floor((t[i] - t0) / width);
    if (c !== col && first >= 0) {
      picks = [first, lo, hi, last];
      emit();
      first = -1;
    }
    col = c;
    if (first < 0) {
      first = lo = hi = i;
    } else {
      if (v[i] < v[lo]) lo = i;
      if (v[i] > v[hi]) hi = i;
    }
    last = i;
  }
  if (first >= 0) {
    picks = [first, lo, hi, last];
    emit();
  }
  flush();
  return lines;
}

/** Size the canvas's backing store to its CSS size × devicePixelRatio; returns the CSS size. */
function fitCanvas(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const width = canvas.clientWidth || canvas.width;
  const height = canvas.clientHeight || canvas.height;
  if (canvas.width !== Math.round(width * ratio) || canvas.height !== Math.round(height * ratio)) {
    canvas.width = Math.round(width * ratio);
    canvas.height = Math.round(height * ratio);
  }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  return { ctx, width, height };
}

/**
 * Draw traces with axes on a canvas.
 *
 * data: {t: ArrayLike<number> (seconds, ascending), columns: {key: ArrayLike<number>}} (NaN = unknown)
 * options: t0, t1 (the time window, s); yMin, yMax (default [-1, 1]); traces (default TRACES);
 *   timeUnit (axis title, default "s"); underlay(ctx, layout) and overlay(ctx, layout) for extra marks
 *   under and over the traces.
 * Returns the layout {left, top, plotWidth, plotHeight, width, height, x(t), y(v), timeAt(px)}. The tick
 * labels drawn are also left on the canvas as data-x-ticks / data-y-ticks (space separated), so a test can
 * read what the axes say.
 */
export function drawChart(canvas, data, options) {
  const { t0, t1, yMin = -1, yMax = 1, traces = TRACES, timeUnit = "s", underlay, overlay } = options;
  const { ctx, width, height } = fitCanvas(canvas);
  const left = MARGIN.left;
  const top = MARGIN.top;
  const plotWidth = Math.max(1, width - MARGIN.left - MARGIN.right);
  const plotHeight = Math.max(1, height - MARGIN.top - MARGIN.bottom);
  const span = t1 > t0 ? t1 - t0 : 1;
  const layout = {
    left,
    top,
    plotWidth,
    plotHeight,
    width,
    height,
    x: (t) => left + ((t - t0) / span) * plotWidth,
    y: (v) => top + ((yMax - v) / (yMax - yMin)) * plotHeight,
    timeAt: (px) => t0 + ((px - left) / plotWidth) * span,
  };
  ctx.clearRect(0, 0, width, height);
  ctx.font = AXIS_FONT;
  ctx.lineWidth = 1;
  ctx.setLineDash([]);

  // Value axis: grid lines and labels.
  const yTicks = niceTicks(yMin, yMax, Math.max(2, Math.min(8, Math.floor(plotHeight / 18))));
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (const v of yTicks.values) {
    const y = Math.round(layout.y(v)) + 0.5;
    ctx.strokeStyle = v === 0 ? "#9ca3af" : "#e5e7eb";
    ctx.beginPath();
    ctx.moveTo(left, y);
    ctx.lineTo(left + plotWidth, y);
    ctx.stroke();
    ctx.fillStyle = "#4b5563";
    ctx.fillText(formatTick(v, yTicks.step), left - 4, y);
  }

  // Time axis: ticks and labels, with the unit at the right end.
  const xTicks = niceTicks(t0, t1, Math.max(2, Math.min(12, Math.floor(plotWidth / 60))));
  const axisY = top + plotHeight + 0.5;
  ctx.strokeStyle = "#6b7280";
  ctx.beginPath();
  ctx.moveTo(left, axisY);
  ctx.lineTo(left + plotWidth, axisY);
  ctx.moveTo(left + 0.5, top);
  ctx.lineTo(left + 0.5, top + plotHeight);
  ctx.stroke();
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  ctx.fillStyle = "#4b5563";
  const xLabels = [];
  let unitDrawn = false;
  for (const t of xTicks.values) {
    const x = Math.round(layout.x(t)) + 0.5;
    ctx.beginPath();
    ctx.moveTo(x, axisY);
    ctx.lineTo(x, axisY + 3);
    ctx.stroke();
    const label = formatTick(t, xTicks.step);
    xLabels.push(label);
    if (x < left + plotWidth - 24) {
      ctx.fillText(label, x, axisY + 4);
    } else {
      // A tick at the right end carries the unit ("0 s"), right-aligned so it stays on the canvas.
      ctx.textAlign = "right";
      ctx.fillText(`${label} ${timeUnit}`, left + plotWidth, axisY + 4);
      ctx.textAlign = "center";
      unitDrawn = true;
    }
  }
  if (!unitDrawn) {
    ctx.textAlign = "right";
    ctx.fillText(timeUnit, left + plotWidth, axisY + 4);
  }
  canvas.dataset.xTicks = xLabels.join(" ");
  canvas.dataset.yTicks = yTicks.values.map((v) => formatTick(v, yTicks.step)).join(" ");
  canvas.dataset.timeUnit = timeUnit;

  ctx.save();
  ctx.beginPath();
  ctx.rect(left, top, plotWidth, plotHeight);
  ctx.clip();
  if (underlay) underlay(ctx, layout);
  ctx.lineWidth = 1.5;
  for (const trace of traces) {
    const values = data.columns[trace.key];
    if (!values) continue;
    ctx.strokeStyle = trace.colour;
    ctx.setLineDash(trace.dash);
    ctx.beginPath();
    for (const line of decimate(data.t, values, t0, t1, Math.ceil(plotWidth))) {
      line.forEach(([t, v], i) => (i === 0 ? ctx.moveTo(layout.x(t), layout.y(v)) : ctx.lineTo(layout.x(t), layout.y(v))));
    }
    ctx.stroke();
  }
  ctx.setLineDash([]);
  if (overlay) overlay(ctx, layout);
  ctx.restore();
  return layout;
}

/** Fill a legend element with one key per trace (colour and dash from TRACES). */
export function renderLegend(container, traces = TRACES) {
  container.replaceChildren();
  for (const trace of traces) {
    const key = document.createElement("span");
    key.className = "key";
    key.dataset.trace = trace.key;
    const swatch = document.createElement("span");
    swatch.className = "key-swatch";
    swatch.style.background = trace.dash.length
      ? `repeating-linear-gradient(90deg, ${trace.colour} 0 ${trace.dash[0]}px, transparent ${trace.dash[0]}px ${trace.dash[0] + trace.dash[1]}px)`
      : trace.colour;
    key.append(swatch, document.createTextNode(trace.label));
    container.append(key);
  }
}

/** The live chart of a car card: the last `seconds` of the car's frames, by their capture times. */
export class RollingChart {
  constructor(canvas, { seconds = CHART_SECONDS } = {}) {
    this.canvas = canvas;
    this.seconds = seconds;
    this.samples = []; // {t (s, car clock), steering, pilot_steering, label, throttle}
    this.drawPending = false;
  }

  /** Forget every sample (a restarted car: its frames and clock start again). */
  clear() {
    this.samples = [];
    this.draw();
  }

  /** Add one telemetry sample at capture time tS (seconds, car clock); values may be null when unknown. */
  push(sample, tS) {
    this.samples.push({ ...sample, t: tS });
    const cutoff = tS - this.seconds;
    while (this.samples.length > 0 && this.samples[0].t < cutoff) this.samples.shift();
    if (!this.drawPending) {
      this.drawPending = true;
      requestAnimationFrame(() => {
        this.drawPending = false;
        this.draw();
      });
    }
  }

  draw() {
    const n = this.samples.length;
    const tEnd = n > 0 ? this.samples[n - 1].t : 0;
    // Times relative to the newest frame: the axis reads -10 … 0 s.
    const t = Float64Array.from(this.samples, (s) => s.t - tEnd);
    const columns = {};
    for (const trace of TRACES) {
      columns[trace.key] = Float64Array.from(this.samples, (s) =>
        typeof s[trace.key] === "number" ? s[trace.key] : NaN,
      );
    }
    drawChart(this.canvas, { t, columns }, { t0: -this.seconds, t1: 0 });
  }
}
