"""Lap tables derived from event streams (server.laps): sources, lap times, infractions, rejects, splits,
settings and the statistics, checked against values computed here by hand."""

from __future__ import annotations

import math
from typing import Any

import pytest

from drivelab.core.events import Event, EventKind, EventSource, StoredEvent
from server.laps import FrameFacts, LapSettings, derive_laps, lap_stats


def ev(kind: str, source: str = "sim", **fields: Any) -> Event:
    return Event.model_validate({"kind": kind, "source": source, **fields})


def sim_laps(times: list[float], t0: float = 100.0, seq0: int = 10) -> list[Event]:
    """Sim crossings with the simulator's own lap times (its lap numbers from 4: it started earlier)."""
    out, t = [], t0
    for k, lt in enumerate(times):
        t += lt
        out.append(ev("lap", time=t, lap_time_s=lt, lap=4 + k, seq=seq0 + 20 * (k + 1), position=(0.0, 0.0)))
    return out


def mean_sd(xs: list[float]) -> tuple[float, float]:
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def test_sim_laps_times_stats_and_best_three_consecutive_clean() -> None:
    times = [9.0, 8.6, 8.5, 8.7, 8.4, 8.8, 8.3]
    events = sim_laps(times)
    # an infraction during the 5th lap (8.4 s: so the best-3 window cannot use it)
    events.insert(4, ev("infraction", time=140.0, seq=95, lap=8, position=(1.5, -0.25), detail="wall"))
    table = derive_laps(events)
    assert table.source == EventSource.SIM and table.crossings == {"sim": 7}
    assert [r.lap for r in table.laps] == [1, 2, 3, 4, 5, 6, 7]
    assert [r.source_lap for r in table.laps] == [4, 5, 6, 7, 8, 9, 10]
    assert [r.lap_time_s for r in table.laps] == times
    assert table.laps[0].start_time == pytest.approx(100.0) and table.laps[0].start_seq is None
    assert table.laps[1].start_seq == 30 and table.laps[1].end_seq == 50
    fifth = table.laps[4]
    assert fifth.infractions == 1 and fifth.valid and not fifth.clean and fifth.reason == "1 infraction(s)"
    assert [i.lap for i in table.infractions] == [5] and table.infractions[0].position == (1.5, -0.25)
    s = table.stats
    m, sd = mean_sd(times)
    assert s.laps == 7 and s.valid_laps == 7 and s.clean_laps == 6 and s.infractions == 1
    assert s.mean_s == pytest.approx(m) and s.sd_s == pytest.approx(sd)
    assert s.best_s == 8.3 and s.best_lap == 7
    # clean windows of 3: laps 1-3, 2-4 (5 has an infraction, so 3-5, 4-6, 5-7 are out)
    windows = {(1, 2, 3): sum(times[0:3]) / 3, (2, 3, 4): sum(times[1:4]) / 3}
    best = min(windows, key=lambda w: windows[w])
    assert s.best_consecutive_laps == list(best) and s.best_consecutive_s == pytest.approx(windows[best])
    assert table.current_lap == 8


def test_one_source_per_table_by_priority_and_each_source_on_request() -> None:
    events: list[Event] = []
    for k in range(4):  # the simulator and the detector report every crossing, the operator some
        t = 10.0 * (k + 1)
        events.append(ev("lap", "detector", time=t + 0.05, seq=200 * k + 1))
        events.append(ev("lap", "sim", time=t, lap_time_s=10.0, lap=k + 1))
        if k % 2 == 0:
            events.append(ev("lap", "operator", time=t + 0.3))
    table = derive_laps(events)
    assert table.source == "sim" and len(table.laps) == 4
    assert table.crossings == {"detector": 4, "sim": 4, "operator": 2}
    det = derive_laps(events, source=EventSource.DETECTOR)
    # no lap time from the detector: its first crossing only starts the clock
    assert [r.lap_time_s for r in det.laps] == pytest.approx([10.0, 10.0, 10.0])
    assert det.laps[0].start_seq == 1 and det.laps[0].end_seq == 201
    op = derive_laps(events, source=EventSource.OPERATOR)
    assert [r.lap_time_s for r in op.laps] == pytest.approx([20.0])
    no_sim = [e for e in events if e.source != "sim"]
    assert derive_laps(no_sim).source == "detector"
    assert derive_laps([e for e in no_sim if e.source == "operator"]).source == "operator"
    empty = derive_laps([ev("infraction", time=1.0)])
    assert empty.source is None and empty.laps == [] and empty.current_lap == 1
    assert empty.stats.mean_s is None and empty.stats.best_consecutive_laps == []


