"""Per-turn excursion margins: the turn windows, the monitor's figures against hand-computed ones, one turn
event per turn per lap from the world, and the margins in a recorded session and a run's results."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.recording import SessionReader
from drivelab.core.runs import LapResult, RunResult, TurnMargin, results_from_events, turn_summary
from drivelab.core.types import Command, Observation
from drivelab.sim import SimConfig, Simulator, Teacher, Track
from drivelab.sim.backend import sim_event_to_event
from drivelab.sim.events import InfractionEvent, TurnEvent
from drivelab.sim.margins import MarginMonitor, turn_windows
from drivelab.sim.record import RecordPlan, record_session
from drivelab.sim.tracks import TARTU17

BLANK = np.zeros((1, 1, 3), np.uint8)
EDGE = 0.375  # tartu17's half width, m


def _turns(events: list[object]) -> list[TurnEvent]:
    return [e for e in events if isinstance(e, TurnEvent)]


def test_windows_run_from_mid_straight_to_mid_straight_and_tile_the_lap(tartu17: Track) -> None:
    seg = [s["length"] if s["type"] == "straight" else s["radius"] * math.pi / 2 for s in TARTU17["segments"]]
    ends = np.cumsum(seg)  # segment i ends at ends[i]; arcs are the odd segments 1, 3, ..., 11
    expected = [0.0] + [ends[i] + seg[i + 1] / 2 for i in (1, 3, 5, 7, 9)] + [17.0]
    windows = turn_windows(tartu17)
    assert [w.number for w in windows] == [1, 2, 3, 4, 5, 6]
    assert [w.start for w in windows] == pytest.approx(expected[:-1], abs=1e-3)
    assert [w.end for w in windows] == pytest.approx(expected[1:], abs=1e-3)
    for w in windows:  # each window holds its turn's arc, approach and exit
        assert w.start < w.turn.start_s < w.turn.end_s < w.end
    assert [w.sign for w in windows] == [1, 1, 1, -1, 1, 1]  # turn 4 bends right: its inside is lateral < 0


def _scripted_lap(monitor: MarginMonitor, lateral_at: dict[int, float], reach: float, k0: int = 0) -> list:
    """Drive the odometer from k0 cm to 17.05 m in 1 cm steps at 1 m/s; lateral 0 except at lateral_at[cm]."""
    out = []
    for cm in range(k0, 1706):
        ev = monitor.step(cm / 100, cm / 100, lateral_at.get(cm, 0.0), reach, seq=cm)
        if ev is not None:
            out.append(ev)
    return out


def test_margins_equal_hand_computed_values_and_the_sign_follows_the_turn(tartu17: Track) -> None:
    windows = turn_windows(tartu17)
    mid = [round(100 * (w.turn.start_s + w.turn.end_s) / 2) for w in windows]  # cm of each apex
    before = [round(100 * (w.start + w.turn.start_s) / 2) for w in windows]  # cm on each approach
    lateral = {
        mid[0]: 0.10,  # turn 1 (left): 10 cm to the inside at the apex ...
        before[0]: -0.05,  # ... 5 cm to the outside on its approach
        mid[3]: 0.08,  # turn 4 (right): left of the centreline is its outside ...
        before[3]: -0.12,  # ... and right its inside
        mid[4]: 0.30,  # turn 5: a body corner 0.30 + 0.10 m out, past the 0.375 m edge: a wall hit
    }
    events = _scripted_lap(MarginMonitor(tartu17), lateral, reach=0.10)
    assert [e.turn for e in events] == [1, 2, 3, 4, 5, 6] and all(e.lap == 1 for e in events)
    by = {e.turn: e for e in events}
    # margin = half width - (|lateral| + reach), the wall-hit test's own quantity
    assert (by[1].inside_cm, by[1].outside_cm, by[1].margin_cm, by[1].hit) == (10.0, 5.0, 17.5, False)
    assert (by[4].inside_cm, by[4].outside_cm, by[4].margin_cm, by[4].hit) == (12.0, 8.0, 15.5, False)
    assert by[4].direction == "right" and by[1].direction == "left"
    assert (by[5].inside_cm, by[5].outside_cm, by[5].margin_cm, by[5].hit) == (30.0, 0.0, 0.0, True)
    assert (by[2].inside_cm, by[2].outside_cm, by[2].margin_cm) == (0.0, 0.0, 27.5)  # on the centreline
    # time and frame: when the car entered the window (1 m/s, odometer in m = time in s)
    assert by[2].time == pytest.approx(windows[1].start, abs=0.011) and by[2].seq == round(100 * by[2].time)
    assert by[2].duration == pytest.approx(windows[1].end - windows[1].start, abs=0.011)
    # the last turn is done at the start line, with its lap: every turn of lap 1 is in before lap 2 begins
    assert by[6].time + by[6].duration == pytest.approx(17.0, abs=0.011)


def test_only_windows_driven_whole_are_recorded(tartu17: Track) -> None:
    w = turn_windows(tartu17)
    # A start in the middle of window 2 records nothing for it.
    events = _scripted_lap(MarginMonitor(tartu17), {}, 0.1, k0=round(100 * (w[1].start + w[1].end) / 2))
    assert [e.turn for e in events] == [3, 4, 5, 6]
    # Reversing out of window 1 behind the line and back: one event for turn 1, its figures from both passes.
    m = MarginMonitor(tartu17)
    odo = (
        [i / 100 for i in range(0, 150)]
        + [i / 100 for i in range(150, -40, -1)]
        + [-0.4 + i / 100 for i in range(1800)]
    )
    events = [
        ev for i, x in enumerate(odo) if (ev := m.step(i * 0.01, x, 0.05 if i == 100 else 0.0, 0.1, None))
    ]
    assert [e.turn for e in events] == [1, 2, 3, 4, 5, 6] and events[0].inside_cm == 5.0
    # A reset by hand that jumps the car forward: the window it left and the one it landed in mid-way are
    # not driven whole; the next one is.
    m = MarginMonitor(tartu17)
    odo = [i / 100 for i in range(0, 100)] + [(w[1].start + w[1].end) / 2 + i / 100 for i in range(1200)]
    events = [ev for i, x in enumerate(odo) if (ev := m.step(i * 0.01, x, 0.0, 0.1, None))]
    assert [e.turn for e in events][:2] == [3, 4]
    # The next lap numbers on: a car put down 3 cm behind the line drives lap 1 whole.
    m = MarginMonitor(tartu17)
    events = [ev for i in range(-3, 3500) if (ev := m.step(i * 0.01, i / 100, 0.0, 0.1, None))]
    assert [(e.lap, e.turn) for e in events] == [(lap, t) for lap in (1, 2) for t in range(1, 7)]


def _drive(sim: Simulator, teacher: Teacher, laps: int, until: float = 120.0) -> None:
    seq = 0
    while len(sim.laps) < laps and sim.time < until:
        seq += 1
        sim.frame_seq = seq
        sim.actuate(teacher(Observation(BLANK, sim.time, seq)))
        sim.step(0.05)


def test_one_turn_event_per_turn_per_lap_each_in_its_lap() -> None:
    sim = Simulator(SimConfig())
    _drive(sim, Teacher(sim, "expert"), 3)
    laps = sim.laps
    assert len(laps) == 3 and sim.infractions == 0
    turns = _turns(sim.events)
    starts = [0.0] + [lap.time for lap in laps]
    for k in range(3):
        mine = [t for t in turns if t.lap == k + 1]
        assert [t.turn for t in mine] == [1, 2, 3, 4, 5, 6]
        assert all(starts[k] <= t.time < starts[k + 1] for t in mine)  # entered within its lap
        assert all(0 < t.margin_cm < 100 * EDGE and not t.hit for t in mine)
    # the shared session event carries the same figures
    ev = sim_event_to_event(turns[3])
    assert (ev.kind, ev.source, ev.lap, ev.time, ev.seq) == ("turn", "sim", 1, turns[3].time, turns[3].seq)
    assert ev.data == {
        "turn": 4,
        "direction": "right",
        "inside_cm": turns[3].inside_cm,
        "outside_cm": turns[3].outside_cm,
        "margin_cm": turns[3].margin_cm,
        "hit": False,
        "duration_s": round(turns[3].duration, 4),
    }


def test_world_margins_match_the_ground_truth_trace() -> None:
    """Step the physics one step at a time and recompute every turn's figures from Truth."""
    sim = Simulator(SimConfig())
    teacher = Teacher(sim, "fast")
    hw, hl = sim.params.body_width / 2, sim.params.body_length / 2
    windows = turn_windows(sim.track)
    trace: list[tuple[float, float, float]] = []  # odometer, lateral, reach after each physics step
    dt, seq = sim.params.dt, 0
    while not sim.laps and sim.time < 40.0:
        if round(sim.time / dt) % 10 == 0:  # 20 Hz decisions
            seq += 1
            sim.actuate(teacher(Observation(BLANK, sim.time, seq)))
        sim.step(dt)
        tr = sim.truth()
        he = tr.heading_error
        trace.append((tr.odometer, tr.lateral, hw * abs(math.cos(he)) + hl * abs(math.sin(he))))
    turns = _turns(sim.events)
    assert [t.turn for t in turns] == [1, 2, 3, 4, 5, 6]
    for t, w in zip(turns, windows, strict=True):
        inside = [(lat * w.sign, EDGE - abs(lat) - r) for odo, lat, r in trace if w.start <= odo < w.end]
        assert t.inside_cm == pytest.approx(max(0.0, max(s for s, _ in inside)) * 100, abs=0.006)
        assert t.outside_cm == pytest.approx(max(0.0, max(-s for s, _ in inside)) * 100, abs=0.006)
        assert t.margin_cm == pytest.approx(min(m for _, m in inside) * 100, abs=0.006)
    assert max(t.inside_cm + t.outside_cm for t in turns) > 1.0  # the teacher does leave the centreline


