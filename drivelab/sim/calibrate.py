"""Calibrating the simulated car to a real one: simple measurements on a Donkey car -> `CarParams`.

What a lab measures (docs/calibrate.md says how, with a tape measure, a phone's camera and the car's own log):

- `turning_circle_m`: the outer front wheel's circle at full lock at walking pace (mean of left and right)
  -> `max_steer_deg`, inverting `CarParams.turning_diameter`;
- `fast_circle`: the same full-lock circle driven at a steady higher speed -> the tyres' cornering stiffness
  (both axles scaled together, their front/rear ratio kept): the steady circle is simulated with the car's own
  physics and the scale found by bisection so that its outer-wheel diameter matches;
- `coast_down` (throttle released, the ESC in neutral as on the track) and optionally `roll_down` (the motor
  unplugged) -> `coast_decel` and `rolling_decel`, with air drag fitted when a speed log is given;
- `steering_step` (a step of the steering command, the wheel angle filmed or logged) -> `actuator_delay` (dead
  time) and `servo_tau` (63 % rise after it); `servo_rate_s_per_60deg` (the servo's rate, datasheet or filmed)
  -> `servo_slew`;
- optional: `top_speed_m_s` (full throttle, full battery) -> `free_speed`; `tilt_slide_deg` (the angle at
  which the car slides down a board covered with the lab's floor) -> `mu` = tan(angle); `wheelbase_m`,
  `body_width_m`, `mass_kg` measured directly.

Everything not measured keeps its literature default (CarParams' comments name the sources). `calibrate()`
returns the parameters and one row per derived value; the CLI (`drivelab sim calibrate`) prints them, writes
a car file (drivelab/sim/carfile.py) and shows the lap-time capability of the calibrated car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivelab.sim.errors import SimConfigError
from drivelab.sim.physics import CarParams

Pos = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
SampleList = Annotated[list[tuple[float, float]], Field(min_length=5, max_length=100_000)]
# What a 1:10 car can plausibly have: a derived value outside is a measurement error, named as such.
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "rolling_decel": (0.02, 2.0),  # m/s^2 (crr 0.002-0.2)
    "coast_decel": (0.0, 5.0),  # m/s^2 of ESC drag brake (0: none)
    "aero_drag": (0.0, 0.5),  # 1/m
    "actuator_delay": (0.0, 0.3),  # s
    "servo_tau": (0.005, 0.5),  # s
    "servo_slew": (0.5, 40.0),  # rad/s
    "free_speed": (0.3, 30.0),  # m/s
}
MIN_DRAG = 1e-3  # m/s^2: CarParams needs a positive drag brake; an ESC without one gets this much
UNDERSTEER_RESOLUTION_M = 0.02  # m; a fast circle this close to the slow one: no measurable understeer
STIFFNESS_SCALES = (0.1, 10.0)  # the bisection's bracket on the cornering-stiffness scale


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FastCircle(_Model):
    """A full-lock circle at a steady speed: its outer-wheel diameter, and the speed or the time per lap."""

    diameter_m: Pos
    speed_m_s: Pos | None = None
    circle_time_s: Pos | None = None

    @model_validator(mode="after")
    def _one_speed(self) -> FastCircle:
        if (self.speed_m_s is None) == (self.circle_time_s is None):
            raise ValueError("give exactly one of speed_m_s and circle_time_s")
        return self


class CoastDown(_Model):
    """A coast-down: a speed log [[t s, v m/s], ...], or the distance coasted to rest from a known speed."""

    samples: SampleList | None = None
    from_speed_m_s: Pos | None = None
    distance_m: Pos | None = None

    @model_validator(mode="after")
    def _one_form(self) -> CoastDown:
        has_log = self.samples is not None
        has_distance = self.from_speed_m_s is not None and self.distance_m is not None
        if has_log == has_distance or (
            not has_log and (self.from_speed_m_s is None) != (self.distance_m is None)
        ):
            raise ValueError("give either samples, or both from_speed_m_s and distance_m")
        return self


class SteeringStep(_Model):
    """A step of the steering command at t = 0: the wheel angle's log [[t s, deg], ...], or its two times."""

    samples: SampleList | None = None
    dead_time_s: Annotated[float, Field(ge=0.0, le=1.0)] | None = None
    rise_63_s: Annotated[float, Field(gt=0.0, le=2.0)] | None = None  # from the end of the dead time

    @model_validator(mode="after")
    def _one_form(self) -> SteeringStep:
        if (self.samples is None) == (self.rise_63_s is None):
            raise ValueError("give either samples, or rise_63_s (and optionally dead_time_s)")
        return self


