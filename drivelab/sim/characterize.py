"""Measured characteristics of the simulated car, as plain data for the docs generator and the tests.

- `capability_lap`: the fastest clean lap an aggressive teacher plan achieves (the capability check: the
  paper's car averaged 8.33 s at expert pace, so the simulated one must be able to go faster);
- `steering_curve` (`steady_circle` is one point of it): steady-state steering needed per lateral
  acceleration at a few speeds, up to saturation (constant-speed circles, as ISO 4138 measures a car's
  steady-state circular behaviour);
- `turn_shift`: per turn, the teacher's peak steering at two speeds and how much earlier the faster one starts
  turning, from driven laps with everything else equal;
- `dt_convergence`: lap times and wall hits at two physics steps for a few settings.

Every figure is measured by driving the simulator (noise and lab variance off unless a setting says so), never
typed in; each call takes well under a minute.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from car_agent.drive import DelayConfig, StepRecord
from drivelab.sim.config import SimConfig
from drivelab.sim.errors import SimConfigError
from drivelab.sim.events import InfractionEvent
from drivelab.sim.physics import CarParams, CarPhysics
from drivelab.sim.session import DriveResult, drive_laps
from drivelab.sim.teacher import SpeedPlan, parse_speed
from drivelab.sim.track import Turn
from drivelab.sim.tracks import get_track
from drivelab.sim.variance import LabVariance


def _config(track: str, seed: int, car: CarParams | None) -> SimConfig:
    """A world with everything but the physics held still: no camera effects, no lab variance."""
    cfg = SimConfig(track=track, seed=seed, car=car or CarParams()).with_effects(False)
    return replace(cfg, variance=LabVariance.none())


def _hits(result: DriveResult) -> int:
    return sum(isinstance(e, InfractionEvent) for e in result.infractions)


# --- capability ---------------------------------------------------------------------------------------------
# Aggressive plans: the profile teacher at corner budgets of 57-79 % of the tyres' mu*g (8.8 m/s^2), a 4 m/s
# cap the straights never reach, firm braking.
AGGRESSIVE_PLANS: tuple[SpeedPlan, ...] = tuple(
    SpeedPlan(4.0, profile=True, lat_accel=a, brake_accel=4.0) for a in (5.0, 6.0, 7.0)
)


@dataclass(frozen=True)
class CapabilityLap:
    """The fastest clean plan found: its mean flying lap, the plan, and every plan tried."""

    track: str
    lap_time_s: float  # mean flying lap of the fastest clean plan (inf when none was clean)
    plan: SpeedPlan | None
    predictive: bool
    lap_times_s: list[float]
    tried: list[dict[str, Any]] = field(default_factory=list)  # plan, lap_time_s, hits

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def capability_lap(
    track: str = "tartu17",
    plans: tuple[SpeedPlan, ...] = AGGRESSIVE_PLANS,
    *,
    laps: int = 3,
    seed: int = 0,
    car: CarParams | None = None,
    predictive: bool = True,
) -> CapabilityLap:
    """Drive each plan `laps` laps (24 ms nominal compute, no added delay); the fastest with no wall hit."""
    if not plans:
        raise SimConfigError("capability_lap needs at least one plan")
    cfg = _config(track, seed, car)
    best: tuple[float, SpeedPlan, list[float]] | None = None
    tried: list[dict[str, Any]] = []
    for plan in plans:
        result = drive_laps(laps, config=cfg, plan=plan, predictive=predictive)
        flying = result.flying_lap_times
        mean = float(np.mean(flying)) if flying and result.completed else math.inf
        hits = _hits(result)
        tried.append({"plan": asdict(plan), "lap_time_s": round(mean, 3), "hits": hits})
        if hits == 0 and (best is None or mean < best[0]):
            best = (mean, plan, flying)
    if best is None:
        return CapabilityLap(track, math.inf, None, predictive, [], tried)
    return CapabilityLap(track, best[0], best[1], predictive, best[2], tried)


# --- steady-state steering ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SteerPoint:
    """One steady circle at constant speed: the steering that holds it and what the tyres give."""

    speed_m_s: float  # measured, held by a speed controller
    lat_accel: float  # m/s^2, v * yaw rate in the steady state
    steering: float  # normalised command in [0, 1]
    wheel_deg: float  # wheel angle (deg)
    kinematic_deg: float  # atan(L * curvature): the wheel angle with no tyre slip
    model_deg: float  # CarParams.steady_steer(curvature, lat_accel): the closed-form inverse the teacher uses
    sideslip_deg: float  # body slip angle atan(vy / vx)


def steady_circle(p: CarParams, speed: float, steering: float, settle_s: float = 4.0) -> SteerPoint | None:
    """One constant-speed circle: hold `steering` (noise-free, from rest) and `speed` (a PI throttle) for
    `settle_s`, averaged over the last 0.5 s; None when the speed cannot be held within 3 % or the car
    slides out (body slip beyond atan 0.3)."""
    car = CarPhysics(p)
    integral = 0.0
    dt = p.dt
    db = p.esc_deadband
    n = round(settle_s / dt)
    tail = round(0.5 / dt)
    acc = np.zeros(5)
    for i in range(n):
        err = speed - car.v
        integral = min(1.0, max(-1.0, integral + 0.5 * err * dt))
        ff = (speed + p.motor_tau * p.rolling_decel) / (p.free_speed * car.speed_scale(0.3))
        ue = min(1.0, max(0.0, ff + 0.8 * err + integral))
        car.step(steering, db + ue * (1.0 - db), noise=False)
        if i >= n - tail:
            acc += (car.v, car.v * car.yaw_rate, car.delta, car.yaw_rate, car.vy)
    v, a_y, delta, r, vy = acc / tail
    if abs(v - speed) > 0.03 * speed or abs(vy) > 0.3 * abs(v):
        return None
    kappa = r / v
    return SteerPoint(
        speed_m_s=round(float(v), 4),
        lat_accel=round(float(a_y), 4),
        steering=round(steering, 4),
        wheel_deg=round(math.degrees(delta), 3),
        kinematic_deg=round(math.degrees(math.atan(p.wheelbase * kappa)), 3),
        model_deg=round(math.degrees(p.steady_steer(kappa, a_y)), 3),
        sideslip_deg=round(math.degrees(math.atan2(vy, v)), 3),
    )


def steering_curve(
    speeds: tuple[float, ...] = (0.7, 1.14, 2.2),
    *,
    car: CarParams | None = None,
    points: int = 12,
    settle_s: float = 4.0,
) -> dict[float, list[SteerPoint]]:
    """Per speed, steady circles from gentle to full lock, up to saturation (lateral acceleration stops
    growing, or the speed cannot be held): the steering-versus-lateral-acceleration curve."""
    if points < 2 or not all(0.2 <= s <= 5.0 for s in speeds):
        raise SimConfigError("steering_curve needs >= 2 points and speeds within [0.2, 5] m/s")
    p = replace(car or CarParams(), servo_jitter=0.0, servo_trim_deg=0.0, servo_backlash_deg=0.0)
    out: dict[float, list[SteerPoint]] = {}
    for speed in speeds:
        curve: list[SteerPoint] = []
        for steering in np.linspace(1.0 / points, 1.0, points):
            pt = steady_circle(p, speed, float(steering), settle_s)
            if pt is None or (curve and pt.lat_accel <= curve[-1].lat_accel):
                break  # saturated
            curve.append(pt)
        out[speed] = curve
    return out


# --- the teacher's task shift per turn ----------------------------------------------------------------------
@dataclass(frozen=True)
class TurnShift:
    """One turn: the teacher's peak steering at each speed and where each starts turning."""

    turn: int  # 1 = the first turn after the start line
    direction: str
    start_s: float  # m, where the turn's arc begins
    peak_slow_deg: float  # commanded wheel angle, towards the turn
    peak_fast_deg: float
    onset_slow_s: float  # m of progress where the command first reaches half the slow peak
    onset_fast_s: float
    earlier_cm: float  # onset_slow - onset_fast: > 0 when the fast teacher turns in earlier