def test_a_wall_hit_flags_its_turn() -> None:
    sim = Simulator(SimConfig(penalty_s=0.5))
    sim.actuate(Command(1.0, 0.5))  # hard left on the first straight: off the inside edge before turn 1
    while not sim.infractions and sim.time < 4.0:
        sim.step(0.01)
    (hit,) = [e for e in sim.events if isinstance(e, InfractionEvent)]
    _drive(sim, Teacher(sim, "fast"), 1)
    turns = _turns(sim.events)
    assert [t.turn for t in turns] == [1, 2, 3, 4, 5, 6]
    window = turn_windows(sim.track)[0]
    assert window.start <= hit.progress < window.end
    assert (turns[0].hit, turns[0].margin_cm) == (True, 0.0)
    assert turns[0].inside_cm > 100 * (EDGE - 0.18)  # it was out to the left (the inside) when it crossed
    assert not any(t.hit for t in turns[1:])


def test_turns_reach_the_recorded_session_and_the_run_results(tmp_path: Path) -> None:
    result = record_session(tmp_path, RecordPlan(laps=2), speed="expert")
    events = SessionReader(result.path).events()
    turns = [e for e in events if e.kind == EventKind.TURN]
    assert len(turns) == 12 and all(e.source == EventSource.SIM and e.seq is not None for e in turns)
    assert set(turns[0].data) == {
        "turn",
        "direction",
        "inside_cm",
        "outside_cm",
        "margin_cm",
        "hit",
        "duration_s",
    }
    derived = results_from_events(events)
    assert derived.out_lap is not None and [m.turn for m in derived.out_lap.turns] == [1, 2, 3, 4, 5, 6]
    (lap,) = derived.laps
    assert [m.turn for m in lap.turns] == [1, 2, 3, 4, 5, 6]
    assert [m.margin_cm for m in lap.turns] == [e.data["margin_cm"] for e in turns[6:]]
    # events without turn events (an older recording) give the same laps, with no turns
    old = results_from_events([e for e in events if e.kind != EventKind.TURN])
    assert [x.lap_time_s for x in old.laps] == [x.lap_time_s for x in derived.laps]
    assert old.laps[0].turns == [] and turn_summary(old.laps) == []


