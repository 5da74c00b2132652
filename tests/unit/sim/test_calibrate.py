"""`drivelab sim calibrate`: measurements simulated on a known car give that car's parameters back."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivelab.cli import main
from drivelab.core.types import Command
from drivelab.sim import SimConfig
from drivelab.sim.calibrate import (
    calibrate,
    full_lock_circle,
    parse_measurements,
)
from drivelab.sim.carfile import changed_fields, load_car_file, save_car_file
from drivelab.sim.errors import SimConfigError
from drivelab.sim.physics import CarParams
from drivelab.sim.variance import LabVariance
from drivelab.sim.world import Simulator

TRUTH = replace(
    CarParams(),
    max_steer_deg=23.0,
    cornering_stiffness_front=CarParams().cornering_stiffness_front * 0.6,
    cornering_stiffness_rear=CarParams().cornering_stiffness_rear * 0.6,
    servo_tau=0.085,
    actuator_delay=0.04,
    rolling_decel=0.3,
    coast_decel=0.5,
    aero_drag=0.03,
    servo_jitter=0.0,
    mu=math.tan(math.radians(40.0)),  # what the tilt test below measures
)


def _decay(a0: float, c: float, v0: float, dt: float = 0.05) -> list[tuple[float, float]]:
    """Closed form of dv/dt = -(a0 + c v^2) from v0 until rest, sampled every dt."""
    k = math.sqrt(a0 * c)
    phase = math.atan(v0 * math.sqrt(c / a0))
    out, t = [], 0.0
    while True:
        v = math.sqrt(a0 / c) * math.tan(phase - k * t)
        if v <= 0:
            return out
        out.append((round(t, 4), round(v, 5)))
        t += dt


def _steering_step(p: CarParams, steering: float = 0.3) -> list[tuple[float, float]]:
    """The wheel angle (deg) after a steering step at t = 0, through the world's transport delay."""
    sim = Simulator(SimConfig(car=p, variance=LabVariance.none()))
    samples = [(-0.01, 0.0)]
    sim.actuate(Command(steering, 0.0))
    for i in range(1, 80):
        sim.step_to(i * 0.005)
        samples.append((round(i * 0.005, 4), math.degrees(sim.car.delta)))
    return samples


def _measurements() -> dict:
    fast = full_lock_circle(TRUTH, 1.5)
    assert fast is not None
    return {
        "name": "test car",
        "turning_circle_m": TRUTH.turning_diameter,
        "fast_circle": {"diameter_m": fast, "speed_m_s": 1.5},
        "coast_down": {"samples": _decay(TRUTH.rolling_decel + TRUTH.coast_decel, TRUTH.aero_drag, 2.5)},
        "roll_down": {"samples": _decay(TRUTH.rolling_decel, TRUTH.aero_drag, 2.5)},
        "steering_step": {"samples": _steering_step(TRUTH)},
        "servo_rate_s_per_60deg": 0.2,
        "tilt_slide_deg": 40.0,
    }


def test_simulated_measurements_give_the_car_back() -> None:
    result = calibrate(parse_measurements(_measurements()))
    p = result.params
    assert p.max_steer_deg == pytest.approx(23.0, abs=0.05)
    assert p.cornering_stiffness_front == pytest.approx(TRUTH.cornering_stiffness_front, rel=0.05)
    assert p.cornering_stiffness_rear / p.cornering_stiffness_front == pytest.approx(
        CarParams().cornering_stiffness_rear / CarParams().cornering_stiffness_front
    )
    assert p.rolling_decel == pytest.approx(0.3, rel=0.03)
    assert p.coast_decel == pytest.approx(0.5, rel=0.05)
    assert p.aero_drag == pytest.approx(0.03, rel=0.1)
    assert p.actuator_delay == pytest.approx(0.04, abs=0.006)
    assert p.servo_tau == pytest.approx(0.085, rel=0.12)
    assert p.servo_slew == pytest.approx(math.radians(60) / 0.2)
    assert p.mu == pytest.approx(math.tan(math.radians(40.0)))
    names = {d.name for d in result.derived}
    assert {"max_steer_deg", "cornering_stiffness_front", "servo_tau", "coast_decel", "mu"} <= names