def test_reject_and_split_replay_in_order_with_numbers_of_their_time() -> None:
    ops = [ev("lap", "operator", time=t) for t in (0.0, 10.0, 30.0, 40.0)]  # start line, then 10, 20, 10
    hits = [ev("infraction", "operator", time=12.0), ev("infraction", "operator", time=25.0)]
    events = [ops[0], ops[1], *hits, ops[2]]  # both infractions fall in the 20 s lap
    split = ev("lap_split", "operator", lap=2, time=20.0, data={"source": "operator"})
    events += [split, ops[3]]
    # lap 4 (after the split) is rejected; a reject of the sim's table leaves this one alone
    events += [
        ev("lap_reject", "operator", lap=4, detail="cut the corner", data={"source": "operator"}),
        ev("lap_reject", "operator", lap=1, data={"source": "sim"}),
    ]
    table = derive_laps(events)
    assert table.source == "operator"
    assert [r.lap_time_s for r in table.laps] == pytest.approx([10.0, 10.0, 10.0, 10.0])
    assert [r.split for r in table.laps] == [False, True, True, False]
    assert [r.infractions for r in table.laps] == [0, 1, 1, 0]  # by their times around the split
    assert table.laps[1].end_time == 20.0 and table.laps[2].start_time == 20.0
    assert [r.valid for r in table.laps] == [True, True, True, False]
    assert table.laps[3].reason == "rejected: cut the corner"
    assert [i.lap for i in table.infractions] == [2, 3]
    assert table.stats.valid_laps == 3 and table.stats.clean_laps == 1
    assert table.stats.best_consecutive_laps == []  # laps 2 and 3 have infractions, 4 is rejected
    # a split outside the lap, or of a lap that is not there, changes nothing
    bad = [*ops[:3], ev("lap_split", "operator", lap=2, time=31.0, data={"source": "operator"})]
    assert len(derive_laps(bad).laps) == 2
    missing = derive_laps([*ops[:2], ev("lap_reject", "operator", lap=5, data={"source": "operator"})])
    assert [r.valid for r in missing.laps] == [True]


def test_reset_invalidates_the_lap_and_settings_and_battery_come_from_the_stream() -> None:
    frames = {
        (None, 40): FrameFacts(40, 20.0, 7.9, None),
        ("boot-a", 60): FrameFacts(60, 30.0, 7.6, (1.0, 2.0)),
    }

    def lookup(segment: str | None, seq: int) -> FrameFacts | None:
        return frames.get((segment, seq))

    events = [
        ev("lap", time=10.0, lap_time_s=10.0, seq=20),
        ev("throttle", "operator", data={"throttle": 0.45}),
        ev("pilot_options", "operator", data={"teacher_speed_m_s": 1.6, "pipelined": True}),
        ev("lap", time=20.0, lap_time_s=10.0, seq=40),
        ev("reset", "operator"),
        ev("mode", "operator", data={"mode": "pilot_steering"}),
        ev("model", "car", detail="m-123"),
        ev("delay", "operator", data={"artificial_delay_ms": 100.0}),
        ev("lap", "sim", time=30.0, lap_time_s=10.0, seq=60, data={"segment": "boot-a"}),
    ]
    initial = LapSettings(mode="teacher", throttle=0.3, artificial_delay_ms=0.0)
    table = derive_laps(events, initial=initial, frames=lookup)
    a, b, c = table.laps
    assert (a.mode, a.throttle, a.teacher_speed_m_s, a.battery_v) == ("teacher", 0.3, None, None)
    assert (b.throttle, b.teacher_speed_m_s, b.battery_v) == (0.45, 1.6, 7.9)
    assert (c.mode, c.model_id, c.artificial_delay_ms, c.battery_v) == ("pilot_steering", "m-123", 100.0, 7.6)
    assert not c.valid and c.reason == "the car was reset during the lap"
    assert table.stats.valid_laps == 2 and table.stats.mean_s == pytest.approx(10.0)


