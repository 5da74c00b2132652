"""The chart, timeline and session-list helpers in chromium: ticks, decimation, axes drawn on a canvas,
frame times from capture times, deleted runs, event placement, the REC badge's clock, metadata text."""

from __future__ import annotations

from typing import Any

import pytest

pytestmark = pytest.mark.browser


def test_nice_ticks_and_their_labels(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { niceTicks, formatTick } = await import('/js/chart.js');
          const labels = (a, b, n) => {
            const t = niceTicks(a, b, n);
            return t.values.map((v) => formatTick(v, t.step));
          };
          return [labels(-1, 1, 5), labels(-10, 0, 6), labels(0, 2900, 10), labels(0.3, 1.1, 4),
                  labels(1, 1, 5)];
        }"""
    )
    assert out[0] == ["-1", "-0.5", "0", "0.5", "1"]
    assert out[1] == ["-10", "-8", "-6", "-4", "-2", "0"]
    assert out[2] == [str(v) for v in range(0, 2901, 500)]
    assert out[3] == ["0.4", "0.6", "0.8", "1"]
    assert out[4] == []  # an empty range has no ticks


def test_decimation_keeps_peaks_and_bounds_the_points(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { decimate } = await import('/js/chart.js');
          const n = 58000;
          const t = Float64Array.from({ length: n }, (_, i) => i * 0.05);
          const v = Float64Array.from({ length: n }, (_, i) => Math.sin(i / 50) * 0.5);
          v[31234] = 0.99; v[40000] = -0.97; v[100] = NaN;
          const lines = decimate(t, v, 0, t[n - 1], 1000);
          const points = lines.flat();
          const values = points.map((p) => p[1]);
          const small = decimate(Float64Array.of(0, 1, 2), Float64Array.of(0.1, NaN, 0.3), 0, 2, 100);
          return { lines: lines.length, points: points.length,
                   max: Math.max(...values), min: Math.min(...values),
                   sorted: points.every((p, i) => i === 0 || p[0] >= points[i - 1][0]), small };
        }"""
    )
    assert out["points"] <= 4 * 1000 + 8 and out["points"] > 1000
    assert out["max"] == pytest.approx(0.99) and out["min"] == pytest.approx(-0.97)
    assert out["sorted"] and out["lines"] == 2  # the unknown value breaks the line once
    assert out["small"] == [[[0, 0.1]], [[2, 0.3]]]


def test_draw_chart_draws_axes_with_labels_and_the_traces(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { drawChart, TRACES } = await import('/js/chart.js');
          const canvas = document.createElement('canvas');
          canvas.style.width = '400px'; canvas.style.height = '150px';
          document.body.append(canvas);
          const t = Float64Array.from({ length: 101 }, (_, i) => i * 0.1);  // 0 .. 10 s
          const ones = new Float64Array(101).fill(1);
          const none = new Float64Array(101).fill(NaN);
          const layout = drawChart(canvas, { t, columns: { steering: ones, pilot_steering: none, label: none,
            throttle: none } }, { t0: 0, t1: 10 });
          const ctx = canvas.getContext('2d');
          const ratio = window.devicePixelRatio || 1;
          const inked = (x0, y0, w, h) => {
            const d = ctx.getImageData(x0 * ratio, y0 * ratio, w * ratio, h * ratio).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n;
          };
          const px = (x, y) =>
            Array.from(ctx.getImageData(Math.round(x * ratio), Math.round(y * ratio), 1, 1).data);
          return { x: canvas.dataset.xTicks, y: canvas.dataset.yTicks, unit: canvas.dataset.timeUnit,
                   leftMargin: inked(0, 0, layout.left - 2, layout.height),
                   bottomMargin: inked(layout.left, layout.top + layout.plotHeight + 4, layout.plotWidth, 10),
                   trace: px(layout.x(5), layout.y(1)), colour: TRACES[0].colour,
                   empty: inked(layout.left + 5, layout.y(-0.75) - 2, layout.plotWidth - 10, 4) };
        }"""
    )
    assert out["x"] == "0 2 4 6 8 10" and out["y"] == "-1 -0.5 0 0.5 1" and out["unit"] == "s"
    assert out["leftMargin"] > 50, "no value-axis labels were drawn"
    assert out["bottomMargin"] > 50, "no time-axis labels were drawn"
    r, g, b, a = out["trace"]
    assert a > 0 and (r, g, b) != (0, 0, 0) and b > r, "the steering trace (blue) is missing at v=1"
    assert out["empty"] == 0, "something was drawn where no trace is"


def test_legend_lists_every_trace(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { renderLegend, TRACES } = await import('/js/chart.js');
          const div = document.createElement('div');
          renderLegend(div);
          return { text: [...div.children].map((c) => c.textContent), n: TRACES.length };
        }"""
    )
    assert out["text"] == ["applied steering", "pilot steering", "label", "applied throttle"]


