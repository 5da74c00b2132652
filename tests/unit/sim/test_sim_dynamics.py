"""The dynamic single-track car: capability, steady-state steering, traction and friction-circle limits, servo
trim and backlash, friction patches, step-size convergence, noise per unit time, determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from car_agent.drive import DelayConfig
from drivelab.sim import CarParams, SimConfig, SimConfigError, SpeedPlan
from drivelab.sim.characterize import (
    ConvergenceSetting,
    capability_lap,
    dt_convergence,
    steering_curve,
    turn_shift,
)
from drivelab.sim.events import InfractionEvent
from drivelab.sim.physics import CarPhysics, G
from drivelab.sim.session import drive_laps
from drivelab.sim.variance import LabVariance

QUIET = CarParams(servo_jitter=0.0)
PAPER_EXPERT_LAP_S = 8.33


def _run(car: CarPhysics, steering: float, throttle: float, seconds: float, **kw: float) -> np.ndarray:
    """(t, x, y, yaw, v, vy, yaw_rate, delta) after every step."""
    rows = []
    for i in range(round(seconds / car.p.dt)):
        car.step(steering, throttle, **kw)  # type: ignore[arg-type]
        rows.append((i * car.p.dt, car.x, car.y, car.yaw, car.v, car.vy, car.yaw_rate, car.delta))
    return np.array(rows)


def test_capability_the_car_can_lap_faster_than_the_papers_expert() -> None:
    """The paper's car averaged 8.33 s at expert pace: tyres that cannot beat that are too weak."""
    cap = capability_lap(plans=(SpeedPlan(4.0, profile=True, lat_accel=6.0, brake_accel=4.0),), laps=2)
    assert cap.plan is not None and cap.tried[0]["hits"] == 0
    assert cap.lap_time_s < PAPER_EXPERT_LAP_S - 1.0  # measured 6.5 s: the check has a margin
    weak = capability_lap(
        plans=(SpeedPlan(4.0, profile=True, lat_accel=6.0, brake_accel=4.0),),
        laps=2,
        car=CarParams(mu=0.35, cornering_stiffness_front=1.0, cornering_stiffness_rear=2.5),
    )
    assert weak.plan is None or weak.lap_time_s > cap.lap_time_s  # the check can fail: weak tyres slide off


def test_steering_per_lateral_acceleration_at_three_speeds_understeers_as_the_parameters_imply() -> None:
    curves = steering_curve(points=8, settle_s=3.0)
    assert set(curves) == {0.7, 1.14, 2.2}
    k_us = QUIET.understeer_gradient  # rad per m/s^2: (1/C_f - 1/C_r) / (mu g) > 0 for f1tenth's tyres
    assert k_us > 0
    for speed, pts in curves.items():
        assert len(pts) >= 6, speed
        a_y = np.array([p.lat_accel for p in pts])
        wheel = np.array([p.wheel_deg for p in pts])
        slip = wheel - np.array([p.kinematic_deg for p in pts])
        assert np.all(np.diff(a_y) > 0) and np.all(np.diff(wheel) > 0)  # monotone
        assert np.all(np.diff(slip) > 0) and slip[-1] > 0.15  # understeer grows with a_y
        if speed == 2.2:  # linear range: slip = K * a_y (slower, the front wheels' drive pull is felt too)
            lin = a_y < 0.4 * QUIET.mu * G
            assert np.allclose(slip[lin], np.degrees(k_us * a_y[lin]), rtol=0.15)
        # the closed form the teacher inverts agrees with the driven circles
        assert np.allclose(wheel, [p.model_deg for p in pts], atol=0.5)
    # More speed, more lateral acceleration at full lock, and more understeer there.
    full = {speed: pts[-1] for speed, pts in curves.items()}
    assert full[0.7].lat_accel < full[1.14].lat_accel < full[2.2].lat_accel
    assert full[2.2].wheel_deg - full[2.2].kinematic_deg > 2.0  # measured 2.7 deg at 7.9 m/s^2
    # Swapping the stiffnesses swaps the direction: the curve follows the parameters, not a constant.
    over = steering_curve(
        (2.2,),
        car=CarParams(cornering_stiffness_front=5.456, cornering_stiffness_rear=4.718),
        points=4,
        settle_s=3.0,
    )[2.2]
    below_limit = [p for p in over if p.lat_accel < 0.85 * QUIET.mu * G]
    assert len(below_limit) >= 3 and all(p.wheel_deg < p.kinematic_deg for p in below_limit)
    assert all(p.model_deg < p.kinematic_deg for p in below_limit)


def test_traction_limits_full_throttle_from_rest_to_mu_g() -> None:
    """The motor alone would give free_speed/motor_tau ~12 m/s^2; four tyres transmit at most mu*g."""
    for mu_scale in (1.0, 0.5):
        car = CarPhysics(QUIET)
        trace = _run(car, 0.0, 1.0, 1.0, mu_scale=mu_scale)
        accel = np.diff(trace[:, 4]) / QUIET.dt
        limit = QUIET.mu * mu_scale * G
        assert accel.max() <= limit
        assert accel.max() > limit - QUIET.rolling_decel - 0.1  # the limit engages, it is not a margin
    assert QUIET.free_speed / QUIET.motor_tau > 1.3 * QUIET.mu * G