def _turn(time: float, turn: int, margin: float, hit: bool = False, **data: object) -> Event:
    body: dict[str, object] = {"turn": turn, "direction": "left", "inside_cm": 5.0, "outside_cm": 2.0}
    body |= {"margin_cm": margin, "hit": hit, "duration_s": 1.0} | data
    return Event(kind=EventKind.TURN, source=EventSource.SIM, time=time, lap=1, data=body)  # type: ignore[arg-type]


def _lap(time: float, lap: int) -> Event:
    return Event(kind=EventKind.LAP, source=EventSource.SIM, time=time, lap=lap, lap_time_s=time / lap)


def test_run_results_carry_per_lap_margins_and_a_per_turn_summary() -> None:
    events = [
        _turn(0.5, 1, 20.0),
        _lap(10.0, 1),  # the out lap
        _turn(10.0, 1, 12.0),  # entered at the crossing's time, after it: the next lap's
        _turn(15.0, 2, 3.0, inside_cm=21.5),
        _lap(20.0, 2),
        _turn(20.5, 1, 0.0, hit=True, outside_cm=24.0),
        _turn(25.0, 2, 8.0),
        _turn(26.0, 2, 9.0, direction="sideways"),  # not a turn's data: left out
        Event(kind=EventKind.INFRACTION, source=EventSource.SIM, time=20.6, lap=3),
        _lap(30.0, 3),
    ]
    derived = results_from_events(events)
    assert [m.turn for m in derived.out_lap.turns] == [1]  # type: ignore[union-attr]
    first, second = derived.laps
    assert [(m.turn, m.margin_cm) for m in first.turns] == [(1, 12.0), (2, 3.0)]
    assert [(m.turn, m.margin_cm, m.hit) for m in second.turns] == [(1, 0.0, True), (2, 8.0, False)]
    summary = turn_summary(derived.laps)
    assert [(s.turn, s.laps, s.hits, s.min_margin_cm, s.mean_margin_cm) for s in summary] == [
        (1, 2, 1, 0.0, 6.0),
        (2, 2, 0, 3.0, 5.5),
    ]
    assert (summary[0].max_outside_cm, summary[1].max_inside_cm) == (24.0, 21.5)