def test_frame_times_come_from_capture_times_across_car_restarts(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { FrameClock } = await import('/js/timeline.js');
          const clock = new FrameClock();
          const frames = [
            { segment: 'a', capture_time: 100.0, wall_time: 5000.0 },
            { segment: 'a', capture_time: 100.04, wall_time: 5000.04 },  // 25 Hz, not 20: times, not indexes
            { segment: 'a', capture_time: 100.08, wall_time: 5000.08 },
            { segment: 'b', capture_time: 2.0, wall_time: 5010.0 },  // restarted car: new clock, 10 s later
            { segment: 'b', capture_time: 2.05, wall_time: 5010.05 },
            { segment: 'c', capture_time: 0.0, wall_time: 5000.0 },  // a wall clock that went back
          ];
          return frames.map((f) => clock.next(f));
        }"""
    )
    assert out == pytest.approx([0.0, 0.04, 0.08, 10.0, 10.05, 10.05])


def test_runs_selection_nearest_and_event_placement(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const tl = await import('/js/timeline.js');
          const flags = Uint8Array.of(0, 1, 1, 0, 1, 0, 0, 1, 1);
          const t = Float64Array.of(0, 0.05, 0.1, 0.2, 0.25);
          const frames = { segment: ['a', 'a', 'b', 'b'], seq: [7, 8, 7, 9] };
          const events = [{ seq: 7, segment: 'b' }, { seq: 8, segment: 'zz' }, { seq: 9 }, { seq: 99 }, {}];
          return { runs: tl.runsOf(flags), sel: [tl.selectionRange(5, 2), tl.selectionRange(3, 3)],
                   near: [0.07, 0.08, -1, 9, 0.2].map((x) => tl.nearestIndex(t, x)),
                   empty: tl.nearestIndex(t, 1, 0),
                   events: tl.eventFrameIndexes(events, frames, 4),
                   secs: [tl.formatSeconds(1.234), tl.formatSeconds(123.45), tl.formatSeconds(2900.2)] };
        }"""
    )
    assert out["runs"] == [[1, 3], [4, 5], [7, 9]]
    assert out["sel"] == [[2, 6], [3, 4]]
    assert out["near"] == [1, 2, 0, 4, 3] and out["empty"] == -1
    assert out["events"] == [2, 1, 3, None, None]
    assert out["secs"] == ["1.23 s", "123.5 s", "2900 s"]


def test_rec_elapsed_is_server_time_minus_the_session_start(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { RecIndicator, formatElapsed } = await import('/js/rec_indicator.js');
          const badge = document.createElement('span'); const output = document.createElement('output');
          const rec = new RecIndicator(badge, output, async (id) => ({ session_id: id, started_at: 1000.0 }));
          const states = [];
          rec.update(null); states.push([badge.hidden, output.textContent]);
          rec.update({ session_id: 's1', frames: 0 });
          await new Promise((r) => setTimeout(r, 0));
          rec.frame(1075.4); states.push([badge.hidden, output.textContent]);
          rec.update(null); states.push([badge.hidden]);
          return { states, formats: [0, 59.9, 61, 3723, -3].map(formatElapsed) };
        }"""
    )
    assert out["states"] == [[True, ""], [False, "1:15"], [True]]
    assert out["formats"] == ["0:00", "0:59", "1:01", "1:02:03", "0:00"]


def test_session_metadata_text_and_filters(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const f = await import('/js/session_facts.js');
          const s = { session_id: 's1', car_id: 'sim-1', status: 'stopped', frame_count: 61, live_frames: 45,
                      deleted_frames: 16, tags: ['slow', 'clean'], mode: 'teacher', teacher_speed_m_s: 1.14,
                      artificial_delay_ms: 0, model_id: null,
                      settings: { pipelined: false, track: 'tartu17' } };
          const trash = { ...s, status: 'deleted' };
          return { settings: f.sessionSettings(s), frames: f.describeFrames(s),
                   filters: [f.matchesFilters(s, {}), f.matchesFilters(trash, {}),
                             f.matchesFilters(trash, { status: 'deleted' }),
                             f.matchesFilters(s, { tag: 'slow' }),
                             f.matchesFilters(s, { tag: 'fast' }), f.matchesFilters(s, { car: 'sim-2' })] };
        }"""
    )
    assert out["settings"] == [
        "mode: teacher",
        "teacher speed: 1.14 m/s",
        "delay: 0 ms",
        "settings: pipelined=false track=tartu17",
    ]
    assert out["frames"] == "61 · 45 live · 16 deleted"
    assert out["filters"] == [True, False, True, True, False, False]
