"""The safety guard: STOP unless armed, not e-stopped and linked; trips on heartbeat loss or stall latch."""

from __future__ import annotations

import threading
import time

import pytest

from car_agent.backends.guard import GuardedBackend, GuardError
from drivelab.core.types import STOP, Command
from tests.unit.car.carside import FakeBackend


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def make(
    beat: list[float | None], clock: Clock, heartbeat_timeout_s: float = 0.5, stall_timeout_s: float = 0.5
) -> tuple[GuardedBackend, FakeBackend, list[str]]:
    fake = FakeBackend()
    trips: list[str] = []
    guard = GuardedBackend(
        fake,
        heartbeat=lambda: beat[0],
        now=clock,
        on_trip=trips.append,
        heartbeat_timeout_s=heartbeat_timeout_s,
        stall_timeout_s=stall_timeout_s,
    )
    return guard, fake, trips


def test_commands_pass_only_when_armed_and_linked_with_trim() -> None:
    clock, beat = Clock(), list[float | None]([None])
    guard, fake, _ = make(beat, clock)
    assert guard.apply(Command(0.5, 0.5)) == STOP  # never armed, no heartbeat
    with pytest.raises(GuardError):
        guard.arm()
    beat[0] = clock.t
    guard.arm()
    guard.steering_trim = 0.1
    assert guard.apply(Command(0.5, 0.4)) == Command(0.6, 0.4)
    assert guard.apply(Command(0.95, 0.4)) == Command(1.0, 0.4)  # trim, then clamp
    guard.estop()
    assert guard.apply(Command(0.5, 0.4)) == STOP
    assert guard.stop_reason == "estop" and fake.stops


def test_missed_heartbeat_trips_and_latches_until_re_armed() -> None:
    clock, beat = Clock(), list[float | None]([100.0])
    guard, fake, trips = make(beat, clock, heartbeat_timeout_s=0.5)
    guard.arm()
    clock.t = 100.4
    guard.check()
    assert guard.armed and not trips
    clock.t = 100.6
    guard.check()
    assert not guard.armed and len(trips) == 1 and "heartbeat" in trips[0]
    assert fake.stops
    beat[0] = clock.t  # the link is back: still stopped until the operator re-arms
    assert guard.apply(Command(0.0, 0.5)) == STOP
    guard.arm()
    assert guard.apply(Command(0.0, 0.5)) == Command(0.0, 0.5)


def test_stalled_drive_loop_trips() -> None:
    clock, beat = Clock(), list[float | None]([100.0])
    guard, _, trips = make(beat, clock, stall_timeout_s=0.3)
    guard.arm()
    guard.apply(Command(0.0, 0.3))
    clock.t = 100.3  # budget = 0.3 + the expected cycle (0.05)
    beat[0] = clock.t
    guard.check()
    assert guard.armed
    clock.t = 100.36
    beat[0] = clock.t
    guard.check()
    assert not guard.armed and "stalled" in trips[0]


def test_watchdog_thread_stops_a_car_whose_loop_is_blocked_in_apply() -> None:
    release = threading.Event()

    class StuckBackend(FakeBackend):
        def apply(self, command: Command) -> Command:
            release.wait(5.0)  # an I2C write that hangs
            return super().apply(command)

    stuck = StuckBackend()
    beat: list[float | None] = [time.monotonic()]
    guard = GuardedBackend(stuck, heartbeat=lambda: beat[0], heartbeat_timeout_s=0.2)
    guard.arm()
    guard.start_watchdog()
    t = threading.Thread(target=guard.apply, args=(Command(0.0, 0.5),))
    t.start()
    t0 = time.monotonic()
    beat[0] = t0
    try:
        deadline = t0 + 2.0
        while not stuck.stops and time.monotonic() < deadline:
            time.sleep(0.005)
        assert stuck.stops, "the watchdog did not stop the car"
        assert stuck.stops[0] - t0 < 0.2 + 0.3  # heartbeat timeout + the 50 ms lock wait + scheduling slack
    finally:
        release.set()
        t.join()
        guard.close_watchdog()
