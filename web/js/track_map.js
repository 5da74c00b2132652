// A car card's track map: the track from the car's outline (GET /api/cars/{id}/track), the car's live pose
// (each live frame's header `pose`: x m, y m, yaw rad), the paths of the current and the last two laps (a
// bounded pose history kept here, split at the car's lap events) and the wall hits where they happened
// (infraction events' `position`). North-up with the pose's own axes: x to the right, y up.
//
// A car without an outline (404: a real car's backend does not know its track) gets lap progress instead: a
// ring on which the car goes round once per lap, timed from its lap events.
//
// Drawing happens on animation frames, only when something changed, never per message: the track is drawn
// once into an offscreen canvas and copied; paths, hits and the car are drawn on top. Test hooks on the
// canvas: data-view (track | progress | none), data-car ("x y yaw" in metres as drawn), data-car-seq,
// data-car-px ("px py" on the canvas), data-wall-hits (JSON [[x, y], ...] metres), data-paths (points per
// lap path, oldest first).

export const LAPS_SHOWN = 3; // the lap being driven and the two before it
const MAX_POINTS_PER_LAP = 6000; // 5 min of 20 Hz frames; a longer lap keeps its newest points
const MIN_STEP_M = 0.01; // poses closer than this to the last kept one are not stored
const MAX_HITS = 100;
const PAD_PX = 10;
const LAP_SOURCE_RANK = Object.freeze({ sim: 0, detector: 1, operator: 2 }); // as server/laps.py
const PATH_STYLES = ["#c7d2fe", "#818cf8", "#2563eb"]; // oldest .. current

/** Bounding box {minX, minY, maxX, maxY} of [[x, y], ...]. */
export function boundsOf(points) {
  let minX = Infinity, minY = Infinity, maxX = -Infinity, maxY = -Infinity;
  for (const [x, y] of points) {
    if (x < minX) minX = x;
    if (x > maxX) maxX = x;
    if (y < minY) minY = y;
    if (y > maxY) maxY = y;
  }
  return { minX, minY, maxX, maxY };
}

/** The two edges of a closed centreline of the given width: its points ± width/2 along each point's normal. */
export function trackEdges(centreline, width) {
  const n = centreline.length;
  const left = [];
  const right = [];
  for (let i = 0; i < n; i++) {
    const [px, py] = centreline[(i - 1 + n) % n];
    const [nx, ny] = centreline[(i + 1) % n];
    const tx = nx - px;
    const ty = ny - py;
    const len = Math.hypot(tx, ty) || 1;
    const ox = (-ty / len) * (width / 2); // left normal of the driving direction
    const oy = (tx / len) * (width / 2);
    const [x, y] = centreline[i];
    left.push([x + ox, y + oy]);
    right.push([x - ox, y - oy]);
  }
  return { left, right };
}

/** The start line: across the track at the centreline's first point, perpendicular to it. */
export function startLine(centreline, width) {
  const { left, right } = trackEdges([centreline[centreline.length - 1], centreline[0], centreline[1]], width);
  return [left[1], right[1]];
}

/**
 * Scale and offset that fit `bounds` into a w × h canvas (pad px margin), north-up: px = ox + x·scale,
 * py = oy − y·scale (the same scale on both axes).
 */
export function fitView(bounds, w, h, pad = PAD_PX) {
  const spanX = Math.max(bounds.maxX - bounds.minX, 1e-6);
  const spanY = Math.max(bounds.maxY - bounds.minY, 1e-6);
  const scale = Math.max(1e-6, Math.min((w - 2 * pad) / spanX, (h - 2 * pad) / spanY));
  const ox = w / 2 - ((bounds.minX + bounds.maxX) / 2) * scale;
  const oy = h / 2 + ((bounds.minY + bounds.maxY) / 2) * scale;
  return { scale, ox, oy, toPx: (x, y) => [ox + x * scale, oy - y * scale] };
}

/** A lap's path: flat [x0, y0, x1, y1, ...] with its capture times, bounded. */
class Path {
  constructor(id) {
    this.id = id;
    this.xy = [];
    this.t = [];
  }