def test_no_measurable_understeer_keeps_the_literature_tyres() -> None:
    m = _measurements()
    m["fast_circle"] = {"diameter_m": CarParams(max_steer_deg=23.0).turning_diameter, "speed_m_s": 0.8}
    result = calibrate(parse_measurements(m))
    assert result.params.cornering_stiffness_front == CarParams().cornering_stiffness_front
    assert any("no measurable" in n for n in result.notes)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"turning_circle_m": 0.4}, "impossible"),
        ({"turning_circle_m": -1}, "turning_circle_m"),
        ({"fast_circle": {"diameter_m": 9.0, "speed_m_s": 1.5}}, "probably slid"),
        ({"fast_circle": {"diameter_m": 1.2, "speed_m_s": 1.5}}, "tighter than the walking-pace circle"),
        ({"fast_circle": {"diameter_m": 1.5}}, "exactly one of"),
        ({"coast_down": {"samples": [[0, 1], [0.1, 1.1], [0.2, 1.2], [0.3, 1.3], [0.4, 1.4]]}}, "fall"),
        (
            {"steering_step": {"samples": [[0, 0], [0.1, 0.1], [0.2, 0.1], [0.3, 0.1], [0.4, 0]]}},
            "1 degree",
        ),
        ({"wheel_base": 0.3}, "Extra inputs"),
        ({"tilt_slide_deg": 89}, "tilt_slide_deg"),
    ],
)
def test_bad_measurements_are_refused_with_the_field_named(change: dict, message: str) -> None:
    m = {**_measurements(), **change}
    with pytest.raises(SimConfigError, match=message):
        calibrate(parse_measurements(m))


def test_car_file_round_trip_and_errors(tmp_path: Path) -> None:
    result = calibrate(parse_measurements(_measurements()))
    path = save_car_file(tmp_path / "car.json", result.params, name="test car", provenance={"x": 1})
    assert changed_fields(load_car_file(path)) == changed_fields(result.params)
    assert changed_fields(load_car_file(path))["max_steer_deg"] == pytest.approx(23.0, abs=0.05)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"params": {"max_steer": 20}}))
    with pytest.raises(SimConfigError, match="unknown car parameter"):
        load_car_file(bad)
    bad.write_text(json.dumps({"params": {"mu": -1}}))
    with pytest.raises(SimConfigError, match=r"bad.json.*mu"):
        load_car_file(bad)
    bad.write_text("{not json")
    with pytest.raises(SimConfigError, match="not a JSON car file"):
        load_car_file(bad)
    with pytest.raises(SimConfigError, match="cannot read"):
        load_car_file(tmp_path / "missing.json")


def test_decay_helper_is_the_model_it_fits() -> None:
    samples = np.asarray(_decay(0.8, 0.03, 2.5))
    decel = -np.diff(samples[:, 1]) / np.diff(samples[:, 0])
    vm = 0.5 * (samples[1:, 1] + samples[:-1, 1])
    assert np.allclose(decel, 0.8 + 0.03 * vm**2, rtol=0.01)


REPO = Path(__file__).resolve().parents[3]


def test_cli_calibrates_the_documented_example_and_sim_drive_uses_the_car_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "car.json"
    example = REPO / "docs" / "examples" / "car-measurements.json"
    assert main(["sim", "calibrate", str(example), "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["params"] == json.loads(out.read_text())["params"]
    assert report["capability_lap_s"] < 8.33  # the documented example car can lap the paper's track fast
    steer = load_car_file(out).max_steer_deg
    assert steer == pytest.approx(report["params"]["max_steer_deg"], abs=1e-5)
    code = main(["sim", "drive", "--car", str(out), "--laps", "1", "--json", "--quiet", "--variance", "none"])
    drive = json.loads(capsys.readouterr().out)
    assert code == 0 and drive["settings"]["car_file"] == str(out)


def test_cli_refuses_a_bad_file_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "m.json"
    bad.write_text(json.dumps({"turning_circle_m": 1.36, "fast_circle": {"diameter_m": 1.5}}))
    assert main(["sim", "calibrate", str(bad), "--no-capability"]) == 2
    err = capsys.readouterr().err
    assert "fast_circle" in err and "exactly one of" in err and "Traceback" not in err
    assert main(["sim", "drive", "--car", str(bad), "--laps", "1"]) == 2
    assert "car file" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"coast_down": {"from_speed_m_s": 2.0, "distance_m": 0.01}}, "outside what a 1:10 car has"),
        ({"roll_down": {"from_speed_m_s": 2.0, "distance_m": 1.5}}, "roll_down: the car with the motor"),
    ],
)
def test_implausible_derived_values_name_the_measurement(change: dict, message: str) -> None:
    m = {**_measurements(), **change}
    m.pop("fast_circle")
    with pytest.raises(SimConfigError, match=message):
        calibrate(parse_measurements(m))


def test_a_coast_down_with_no_drag_brake_still_writes_a_loadable_car(tmp_path: Path) -> None:
    same = {"from_speed_m_s": 2.0, "distance_m": 3.0}  # motor unplugged or not: the ESC brakes nothing
    m = {"turning_circle_m": 1.36, "coast_down": same, "roll_down": same}
    result = calibrate(parse_measurements(m))
    path = save_car_file(tmp_path / "car.json", result.params, name="x", provenance={})
    assert load_car_file(path).coast_decel > 0 and any("no drag brake" in n for n in result.notes)


def test_cli_write_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = REPO / "docs" / "examples" / "car-measurements.json"
    for out in (tmp_path / "missing" / "car.json", tmp_path):
        assert main(["sim", "calibrate", str(example), "-o", str(out), "--no-capability"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: cannot write") and "Traceback" not in err
