"""Car physics of a 1:10 Donkey-like car: servo lag and slew, DC motor with ESC deadband and brake,
friction-limited cornering (understeer, sliding wide), rolling/aero/cornering losses, 2S LiPo drain and sag,
motor heating.

Every parameter is documented with what it reproduces (docs/sim.md has the table). The integrator is
fixed-step (`CarParams.dt`, 200 Hz) with exact exponentials for the first-order lags, so it is stable at every
speed, and the only randomness (servo jitter) comes from a seeded generator, so a run is a pure function of
its seed.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields

from drivelab.sim.errors import SimConfigError

G = 9.81


@dataclass(frozen=True)
class CarParams:
    """Physical parameters; defaults reproduce the paper's Donkey Car S1 (see docs/sim.md)."""

    dt: float = 0.005  # s; 200 Hz physics (the prototype was stable at every speed with this step)
    wheelbase: float = 0.26  # m; Donkey S1 / f1tenth-class 1:10 chassis
    body_length: float = 0.30  # m; the body is what hits the track edge
    body_width: float = 0.19  # m
    max_steer_deg: float = 26.0  # wheel angle at |steering| = 1: outer-wheel turning diameter 1.36 m (< 1.4)
    servo_tau: float = 0.06  # s; first-order servo lag
    servo_slew: float = 6.0  # rad/s; slew limit of the wheel angle (a standard 0.17 s/60 deg servo)
    servo_jitter: float = 0.002  # rad; std of per-step servo noise (seeded)
    actuator_delay: float = 0.03  # s; transport delay from apply() to the servo/ESC (PWM + ESC latency)
    understeer_gradient: float = 0.04  # s^2/m^2; path curvature = tan(delta)/L / (1 + K v^2)
    mu: float = 0.8  # tyre-floor friction: lateral acceleration is capped at mu*g, the car slides wide beyond
    motor_tau: float = 0.35  # s; speed follows the motor's free speed with this lag (rotor + car inertia)
    esc_deadband: float = 0.08  # |throttle| below this does nothing (ESC neutral band)
    free_speed: float = 4.3  # m/s at throttle 1, full and cold battery: throttle 0.40 laps tartu17 in ~12.4 s
    brake_decel: float = 4.0  # m/s^2 at throttle -1 while moving forward (ESC brake)
    reverse_scale: float = 0.35  # reverse free speed as a fraction of the forward one
    coast_decel: float = 0.6  # m/s^2 of ESC drag brake when the throttle is in the deadband
    rolling_decel: float = 0.25  # m/s^2 rolling resistance
    aero_drag: float = 0.02  # 1/m; deceleration = aero_drag * v^2
    cornering_drag: float = 0.06  # deceleration = cornering_drag * lateral acceleration (tyre scrub)
    battery_full: float = 8.4  # V; 2S LiPo open-circuit voltage at full charge
    battery_empty: float = 7.0  # V; open-circuit voltage at the end of the usable charge
    battery_sag: float = 0.25  # V of sag at full throttle (internal resistance)
    battery_drain: float = 9.0e-4  # charge fraction per second at full effective throttle (~18 min to empty)
    battery_idle_drain: float = 1.0e-5  # charge fraction per second for the computer, servo and ESC
    start_charge: float = 1.0  # initial state of charge in [0, 1]
    motor_heat_rate: float = 0.19  # K/s at full effective throttle
    motor_cool_tau: float = 300.0  # s; thermal time constant towards ambient
    motor_heat_loss: float = 0.001  # free-speed loss per K of motor temperature rise (magnets weaken)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise SimConfigError(f"CarParams.{f.name} must be a finite number, got {value!r}")
        positive = {f.name for f in fields(self)} - {"servo_jitter", "understeer_gradient", "aero_drag"}
        for name in positive:
            if getattr(self, name) <= 0 and name not in ("start_charge",):
                raise SimConfigError(f"CarParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0005 <= self.dt <= 0.02:
            raise SimConfigError(f"CarParams.dt must be within [0.0005, 0.02] s (>= 50 Hz), got {self.dt}")
        if not 0.0 < self.start_charge <= 1.0:
            raise SimConfigError(f"CarParams.start_charge must be in (0, 1], got {self.start_charge}")
        if not 0.0 <= self.esc_deadband < 0.5:
            raise SimConfigError(f"CarParams.esc_deadband must be in [0, 0.5), got {self.esc_deadband}")
        if self.battery_empty >= self.battery_full:
            raise SimConfigError("CarParams.battery_empty must be below battery_full")

    @property
    def max_steer(self) -> float:
        return math.radians(self.max_steer_deg)

    @property
    def turning_diameter(self) -> float:
        """Turning diameter (m) traced by the outer front wheel at full lock and walking speed."""
        r_rear = self.wheelbase / math.tan(self.max_steer)
        return 2.0 * math.hypot(r_rear + self.body_width / 2, self.wheelbase)


class CarPhysics:
    """Mutable car state (body-centre pose, speed, wheel angle, battery, motor) and its fixed-step update."""

    __slots__ = (
        "_a_motor",
        "_a_servo",
        "_rng",
        "delta",
        "p",
        "reverse_armed",
        "soc",
        "temp_rise",
        "v",
        "x",
        "y",
        "yaw",
    )

    def __init__(self, params: CarParams, seed: int = 0) -> None:
        self.p = params
        self._a_servo = 1.0 - math.exp(-params.dt / params.servo_tau)
        self._a_motor = math.exp(-params.dt / params.motor_tau)
        self._rng = random.Random(seed)
        self.x = self.y = self.yaw = 0.0
        self.v = 0.0  # m/s along the heading (negative when reversing)
        self.delta = 0.0  # rad, front wheel angle, > 0 left
        self.soc = params.start_charge
        self.temp_rise = 0.0  # K above ambient
        self.reverse_armed = False  # a hobby ESC reverses only after the throttle returned to neutral at rest

    def place(self, x: float, y: float, yaw: float) -> None:
        """Put the car at rest at a pose, wheels straight (the reset after a wall hit)."""
        self.x, self.y, self.yaw = x, y, yaw
        self.v = 0.0
        self.delta = 0.0

    def copy_state_from(self, other: CarPhysics) -> None:
        """Load another car's kinematic and energy state (for forward prediction without noise)."""
        self.x, self.y, self.yaw, self.v, self.delta = other.x, other.y, other.yaw, other.v, other.delta
        self.soc, self.temp_rise, self.reverse_armed = other.soc, other.temp_rise, other.reverse_armed

    def speed_scale(self, effective_throttle: float = 0.0) -> float:
        """Free speed relative to a full, cold battery: terminal voltage / full voltage x heating loss."""
        p = self.p
        volts = (
            p.battery_empty
            + (p.battery_full - p.battery_empty) * self.soc
            - p.battery_sag * effective_throttle
        )
        return volts / p.battery_full * (1.0 - p.motor_heat_loss * self.temp_rise)

    def battery_voltage(self) -> float:
        p = self.p
        return p.battery_empty + (p.battery_full - p.battery_empty) * self.soc

    def step(self, steering: float, throttle: float, noise: bool = True) -> None:
        """Advance one dt under the command (steering, throttle in [-1, 1]) now at the servo and ESC."""
        p = self.p
        dt = p.dt
        # Servo: exact first-order lag towards the target angle, then the slew limit.
        d = (steering * p.max_steer - self.delta) * self._a_servo
        lim = p.servo_slew * dt
        d = lim if d > lim else (-lim if d < -lim else d)
        self.delta += d
        if noise and p.servo_jitter > 0.0:
            self.delta += self._rng.gauss(0.0, p.servo_jitter)
        # Motor/ESC: speed relaxes exponentially to the free speed of the effective throttle.
        db = p.esc_deadband
        v = self.v
        ue = 0.0
        if throttle > db:
            ue = (throttle - db) / (1.0 - db)
            target = ue * p.free_speed * self.speed_scale(ue)
            v = target + (v - target) * self._a_motor
        elif throttle < -db:
            ue = (-throttle - db) / (1.0 - db)
            if v > 0.02 or not self.reverse_armed:
                v = max(0.0, v - p.brake_decel * ue * dt)
                ue = 0.0
            else:
                target = -ue * p.reverse_scale * p.free_speed * self.speed_scale(ue)
                v = target + (v - target) * self._a_motor
        elif v > 0.0:
            v = max(0.0, v - p.coast_decel * dt)
        elif v < 0.0:
            v = min(0.0, v + p.coast_decel * dt)
        if throttle > db:
            self.reverse_armed = False
        elif throttle >= -db and abs(v) < 0.02:
            self.reverse_armed = True
        # Cornering: kinematic curvature with understeer, capped by the friction limit (slides wide beyond).
        kappa = math.tan(self.delta) / p.wheelbase / (1.0 + p.understeer_gradient * v * v)
        a_lat = v * v * abs(kappa)
        a_max = p.mu * G
        if a_lat > a_max:
            kappa = math.copysign(a_max / (v * v), kappa)
            a_lat = a_max
        loss = (p.rolling_decel + p.aero_drag * v * v + p.cornering_drag * a_lat) * dt
        if v > 0.0:
            v = max(0.0, v - loss)
        elif v < 0.0:
            v = min(0.0, v + loss)
        # Pose: midpoint rule on the heading.
        dyaw = v * kappa * dt
        mid = self.yaw + 0.5 * dyaw
        dist = 0.5 * (self.v + v) * dt
        self.x += dist * math.cos(mid)
        self.y += dist * math.sin(mid)
        self.yaw = math.remainder(self.yaw + dyaw, 2.0 * math.pi)
        self.v = v
        # Energy: the battery drains with the effective throttle, the motor heats with it and cools
        # to ambient.
        self.soc = max(0.0, self.soc - (p.battery_drain * ue + p.battery_idle_drain) * dt)
        self.temp_rise += (p.motor_heat_rate * ue - self.temp_rise / p.motor_cool_tau) * dt