class Measurements(_Model):
    """A real car's measurements (docs/calibrate.md); only `turning_circle_m` is required."""

    name: Annotated[str, Field(min_length=1, max_length=120)] = "calibrated car"
    turning_circle_m: Pos
    fast_circle: FastCircle | None = None
    coast_down: CoastDown | None = None
    roll_down: CoastDown | None = None
    steering_step: SteeringStep | None = None
    servo_rate_s_per_60deg: Annotated[float, Field(ge=0.03, le=1.0)] | None = None
    top_speed_m_s: Annotated[float, Field(gt=0.3, le=30.0)] | None = None
    tilt_slide_deg: Annotated[float, Field(gt=5.0, lt=70.0)] | None = None
    wheelbase_m: Annotated[float, Field(ge=0.1, le=0.6)] | None = None
    body_width_m: Annotated[float, Field(ge=0.08, le=0.5)] | None = None
    mass_kg: Annotated[float, Field(ge=0.3, le=20.0)] | None = None


def parse_measurements(doc: Any, where: str = "measurements") -> Measurements:
    """Validated measurements; SimConfigError naming each bad field."""
    try:
        return Measurements.model_validate(doc)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(top)'}: {err['msg']}" for err in exc.errors()
        )
        raise SimConfigError(f"{where}: {problems}") from None


@dataclass(frozen=True)
class Derived:
    """One parameter the calibration set: its default, its new value, and what it came from."""

    name: str
    default: float
    value: float
    source: str


@dataclass(frozen=True)
class Calibration:
    params: CarParams
    derived: list[Derived]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "derived": [d.__dict__ for d in self.derived],
            "notes": list(self.notes),
        }


# --- geometry -----------------------------------------------------------------------------------------------
def outer_wheel_diameter(p: CarParams, cg_radius: float) -> float:
    """Outer front wheel's circle (m) when the car's centre runs on a circle of `cg_radius` m."""
    rear = math.sqrt(max(cg_radius**2 - (p.wheelbase - p.cg_to_front) ** 2, 1e-12))
    return 2.0 * math.hypot(rear + p.body_width / 2.0, p.wheelbase)


def cg_radius_for_outer(p: CarParams, diameter: float) -> float:
    """Radius (m) of the car centre's circle when the outer front wheel runs on `diameter` (the inverse)."""
    rear = math.sqrt(max((diameter / 2.0) ** 2 - p.wheelbase**2, 0.0)) - p.body_width / 2.0
    return math.hypot(max(rear, 0.0), p.wheelbase - p.cg_to_front)


def max_steer_for_diameter(p: CarParams, diameter: float) -> float:
    """Wheel angle (deg) at full lock for a walking-pace outer-wheel diameter (turning_diameter inverted)."""
    half = diameter / 2.0
    if half <= p.wheelbase:
        raise SimConfigError(
            f"turning_circle_m {diameter} m is impossible for a {p.wheelbase} m wheelbase (must be > 2x)"
        )
    rear = math.sqrt(half**2 - p.wheelbase**2) - p.body_width / 2.0
    if rear <= 0.0:
        raise SimConfigError(f"turning_circle_m {diameter} m is too small for a {p.body_width} m wide car")
    deg = math.degrees(math.atan(p.wheelbase / rear))
    if not 5.0 <= deg <= 45.0:
        raise SimConfigError(f"turning_circle_m {diameter} m gives {deg:.1f} deg of lock (outside 5-45 deg)")
    return deg


def full_lock_circle(p: CarParams, speed: float) -> float | None:
    """Outer-wheel diameter (m) of the steady full-lock circle at `speed`, simulated; None: it slides out."""
    from drivelab.sim.characterize import steady_circle  # the characterisation's own speed-held circle

    quiet = replace(p, servo_jitter=0.0, servo_trim_deg=0.0, servo_backlash_deg=0.0)
    point = steady_circle(quiet, speed, 1.0, settle_s=4.0)
    if point is None or point.lat_accel <= 0.0:
        return None
    return outer_wheel_diameter(quiet, point.speed_m_s**2 / point.lat_accel)