  push(x, y, t) {
    const n = this.xy.length;
    if (n >= 2 && Math.hypot(x - this.xy[n - 2], y - this.xy[n - 1]) < MIN_STEP_M) return;
    this.xy.push(x, y);
    this.t.push(t);
    if (this.t.length > MAX_POINTS_PER_LAP) {
      this.xy.splice(0, 2);
      this.t.shift();
    }
  }

  get points() {
    return this.t.length;
  }

  /** Move the points captured after time `t` to a new path (a lap event may overtake frames before it). */
  splitAfter(t, id) {
    const next = new Path(id);
    if (typeof t !== "number") return next;
    let i = this.t.length;
    while (i > 0 && this.t[i - 1] > t) i -= 1;
    next.xy = this.xy.splice(2 * i);
    next.t = this.t.splice(i);
    return next;
  }
}

export class TrackMap {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {HTMLElement} caption  a line under the map saying what it shows
   */
  constructor(canvas, caption, { requestFrame = (fn) => requestAnimationFrame(fn) } = {}) {
    this.canvas = canvas;
    this.caption = caption;
    this.requestFrame = requestFrame;
    this.outline = null;
    this.edges = null;
    this.view = "none";
    this.lapSource = null;
    this.scheduled = false;
    this.background = null;
    this.backgroundKey = "";
    this.canvas.dataset.view = "none";
    this.reset();
  }

  /** Forget the pose history (a new car process: its seqs and clock start again). */
  reset() {
    this.nextPathId = 1;
    this.paths = [new Path(0)];
    this.pose = null;
    this.lastLapTime = null; // car clock of the last crossing (progress view)
    this.lastLapDuration = null;
    this.lapNumber = null;
    this.lastCapture = null;
    this.hits = [];
    this.schedule();
  }

  /** The car's TrackOutline: draw the track. */
  setOutline(outline) {
    this.outline = outline;
    const { left, right } = trackEdges(outline.centreline, outline.width_m);
    this.edges = { left, right, bounds: boundsOf([...left, ...right]) };
    this.view = "track";
    this.backgroundKey = "";
    this.caption.textContent =
      `${outline.name}: ${outline.width_m.toFixed(2)} m wide · the car (▲) and its last ${LAPS_SHOWN} laps, wall hits ✕`;
    this.schedule();
  }

  /** No outline for this car: show lap progress from its lap events, and say why. */
  setNoOutline(why) {
    this.outline = null;
    this.edges = null;
    this.view = "progress";
    this.backgroundKey = "";
    this.noOutlineWhy = why;
    this.caption.textContent = `No track map: ${why}. Lap progress from the car's lap events instead.`;
    this.schedule();
  }

  /** A live frame's header. */
  frame(header) {
    if (typeof header.capture_time === "number") this.lastCapture = header.capture_time;
    const pose = header.pose;
    if (Array.isArray(pose) && pose.length === 3 && pose.every(Number.isFinite)) {
      this.pose = { x: pose[0], y: pose[1], yaw: pose[2], seq: header.seq };
      this.current.push(pose[0], pose[1], header.capture_time);
    }
    this.schedule();
  }

  get current() {
    return this.paths[this.paths.length - 1];
  }

  /** A session event of the car: laps split the path, infractions are marked. */
  event(ev) {
    if (ev.kind === "lap") this.lap(ev);
    else if (ev.kind === "infraction") {
      const pos = Array.isArray(ev.position) ? ev.position : null;
      this.hits.push({ x: pos ? pos[0] : null, y: pos ? pos[1] : null, time: ev.time, path: this.current.id });
      if (this.hits.length > MAX_HITS) this.hits.shift();
      this.schedule();
    }
  }

