"""The live lap tracker (server.lap_tracker) on a minimal hub: boots kept apart, the cache never stale."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

from drivelab.core import wire
from drivelab.core.events import Event, EventKind, EventSource
from server.hub import CarHub
from server.lap_tracker import LapTracker


class _Hub:
    def __init__(self) -> None:
        self.cars: dict[str, Any] = {"c": SimpleNamespace(boot_id="A", state=None, latest=None)}
        self.recorder = SimpleNamespace(active={})
        self.on_event: Any = None
        self.on_frame: Any = None

    def add_event_listener(self, fn: Any) -> None:
        self.on_event = fn

    def add_frame_listener(self, fn: Any) -> None:
        self.on_frame = fn


def _frame(seq: int, t: float, battery: float) -> wire.FrameHeader:
    return wire.FrameHeader(
        seq=seq, capture_time=t, steering=0.0, throttle=0.3, mode="teacher", battery_v=battery
    )


def _lap(eseq: int, t: float, seq: int) -> Event:
    return Event(kind=EventKind.LAP, source=EventSource.SIM, eseq=eseq, time=t, lap_time_s=10.0, seq=seq)


def test_battery_comes_from_the_crossings_boot_and_frame_and_the_cache_follows_new_frames() -> None:
    hub = _Hub()
    tracker = LapTracker(cast(CarHub, hub))
    for seq in (1, 2, 3):
        hub.on_frame("c", _frame(seq, 10.0 * seq, 8.0))
    hub.on_event("c", _lap(1, 30.0, 3))
    hub.on_event("c", _lap(2, 40.0, 4))  # its frame is not in yet (the car's encoder holds it)
    assert [lap.battery_v for lap in tracker.table("c").laps] == [8.0, 8.0]  # the frame before it, for now
    hub.on_frame("c", _frame(4, 40.0, 7.0))
    assert [lap.battery_v for lap in tracker.table("c").laps] == [8.0, 7.0]  # not the cached table

    hub.cars["c"].boot_id = "B"  # the car rebooted: seqs and clock start again
    for seq in (1, 2, 3):
        hub.on_frame("c", _frame(seq, float(seq), 6.0))
    hub.on_event("c", _lap(1, 3.0, 3))
    table = tracker.table("c")
    assert [lap.battery_v for lap in table.laps] == [8.0, 7.0, 6.0]  # boot A's laps keep boot A's frames
    assert all(lap.lap_time_s == 10.0 for lap in table.laps)


def test_settings_changed_by_events_the_live_stream_dropped_stay_in_force(monkeypatch: Any) -> None:
    from drivelab.core.events import Event as E
    from server import lap_tracker

    monkeypatch.setattr(lap_tracker, "MAX_STREAM_EVENTS", 5)
    hub = _Hub()
    tracker = LapTracker(cast(CarHub, hub))
    hub.on_event("c", E(kind=EventKind.MODE, source=EventSource.OPERATOR, data={"mode": "pilot_steering"}))
    hub.on_event("c", E(kind=EventKind.THROTTLE, source=EventSource.OPERATOR, data={"throttle": 0.45}))
    for k in range(8):  # the mode and throttle events fall out of the stream
        hub.on_event("c", _lap(k + 1, 10.0 * (k + 1), k + 1))
    laps = tracker.table("c").laps
    assert laps and all((lap.mode, lap.throttle) == ("pilot_steering", 0.45) for lap in laps)