def test_results_without_turns_stay_backwards_compatible() -> None:
    lap = LapResult.model_validate({"lap": 2, "lap_time_s": 8.5, "infractions": 0, "clean": True})
    assert lap.turns == []
    stored = {
        "spec": {"pilot": {"kind": "teacher"}, "speed": {"kind": "teacher_speed", "m_s": 1.2}, "laps": 1},
        "executor": "headless",
        "car_id": "sim",
        "session_id": "s1",
        "laps": [lap.model_dump(exclude={"turns"})],
        "infractions": 0,
        "infractions_per_10_laps": 0.0,
        "mean_clean_lap_s": 8.5,
        "clean_laps": 1,
        "completed": True,
        "drive_time_s": 20.0,
        "wall_s": 1.0,
        "started_at": 0.0,
        "finished_at": 1.0,
    }
    assert RunResult.model_validate(stored).turns == []
    with pytest.raises(ValueError):
        TurnMargin(turn=1, direction="left", inside_cm=1.0, outside_cm=1.0, margin_cm=-1.0, hit=False)


def test_a_laps_turn_events_all_come_before_its_lap_event() -> None:
    from drivelab.sim import LabVariance, SimConfig
    from drivelab.sim.events import LapEvent, TurnEvent
    from drivelab.sim.session import drive_laps

    seen: list[object] = []
    drive_laps(2, config=SimConfig(variance=LabVariance.none()), plan="expert", on_event=seen.append)
    for lap in (e for e in seen if isinstance(e, LapEvent)):
        before = [e for e in seen[: seen.index(lap)] if isinstance(e, TurnEvent) and e.lap == lap.lap]
        assert len(before) == 6, f"lap {lap.lap}: {len(before)} of its 6 turns before its lap event"
