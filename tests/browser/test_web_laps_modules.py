"""The lap panel's, speed controls', track map's and hotkeys' pure parts in chromium: lap markers and stats
text, when the throttle control acts, the tuner's state in words, track edges and the north-up fit, the
bounded pose history split at lap events, and which key presses are hotkeys."""

from __future__ import annotations

from typing import Any

import pytest

pytestmark = pytest.mark.browser


LAP = {
    "lap": 3, "source": "sim", "lap_time_s": 14.517, "infractions": 0, "valid": True, "clean": True,
    "reason": None, "split": False, "mode": "teacher", "model_id": None, "throttle": 0.3,
    "teacher_speed_m_s": 1.2, "artificial_delay_ms": 50, "battery_v": 7.81,
}  # fmt: skip


def test_lap_markers_cells_and_stats(modules: Any) -> None:
    out = modules.evaluate(
        """async (lap) => {
          const m = await import('/js/lap_panel.js');
          return {
            clean: m.lapStatus(lap),
            hit: m.lapStatus({...lap, clean: false, infractions: 2}),
            invalid: m.lapStatus({...lap, valid: false, clean: false, reason: 'rejected: pushed'}),
            cells: m.lapCells(lap),
            none: m.formatStats({laps: 0}),
            stats: m.formatStats({laps: 4, valid_laps: 4, clean_laps: 3, infractions: 1, mean_s: 14.5,
              sd_s: 0.031, best_s: 14.48, best_lap: 2, best_consecutive_s: 14.51,
              best_consecutive_laps: [2, 3, 4]}),
            erase: m.describeErase({session_id: 's1', from_time: 10, to_time: 15, frames: 100,
                                    ranges: [[5, 105]]}),
            empty: m.describeErase({session_id: 's1', from_time: 10, to_time: 15, frames: 0, ranges: []}),
            partly: m.describeErase({session_id: 's1', from_time: 10, to_time: 15, frames: 2,
                                     already_deleted: 3, ranges: [[5, 7]]}),
          };
        }""",
        LAP,
    )
    assert out["clean"] == {"state": "clean", "text": "clean"}
    assert out["hit"] == {"state": "hit", "text": "2 infractions"}
    assert out["invalid"] == {"state": "invalid", "text": "invalid: rejected: pushed"}
    assert out["cells"] == [
        "3",
        "14.52 s",
        "0",
        None,
        "teacher",
        "–",
        "0.30",
        "1.20 m/s",
        "50 ms",
        "7.81 V",
        "sim",
    ]
    assert out["none"] == "no laps yet"
    assert out["stats"] == (
        "4 laps (4 valid, 3 clean) · mean 14.50 ± 0.03 s · best 14.48 s (lap 2) · "
        "best 3 clean in a row 14.51 s (laps 2–4) · 1 infraction"
    )
    assert out["erase"] == "erased the last 5.0 s: 100 frames (index 5–104) of s1"
    assert out["empty"] == "erase: no frames to mark in the last 5.0 s"
    assert out["partly"] == "erased the last 5.0 s: 2 frames (index 5–6) of s1 (3 deleted before, left so)"


def test_the_throttle_control_acts_only_where_it_decides_the_throttle(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const m = await import('/js/speed_controls.js');
          const { throttleControl, teacherSpeedControl, describeTarget } = m;
          const car = (mode, source, teacher = 'speed_plan') => ({connected: true, mode,
            throttle_source: source, teacher_throttle: teacher, teacher_speed_m_s: 1.2});
          const t = (c) => throttleControl(c).enabled;
          return {
            enabled: [t(car('user', 'user')), t(car('teacher', 'speed_plan')),
                      t(car('teacher', 'constant', 'constant')), t(car('pilot_steering', 'constant')),
                      t(car('pilot', 'model')), t({connected: false}), t({connected: true, mode: 'teacher'})],
            why: throttleControl(car('teacher', 'speed_plan')).reason,
            speed: [teacherSpeedControl(car('teacher', 'speed_plan')).reason,
                    teacherSpeedControl(car('teacher', 'constant', 'constant')).reason,
                    teacherSpeedControl({connected: true, teacher_speed_m_s: null,
                                         teacher_throttle: null}).enabled],
            none: describeTarget(null),
            target: describeTarget({lap_time_s: 14.5, speed_m_s: null, tolerance: 0.03,
              status: 'holding', reason: 'throttle 0.42 after lap 5', controls: 'throttle',
              adjustments: 3, last_lap_time_s: 14.62, last_error: 0.0083}),
          };
        }"""
    )
    # user, teacher on its speed plan, teacher at constant, pilot_steering, pilot, offline, a car that
    # does not say
    assert out["enabled"] == [False, False, True, True, False, False, True]
    assert "speed plan" in out["why"]
    assert out["speed"][0].startswith("in force") and out["speed"][1].startswith("not in force")
    assert out["speed"][2] is False
    assert out["none"].startswith("no target")
    assert out["target"] == (
        "holding: 14.50 s per lap ±3 % · adjusts the throttle · last lap 14.62 s (+0.8 %) · 3 adjustments · "
        "throttle 0.42 after lap 5"
    )


def test_track_edges_and_the_north_up_fit(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const m = await import('/js/track_map.js');
          // A 2 m square, counter-clockwise from (0, 0): its edges lie 0.25 m either side.
          const square = [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2], [1, 2], [0, 2], [0, 1]];
          const { left, right } = m.trackEdges(square, 0.5);
          const view = m.fitView({minX: 0, minY: 0, maxX: 4, maxY: 2}, 220, 120, 10);
          return { left1: left[1], right1: right[1], start: m.startLine(square, 0.5),
                   origin: view.toPx(0, 0), far: view.toPx(4, 2), scale: view.scale };
        }"""
    )
    assert out["left1"] == pytest.approx([1, 0.25]) and out["right1"] == pytest.approx([1, -0.25])
    # across the track at the first point (a corner here: the diagonal), left edge first
    assert out["start"][0] + out["start"][1] == pytest.approx([0.1768, 0.1768, -0.1768, -0.1768], abs=1e-3)
    # north-up: y grows upwards on the screen; one scale for both axes, the box centred
    assert out["scale"] == pytest.approx(50)
    assert out["origin"] == pytest.approx([10, 110]) and out["far"] == pytest.approx([210, 10])