def test_stats_of_one_lap_have_no_sd_and_kinds_are_new() -> None:
    table = derive_laps(sim_laps([12.0]))
    assert table.stats.sd_s is None and table.stats.mean_s == 12.0 and table.stats.best_lap == 1
    assert lap_stats([]).best_s is None
    assert EventKind("lap_reject") is EventKind.LAP_REJECT and EventKind("lap_split") is EventKind.LAP_SPLIT


def stored(kind: str, source: str, segment: str, **fields: Any) -> Event:
    return StoredEvent.model_validate(
        {"kind": kind, "source": source, "wall_time": 0.0, "segment": segment, **fields}
    )


def test_no_lap_pairs_crossings_of_two_car_boots() -> None:
    """A car restarted mid-session counts its clock and seqs from the start again: the reviewer's lap across
    the reboot had -572 s, valid, clean and best."""
    ops = [
        ev("lap", "operator", time=1000.0, seq=500, data={"segment": "b1"}),
        ev("lap", "operator", time=1012.0, seq=740, data={"segment": "b1"}),  # lap 1: 12 s
        ev("infraction", "operator", time=1013.0, data={"segment": "b1"}),  # the old boot's unfinished lap
        ev("lap", "operator", time=5.0, seq=90, data={"segment": "b2"}),  # the start line of boot 2
        ev("infraction", "operator", time=8.0, data={"segment": "b2"}),
        ev("lap", "operator", time=18.0, seq=350, data={"segment": "b2"}),  # lap 2: 13 s, one infraction
    ]
    table = derive_laps(ops)
    assert [(lap.lap_time_s, lap.infractions, lap.start_seq) for lap in table.laps] == [
        (12.0, 0, 500),
        (13.0, 1, 90),
    ]
    assert [i.lap for i in table.infractions] == [None, 2]  # the old boot's cut lap is in no lap
    # The simulator tells its own lap time: the first lap of the new boot is a lap (from its standing start),
    # starting lap_time_s before it, not at the old boot's last crossing.
    sims = [
        stored("lap", "sim", "b1", time=500.0, lap_time_s=12.5, seq=200),
        stored("lap", "sim", "b2", time=14.0, lap_time_s=14.0, seq=280),
    ]
    laps = derive_laps(sims).laps
    assert [(lap.start_time, lap.end_time, lap.start_seq) for lap in laps] == [
        (487.5, 500.0, None),
        (0.0, 14.0, None),
    ]
    assert all(lap.lap_time_s is not None and lap.lap_time_s > 0 for lap in laps)


def test_a_long_stream_lists_the_newest_laps_and_keeps_its_statistics_over_all() -> None:
    times = [10.0 + 0.01 * (k % 7) for k in range(500)]
    table = derive_laps(sim_laps(times), limit=50)
    assert table.stats.laps == 500 and table.current_lap == 501
    assert table.first_lap == 451 and [r.lap for r in table.laps] == list(range(451, 501))
    m, sd = mean_sd(times)
    assert table.stats.mean_s == pytest.approx(m) and table.stats.sd_s == pytest.approx(sd)
    assert table.stats.best_s == pytest.approx(10.0) and table.stats.best_lap == 1  # outside the listed ones
    assert derive_laps(sim_laps(times)).first_lap == 1


