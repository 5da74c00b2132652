"""Car physics: turning circle, servo lag and slew, sliding wide, throttle, validation, battery/heat drift."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivelab.core.types import Observation
from drivelab.sim import CarParams, SimConfig, SimConfigError, Simulator, Teacher
from drivelab.sim.physics import CarPhysics, G


def _drive(car: CarPhysics, steering: float, throttle: float, seconds: float) -> list[tuple[float, ...]]:
    out: list[tuple[float, ...]] = []
    for _ in range(round(seconds / car.p.dt)):
        car.step(steering, throttle)
        out.append((car.x, car.y, car.yaw, car.v, car.delta))
    return out


def test_turning_diameter_is_within_the_papers_limit() -> None:
    p = CarParams()
    assert p.turning_diameter <= 1.4  # outer front wheel, as the paper measures it
    car = CarPhysics(p)
    trace = np.array(_drive(car, 1.0, 0.2, 12.0))[-1600:]  # steady circle at walking speed
    x, y = trace[:, 0], trace[:, 1]
    # Algebraic circle fit: x^2 + y^2 + D x + E y + F = 0.
    (d, e, f), *_ = np.linalg.lstsq(np.stack([x, y, np.ones_like(x)], 1), -(x * x + y * y), rcond=None)
    diameter = 2 * math.sqrt(d * d / 4 + e * e / 4 - f)  # body centre
    assert 0.9 < diameter < 1.4 - p.body_width


def test_servo_is_a_first_order_lag_with_a_slew_limit() -> None:
    p = CarParams(servo_jitter=0.0)
    car = CarPhysics(p)
    trace = _drive(car, 1.0, 0.0, 0.5)
    deltas = np.array([t[4] for t in trace])
    per_step = np.diff(deltas, prepend=0.0)
    assert per_step.max() <= p.servo_slew * p.dt + 1e-12  # slew limit
    assert deltas[-1] == pytest.approx(p.max_steer, rel=1e-3)  # settles at full lock
    # Without the slew limit the lag reaches 63 % of the step after one time constant.
    fast = CarPhysics(CarParams(servo_jitter=0.0, servo_slew=1000.0))
    lag = _drive(fast, 1.0, 0.0, p.servo_tau)
    assert lag[-1][4] / p.max_steer == pytest.approx(1 - math.exp(-1), abs=0.01)


def test_throttle_response_deadband_and_brake() -> None:
    car = CarPhysics(CarParams())
    _drive(car, 0.0, CarParams().esc_deadband * 0.9, 2.0)
    assert car.v == 0.0  # inside the ESC deadband nothing moves
    trace = _drive(car, 0.0, 0.5, 3.0)
    v = np.array([t[3] for t in trace])
    assert np.all(np.diff(v) >= -1e-4) and v[-1] > 1.5  # smooth rise with inertia (servo jitter aside)
    t63 = np.argmax(v > 0.63 * v[-1]) * car.p.dt
    assert 0.2 < t63 < 0.6  # motor lag tau ~0.35 s
    _drive(car, 0.0, -1.0, 1.5)
    assert car.v == 0.0  # braked to a stop, and held: a hobby ESC reverses only after neutral
    _drive(car, 0.0, 0.0, 0.1)
    _drive(car, 0.0, -0.6, 1.0)
    assert car.v < -0.3  # neutral, then reverse


def test_beyond_the_tyres_limit_the_car_slides_wide() -> None:
    """Full lock at 3 m/s asks for ~16 m/s^2 (kinematic); the tyres give at most mu*g, the car slides.

    The first landing capped the path's curvature at mu*g/v^2; the dynamic model's tyres saturate instead
    (the wheel-angle and friction-circle figures are in test_sim_dynamics.py)."""
    p = CarParams(servo_jitter=0.0)
    car = CarPhysics(p)
    _drive(car, 0.0, 0.75, 3.0)
    v0 = car.v
    assert v0 > 2.8
    trace = np.array(_drive(car, 1.0, 0.75, 0.8))
    vel = np.diff(trace[:, :2], axis=0) / p.dt  # world-frame velocity of the CG
    acc = np.diff(vel, axis=0) / p.dt
    assert np.linalg.norm(acc, axis=1).max() <= p.mu * G + p.rolling_decel + p.aero_drag * v0 * v0 + 0.05
    speed = np.linalg.norm(vel, axis=1)
    a_perp = speed[1:] * np.diff(np.unwrap(np.arctan2(vel[:, 1], vel[:, 0]))) / p.dt  # path's lateral accel
    demand = trace[2:, 3] ** 2 * np.tan(trace[2:, 4]) / p.wheelbase  # what the wheels point at, no slip
    assert demand.max() > 1.4 * p.mu * G
    assert np.abs(a_perp).max() <= p.mu * G * 1.01


def test_invalid_parameters_are_refused() -> None:
    with pytest.raises(SimConfigError, match="dt"):
        CarParams(dt=0.5)
    with pytest.raises(SimConfigError, match="mu"):
        CarParams(mu=float("nan"))
    with pytest.raises(SimConfigError, match="start_charge"):
        CarParams(start_charge=1.5)
    with pytest.raises(SimConfigError, match="cg_to_front"):
        CarParams(cg_to_front=0.3)
    with pytest.raises(SimConfigError, match="v_dynamic"):
        CarParams(v_kinematic=0.5, v_dynamic=0.4)
    with pytest.raises(SimConfigError, match="servo_backlash_deg"):
        CarParams(servo_backlash_deg=-1.0)
    with pytest.raises(SimConfigError, match="cornering_stiffness_rear"):
        CarParams(cornering_stiffness_rear=0.0)
    with pytest.raises(SimConfigError, match="max_steer_deg"):
        CarParams(max_steer_deg=120.0)  # tan(120 deg) < 0: full left lock would turn the car right
    car = CarPhysics(CarParams())
    with pytest.raises(SimConfigError, match="mu_scale"):
        car.step(0.0, 0.5, mu_scale=float("nan"))
    with pytest.raises(SimConfigError, match="dt"):
        car.step(0.0, 0.5, dt=0.01)  # longer than CarParams.dt


def test_same_seed_same_trajectory_and_another_seed_differs() -> None:
    def run(seed: int) -> np.ndarray:
        return np.array(_drive(CarPhysics(CarParams(), seed=seed), 0.3, 0.5, 2.0))

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


@pytest.mark.slow
def test_fixed_throttle_lap_time_drifts_with_battery_and_heat() -> None:
    """The paper: at a fixed throttle the real car slows as the battery drains and the motor heats."""
    sim = Simulator(SimConfig())
    teacher = Teacher(sim, "fast", fixed_throttle=0.40)
    img = np.zeros((1, 1, 3), np.uint8)
    seq = 0
    while sim.time < 15 * 60:
        seq += 1
        sim.actuate(teacher(Observation(img, sim.time, seq)))
        sim.step(0.05)
    laps = [lap.lap_time for lap in sim.laps]
    early, late = np.mean(laps[1:4]), np.mean(laps[-3:])
    assert sim.infractions == 0
    assert 11.5 < early < 13.5
    assert 0.04 < late / early - 1 < 0.10  # several percent slower after 15 minutes (prototype +7 %)
    truth = sim.truth()
    assert truth.battery_voltage < 8.1 and truth.motor_temp_rise > 10