def test_friction_circle_is_shared_by_drive_and_cornering() -> None:
    """Full throttle in a full-lock turn: each axle's force stays inside mu*Fz, and drive costs cornering."""
    mu = QUIET.mu
    car = CarPhysics(QUIET)
    _run(car, 0.0, 0.7, 2.0)  # ~2.5 m/s
    _run(car, 1.0, 0.7, 0.3)  # turned in: both axles slide
    lateral = {}
    for throttle in (0.0, 1.0):  # from the same state: coasting, then full throttle
        twin = CarPhysics(QUIET)
        twin.copy_state_from(car)
        for _ in range(3):
            twin.step(1.0, throttle)
            fxf, fyf, fzf, fxr, fyr, fzr = twin.tyre_forces
            for fx, fy, fz in ((fxf, fyf, fzf), (fxr, fyr, fzr)):
                assert math.hypot(fx, fy) <= mu * fz * (1 + 1e-9)
        lateral[throttle] = (abs(fyf) + abs(fyr)) / (fzf + fzr)
    # Under full drive both axles are on the circle: the lateral force is what the drive force leaves.
    for fx, fy, fz in ((fxf, fyf, fzf), (fxr, fyr, fzr)):
        assert math.hypot(fx, fy) == pytest.approx(mu * fz, rel=1e-6)
        assert fx > 0.4 * mu * fz and abs(fy) == pytest.approx(math.sqrt((mu * fz) ** 2 - fx * fx), rel=1e-6)
    assert lateral[1.0] < lateral[0.0] - 0.05  # measured 0.85 -> 0.76 of the axle loads


def test_mu_scale_lowers_grip() -> None:
    """Full lock at ~1.6 m/s needs ~4.6 m/s^2: the full floor gives it, a patch at 0.4 x mu cannot."""

    def peak_acceleration(mu_scale: float) -> float:
        car = CarPhysics(QUIET)
        _run(car, 0.0, 0.45, 2.0)
        trace = _run(car, 1.0, 0.45, 1.5, mu_scale=mu_scale)
        vel = np.diff(trace[:, 1:3], axis=0) / QUIET.dt
        return float(np.linalg.norm(np.diff(vel, axis=0), axis=1).max() / QUIET.dt)

    grip, slippery = peak_acceleration(1.0), peak_acceleration(0.4)
    assert slippery <= 0.4 * QUIET.mu * G + QUIET.rolling_decel + 0.1
    assert grip > 4.0 and slippery < 0.8 * grip
    with pytest.raises(SimConfigError, match="mu_scale"):
        CarPhysics(QUIET).step(0.0, 0.5, mu_scale=0.0)


def test_servo_trim_offsets_the_wheel_and_backlash_delays_reversals() -> None:
    trim = CarPhysics(dataclasses.replace(QUIET, servo_trim_deg=1.5))
    trace = _run(trim, 0.0, 0.3, 3.0)
    assert math.degrees(trim.delta) == pytest.approx(1.5)
    assert trace[-1, 6] > 0.0  # steering 0, but the car curves left
    play = 4.0
    car = CarPhysics(dataclasses.replace(QUIET, servo_backlash_deg=play))
    _run(car, 0.5, 0.0, 1.0)
    servo = math.degrees(car.servo)
    assert servo == pytest.approx(13.0, abs=1e-3)
    assert math.degrees(car.delta) == pytest.approx(13.0 - play / 2, abs=1e-3)  # the wheel trails the servo
    _run(car, 0.45, 0.0, 1.0)  # a 1.3 deg reversal: inside the play, the wheel does not move
    assert math.degrees(car.delta) == pytest.approx(13.0 - play / 2, abs=1e-3)
    _run(car, 0.3, 0.0, 1.0)  # 5.2 deg back: the play is taken up, then the wheel follows
    assert math.degrees(car.delta) == pytest.approx(7.8 + play / 2, abs=1e-3)
    no_play = CarPhysics(QUIET)
    _run(no_play, 0.5, 0.0, 1.0)
    _run(no_play, 0.45, 0.0, 1.0)
    assert math.degrees(no_play.delta) == pytest.approx(11.7, abs=1e-3)


def test_stable_from_rest_and_the_integrator_converges() -> None:
    """From rest through the kinematic blend, hard turns, braking at full lock and a coast to a stop: finite,
    stopped, and the end point converges as the step shrinks (first order: splitting of the coupled
    longitudinal and lateral updates)."""
    ends = []
    for dt in (0.02, 0.005, 0.001, 0.0005):
        car = CarPhysics(dataclasses.replace(QUIET, dt=dt))
        legs = [_run(car, 0.7, 0.6, 1.5), _run(car, -0.7, 0.5, 1.0), _run(car, 1.0, -1.0, 0.5)]
        trace = np.concatenate([*legs, _run(car, 0.0, 0.0, 3.0)])
        assert np.isfinite(trace).all() and np.abs(trace[:, 6]).max() < 8.0
        assert car.v == 0.0 and car.yaw_rate == 0.0  # coasted to a stop, no creeping
        ends.append(np.array([car.x, car.y]))
    reference = ends[-1]
    err = [float(np.linalg.norm(end - reference)) for end in ends[:-1]]
    assert err[1] < 0.05  # 5 ms: 3.9 cm off after ~6 m of hard driving
    assert err[2] < err[1] / 3  # 1 ms: 0.4 cm
    assert err[0] < 0.25  # even at the coarsest step allowed (20 ms) it stays on the same path


