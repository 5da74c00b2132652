"""The world: wall hits (one infraction, one reset at rest on the centreline), lap events and lap times."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivelab.core.types import STOP, Command
from drivelab.sim import InfractionEvent, LapEvent, SimConfig, Simulator
from drivelab.sim.variance import LabVariance


def _hit_the_wall(sim: Simulator) -> None:
    sim.actuate(Command(1.0, 0.5))  # hard left on the first straight: off the inside edge
    for _ in range(400):
        sim.step(0.01)
        if sim.infractions:
            break
    sim.actuate(STOP)


def test_one_wall_hit_gives_one_infraction_and_one_reset() -> None:
    sim = Simulator(SimConfig(penalty_s=2.0))
    _hit_the_wall(sim)
    events = sim.drain_events()
    assert len(events) == 1
    hit = events[0]
    assert isinstance(hit, InfractionEvent)
    assert (hit.source, hit.kind, hit.lap) == ("sim", "wall", 1)
    assert abs(hit.lateral) + math.hypot(0.095, 0.15) > 0.375  # a body corner crossed the edge
    truth = sim.truth()
    assert abs(truth.lateral) < 0.01  # back on the centreline ...
    assert abs(truth.heading_error) < 0.02  # ... heading along the track ...
    assert truth.speed == 0.0  # ... at rest, the wheels at the servo's (drawn) trim
    assert truth.wheel_angle == pytest.approx(math.radians(sim.params.servo_trim_deg), abs=1e-12)
    assert truth.held and truth.infractions == 1
    assert math.remainder(truth.progress - hit.progress, 17.0) == pytest.approx(0.0, abs=0.05)
    # Held for the penalty time even if a command arrives, then free again; no second infraction.
    sim.actuate(Command(0.0, 0.5))
    sim.step(1.5)
    assert sim.truth().held and sim.truth().speed == 0.0
    sim.actuate(Command(0.0, 0.5))
    sim.step(1.0)
    after = sim.truth()
    assert not after.held and after.speed > 0.1
    assert sim.drain_events() == [] and sim.infractions == 1


def test_events_are_json_serialisable() -> None:
    sim = Simulator()
    _hit_the_wall(sim)
    data = json.loads(json.dumps([e.to_dict() for e in sim.events]))
    assert data[0]["type"] == "infraction" and data[0]["source"] == "sim"
    assert set(data[0]) >= {"time", "lap", "x", "y", "progress", "seq"}


def test_lap_event_on_forward_crossing_with_interpolated_time() -> None:
    sim = Simulator(SimConfig(start_progress=16.0))  # 1 m before the line, on the straight
    sim.actuate(Command(0.0, 0.4))
    crossing = None
    while sim.time < 5.0 and crossing is None:
        before = sim.truth()
        sim.step(sim.params.dt)
        after = sim.truth()
        if after.progress < before.progress:  # wrapped past the line
            crossing = (before, after)
    assert crossing is not None
    (lap,) = sim.drain_events()
    assert isinstance(lap, LapEvent)
    assert (lap.lap, lap.infractions, lap.source) == (1, 0, "sim")
    before, after = crossing
    assert before.time <= lap.time <= after.time
    assert lap.lap_time == pytest.approx(lap.time)  # the first lap is timed from the start
    assert sim.truth().lap == 2


def test_reversing_over_the_line_is_not_a_lap() -> None:
    sim = Simulator(SimConfig(start_progress=0.3))
    sim.actuate(Command(0.0, 0.0))
    sim.step(0.2)
    sim.actuate(Command(0.0, -0.8))  # reverse (armed after neutral at rest) back over the line
    sim.step(2.0)
    assert sim.truth().odometer < 0
    sim.actuate(Command(0.0, 0.6))  # and forward again over it
    sim.step(3.0)
    assert sim.laps == []  # neither crossing completes a lap: the car has not gone round


def test_transport_delay_reaches_the_actuators_later() -> None:
    sim = Simulator()
    sim.step(0.1)
    applied = sim.actuate(Command(float("nan"), 2.0))
    assert applied == Command(0.0, 1.0)  # clamped
    sim.step(sim.params.actuator_delay - 0.006)
    assert sim.actuator == STOP
    sim.step(0.012)
    assert sim.actuator == applied
    sim.stop_now()
    assert sim.actuator == STOP and sim.pending() == []


def test_lap_event_counts_the_infractions_of_its_lap() -> None:
    from drivelab.core.types import Observation
    from drivelab.sim import Teacher

    sim = Simulator(SimConfig(penalty_s=0.5, variance=LabVariance.none()))  # an even pace: no wander
    _hit_the_wall(sim)
    teacher = Teacher(sim, "expert")
    blank = np.zeros((1, 1, 3), np.uint8)
    seq = 0
    while len(sim.laps) < 2 and sim.time < 40.0:
        seq += 1
        sim.actuate(teacher(Observation(blank, sim.time, seq)))
        sim.step(0.05)
    first, second = sim.laps
    assert (first.lap, first.infractions) == (1, 1)
    assert (second.lap, second.infractions) == (2, 0)
    assert first.lap_time > second.lap_time + 0.4  # the hit, the penalty hold and the restart cost time
    assert second.lap_time == pytest.approx(second.time - first.time)
    assert json.loads(json.dumps(sim.truth().to_dict()))["lap"] == 3


def test_operator_reset_is_not_an_infraction() -> None:
    sim = Simulator()
    sim.actuate(Command(0.15, 0.5))
    sim.step(0.6)
    assert abs(sim.truth().lateral) > 0.02 and sim.truth().speed > 0.5
    sim.reset()
    truth = sim.truth()
    assert abs(truth.lateral) < 0.01 and truth.speed == 0.0 and not truth.held
    assert sim.events == [] and sim.pending() == []
    sim.reset(progress=16.5)  # back to just before the line: the next crossing completes lap 1
    sim.actuate(Command(0.0, 0.4))
    sim.step(2.0)
    assert [lap.lap for lap in sim.laps] == [1]
