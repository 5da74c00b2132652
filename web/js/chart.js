// A small rolling line chart of steering (applied, pilot, label) and applied throttle, on a canvas.

export const CHART_SECONDS = 10;

const SERIES = Object.freeze([
  { key: "steering", colour: "#2563eb", dash: [] },
  { key: "pilot_steering", colour: "#ea580c", dash: [] },
  { key: "label", colour: "#16a34a", dash: [4, 3] },
  { key: "throttle", colour: "#6b7280", dash: [] },
]);

export class RollingChart {
  constructor(canvas, { seconds = CHART_SECONDS } = {}) {
    this.canvas = canvas;
    this.seconds = seconds;
    this.samples = []; // {t (ms), steering, pilot_steering, label, throttle}
    this.drawPending = false;
  }

  /** Forget every sample (a restarted car: its frames start again from seq 1). */
  clear() {
    this.samples = [];
    this.draw();
  }

  /** Add one telemetry sample; values may be null when unknown. */
  push(sample, tMs = performance.now()) {
    this.samples.push({ t: tMs, ...sample });
    const cutoff = tMs - this.seconds * 1000;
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
    const canvas = this.canvas;
    const ratio = window.devicePixelRatio || 1;
    const width = canvas.clientWidth || canvas.width;
    const height = canvas.clientHeight || canvas.height;
    if (canvas.width !== Math.round(width * ratio) || canvas.height !== Math.round(height * ratio)) {
      canvas.width = Math.round(width * ratio);
      canvas.height = Math.round(height * ratio);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    ctx.clearRect(0, 0, width, height);

    // Grid: -1, 0, +1.
    ctx.strokeStyle = "#e5e7eb";
    ctx.lineWidth = 1;
    ctx.setLineDash([]);
    for (const v of [-1, 0, 1]) {
      const y = ((1 - v) / 2) * (height - 8) + 4;
      ctx.beginPath();
      ctx.moveTo(0, y);
      ctx.lineTo(width, y);
      ctx.stroke();
    }
    if (this.samples.length < 2) return;
    const tEnd = this.samples[this.samples.length - 1].t;
    const x = (t) => width - ((tEnd - t) / (this.seconds * 1000)) * width;
    const y = (v) => ((1 - v) / 2) * (height - 8) + 4;

    ctx.lineWidth = 1.5;
    for (const series of SERIES) {
      ctx.strokeStyle = series.colour;
      ctx.setLineDash(series.dash);
      ctx.beginPath();
      let penDown = false;
      for (const s of this.samples) {
        const v = s[series.key];
        if (typeof v !== "number" || !Number.isFinite(v)) {
          penDown = false;
          continue;
        }
        if (penDown) ctx.lineTo(x(s.t), y(v));
        else ctx.moveTo(x(s.t), y(v));
        penDown = true;
      }
      ctx.stroke();
    }
  }
}