def stiffness_scale_for_circle(
    p: CarParams, diameter: float, speed: float, slow_diameter: float
) -> float | None:
    """Scale of both cornering stiffnesses that makes the full-lock circle at `speed` `diameter` wide.

    None when it is within `UNDERSTEER_RESOLUTION_M` of the walking-pace circle `slow_diameter` (no measurable
    understeer); SimConfigError when it is tighter than that, or when no tyres in the bracket hold a circle
    that wide (the car slid: measure at a lower speed)."""

    def circle(scale: float) -> float | None:
        return full_lock_circle(
            replace(
                p,
                cornering_stiffness_front=p.cornering_stiffness_front * scale,
                cornering_stiffness_rear=p.cornering_stiffness_rear * scale,
            ),
            speed,
        )

    lo, hi = STIFFNESS_SCALES
    if diameter < slow_diameter - UNDERSTEER_RESOLUTION_M:
        # Tighter at speed than at walking pace: oversteer, which tyres with the defaults' front/rear ratio
        # cannot give, or (far more likely on a 1:10 car) a circle measured at another point of the car.
        raise SimConfigError(
            f"fast_circle: {diameter:.2f} m at {speed:.2f} m/s is tighter than the walking-pace circle "
            f"({slow_diameter:.2f} m): measure both at the outer front wheel"
        )
    if diameter <= slow_diameter + UNDERSTEER_RESOLUTION_M:
        return None
    if circle(hi) is None:
        raise SimConfigError(
            f"fast_circle: the simulated car cannot hold full lock at {speed:.2f} m/s at all"
        )
    # The circle widens as the tyres soften, until they cannot hold it at all (the car slides out): bisect
    # on a log scale, a slide counting as "too soft".
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        d = circle(mid)
        if d is None or d > diameter:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.001:
            break
    reached = circle(hi)
    if reached is None or abs(reached - diameter) > 0.01:
        widest = "" if reached is None else f" (the widest circle any tyres hold is {reached:.2f} m)"
        raise SimConfigError(
            f"fast_circle: {diameter:.2f} m at {speed:.2f} m/s is wider than plausible tyres hold{widest}:"
            " the car probably slid, measure at a lower speed"
        )
    return hi