def test_the_pose_history_is_split_at_lap_events_and_bounded(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { TrackMap, LAPS_SHOWN } = await import('/js/track_map.js');
          const canvas = document.createElement('canvas');
          canvas.width = 200; canvas.height = 150;
          document.body.append(canvas);
          const caption = document.createElement('p');
          const frames = [];
          const map = new TrackMap(canvas, caption, { requestFrame: (fn) => frames.push(fn) });
          map.setOutline({name: 't', width_m: 0.5, centreline: [[0, 0], [2, 0], [2, 2], [0, 2]]});
          let seq = 0;
          const drive = (n, t0) => {
            for (let i = 0; i < n; i++) {
              map.frame({seq: ++seq, capture_time: t0 + i * 0.05, pose: [i * 0.02, 0, 0]});
            }
          };
          drive(10, 0);
          // a lap event that overtook the frames after it: points after its time go to the new lap
          map.event({kind: 'lap', source: 'sim', time: 0.2, lap: 1, lap_time_s: 0.2});
          map.event({kind: 'lap', source: 'operator', time: 0.3});  // another source: no split
          map.event({kind: 'infraction', source: 'sim', time: 0.4, position: [0.1, 0.2]});
          const afterOne = map.paths.map((p) => p.points);
          drive(5, 1); map.event({kind: 'lap', source: 'sim', time: 2, lap: 2, lap_time_s: 1});
          drive(5, 3); map.event({kind: 'lap', source: 'sim', time: 4, lap: 3, lap_time_s: 1});
          const scheduled = frames.length;
          frames.splice(0).forEach((fn) => fn());
          const hits = JSON.parse(canvas.dataset.wallHits);
          map.event({kind: 'lap', source: 'sim', time: 5, lap: 4, lap_time_s: 1});
          frames.splice(0).forEach((fn) => fn());
          return { afterOne, paths: map.paths.length, laps: LAPS_SHOWN, scheduled, view: canvas.dataset.view,
                   hits, later: JSON.parse(canvas.dataset.wallHits), car: canvas.dataset.car,
                   seq: canvas.dataset.carSeq };
        }"""
    )
    assert out["afterOne"] == [5, 5]  # t 0..0.2 stay with lap 1, t 0.25..0.45 start lap 2
    assert out["paths"] == out["laps"] == 3
    assert out["scheduled"] == 1  # many messages, one draw per animation frame
    assert out["view"] == "track"
    assert out["hits"] == [[0.1, 0.2]]  # in the second path, still shown
    assert out["later"] == []  # its path scrolled out with the next lap
    assert out["car"] == "0.080 0.000 0.000" and out["seq"] == "20"


def test_which_key_presses_are_hotkeys(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { hotkeyAction, HOTKEYS } = await import('/js/hotkeys.js');
          const input = document.createElement('input');
          const button = document.createElement('button');
          const key = (code, extra = {}) => hotkeyAction({code, target: button, repeat: false, ctrlKey: false,
                                                          metaKey: false, altKey: false, ...extra});
          return { map: HOTKEYS, l: key('KeyL'), i: key('KeyI'), e: key('KeyE'), w: key('KeyW'),
                   typed: key('KeyL', {target: input}), repeat: key('KeyI', {repeat: true}),
                   ctrl: key('KeyE', {ctrlKey: true}) };
        }"""
    )
    assert out["map"] == {"KeyL": "lap", "KeyI": "infraction", "KeyE": "erase"}
    assert (out["l"], out["i"], out["e"]) == ("lap", "infraction", "erase")
    assert out["w"] is None and out["typed"] is None and out["repeat"] is None and out["ctrl"] is None
