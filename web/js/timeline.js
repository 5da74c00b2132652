// Pure helpers of the session scrubber: frame times from capture times, deleted runs, selections, and
// placing events on the timeline. No DOM here (tests/browser/test_web_modules.py runs them in chromium).

import { lowerBound } from "./chart.js";

/**
 * Seconds since the session's first frame, from capture times (never from frame indexes).
 *
 * Within one segment (one car boot) a frame's time is its capture_time minus the segment's first; a new
 * segment (the car restarted: a new monotonic clock) starts where the wall clock says it did
 * (wall_time − the session's first wall_time), and never before the previous frame. Feed frames in
 * index order.
 */
export class FrameClock {
  constructor() {
    this.segment = undefined;
    this.segmentStartCapture = 0;
    this.segmentStartT = 0;
    this.firstWall = null;
    this.lastT = 0;
  }

  /** The time of the next frame (index order); frame: {segment, capture_time, wall_time}. */
  next(frame) {
    if (this.firstWall === null) {
      this.firstWall = frame.wall_time;
      this.segment = frame.segment;
      this.segmentStartCapture = frame.capture_time;
      this.segmentStartT = 0;
    } else if (frame.segment !== this.segment) {
      this.segment = frame.segment;
      this.segmentStartCapture = frame.capture_time;
      this.segmentStartT = Math.max(this.lastT, frame.wall_time - this.firstWall);
    }
    const t = Math.max(this.lastT, this.segmentStartT + (frame.capture_time - this.segmentStartCapture));
    this.lastT = t;
    return t;
  }
}

/** [start, stop) runs of set flags in deleted[0..n). */
export function runsOf(flags, n = flags.length) {
  const runs = [];
  let start = -1;
  for (let i = 0; i < n; i++) {
    if (flags[i] && start < 0) start = i;
    else if (!flags[i] && start >= 0) {
      runs.push([start, i]);
      start = -1;
    }
  }
  if (start >= 0) runs.push([start, n]);
  return runs;
}

/** The [start, stop) index range covering frames a and b (both included, any order). */
export function selectionRange(a, b) {
  return [Math.min(a, b), Math.max(a, b) + 1];
}

/** The frame nearest to time `time` among the first n of ascending times t (-1 when n is 0). */
export function nearestIndex(t, time, n = t.length) {
  if (n === 0) return -1;
  const i = lowerBound(t, time, 0, n);
  if (i >= n) return n - 1;
  if (i === 0) return 0;
  return time - t[i - 1] <= t[i] - time ? i - 1 : i;
}

/**
 * The frame index of each event: by (segment, seq) when the frames have it, else by seq alone (first
 * frame with that seq); null when its frame is unknown. frames: {segment: [], seq: []}, n frames.
 */
export function eventFrameIndexes(events, frames, n) {
  const bySegmentSeq = new Map();
  const bySeq = new Map();
  for (let i = 0; i < n; i++) {
    bySegmentSeq.set(`${frames.segment[i]}\u0000${frames.seq[i]}`, i);
    if (!bySeq.has(frames.seq[i])) bySeq.set(frames.seq[i], i);
  }
  return events.map((ev) => {
    if (!Number.isInteger(ev.seq)) return null;
    const exact = bySegmentSeq.get(`${ev.segment}\u0000${ev.seq}`);
    if (exact !== undefined) return exact;
    const any = bySeq.get(ev.seq);
    return any === undefined ? null : any;
  });
}

/** "12.35 s" (two decimals below 100 s, one below 1000 s, none above). */
export function formatSeconds(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "–";
  const digits = Math.abs(seconds) < 100 ? 2 : Math.abs(seconds) < 1000 ? 1 : 0;
  return `${seconds.toFixed(digits)} s`;
}