def _lap_two(config: SimConfig, plan: SpeedPlan, delay: DelayConfig | None) -> np.ndarray:
    """(progress at capture, commanded wheel deg) of every decision in the second (flying) lap."""
    rows: list[tuple[float, float]] = []

    def watch(record: StepRecord) -> None:
        rows.append((record.obs.capture_time, record.pilot_command.steering))

    result = drive_laps(2, config=config, plan=plan, delay=delay, sample_every=1, on_frame=watch)
    if not result.completed or _hits(result):
        raise SimConfigError(f"turn_shift: the teacher at {plan} did not drive two clean laps")
    samples = np.array(result.samples)  # (N, 5) t, x, y, yaw, v at each apply time
    t0, t1 = result.laps[0].time, result.laps[1].time
    capture = np.array([t for t, _ in rows])
    steer = np.array([s for _, s in rows])
    sel = (capture >= t0) & (capture < t1)
    xs = np.interp(capture[sel], samples[:, 0], samples[:, 1])  # the pose when the frame was taken
    ys = np.interp(capture[sel], samples[:, 0], samples[:, 2])
    track = get_track(config.track)
    progress = np.array([track.locate(float(x), float(y))[0] for x, y in zip(xs, ys, strict=True)])
    return np.stack([progress, steer[sel] * config.car.max_steer_deg], axis=1)


def _onset(rows: np.ndarray, sign: float, lo: float, peak_at: float, threshold: float) -> float:
    """Progress where the signed command last rose through `threshold` between `lo` and the peak."""
    sel = (rows[:, 0] >= lo) & (rows[:, 0] <= peak_at)
    s, d = rows[sel, 0], sign * rows[sel, 1]
    order = np.argsort(s)
    s, d = s[order], d[order]
    below = np.nonzero(d < threshold)[0]
    if len(below) == 0 or below[-1] + 1 >= len(s):
        return float(lo)
    i = int(below[-1])
    frac = (threshold - d[i]) / (d[i + 1] - d[i])
    return float(s[i] + frac * (s[i + 1] - s[i]))


