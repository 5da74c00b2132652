"""What throttle means in each mode, and the max-throttle cap on every mode's command (docs/speed.md)."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest

from car_agent.agent import AgentConfig, CarAgent
from car_agent.backends.guard import GuardedBackend, GuardError
from car_agent.link import LinkConfig
from car_agent.pilots.modes import ModePilot, ModePilotError
from car_agent.pilots.onnx import OnnxPilot, build_pilot
from car_agent.pilots.remote import RemoteUserPilot
from drivelab.core import wire
from drivelab.core.types import Command, Observation
from drivelab.sim import make_sim
from tests.unit.car.carside import FakeBackend, WireServer
from tests.unit.car.test_agent import running


class Teacher:
    name = "teacher"

    def __call__(self, obs: Observation) -> Command:
        return Command(0.4, 0.9)  # its speed plan asks for 0.9


def frame(seq: int) -> Observation:
    return Observation(np.full((120, 160, 3), 80, np.uint8), capture_time=seq * 0.05, seq=seq)


def model(throttle: bool) -> OnnxPilot:
    from tests.unit.car.onnx_models import card_for, mean_model

    m = mean_model("NHWC", 1, 120, 160, throttle=throttle)
    return build_pilot(m, card_for(m, throttle=throttle), "thr" if throttle else "m", None)


def test_each_mode_takes_its_throttle_from_one_documented_place() -> None:
    remote = RemoteUserPilot()
    pilot = ModePilot(remote, teacher=Teacher())
    pilot.throttle = 0.33  # the operator's constant throttle
    remote.update(-0.2, 0.7)
    assert pilot.throttle_source() == "user"
    assert pilot(frame(1)) == Command(-0.2, 0.7)  # user: the remote user's throttle, not 0.33

    pilot.set_mode("teacher")
    assert pilot.throttle_source() == "speed_plan"
    assert pilot(frame(2)) == Command(0.4, 0.9)  # teacher at speed_plan: its own throttle
    pilot.teacher_throttle = "constant"
    assert pilot.throttle_source() == "constant"
    cmd = pilot(frame(3))
    assert cmd == Command(0.4, 0.33)  # the teacher steers at the operator's constant throttle
    decision = pilot.decision_for(3)
    assert decision is not None and decision.pilot == cmd and decision.label == 0.4

    steer = model(throttle=False)
    pilot.swap_model(steer)
    pilot.set_mode("pilot_steering")
    assert pilot.throttle_source() == "constant"
    out = pilot(frame(4))
    assert out.throttle == 0.33 and out.steering == steer(frame(4)).clamped().steering

    both = model(throttle=True)
    pilot.swap_model(both)
    pilot.set_mode("pilot")
    assert pilot.throttle_source() == "model"
    assert pilot(frame(5)).throttle == both(frame(5)).clamped().throttle  # the model's, not 0.33


def test_max_throttle_caps_every_command_at_actuation_and_only_lowers_it() -> None:
    backend = FakeBackend()
    guard = GuardedBackend(backend, heartbeat=lambda: math.inf)  # a heartbeat from the future: always linked
    guard.arm()
    guard.set_max_throttle(0.5)
    for asked, applied in ((0.9, 0.5), (-1.0, -0.5), (0.3, 0.3), (-0.2, -0.2), (0.0, 0.0)):
        assert guard.apply(Command(0.1, asked)).throttle == applied
    guard.set_max_throttle(0.0)
    assert guard.apply(Command(0.1, 0.8)) == Command(0.1, 0.0)  # a cap of 0 keeps the car still
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(GuardError, match="within"):
            guard.set_max_throttle(bad)
    assert guard.max_throttle == 0.0  # a refused cap changes nothing


def test_max_throttle_reaches_the_remote_user_and_the_teacher_and_is_reported() -> None:
    with WireServer() as server, running(server, FakeBackend(), max_throttle=0.6) as agent:
        hello = server.log.hellos[0]
        assert hello.state.max_throttle == 0.6 and hello.state.throttle_source == "user"
        assert hello.state.teacher_throttle == "speed_plan"
        assert server.command(wire.Arm(), "a").ok
        ack = server.command(wire.SetMaxThrottle(max_throttle=0.25), "m")
        assert ack.ok and ack.state is not None and ack.state.max_throttle == 0.25
        backend = agent.guard.backend
        assert isinstance(backend, FakeBackend)

        def throttles_after(mark: int) -> list[float]:
            with backend.lock:
                return [c.throttle for _, c in backend.applied[mark:]]

        mark = len(backend.applied)
        for _ in range(10):  # the remote user asks for full throttle
            server.send(wire.Drive(steering=0.0, throttle=1.0))
            server.wait_for(lambda: len(backend.applied) > mark + 2, what="drive commands applied")
        assert max(throttles_after(mark)) == 0.25

        ack = server.command(wire.SetMode(mode="teacher"), "t")  # the teacher asks for 0.35
        assert ack.ok and ack.state is not None and ack.state.throttle_source == "speed_plan"
        mark = len(backend.applied)
        server.wait_for(lambda: len(backend.applied) > mark + 5, what="teacher commands applied")
        assert set(throttles_after(mark + 1)) == {0.25}
    with pytest.raises(pydantic.ValidationError):
        wire.SetMaxThrottle(max_throttle=1.5)  # the wire refuses a cap above 1 before any car sees it


def test_teacher_throttle_option_is_all_or_nothing_and_needs_a_teacher() -> None:
    link = LinkConfig(server="http://127.0.0.1:9", token="t")
    car = make_sim(speed="slow")
    agent = CarAgent(
        AgentConfig(car_id="a", backend="sim", throttle=0.42), car.backend, link, teacher=car.teacher
    )
    assert agent.state().teacher_throttle == "speed_plan" and car.teacher.fixed_throttle is None
    agent.execute(wire.SetPilotOptions(teacher_throttle="constant"))
    assert car.teacher.fixed_throttle == 0.42  # the predictive teacher plans with the applied throttle
    agent.execute(wire.SetThrottle(throttle=0.38))
    assert car.teacher.fixed_throttle == 0.38
    agent.execute(wire.SetPilotOptions(teacher_speed_m_s=0.9))  # kept for the plan, the constant stays
    assert car.teacher.plan.speed == 0.9 and car.teacher.fixed_throttle == 0.38
    state = agent.state()
    assert state.teacher_speed_m_s == 0.9 and state.teacher_throttle == "constant"
    agent.execute(wire.SetPilotOptions(teacher_throttle="speed_plan"))
    assert car.teacher.fixed_throttle is None
    no_teacher = CarAgent(AgentConfig(car_id="b", backend="fake"), FakeBackend(), link)
    with pytest.raises(ModePilotError, match="has none"):
        no_teacher.execute(wire.SetPilotOptions(teacher_throttle="constant", pipelined=True))
    assert not no_teacher.delay.pipelined and no_teacher.state().teacher_throttle is None
    with pytest.raises(ValueError, match="max_throttle"):
        AgentConfig(car_id="c", backend="fake", max_throttle=1.2)
