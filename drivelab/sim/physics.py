"""Car physics of a 1:10 Donkey-class car: a dynamic single-track model with saturating tyres, yaw inertia,
longitudinal load transfer and a friction circle per axle, driven by a DC motor behind a hobby ESC, steered
by a lagging, slew-limited servo with trim, gear play and jitter, on a draining, sagging 2S LiPo.

The model is the single-track ("bicycle") model of the CommonRoad vehicle models (Althoff et al.,
"CommonRoad: Vehicle Models", model ST) and of the F1TENTH gym (`vehicle_dynamics_st`), with two changes that
matter at the limit: each axle's lateral force saturates with its slip angle (a tanh curve with their linear
tyre's initial slope mu*C*Fz), and each axle's force is held inside its friction circle (|F| <= mu*Fz), shared
by drive, braking and cornering. States: position (x, y) of the centre of gravity (taken as the body's centre,
the hit box), yaw, longitudinal and lateral velocity in the body frame (`v`, `vy`), yaw rate, wheel angle,
servo angle, gear play, servo jitter, battery charge and motor temperature.

Drive: all four wheels. The Donkey S1's 1:10 chassis has one motor driving both axles through a solid centre
shaft (no centre differential); with the same wheel slip on both axles the drive force splits in proportion
to the axle loads, so full throttle accelerates the car at most at mu*g.

Integration (fixed step `CarParams.dt`, 200 Hz by default): exact exponentials for the first-order lags
(servo, motor, jitter) and a linearly implicit (Rosenbrock-Euler) step for the stiff lateral and yaw modes,
whose time constant falls to a few milliseconds at walking pace: stable at every speed and step. Below
`v_kinematic` the state follows the kinematic single-track model, between `v_kinematic` and `v_dynamic` the
two are blended (CommonRoad switches at 0.1 m/s, F1TENTH at 0.5 m/s; Kabzan et al. 2019 blend the two), so
the car starts and stops without the slip angles' 0/0; reversing is kinematic. The only randomness, servo
jitter, is an Ornstein-Uhlenbeck process defined per unit time (its statistics do not depend on `dt`) drawn
from a seeded generator: a run is a pure function of its seed.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, fields

from drivelab.sim.errors import SimConfigError

G = 9.81

BLEND_TAU = 0.02  # s; at mid-blend the slip relaxes to the kinematic state with this time constant
_NO_FORCES = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_SIGNED = ("servo_trim_deg",)  # any sign
_NON_NEGATIVE = ("servo_jitter", "servo_backlash_deg", "aero_drag", "cg_height")


@dataclass(frozen=True)
class CarParams:
    """Physical parameters of a 1:10 Donkey-class car; each comment gives its source and literature range.

    f1tenth: the F1TENTH gym's identified 1:10 car (Traxxas chassis, 0.33 m wheelbase; O'Kelly et al. 2020).
    1:43: the ORCA cars identified by Liniger et al. 2015 (normalised cornering stiffness ~2.8 / 4.0 per rad,
    mu ~0.9). "Calibrated" marks the few values set to reproduce a measured figure, named beside them.
    """

    dt: float = 0.005  # s; 200 Hz physics (stable and converged: tests compare 5 ms with 1 ms)
    # --- geometry and mass --------------------------------------------------------------------------------
    wheelbase: float = 0.26  # m; Donkey S1's 1:10 chassis (1:10 cars: 0.25-0.27 m; f1tenth 0.33 m)
    body_length: float = 0.30  # m; the body is what hits the track edge
    body_width: float = 0.19  # m
    mass: float = 2.2  # kg; 1:10 4WD chassis 1.5-2.0 kg + Pi 4, MM1, camera, 2S LiPo ~0.45 kg (f1tenth 3.74)
    yaw_inertia: float = 0.0172  # kg m^2; radius of gyration 0.34 x wheelbase as f1tenth (0.04712 at 3.74 kg)
    cg_to_front: float = 0.125  # m, CG to front axle; f1tenth's 0.15875 / 0.3302 = 48 % of the wheelbase
    cg_height: float = 0.06  # m; f1tenth 0.074 (lidar on top); a Donkey's plate and Pi sit lower: 0.05-0.07
    # --- tyres on the lab's floor -------------------------------------------------------------------------
    mu: float = 0.9  # tyre-floor friction; literature 0.8-1.05 (1:43 ~0.9, f1tenth 1.0489); not fitted
    cornering_stiffness_front: float = 4.718  # per rad, normalised (Fy = mu*C*Fz*alpha); f1tenth; 1:43 ~2.8
    cornering_stiffness_rear: float = 5.456  # per rad, normalised; f1tenth 5.4562; 1:43 ~4.0
    v_kinematic: float = 0.15  # m/s; kinematic model below (CommonRoad 0.1, f1tenth 0.5)
    v_dynamic: float = 0.4  # m/s; dynamic model above, the two blended in between
    # --- steering servo -----------------------------------------------------------------------------------
    max_steer_deg: float = 26.0  # wheel angle at |steering| = 1: outer-wheel turning diameter 1.36 m (< 1.4)
    servo_tau: float = 0.06  # s; first-order servo lag (hobby servos under load: 40-100 ms)
    servo_slew: float = 6.0  # rad/s; slew limit of the wheel angle (a standard 0.17 s/60 deg servo)
    # Jitter: stationary sd (rad) and correlation time (s) of an Ornstein-Uhlenbeck wheel-angle disturbance
    # (servo dead band 1-4 us of a +-500 us, +-26 deg travel: 0.05-0.2 deg, plus hunting and tyre scrub).
    # 0.29 deg with the servo's 60 ms correlation is what the first landing's per-step jitter gave at 5 ms.
    servo_jitter: float = 0.005  # rad
    servo_jitter_tau: float = 0.06  # s
    servo_trim_deg: float = 0.0  # deg; constant offset of the wheel angle (a car's steering trim error)
    servo_backlash_deg: float = 0.0  # deg; gear play: after a reversal the wheel waits this much servo travel
    actuator_delay: float = 0.03  # s; transport delay from apply() to the servo/ESC (PWM + ESC latency)
    # --- motor and ESC ------------------------------------------------------------------------------------
    motor_tau: float = 0.35  # s; speed follows the motor's free speed with this lag (rotor + car inertia)
    esc_deadband: float = 0.08  # |throttle| below this does nothing (ESC neutral band)
    free_speed: float = 4.3  # m/s at throttle 1, full cold battery; calibrated: throttle 0.40 laps in ~12.6 s
    brake_decel: float = 4.0  # m/s^2 at throttle -1 while moving forward (ESC brake, through the tyres)
    reverse_scale: float = 0.35  # reverse free speed as a fraction of the forward one
    coast_decel: float = 0.6  # m/s^2 of ESC drag brake when the throttle is in the deadband
    rolling_decel: float = 0.25  # m/s^2 rolling resistance (crr ~0.025 of small rubber tyres)
    aero_drag: float = 0.02  # 1/m; deceleration = aero_drag * v^2 (0.5 rho CdA / m, CdA ~0.07 m^2)
    # --- battery and heat (calibrated: at fixed throttle 0.40 the lap time drifts ~+7 % in 15 min) ---------
    battery_full: float = 8.4  # V; 2S LiPo open-circuit voltage at full charge
    battery_empty: float = 7.0  # V; open-circuit voltage at the end of the usable charge
    battery_sag: float = 0.25  # V of sag at full throttle (internal resistance)
    battery_drain: float = 9.0e-4  # charge fraction per second at full effective throttle (~18 min to empty)
    battery_idle_drain: float = 1.0e-5  # charge fraction per second for the computer, servo and ESC
    start_charge: float = 1.0  # initial state of charge in (0, 1]
    motor_heat_rate: float = 0.19  # K/s at full effective throttle
    motor_cool_tau: float = 300.0  # s; thermal time constant towards ambient
    motor_heat_loss: float = 0.001  # free-speed loss per K of motor temperature rise (magnets weaken)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise SimConfigError(f"CarParams.{f.name} must be a finite number, got {value!r}")
            if f.name in _NON_NEGATIVE:
                if value < 0:
                    raise SimConfigError(f"CarParams.{f.name} must be >= 0, got {value!r}")
            elif f.name not in _SIGNED and value <= 0:
                raise SimConfigError(f"CarParams.{f.name} must be > 0, got {value!r}")
        if not 0.0005 <= self.dt <= 0.02:
            raise SimConfigError(f"CarParams.dt must be within [0.0005, 0.02] s (>= 50 Hz), got {self.dt}")
        if not 0.0 < self.start_charge <= 1.0:
            raise SimConfigError(f"CarParams.start_charge must be in (0, 1], got {self.start_charge}")
        if not 0.0 <= self.esc_deadband < 0.5:
            raise SimConfigError(f"CarParams.esc_deadband must be in [0, 0.5), got {self.esc_deadband}")
        if self.battery_empty >= self.battery_full:
            raise SimConfigError("CarParams.battery_empty must be below battery_full")
        if not 0.0 < self.cg_to_front < self.wheelbase:
            raise SimConfigError(
                f"CarParams.cg_to_front must be within the wheelbase, got {self.cg_to_front}"
            )
        if self.v_dynamic <= self.v_kinematic:
            raise SimConfigError("CarParams.v_dynamic must be above v_kinematic")
        if self.mu > 2.0:
            raise SimConfigError(f"CarParams.mu must be within (0, 2], got {self.mu}")
        if abs(self.servo_trim_deg) > 10.0 or self.servo_backlash_deg > 10.0:
            raise SimConfigError("CarParams.servo_trim_deg and servo_backlash_deg must be within 10 degrees")
        if self.servo_backlash_deg >= self.max_steer_deg:
            raise SimConfigError("CarParams.servo_backlash_deg must be below max_steer_deg")
        if self.max_steer_deg > 45.0:  # tan() of the wheel angle: beyond 90 deg it steers the other way
            raise SimConfigError(
                f"CarParams.max_steer_deg must be within (0, 45] (1:10 cars: 20-35 deg), "
                f"got {self.max_steer_deg}"
            )

    @property
    def max_steer(self) -> float:
        return math.radians(self.max_steer_deg)

    @property
    def cg_to_rear(self) -> float:
        return self.wheelbase - self.cg_to_front

    @property
    def understeer_gradient(self) -> float:
        """Linear-range understeer gradient K (rad per m/s^2): steady wheel angle = L*kappa + K*a_y.

        With normalised cornering stiffness, each axle's slip is a_y/(mu*g*C) in steady cornering, so
        K = (1/C_front - 1/C_rear) / (mu*g): > 0 understeers, independent of mass and CG position.
        """
        return (1.0 / self.cornering_stiffness_front - 1.0 / self.cornering_stiffness_rear) / (self.mu * G)

    def steady_steer(self, curvature: float, lat_accel: float, mu_scale: float = 1.0) -> float:
        """Wheel angle (rad) that holds a steady turn of this path curvature (1/m) and lateral acceleration.

        The tanh tyre's inverse: each axle needs slip atanh(a_y/(mu g))/C, so delta = atan(L*kappa) +
        atanh(a_y/(mu g)) * (1/C_f - 1/C_r) (drive force and load transfer neglected). Beyond 99 % of the
        friction limit the slip is that of 99 %: no steering holds the turn.
        """
        ratio = min(abs(lat_accel) / (self.mu * mu_scale * G), 0.99)
        compliance = 1.0 / self.cornering_stiffness_front - 1.0 / self.cornering_stiffness_rear
        slip = math.atanh(ratio) * compliance
        return math.atan(self.wheelbase * curvature) + (slip if curvature >= 0.0 else -slip)

    @property
    def turning_diameter(self) -> float:
        """Turning diameter (m) traced by the outer front wheel at full lock and walking speed."""
        r_rear = self.wheelbase / math.tan(self.max_steer)
        return 2.0 * math.hypot(r_rear + self.body_width / 2, self.wheelbase)


class CarPhysics:
    """Mutable car state and its fixed-step update (`step`)."""

    __slots__ = (
        "_a_motor",
        "_a_servo",
        "_ax",
        "_jit_a",
        "_jit_b",
        "_rng",
        "delta",
        "gear",
        "jitter",
        "p",
        "reverse_armed",
        "servo",
        "soc",
        "temp_rise",
        "tyre_forces",
        "v",
        "vy",
        "x",
        "y",
        "yaw",
        "yaw_rate",
    )

    def __init__(self, params: CarParams, seed: int = 0) -> None:
        self.p = params
        dt = params.dt
        self._a_servo = 1.0 - math.exp(-dt / params.servo_tau)
        # The motor lag's exact exponential, as an acceleration: (target - v) * _a_motor.
        self._a_motor = (1.0 - math.exp(-dt / params.motor_tau)) / dt
        # Ornstein-Uhlenbeck jitter, exact discretisation: n' = a n + b N(0, 1), stationary sd servo_jitter.
        self._jit_a = math.exp(-dt / params.servo_jitter_tau)
        self._jit_b = params.servo_jitter * math.sqrt(1.0 - self._jit_a * self._jit_a)
        self._rng = random.Random(seed)
        self.x = self.y = self.yaw = 0.0
        self.v = 0.0  # m/s, body-frame longitudinal velocity: the speed along the heading (< 0 reversing)
        self.vy = 0.0  # m/s, body-frame lateral velocity of the CG, > 0 to the left
        self.yaw_rate = 0.0  # rad/s, > 0 turning left
        self.delta = math.radians(params.servo_trim_deg)  # rad, wheel angle > 0 left: gear + trim + jitter
        self.servo = 0.0  # rad, the servo's output angle (lag + slew)
        self.gear = 0.0  # rad, the wheel angle behind the gear play (without trim and jitter)
        self.jitter = 0.0  # rad, the jitter process's state
        self._ax = 0.0  # m/s^2, last step's longitudinal acceleration of the CG (for the load transfer)
        # Last step's tyre forces (N) in each wheel's frame: front Fx, Fy, Fz, rear Fx, Fy, Fz; all zero in
        # the kinematic regime (below v_kinematic, where the model has no tyre forces).
        self.tyre_forces: tuple[float, float, float, float, float, float] = _NO_FORCES
        self.soc = params.start_charge
        self.temp_rise = 0.0  # K above ambient
        self.reverse_armed = False  # a hobby ESC reverses only after the throttle returned to neutral at rest

    def place(self, x: float, y: float, yaw: float) -> None:
        """Put the car at rest at a pose, servo centred (the reset after a wall hit)."""
        self.x, self.y, self.yaw = x, y, yaw
        self.v = self.vy = self.yaw_rate = self._ax = 0.0
        self.servo = self.gear = self.jitter = 0.0
        self.delta = math.radians(self.p.servo_trim_deg)
        self.tyre_forces = _NO_FORCES

    def copy_state_from(self, other: CarPhysics) -> None:
        """Load another car's whole state (for forward prediction without noise)."""
        self.x, self.y, self.yaw = other.x, other.y, other.yaw
        self.v, self.vy, self.yaw_rate, self._ax = other.v, other.vy, other.yaw_rate, other._ax
        self.delta, self.servo, self.gear, self.jitter = other.delta, other.servo, other.gear, other.jitter
        self.soc, self.temp_rise, self.reverse_armed = other.soc, other.temp_rise, other.reverse_armed
        self.tyre_forces = other.tyre_forces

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

    def step(
        self,
        steering: float,
        throttle: float,
        noise: bool = True,
        mu_scale: float = 1.0,
        dt: float | None = None,
    ) -> None:
        """Advance one step under the command (steering, throttle in [-1, 1]) now at the servo and ESC.

        `mu_scale` multiplies the tyre friction for this step (a patch of floor with more or less grip);
        `noise=False` replaces the jitter by its expected decay (a noise-free prediction). `dt` (s, within
        (0, CarParams.dt]) makes it a shorter step, so a world can land on an event's time exactly; by
        default the step is `CarParams.dt`.
        """
        if not 0.0 < mu_scale <= 5.0:  # also refuses NaN
            raise SimConfigError(f"mu_scale must be within (0, 5], got {mu_scale!r}")
        p = self.p
        if dt is None:
            dt = p.dt
            a_servo, a_motor, jit_a, jit_b = self._a_servo, self._a_motor, self._jit_a, self._jit_b
        else:
            if not 0.0 < dt <= p.dt * (1.0 + 1e-9):
                raise SimConfigError(f"a step's dt must be within (0, {p.dt}] s, got {dt!r}")
            a_servo = 1.0 - math.exp(-dt / p.servo_tau)
            a_motor = (1.0 - math.exp(-dt / p.motor_tau)) / dt
            jit_a = math.exp(-dt / p.servo_jitter_tau)
            jit_b = p.servo_jitter * math.sqrt(1.0 - jit_a * jit_a)
        # --- steering: servo lag and slew, gear play, trim, jitter ------------------------------------------
        d = (steering * p.max_steer - self.servo) * a_servo
        lim = p.servo_slew * dt
        servo = self.servo + (lim if d > lim else (-lim if d < -lim else d))
        self.servo = servo
        gear = self.gear
        half_play = 0.5 * math.radians(p.servo_backlash_deg)
        if servo - gear > half_play:
            gear = servo - half_play
        elif gear - servo > half_play:
            gear = servo + half_play
        self.gear = gear
        jitter = self.jitter * jit_a
        if noise and jit_b > 0.0:
            jitter += jit_b * self._rng.gauss(0.0, 1.0)
        self.jitter = jitter
        delta = gear + math.radians(p.servo_trim_deg) + jitter
        self.delta = delta
        # --- motor and ESC: the longitudinal acceleration they ask of the tyres -----------------------------
        db = p.esc_deadband
        vx = self.v
        ue = 0.0
        dissipative = False  # a brake or drag force: stops the car, never reverses it
        if throttle > db:
            ue = (throttle - db) / (1.0 - db)
            a_cmd = (ue * p.free_speed * self.speed_scale(ue) - vx) * a_motor
        elif throttle < -db:
            ue = (-throttle - db) / (1.0 - db)
            if vx > 0.02 or not self.reverse_armed:
                a_cmd = -math.copysign(p.brake_decel * ue, vx) if vx != 0.0 else 0.0
                dissipative = True
                ue = 0.0
            else:
                a_cmd = (-ue * p.reverse_scale * p.free_speed * self.speed_scale(ue) - vx) * a_motor
        else:
            a_cmd = -math.copysign(p.coast_decel, vx) if vx != 0.0 else 0.0
            dissipative = True
        # --- tyres: loads with longitudinal transfer, drive split by load, friction circle per axle ---------
        mu_g = p.mu * mu_scale * G
        a_lim = a_cmd if -mu_g <= a_cmd <= mu_g else math.copysign(mu_g, a_cmd)
        vy, r = self.vy, self.yaw_rate
        lf, lr, L = p.cg_to_front, p.wheelbase - p.cg_to_front, p.wheelbase
        tan_d = math.tan(delta)
        w = (vx - p.v_kinematic) / (p.v_dynamic - p.v_kinematic)
        if w > 0.0:
            w = 1.0 if w > 1.0 else w
            m = p.mass
            cos_d, sin_d = math.cos(delta), math.sin(delta)
            transfer = self._ax * p.cg_height / L
            nf = max(G * lr / L - transfer, 0.0)  # axle load / mass, m/s^2
            nr = max(G * lf / L + transfer, 0.0)
            fmax_f = p.mu * mu_scale * nf * m  # N
            fmax_r = p.mu * mu_scale * nr * m
            share = a_lim * m / G  # drive force per unit of axle load / mass
            fxf, fxr = share * nf, share * nr
            a_f = delta - math.atan2(vy + lf * r, vx)
            a_r = -math.atan2(vy - lr * r, vx)
            th_f = math.tanh(p.cornering_stiffness_front * a_f)
            th_r = math.tanh(p.cornering_stiffness_rear * a_r)
            fyf, fyr = fmax_f * th_f, fmax_r * th_r
            s_f = s_r = 1.0
            n = math.hypot(fxf, fyf)
            if n > fmax_f:
                s_f = fmax_f / n
                fxf, fyf = fxf * s_f, fyf * s_f
            n = math.hypot(fxr, fyr)
            if n > fmax_r:
                s_r = fmax_r / n
                fxr, fyr = fxr * s_r, fyr * s_r
            # Lateral and yaw: m (vy' + vx r) = Fyf cos d + Fxf sin d + Fyr; Iz r' = lf (..front..) - lr Fyr.
            front_y = fyf * cos_d + fxf * sin_d
            f_vy = (front_y + fyr) / m - vx * r
            f_r = (lf * front_y - lr * fyr) / p.yaw_inertia
            # Linearly implicit step: (I - dt J) d = dt f, J the Jacobian in (vy, r) through the slip angles.
            k_f = fmax_f * p.cornering_stiffness_front * (1.0 - th_f * th_f) * s_f * cos_d
            k_r = fmax_r * p.cornering_stiffness_rear * (1.0 - th_r * th_r) * s_r
            u = vy + lf * r
            rho_f = k_f * vx / (vx * vx + u * u)
            u = vy - lr * r
            rho_r = k_r * vx / (vx * vx + u * u)
            iz = p.yaw_inertia
            j11 = -(rho_f + rho_r) / m
            j12 = (lr * rho_r - lf * rho_f) / m - vx
            j21 = (lr * rho_r - lf * rho_f) / iz
            j22 = -(lf * lf * rho_f + lr * lr * rho_r) / iz
            a11, a22 = 1.0 - dt * j11, 1.0 - dt * j22
            det = a11 * a22 - dt * dt * j12 * j21
            vy_dyn = vy + dt * (a22 * f_vy + dt * j12 * f_r) / det
            r_dyn = r + dt * (dt * j21 * f_vy + a11 * f_r) / det
            ax_dyn = (fxf * cos_d - fyf * sin_d + fxr) / m + vy * r  # vx' (body frame)
            vx_new = vx + dt * (w * ax_dyn + (1.0 - w) * a_lim)
            self.tyre_forces = (fxf, fyf, nf * m, fxr, fyr, nr * m)
        else:
            vx_new = vx + dt * a_lim
            vy_dyn = r_dyn = 0.0
            self.tyre_forces = _NO_FORCES
        if dissipative and (vx_new > 0.0) != (vx > 0.0):
            vx_new = 0.0
        loss = (p.rolling_decel + p.aero_drag * vx_new * vx_new) * dt
        if vx_new > 0.0:
            vx_new = max(0.0, vx_new - loss)
        elif vx_new < 0.0:
            vx_new = min(0.0, vx_new + loss)
        # Kinematic single-track at the CG (no slip): r = vx tan(d) / L, vy = lr r. In the blend region the
        # dynamic state relaxes towards it at the rate (1 - w) / (w * BLEND_TAU): per unit time, not per
        # step, so the blend means the same at every dt; at w = 0 the state is the kinematic one.
        r_kin = vx_new * tan_d / L
        if w >= 1.0:
            vy_new, r_new = vy_dyn, r_dyn
        elif w > 0.0:
            k = 1.0 - math.exp(-dt * (1.0 - w) / (w * BLEND_TAU))
            vy_new = vy_dyn + k * (lr * r_kin - vy_dyn)
            r_new = r_dyn + k * (r_kin - r_dyn)
        else:
            vy_new, r_new = lr * r_kin, r_kin
        self._ax = (vx_new - vx) / dt - 0.5 * (vy + vy_new) * 0.5 * (r + r_new)
        # --- pose: midpoint rule ----------------------------------------------------------------------------
        yaw_mid = self.yaw + 0.25 * (r + r_new) * dt
        c, s = math.cos(yaw_mid), math.sin(yaw_mid)
        vxm, vym = 0.5 * (vx + vx_new), 0.5 * (vy + vy_new)
        self.x += (vxm * c - vym * s) * dt
        self.y += (vxm * s + vym * c) * dt
        self.yaw = math.remainder(self.yaw + 0.5 * (r + r_new) * dt, 2.0 * math.pi)
        self.v, self.vy, self.yaw_rate = vx_new, vy_new, r_new
        if throttle > db:
            self.reverse_armed = False
        elif throttle >= -db and abs(vx_new) < 0.02:
            self.reverse_armed = True
        # --- energy: the battery drains with the effective throttle, the motor heats with it and cools ------
        self.soc = max(0.0, self.soc - (p.battery_drain * ue + p.battery_idle_drain) * dt)
        self.temp_rise += (p.motor_heat_rate * ue - self.temp_rise / p.motor_cool_tau) * dt