def test_a_shorter_step_is_the_same_model_at_that_step() -> None:
    """`step(dt=h)` lets a world land on an event's time: it is exactly the model with CarParams.dt = h."""
    coarse = CarPhysics(QUIET)
    fine = CarPhysics(dataclasses.replace(QUIET, dt=QUIET.dt / 2))
    for i in range(600):
        steering, throttle = (0.6, 0.7) if i < 300 else (-0.4, -0.5)
        coarse.step(steering, throttle, dt=QUIET.dt / 2)
        fine.step(steering, throttle)
    assert (coarse.x, coarse.y, coarse.yaw, coarse.v, coarse.vy) == pytest.approx(
        (fine.x, fine.y, fine.yaw, fine.v, fine.vy), abs=1e-12
    )


def test_servo_jitter_statistics_do_not_depend_on_the_step() -> None:
    """An Ornstein-Uhlenbeck wheel-angle disturbance: the same sd and correlation at 5 ms and at 1 ms."""
    stats = []
    for dt in (0.005, 0.001):
        p = CarParams(dt=dt)
        car = CarPhysics(p, seed=7)
        n = round(300.0 / dt)
        lag = round(p.servo_jitter_tau / dt)
        series = np.empty(n)
        for i in range(n):
            car.step(0.0, 0.0)
            series[i] = car.delta
        stride = max(1, lag // 6)
        sub = series[::stride]
        k = lag // stride
        corr = float(np.corrcoef(sub[:-k], sub[k:])[0, 1])
        stats.append((float(series.std()), corr))
    (sd5, c5), (sd1, c1) = stats
    assert sd5 == pytest.approx(CarParams().servo_jitter, rel=0.1)
    assert sd1 == pytest.approx(sd5, rel=0.1)  # the first landing: 0.29 deg at 5 ms, 0.65 deg at 1 ms
    assert c5 == pytest.approx(math.exp(-1), abs=0.08) and c1 == pytest.approx(c5, abs=0.08)


def _drive(
    dt: float, plan: str, delay_s: float, *, noise: bool, seed: int = 0, laps: int = 6
) -> tuple[float, int]:
    car = CarParams(dt=dt) if noise else CarParams(dt=dt, servo_jitter=0.0)
    cfg = dataclasses.replace(SimConfig(seed=seed, car=car).with_effects(False), variance=LabVariance.none())
    result = drive_laps(
        laps, config=cfg, plan=plan, delay=DelayConfig(compute="nominal", artificial_delay_s=delay_s)
    )
    hits = sum(isinstance(e, InfractionEvent) for e in result.infractions)
    return float(np.mean(result.lap_times[1:])), hits


def test_dt_convergence_at_a_clean_setting() -> None:
    """Fast regime, no added delay, jitter on: lap time within 5 % and the same (zero) hits at 5 and 1 ms."""
    rows = dt_convergence((ConvergenceSetting("clean", "fast", 0.0, True),), laps=3)
    (t5, h5), (t1, h1) = ((r.lap_time_s, r.hits) for r in rows)
    assert abs(t5 / t1 - 1.0) < 0.05 and h5 == h1 == 0


def test_dt_convergence_at_a_marginal_setting() -> None:
    """Fast regime with 100 ms added delay (the first delay at which the plain teacher hits walls),
    noise-free: lap time and hit count within 5 % between 5 ms and 1 ms physics steps."""
    t5, h5 = _drive(0.005, "fast", 0.1, noise=False)
    t1, h1 = _drive(0.001, "fast", 0.1, noise=False)
    assert h1 >= 3  # marginal: it does hit
    assert abs(t5 / t1 - 1.0) < 0.05 and abs(h5 - h1) <= 0.05 * h1


def test_turn_shift_fast_teacher_turns_in_earlier() -> None:
    shifts = turn_shift()
    assert [s.turn for s in shifts] == [1, 2, 3, 4, 5, 6]
    earlier = np.array([s.earlier_cm for s in shifts])
    assert np.median(earlier) > 2.0  # measured 5-13 cm on turns 1-5 (turn 6 runs on from turn 5)
    assert all(0.0 < s.peak_slow_deg < 26.0 and 0.0 < s.peak_fast_deg < 26.0 for s in shifts)


def test_same_seed_same_laps_and_another_seed_differs() -> None:
    def laps(seed: int) -> list[float]:
        cfg = dataclasses.replace(SimConfig(seed=seed).with_effects(False), variance=LabVariance.none())
        return drive_laps(2, config=cfg, plan="expert").lap_times

    assert laps(3) == laps(3)
    assert laps(3) != laps(4)  # the jitter differs
