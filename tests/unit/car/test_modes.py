"""The mode switch: who drives in each mode, and what each frame reports as pilot output and label."""

from __future__ import annotations

import numpy as np
import pytest

from car_agent.pilots.modes import ModePilot, ModePilotError
from car_agent.pilots.onnx import OnnxPilot, build_pilot
from car_agent.pilots.remote import RemoteUserPilot
from drivelab.core.types import STOP, Command, Observation
from tests.unit.car.onnx_models import card_for, mean_model


class CountingTeacher:
    name = "teacher"

    def __init__(self) -> None:
        self.calls = 0
        self.labels = 0

    def __call__(self, obs: Observation) -> Command:
        self.calls += 1
        return Command(0.4, 0.5)

    def label(self, obs: Observation) -> float:
        self.labels += 1
        return 0.4


def obs(seq: int, value: int = 51) -> Observation:
    return Observation(np.full((120, 160, 3), value, np.uint8), capture_time=seq * 0.05, seq=seq)


def model(throttle: bool = False) -> OnnxPilot:
    m = mean_model("NHWC", 1, 120, 160, throttle=throttle)
    return build_pilot(m, card_for(m, throttle=throttle), "thr" if throttle else "m", None)


def test_user_mode_with_the_teacher_as_label_does_not_count_teacher_commands() -> None:
    remote = RemoteUserPilot()
    teacher = CountingTeacher()
    mp = ModePilot(remote, teacher=teacher, label_from_teacher=True)
    remote.update(-0.3, 0.2)
    assert mp(obs(1)) == Command(-0.3, 0.2)
    d = mp.decision_for(1)
    assert d is not None and (d.mode, d.pilot, d.label) == ("user", Command(-0.3, 0.2), 0.4)
    assert teacher.calls == 0 and teacher.labels == 1  # a predictive teacher's queue is not disturbed
    assert mp.decision_for(1) is None  # reported once


def test_teacher_mode_drives_with_the_teacher() -> None:
    teacher = CountingTeacher()
    mp = ModePilot(RemoteUserPilot(), teacher=teacher, label_from_teacher=True, mode="teacher")
    assert mp(obs(1)) == Command(0.4, 0.5)
    d = mp.decision_for(1)
    assert d is not None and d.label == 0.4 and teacher.calls == 1 and teacher.labels == 0


def test_shadow_model_reports_its_output_while_the_user_drives() -> None:
    remote = RemoteUserPilot()
    mp = ModePilot(remote)
    with pytest.raises(ModePilotError):
        mp.set_shadow(True)
    mp.swap_model(model())
    mp.set_shadow(True)
    remote.update(0.1, 0.3)
    assert mp(obs(1, value=102)) == Command(0.1, 0.3)  # the user still drives
    d = mp.decision_for(1)
    assert d is not None and d.pilot.steering == pytest.approx(0.4, abs=1e-3) and d.label == 0.1


def test_pilot_modes_need_a_model_and_pilot_needs_throttle() -> None:
    mp = ModePilot(RemoteUserPilot())
    for mode in ("pilot_steering", "pilot", "teacher"):
        with pytest.raises(ModePilotError):
            mp.set_mode(mode)
    with pytest.raises(ModePilotError):
        mp.set_mode("reverse")
    mp.swap_model(model())
    mp.set_mode("pilot_steering")
    mp.throttle = 0.35
    assert mp(obs(1, value=51)) == Command(pytest.approx(0.2, abs=1e-3), 0.35)  # type: ignore[arg-type]
    with pytest.raises(ModePilotError, match="throttle"):
        mp.set_mode("pilot")
    mp.swap_model(model(throttle=True))
    mp.set_mode("pilot")
    assert mp(obs(2)).throttle == pytest.approx(0.5)
    with pytest.raises(ModePilotError, match="throttle"):
        mp.swap_model(model())  # would leave 'pilot' mode without a throttle
    assert mp.model is not None and mp.model.outputs_throttle


def test_user_pilot_goes_to_stop_without_fresh_drive_messages() -> None:
    t = [0.0]
    remote = RemoteUserPilot(timeout_s=0.5, now=lambda: t[0])
    assert remote.current() == STOP
    remote.update(0.5, float("nan"))
    assert remote.current() == Command(0.5, 0.0)
    t[0] = 0.6
    assert remote.current() == STOP


def test_decisions_are_bounded() -> None:
    mp = ModePilot(RemoteUserPilot(), keep_decisions=8)
    for seq in range(1, 50):
        mp(obs(seq))
    assert mp.decision_for(1) is None and mp.decision_for(49) is not None
