"""The car agent with the real simulator backend: operator reset and the teacher's target speed."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pydantic
import pytest

from car_agent.agent import AgentConfig, CarAgent
from car_agent.link import LinkConfig
from car_agent.pilots.modes import ModePilotError
from drivelab.core import wire
from drivelab.core.types import Command, Observation
from drivelab.sim import LabVariance, SimCar, SimConfig, make_sim
from tests.unit.car.carside import FakeBackend, WireServer


def sim_agent(server_url: str, car: SimCar, mode: wire.Mode) -> CarAgent:
    config = AgentConfig(car_id="sim-t", backend="sim", mode=mode, armed_at_start=True)
    link = LinkConfig(server=server_url, token="t", backoff_initial_s=0.05, backoff_max_s=0.2)
    return CarAgent(config, car.backend, link, teacher=car.teacher, label_from_teacher=True, clock=car.clock)


@contextmanager
def running(agent: CarAgent, server: WireServer) -> Iterator[CarAgent]:
    stop = threading.Event()
    thread = threading.Thread(target=agent.run, args=(stop,))
    thread.start()
    try:
        server.wait_for(lambda: agent.guard.armed or None, what="armed")
        yield agent
    finally:
        stop.set()
        thread.join(5.0)
        assert not thread.is_alive()


def test_reset_puts_the_sim_car_back_on_the_centreline_at_rest() -> None:
    car = make_sim(realtime=True)
    with WireServer() as server, running(sim_agent(server.url, car, "user"), server) as agent:
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and abs(car.sim.truth().lateral) < 0.08:
            server.send(wire.Drive(steering=1.0, throttle=0.5))  # hard left: off the centreline
            time.sleep(0.05)
        assert abs(car.sim.truth().lateral) >= 0.08 and car.sim.car.v > 0.1
        infractions = car.sim.infractions
        ack = server.command(wire.Reset(), "r1")
        assert ack.ok, ack.error
        truth = car.sim.truth()
        assert abs(truth.lateral) < 0.02 and abs(car.sim.car.v) < 0.05
        assert car.sim.infractions == infractions
        server.wait_for(
            lambda: any(isinstance(m, wire.Event) and m.kind == "reset" for m in server.log.texts) or None,
            what="reset event",
        )
        assert agent.pilot.mode == "user"


class NoResetBackend:
    """A backend without reset(), like the Donkey hardware backend."""

    def __init__(self) -> None:
        self.inner = FakeBackend()

    def read(self) -> Observation:
        return self.inner.read()

    def apply(self, command: Command) -> Command:
        return self.inner.apply(command)

    def stop(self) -> None:
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


def test_reset_on_a_backend_that_cannot_is_acked_with_the_reason() -> None:
    config = AgentConfig(car_id="hw", backend="donkey", armed_at_start=True)
    with WireServer() as server:
        agent = CarAgent(config, NoResetBackend(), LinkConfig(server=server.url, token="t"))
        with running(agent, server):
            ack = server.command(wire.Reset(), "r1")
            assert not ack.ok and ack.error is not None
            assert "backend 'donkey' cannot reset the car" in ack.error and "by hand" in ack.error
            assert ack.state is not None and ack.state.armed  # refused, nothing else changed


@pytest.mark.slow
def test_operator_sets_the_teachers_target_speed() -> None:
    car = make_sim(realtime=True, speed="fast")
    with WireServer() as server, running(sim_agent(server.url, car, "teacher"), server):
        ack = server.command(wire.SetPilotOptions(teacher_speed_m_s=0.45), "s1")
        assert ack.ok, ack.error
        assert car.teacher.plan.speed == pytest.approx(0.45)
        time.sleep(2.5)  # motor time constant ~0.35 s: settled well within this
        assert car.sim.car.v == pytest.approx(0.45, abs=0.12)
        ack = server.command(wire.SetPilotOptions(teacher_speed_m_s=1.3), "s2")
        assert ack.ok
        time.sleep(2.5)
        assert car.sim.car.v == pytest.approx(1.3, abs=0.25)


def test_teacher_speed_is_validated_and_refused_where_it_cannot_apply() -> None:
    for bad in (0.0, 6.5, float("nan")):
        with pytest.raises(pydantic.ValidationError):
            wire.SetPilotOptions(teacher_speed_m_s=bad)
    link = LinkConfig(server="http://127.0.0.1:9", token="t")
    expert = make_sim(SimConfig(variance=LabVariance.none()), speed="expert")  # no pace wander around the cap
    agent = CarAgent(AgentConfig(car_id="x", backend="sim"), expert.backend, link, teacher=expert.teacher)
    agent.set_teacher_speed(1.6)  # the curvature profile is re-planned under the new cap
    assert expert.teacher.plan.profile and expert.teacher.plan.speed == 1.6
    assert expert.teacher.target_speed(0.0, 0.0) <= 1.6
    no_teacher = CarAgent(AgentConfig(car_id="y", backend="fake"), FakeBackend(), link)
    with pytest.raises(ModePilotError, match="has none"):
        no_teacher.set_teacher_speed(1.0)
    fixed = make_sim(speed="slow")
    fixed.teacher.fixed_throttle = 0.3
    agent = CarAgent(AgentConfig(car_id="z", backend="sim"), fixed.backend, link, teacher=fixed.teacher)
    agent.set_teacher_speed(0.9)
    assert fixed.teacher.plan.speed == 0.9 and fixed.teacher.fixed_throttle is None


def test_pilot_options_are_applied_all_or_nothing() -> None:
    link = LinkConfig(server="http://127.0.0.1:9", token="t")
    car = make_sim(speed="fast")
    agent = CarAgent(AgentConfig(car_id="a", backend="sim"), car.backend, link, teacher=car.teacher)
    before_plan, before_delay = car.teacher.plan, agent.delay
    # shadow needs a model and this car has none: the valid speed and delay fields must not apply either
    refused = wire.SetPilotOptions(teacher_speed_m_s=0.5, pipelined=True, compute="nominal", shadow=True)
    with pytest.raises(ModePilotError, match="shadow mode needs a model"):
        agent.execute(refused)
    assert car.teacher.plan == before_plan and agent.delay == before_delay and not agent.pilot.shadow
    no_teacher = CarAgent(AgentConfig(car_id="b", backend="fake"), FakeBackend(), link)
    with pytest.raises(ModePilotError, match="has none"):
        no_teacher.execute(wire.SetPilotOptions(teacher_speed_m_s=0.5, pipelined=True))
    assert no_teacher.delay == before_delay
    agent.execute(wire.SetPilotOptions(teacher_speed_m_s=0.5, pipelined=True, nominal_compute_ms=40.0))
    assert car.teacher.plan.speed == 0.5 and agent.delay.pipelined
    assert agent.delay.nominal_compute_s == pytest.approx(0.040)


def test_a_predictive_teacher_plans_for_every_delay_change() -> None:
    link = LinkConfig(server="http://127.0.0.1:9", token="t")
    car = make_sim(speed="fast", predictive=True)
    agent = CarAgent(AgentConfig(car_id="p", backend="sim"), car.backend, link, teacher=car.teacher)
    agent.execute(wire.SetDelay(artificial_delay_ms=100))  # set_delay used to leave the teacher behind
    assert agent.delay.compute == "measured" and car.teacher.latency_s == pytest.approx(0.100)
    agent.execute(wire.SetPilotOptions(compute="nominal", nominal_compute_ms=40.0))
    assert car.teacher.latency_s == pytest.approx(0.140)