def turn_shift(
    slow: str | SpeedPlan = "slow",
    fast: str | SpeedPlan = "fast",
    *,
    track: str = "tartu17",
    seed: int = 0,
    car: CarParams | None = None,
    delay: DelayConfig | None = None,
) -> list[TurnShift]:
    """Per turn (Track.turns()), the plain teacher's peak command at each speed and how many cm earlier the
    fast one starts turning (the progress where its command first reaches half the slow teacher's peak),
    from the second lap of two, with the same world, seed and delay."""
    cfg = _config(track, seed, car)
    plans = [parse_speed(x) if isinstance(x, str) else x for x in (slow, fast)]
    rows_slow, rows_fast = (_lap_two(cfg, plan, delay) for plan in plans)
    return shift_per_turn(rows_slow, rows_fast, get_track(track).turns())


def shift_per_turn(rows_slow: np.ndarray, rows_fast: np.ndarray, turns: list[Turn]) -> list[TurnShift]:
    """Per turn, the peak command towards the turn in each of two (progress m, commanded wheel deg) row sets
    (one lap each, or a profile averaged over laps) and how many cm earlier the fast one reaches half the slow
    one's peak: turn_shift's measure, for any two drives (the speed study applies it to collected data)."""
    out: list[TurnShift] = []
    prev_end = 0.0
    for k, turn in enumerate(turns, start=1):
        sign = 1.0 if turn.direction == "left" else -1.0
        lo = max(prev_end, turn.start_s - 1.5)
        peaks, where = [], []
        for rows in (rows_slow, rows_fast):
            sel = (rows[:, 0] >= turn.start_s - 0.6) & (rows[:, 0] <= turn.end_s)
            i = int(np.argmax(sign * rows[sel, 1]))
            peaks.append(float(sign * rows[sel, 1][i]))
            where.append(float(rows[sel, 0][i]))
        threshold = 0.5 * peaks[0]
        onsets = [
            _onset(r, sign, lo, w, threshold) for r, w in zip((rows_slow, rows_fast), where, strict=True)
        ]
        out.append(
            TurnShift(
                turn=k,
                direction=turn.direction,
                start_s=round(turn.start_s, 3),
                peak_slow_deg=round(peaks[0], 2),
                peak_fast_deg=round(peaks[1], 2),
                onset_slow_s=round(onsets[0], 3),
                onset_fast_s=round(onsets[1], 3),
                earlier_cm=round(100.0 * (onsets[0] - onsets[1]), 1),
            )
        )
        prev_end = turn.end_s - 0.3  # the next turn's onset is searched from near this one's exit
    return out


# --- step-size convergence ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConvergenceSetting:
    """A driving setting to compare at two physics steps."""

    name: str
    plan: str
    delay_s: float  # added delay on top of 24 ms nominal compute and 30 ms transport
    noise: bool  # servo jitter on (different draws at each dt) or off (the deterministic integrator)


CONVERGENCE_SETTINGS: tuple[ConvergenceSetting, ...] = (
    ConvergenceSetting("clean: fast, no added delay, jitter on", "fast", 0.0, True),
    ConvergenceSetting("clean: expert, no added delay, jitter on", "expert", 0.0, True),
    ConvergenceSetting("marginal: fast, +100 ms (the first delay with hits), noise-free", "fast", 0.1, False),
    ConvergenceSetting(
        "marginal: expert, +50 ms (the first delay with hits), noise-free", "expert", 0.05, False
    ),
)


@dataclass(frozen=True)
class ConvergenceRow:
    setting: str
    dt_s: float
    lap_time_s: float  # mean flying lap
    hits: int


def dt_convergence(
    settings: tuple[ConvergenceSetting, ...] = CONVERGENCE_SETTINGS,
    *,
    dts: tuple[float, ...] = (0.005, 0.001),
    laps: int = 6,
    track: str = "tartu17",
    seed: int = 0,
    car: CarParams | None = None,
) -> list[ConvergenceRow]:
    """Lap time and wall hits of the plain teacher for each setting at each physics step."""
    base = car or CarParams()
    rows: list[ConvergenceRow] = []
    for setting in settings:
        for dt in dts:
            params = replace(base, dt=dt) if setting.noise else replace(base, dt=dt, servo_jitter=0.0)
            result = drive_laps(
                laps,
                config=_config(track, seed, params),
                plan=setting.plan,
                delay=DelayConfig(compute="nominal", artificial_delay_s=setting.delay_s),
            )
            flying = result.flying_lap_times
            rows.append(ConvergenceRow(setting.name, dt, round(float(np.mean(flying)), 3), _hits(result)))
    return rows
