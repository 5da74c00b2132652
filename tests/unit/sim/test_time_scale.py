"""`--time-scale`: the live simulated car's world runs up to K times faster than the wall clock."""

from __future__ import annotations

import itertools
import time

import pytest

from car_agent.drive import DriveLoop
from drivelab.core.types import Command
from drivelab.sim import make_sim
from drivelab.sim.backend import PacedClock
from drivelab.sim.errors import SimError


class FakeWall:
    def __init__(self) -> None:
        self.t = 1000.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.slept.append(dt)
        self.t += dt


def test_paced_clock_waits_one_kth_of_sim_time_and_never_bursts_to_catch_up() -> None:
    wall = FakeWall()
    clock = PacedClock(20.0, wall=wall, sleep=wall.sleep)
    start = clock.now()
    clock.sleep_until(start + 1.0)  # one sim second
    assert clock.now() == start + 1.0 and wall.slept == [pytest.approx(0.05)]
    wall.t += 10.0  # the CPU was busy for 10 s of wall time: the world did not move meanwhile
    assert clock.now() == start + 1.0
    clock.sleep_until(start + 1.05)
    assert clock.now() == start + 1.05 and len(wall.slept) == 1  # late: no wait, and the lag is forgiven
    clock.sleep_until(start + 2.05)
    assert wall.slept[-1] == pytest.approx(0.05)  # paced again from there, not racing 10 s of backlog
    for bad in (0.0, float("nan"), 5000.0):
        with pytest.raises(SimError, match="time scale"):
            PacedClock(bad)


def test_a_time_scaled_live_car_decides_at_20_hz_of_sim_time_faster_than_the_wall_clock() -> None:
    car = make_sim(realtime=True, time_scale=10.0)
    captured: list[float] = []
    loop = DriveLoop(
        car.backend,
        lambda obs: Command(0.0, 0.4),
        car.clock,
        hz=20.0,
        sinks=[lambda record: captured.append(record.obs.capture_time)],
    )
    started = time.monotonic()
    stats = loop.run(max_frames=60)  # 3 s of sim time
    wall = time.monotonic() - started
    gaps = [b - a for a, b in itertools.pairwise(captured)]
    assert stats.frames == 60 and all(g == pytest.approx(0.05, abs=0.002) for g in gaps)
    sim_s = car.sim.time
    assert sim_s == pytest.approx(3.0, abs=0.1)  # every frame 50 ms of sim time apart
    assert wall < 3.0 / 10.0 * 3  # ~0.3 s at 10x, with room for a loaded machine
    assert car.sim.progress > 0.3  # and it drove (m along the track)
    with pytest.raises(SimError, match="live"):
        make_sim(time_scale=10.0)  # virtual time already runs flat out