def test_a_reject_names_its_lap_by_the_end_crossing_where_numbers_differ() -> None:
    """A live table that dropped its oldest events numbers laps from 1 again: its "last lap" number is not
    the session's. The lap's end crossing (car time and boot) says which lap is meant."""
    laps = sim_laps([10.0, 11.0, 12.0])
    target = derive_laps(laps).laps[2]
    reject = ev(
        "lap_reject",
        "operator",
        lap=1,  # the number a trimmed live table gave it
        detail="pushed",
        data={"source": "sim", "lap_end_time": target.end_time},
    )
    table = derive_laps([*laps, reject])
    assert [r.valid for r in table.laps] == [True, True, False]
    gone = ev("lap_reject", "operator", lap=3, data={"source": "sim", "lap_end_time": 1.0})  # no such lap
    assert all(r.valid for r in derive_laps([*laps, gone]).laps)


def test_a_lap_shows_the_throttle_and_teacher_speed_in_force_after_mid_session_changes() -> None:
    """Switching from pilot_steering to the teacher's speed plan hands the throttle to the teacher: the lap
    record used to go on showing the constant throttle (and never the teacher speed)."""
    events = [
        ev("lap", time=10.0, lap_time_s=10.0, seq=20),
        ev("mode", "operator", data={"mode": "teacher"}),
        ev("pilot_options", "operator", data={"teacher_throttle": "speed_plan"}),
        ev("lap", time=20.0, lap_time_s=10.0, seq=40),
        ev("throttle", "operator", data={"throttle": 0.6}),  # not in force on the speed plan
        ev("lap", time=30.0, lap_time_s=10.0, seq=60),
        ev("pilot_options", "operator", data={"teacher_throttle": "constant"}),
        ev("lap", time=40.0, lap_time_s=10.0, seq=80),
        ev("mode", "operator", data={"mode": "user"}),
        ev("lap", time=50.0, lap_time_s=10.0, seq=100),
    ]
    initial = LapSettings(mode="pilot_steering", throttle=0.3, teacher_speed_m_s=1.2)
    laps = derive_laps(events, initial=initial).laps
    assert [(r.mode, r.throttle, r.teacher_speed_m_s) for r in laps] == [
        ("pilot_steering", 0.3, None),
        ("teacher", None, 1.2),
        ("teacher", None, 1.2),
        ("teacher", 0.6, None),
        ("user", None, None),
    ]


def test_a_lap_of_no_or_negative_time_is_invalid() -> None:
    crossings = [
        ev("lap", "detector", time=10.0, seq=10),
        ev("lap", "detector", time=20.0, seq=30),
        ev("lap", "detector", time=20.0, seq=31),  # two crossings at one instant
        ev("lap", "detector", time=5.0, seq=40),  # the clock stepped back within the boot
        ev("lap", "detector", time=15.0, seq=60),
    ]
    table = derive_laps(crossings)
    assert [(r.lap_time_s, r.valid) for r in table.laps] == [
        (10.0, True),
        (0.0, False),
        (-15.0, False),
        (10.0, True),
    ]
    assert table.stats.best_s == pytest.approx(10.0) and "not positive" in (table.laps[1].reason or "")


def test_the_table_cache_derives_once_per_key_and_drops_the_oldest() -> None:
    from server.laps import TableCache

    cache, calls = TableCache(size=2), []

    def derive(n: int) -> Any:
        calls.append(n)
        return derive_laps(sim_laps([10.0] * n))

    assert cache.get("a", lambda: derive(1)).stats.laps == 1
    assert cache.get("a", lambda: derive(9)).stats.laps == 1 and calls == [1]  # cached
    cache.get("b", lambda: derive(2))
    cache.get("c", lambda: derive(3))  # "a" goes
    assert cache.get("a", lambda: derive(4)).stats.laps == 4 and calls == [1, 2, 3, 4]