  lap(ev) {
    // One source splits laps (as the server's table does): the best one seen so far.
    const rank = LAP_SOURCE_RANK[ev.source] ?? 9;
    if (this.lapSource === null || rank < LAP_SOURCE_RANK[this.lapSource]) this.lapSource = ev.source;
    if (ev.source !== this.lapSource) return;
    if (typeof ev.lap_time_s === "number") this.lastLapDuration = ev.lap_time_s;
    else if (typeof ev.time === "number" && typeof this.lastLapTime === "number") {
      this.lastLapDuration = ev.time - this.lastLapTime;
    }
    if (typeof ev.time === "number") this.lastLapTime = ev.time;
    if (Number.isInteger(ev.lap)) this.lapNumber = ev.lap;
    const next = this.current.splitAfter(ev.time, this.nextPathId++);
    this.paths.push(next);
    while (this.paths.length > LAPS_SHOWN) this.paths.shift();
    const oldest = this.paths[0].id;
    this.hits = this.hits.filter((h) => h.path >= oldest);
    this.schedule();
  }

  schedule() {
    if (this.scheduled) return;
    this.scheduled = true;
    this.requestFrame(() => {
      this.scheduled = false;
      this.draw();
    });
  }

  /** Size the canvas to its box (device pixels) and return its 2-D context in CSS pixels. */
  context() {
    const c = this.canvas;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round((c.clientWidth || c.width) * dpr));
    const h = Math.max(1, Math.round((c.clientHeight || c.height) * dpr));
    if (c.width !== w || c.height !== h) {
      c.width = w;
      c.height = h;
    }
    const ctx = c.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w: w / dpr, h: h / dpr, dpr };
  }

  draw() {
    const { ctx, w, h, dpr } = this.context();
    ctx.clearRect(0, 0, w, h);
    this.canvas.dataset.view = this.view;
    if (this.view === "track") this.drawTrack(ctx, w, h, dpr);
    else if (this.view === "progress") this.drawProgress(ctx, w, h);
    this.canvas.dataset.paths = this.paths.map((p) => p.points).join(" ");
    this.canvas.dataset.wallHits = JSON.stringify(
      this.hits.filter((hit) => hit.x !== null).map((hit) => [hit.x, hit.y]),
    );
  }

  drawTrack(ctx, w, h, dpr) {
    const { left, right, bounds } = this.edges;
    const view = fitView(bounds, w, h);
    const key = `${w}x${h}@${dpr}`;
    if (this.backgroundKey !== key) {
      this.background = this.renderBackground(view, left, right, w, h, dpr);
      this.backgroundKey = key;
    }
    ctx.drawImage(this.background, 0, 0, w, h);

    // Lap paths, oldest faintest.
    ctx.lineJoin = "round";
    this.paths.forEach((path, i) => {
      if (path.points < 2) return;
      ctx.strokeStyle = PATH_STYLES[PATH_STYLES.length - this.paths.length + i];
      ctx.lineWidth = i === this.paths.length - 1 ? 2 : 1.5;
      ctx.beginPath();
      for (let k = 0; k < path.xy.length; k += 2) {
        const [px, py] = view.toPx(path.xy[k], path.xy[k + 1]);
        if (k === 0) ctx.moveTo(px, py);
        else ctx.lineTo(px, py);
      }
      ctx.stroke();
    });

    // Wall hits where they happened.
    ctx.strokeStyle = "#dc2626";
    ctx.lineWidth = 2.5;
    for (const hit of this.hits) {
      if (hit.x === null) continue;
      const [px, py] = view.toPx(hit.x, hit.y);
      ctx.beginPath();
      ctx.moveTo(px - 5, py - 5);
      ctx.lineTo(px + 5, py + 5);
      ctx.moveTo(px + 5, py - 5);
      ctx.lineTo(px - 5, py + 5);
      ctx.stroke();
    }

    // The car: a triangle pointing along its heading (yaw from +x, counter-clockwise; canvas y is down).
    const pose = this.pose;
    if (pose) {
      const [px, py] = view.toPx(pose.x, pose.y);
      const c = Math.cos(pose.yaw);
      const s = -Math.sin(pose.yaw);
      const tip = 9;
      const back = 5;
      ctx.fillStyle = "#111827";
      ctx.beginPath();
      ctx.moveTo(px + c * tip, py + s * tip);
      ctx.lineTo(px - c * back - s * back, py - s * back + c * back);
      ctx.lineTo(px - c * back + s * back, py - s * back - c * back);
      ctx.closePath();
      ctx.fill();
      this.canvas.dataset.car = `${pose.x.toFixed(3)} ${pose.y.toFixed(3)} ${pose.yaw.toFixed(3)}`;
      this.canvas.dataset.carSeq = String(pose.seq);
      this.canvas.dataset.carPx = `${px.toFixed(1)} ${py.toFixed(1)}`;
    }
  }

  /** The track surface, its edges and the start line, drawn once per canvas size. */
  renderBackground(view, left, right, w, h, dpr) {
    const bg = document.createElement("canvas");
    bg.width = Math.round(w * dpr);
    bg.height = Math.round(h * dpr);
    const ctx = bg.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const ring = (points) => {
      points.forEach(([x, y], i) => {
        const [px, py] = view.toPx(x, y);
        if (i === 0) ctx.moveTo(px, py);
        else ctx.lineTo(px, py);
      });
      ctx.closePath();
    };
    ctx.fillStyle = "#e5e7eb";
    ctx.beginPath();
    ring(left);
    ring([...right].reverse());
    ctx.fill("evenodd");
    ctx.strokeStyle = "#374151";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ring(left);
    ctx.stroke();
    ctx.beginPath();
    ring(right);
    ctx.stroke();
    const [a, b] = startLine(this.outline.centreline, this.outline.width_m);
    const [ax, ay] = view.toPx(a[0], a[1]);
    const [bx, by] = view.toPx(b[0], b[1]);
    ctx.strokeStyle = "#16a34a";
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.moveTo(ax, ay);
    ctx.lineTo(bx, by);
    ctx.stroke();
    return bg;
  }

  /** The fraction of a lap driven since the last crossing, from the last lap's duration (null: unknown). */
  progress() {
    if (typeof this.lastLapTime !== "number" || typeof this.lastCapture !== "number") return null;
    if (!(this.lastLapDuration > 0)) return null;
    return ((this.lastCapture - this.lastLapTime) / this.lastLapDuration) % 1;
  }

  drawProgress(ctx, w, h) {
    const r = Math.max(10, Math.min(w, h) / 2 - 18);
    const cx = w / 2;
    const cy = h / 2;
    ctx.strokeStyle = "#d1d5db";
    ctx.lineWidth = 10;
    ctx.beginPath();
    ctx.arc(cx, cy, r, 0, 2 * Math.PI);
    ctx.stroke();
    const at = (f) => -Math.PI / 2 + 2 * Math.PI * f; // the start line at the top, clockwise
    ctx.strokeStyle = "#16a34a";
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.moveTo(cx, cy - r - 9);
    ctx.lineTo(cx, cy - r + 9);
    ctx.stroke();
    const f = this.progress();
    ctx.fillStyle = "#374151";
    ctx.font = "13px system-ui, sans-serif";
    ctx.textAlign = "center";
    const lap = this.lapNumber === null ? "no lap event yet" : `lap ${this.lapNumber + 1}`;
    ctx.fillText(lap, cx, cy - 4);
    if (f === null) {
      ctx.fillText("progress after two crossings", cx, cy + 14);
      this.canvas.dataset.progress = "";
      return;
    }
    ctx.fillText(`${Math.round(f * 100)} % of ${this.lastLapDuration.toFixed(2)} s`, cx, cy + 14);
    ctx.strokeStyle = "#2563eb";
    ctx.lineWidth = 10;
    ctx.beginPath();
    ctx.arc(cx, cy, r, at(0), at(f));
    ctx.stroke();
    ctx.fillStyle = "#dc2626";
    for (const hit of this.hits) {
      if (typeof hit.time !== "number" || hit.time < this.lastLapTime) continue;
      const a = at(((hit.time - this.lastLapTime) / this.lastLapDuration) % 1);
      ctx.fillRect(cx + Math.cos(a) * r - 3, cy + Math.sin(a) * r - 3, 6, 6);
    }
    this.canvas.dataset.progress = f.toFixed(3);
  }
}