# --- time responses -----------------------------------------------------------------------------------------
def _sorted(samples: list[tuple[float, float]], where: str) -> np.ndarray:
    a = np.asarray(samples, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise SimConfigError(f"{where}: samples must be finite numbers")
    a = a[np.argsort(a[:, 0], kind="stable")]
    if np.any(np.diff(a[:, 0]) <= 0):
        raise SimConfigError(f"{where}: sample times must be distinct")
    return a


def fit_coast(run: CoastDown, aero_default: float, where: str) -> tuple[float, float | None]:
    """(constant deceleration m/s^2, air drag 1/m or None when not fitted) of dv/dt = -(a0 + c v^2)."""
    if run.samples is None:
        v0, d = float(run.from_speed_m_s or 0.0), float(run.distance_m or 0.0)
        c = aero_default
        a0 = c * v0 * v0 / math.expm1(2.0 * c * d) if c > 0 else v0 * v0 / (2.0 * d)
        return a0, None
    a = _sorted(run.samples, where)
    t, v = a[:, 0], a[:, 1]
    if np.any(v < 0) or v[0] <= v[-1]:
        raise SimConfigError(f"{where}: a coast-down's speeds must be >= 0 and fall over time")
    moving = v > 0.05
    t, v = t[moving], v[moving]
    if len(v) < 5:
        raise SimConfigError(f"{where}: fewer than 5 samples above 0.05 m/s")
    decel = -np.diff(v) / np.diff(t)
    vm = 0.5 * (v[1:] + v[:-1])
    design = np.stack([np.ones_like(vm), vm * vm], axis=1)
    (a0, c), *_ = np.linalg.lstsq(design, decel, rcond=None)
    if c < 0:  # noise: no measurable air drag; a constant deceleration alone
        c, a0 = 0.0, float(np.mean(decel))
    if a0 <= 0:
        raise SimConfigError(f"{where}: the fitted constant deceleration is not positive ({a0:.3f} m/s^2)")
    return float(a0), float(c)


def fit_steering_step(step: SteeringStep) -> tuple[float, float]:
    """(dead time s, first-order time constant s) of a steering step."""
    if step.samples is None:
        return float(step.dead_time_s or 0.0), float(step.rise_63_s or 0.0)
    a = _sorted(step.samples, "steering_step")
    t, deg = a[:, 0], a[:, 1]
    start = float(np.median(deg[t <= 0])) if np.any(t <= 0) else 0.0
    tail = deg[t >= t[0] + 0.8 * (t[-1] - t[0])]
    final = float(np.median(tail))
    span = final - start
    if abs(span) < 1.0:
        raise SimConfigError("steering_step: the wheel moved less than 1 degree; log a larger step")
    frac = (deg - start) / span
    after = t > 0

    def first_time(level: float) -> float:
        idx = np.nonzero(after & (frac >= level))[0]
        if not len(idx):
            raise SimConfigError(f"steering_step: the wheel never reached {level:.0%} of its final angle")
        i = int(idx[0])
        if i == 0 or not after[i - 1]:
            return float(t[i])
        f0, f1 = frac[i - 1], frac[i]
        return float(t[i - 1] + (level - f0) / (f1 - f0) * (t[i] - t[i - 1]))

    dead = max(0.0, first_time(0.05))
    rise = first_time(1.0 - math.exp(-1.0)) - dead
    if rise <= 0:
        raise SimConfigError("steering_step: samples too coarse to time the rise; log at >= 100 Hz or film")
    return dead, rise


# --- the calibration ----------------------------------------------------------------------------------------
def calibrate(m: Measurements, base: CarParams | None = None) -> Calibration:
    """The simulator's parameters for the measured car; SimConfigError when a measurement is inconsistent."""
    p = base or CarParams()
    default = CarParams()
    derived: list[Derived] = []
    notes: list[str] = []

    def put(name: str, value: float, source: str) -> None:
        nonlocal p
        lo, hi = PLAUSIBLE.get(name, (-math.inf, math.inf))
        if not lo <= value <= hi:
            raise SimConfigError(
                f"{source}: gives {name} = {value:.4g}, outside what a 1:10 car has ({lo:g} to {hi:g}):"
                " check the measurement"
            )
        try:
            p = replace(p, **{name: float(value)})
        except SimConfigError as exc:
            raise SimConfigError(f"{source}: gives {name} = {value:.4g}, refused: {exc}") from None
        derived.append(Derived(name, float(getattr(default, name)), float(value), source))

    if m.wheelbase_m is not None:
        put("wheelbase", m.wheelbase_m, "wheelbase_m (measured)")
        put(
            "cg_to_front",
            m.wheelbase_m * default.cg_to_front / default.wheelbase,
            "wheelbase_m, CG share kept",
        )
    if m.body_width_m is not None:
        put("body_width", m.body_width_m, "body_width_m (measured)")
    if m.mass_kg is not None:
        put("mass", m.mass_kg, "mass_kg (measured)")
        put("yaw_inertia", default.yaw_inertia * m.mass_kg / default.mass, "mass_kg, radius of gyration kept")
    put("max_steer_deg", max_steer_for_diameter(p, m.turning_circle_m), "turning_circle_m")
    if m.tilt_slide_deg is not None:
        put("mu", math.tan(math.radians(m.tilt_slide_deg)), "tilt_slide_deg: mu = tan(angle)")
    if m.steering_step is not None:
        dead, rise = fit_steering_step(m.steering_step)
        put("actuator_delay", max(dead, 1e-3), "steering_step: dead time")
        put("servo_tau", rise, "steering_step: 63 % rise after the dead time")
    if m.servo_rate_s_per_60deg is not None:
        put("servo_slew", math.radians(60.0) / m.servo_rate_s_per_60deg, "servo_rate_s_per_60deg")
    if m.top_speed_m_s is not None:
        put("free_speed", m.top_speed_m_s, "top_speed_m_s (full throttle, full battery)")
    if m.roll_down is not None:
        rolling, c_roll = fit_coast(m.roll_down, p.aero_drag, "roll_down")
        put("rolling_decel", rolling, "roll_down: constant deceleration")
        if c_roll is not None:
            put("aero_drag", c_roll, "roll_down: speed-squared term")
    if m.coast_down is not None:
        a0, c = fit_coast(m.coast_down, p.aero_drag, "coast_down")
        if c is not None and m.roll_down is None:
            put("aero_drag", c, "coast_down: speed-squared term")
        if m.roll_down is None:
            share = default.rolling_decel / (default.rolling_decel + default.coast_decel)
            put("rolling_decel", a0 * share, "coast_down, split as the defaults (no roll_down given)")
            notes.append(
                "rolling_decel and coast_decel split in the defaults' ratio: add a roll_down to measure it"
            )
        drag = a0 - p.rolling_decel
        if m.roll_down is not None and drag < -0.05 * a0:
            raise SimConfigError(
                f"roll_down: the car with the motor unplugged slows harder ({p.rolling_decel:.3f} m/s^2) than"
                f" with the ESC's drag brake (coast_down: {a0:.3f} m/s^2); measure both from the same speed"
            )
        if drag <= MIN_DRAG:
            notes.append(
                f"coast_down ({a0:.3f} m/s^2) is no more than the roll-down: the ESC has no drag brake"
            )
            drag = MIN_DRAG
        put("coast_decel", drag, "coast_down minus rolling")
    if m.fast_circle is not None:
        fc = m.fast_circle
        speed = fc.speed_m_s or 2.0 * math.pi * cg_radius_for_outer(p, fc.diameter_m) / float(
            fc.circle_time_s or 1.0
        )
        scale = stiffness_scale_for_circle(p, fc.diameter_m, speed, m.turning_circle_m)
        if scale is None:
            notes.append(
                f"fast_circle: {fc.diameter_m:.2f} m at {speed:.2f} m/s is within"
                f" {UNDERSTEER_RESOLUTION_M * 100:.0f} cm of the walking-pace circle: no measurable"
                " understeer, cornering stiffness kept"
            )
        else:
            put("cornering_stiffness_front", p.cornering_stiffness_front * scale, "fast_circle (bisection)")
            put(
                "cornering_stiffness_rear",
                p.cornering_stiffness_rear * scale,
                "fast_circle, front/rear ratio kept",
            )
    return Calibration(p, derived, notes)
