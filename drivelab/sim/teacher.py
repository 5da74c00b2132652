"""The expert teacher: pure pursuit on ground truth with a speed-dependent look-ahead, at a target speed.

Steering: the pure-pursuit curvature turned into a wheel angle by the car's steady-state inverse
(`CarParams.steady_steer`: delta = atan(L*kappa) + the tyres' slip difference at the lateral acceleration
v^2*kappa, the understeer the parameters imply). Speed: a constant target, or a curvature profile (corner
speed sqrt(a_lat / curvature), braking ahead of corners) capped at a maximum; with `LabVariance.pace` on, the
target wanders around the plan's as a seeded slow random process (`PaceWander`: a human operator, or a model
at a hand-set throttle, does not hold a speed exactly). Throttle: the inverse of the motor model (it knows the
battery, being an expert with ground truth) plus a PI correction. Predictive option: before deciding, it
forward-simulates the car (the same physics, noise-free) over the delay its command will suffer (compute +
artificial + actuator transport), applying the commands already on their way, and steers from the predicted
pose: the paper's preemptive action. The teacher reads the Simulator's ground truth and is never a learned
pilot's input.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from drivelab.core.types import Command, Observation
from drivelab.sim.errors import SimConfigError
from drivelab.sim.physics import CarPhysics
from drivelab.sim.world import Simulator


@dataclass(frozen=True)
class SpeedPlan:
    """Target speed: a constant `speed` (m/s), or a curvature profile capped at `speed` if `profile`."""

    speed: float
    profile: bool = False
    lat_accel: float = 5.2  # m/s^2 allowed in corners by the profile (the tyres' mu*g = 8.8: a margin)
    brake_accel: float = 2.5  # m/s^2 of planned braking ahead of a corner

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.05 <= self.speed <= 6.0):
            raise SimConfigError(f"target speed must be within [0.05, 6] m/s, got {self.speed!r}")


# The paper's three regimes. Calibrated: each speed is set so that the teacher's mean flying lap on tartu17
# (default car, no lab variance, 24 ms nominal compute) matches the paper's mean lap time, 24.25, 14.85 and
# 8.33 s; the expert's corner budget a_lat is a plan, well inside the tyres' mu*g (8.8 m/s^2).
REGIMES: dict[str, SpeedPlan] = {
    "slow": SpeedPlan(0.682),  # calibrated: 24.24 s (the paper 24.25 s)
    "fast": SpeedPlan(1.115),  # calibrated: 14.85 s (14.85 s)
    # the prototype's 2.2 m/s cap; a_lat calibrated: 8.34 s (8.33 s)
    "expert": SpeedPlan(2.2, profile=True, lat_accel=4.0),
}


class PaceWander:
    """The operator's pace: a seeded Ornstein-Uhlenbeck factor on the target speed, a function of sim time.

    What it models: a human, or a model at a hand-set throttle, does not hold a speed exactly; the paper's
    operator tweaked the throttle as laps came in slow or fast (its lap times: slow 24.25 +- 1.9 s, fast
    14.85 +- 0.8 s, expert 8.33 +- 0.41 s, i.e. 5-8 % sd). Calibrated: sd 6.5 % with a 10 s correlation time
    gives a lap-time sd of ~5-6 % at each regime (docs/sim.md; test_sim_teacher). The process lives on a fixed
    0.1 s grid, linearly interpolated, so its value at a time depends only on the seed and that time, not on
    how often the teacher decides (values more than KEEP grid points before the latest one asked for are
    dropped: asking for such a time again reads the oldest kept value).
    """

    GRID_S = 0.1
    KEEP = 36_000  # one hour of sim time

    def __init__(self, seed: int, sd: float = 0.065, tau_s: float = 10.0) -> None:
        if not (0.0 <= sd <= 0.3 and tau_s > 0.0):
            raise SimConfigError(f"pace wander sd must be within [0, 0.3] and tau > 0, got {sd!r}, {tau_s!r}")
        self.sd, self.tau_s = sd, tau_s
        self._rng = random.Random(f"pace-{seed}")
        self._a = math.exp(-self.GRID_S / tau_s)
        self._b = sd * math.sqrt(1.0 - self._a * self._a)
        self._values = [sd * self._rng.gauss(0.0, 1.0)]  # stationary from the start
        self._base = 0  # grid index of _values[0]

    def factor(self, t: float) -> float:
        """Multiplier on the target speed at sim time t (>= 0), clamped to [0.7, 1.3]."""
        u = max(t / self.GRID_S, float(self._base))
        i = int(u)
        values = self._values
        while self._base + len(values) < i + 2:
            values.append(self._a * values[-1] + self._b * self._rng.gauss(0.0, 1.0))
        if len(values) > 2 * self.KEEP:
            drop = len(values) - self.KEEP
            del values[:drop]
            self._base += drop
        j = i - self._base
        e = values[j] + (u - i) * (values[j + 1] - values[j])
        return min(1.3, max(0.7, 1.0 + e))


def parse_speed(text: str) -> SpeedPlan:
    """'slow' | 'fast' | 'expert' | a number of m/s (constant target) -> SpeedPlan, else SimConfigError."""
    if text in REGIMES:
        return REGIMES[text]
    try:
        value = float(text)
    except ValueError:
        raise SimConfigError(f"speed must be slow, fast, expert or a number of m/s, got {text!r}") from None
    return SpeedPlan(value)


class Teacher:
    """Expert pilot `(obs) -> Command` driving from the simulator's ground truth."""

    def __init__(
        self,
        sim: Simulator,
        plan: SpeedPlan | str = "fast",
        *,
        predictive: bool = False,
        latency_s: float = 0.0,
        lookahead: float = 0.25,
        lookahead_gain: float = 0.25,
        fixed_throttle: float | None = None,
        name: str = "teacher",
    ) -> None:
        self.sim = sim
        self.predictive = predictive
        self.latency_s = latency_s  # expected capture -> apply time (compute + artificial delay)
        self.lookahead, self.lookahead_gain = lookahead, lookahead_gain
        # A constant throttle instead of the speed plan: the paper's setup, where lap times drift as the
        # battery drains and the motor heats.
        self.fixed_throttle = fixed_throttle
        self.name = name
        p = sim.params
        self._p = p
        # The forward model: the same physics at 100 Hz (stable and converged at that step), noise-free.
        self._scratch = CarPhysics(replace(p, dt=0.01, servo_jitter=0.0))
        self._pace = PaceWander(sim.config.seed) if sim.config.variance.pace else None
        # (expected apply time, command) of the commands it sent: only the predictive option needs them
        self._sent: deque[tuple[float, Command]] = deque(maxlen=512)
        self._integral = 0.0
        self.plan = parse_speed(plan) if isinstance(plan, str) else plan  # plans the profile too

    @property
    def plan(self) -> SpeedPlan:
        """The speed plan it drives to; setting one re-plans the curvature profile (a few ms)."""
        return self._plan

    @plan.setter
    def plan(self, plan: SpeedPlan) -> None:
        profile = self._speed_profile(plan) if plan.profile else None
        # set from the link thread while the drive loop reads: in profile mode it reads `_profile` alone
        self._profile = profile
        self._plan = plan

    def set_latency(self, latency_s: float) -> None:
        """The capture -> apply time its predictive option plans for (compute + artificial delay)."""
        if not (math.isfinite(latency_s) and 0.0 <= latency_s <= 10.0):
            raise SimConfigError(f"latency must be within [0, 10] s, got {latency_s!r}")
        self.latency_s = float(latency_s)

    def set_target_speed(self, speed_m_s: float) -> None:
        """Drive to `speed_m_s` from the next decision: the constant target, or the profile's new cap.

        Replaces a constant `fixed_throttle`. SimConfigError (nothing changed) when out of [0.05, 6] m/s.
        """
        self.plan = replace(self.plan, speed=float(speed_m_s))  # the plan checks its range first
        self.fixed_throttle = None

    def target_speed_m_s(self) -> float | None:
        """The plan's constant target (or the profile's cap), m/s; in force unless a fixed throttle drives."""
        return self.plan.speed

    def set_constant_throttle(self, throttle: float | None) -> None:
        """Steer at this constant throttle instead of the speed plan (None: the plan again); ConstantThrottle.

        The car agent keeps it equal to the operator's throttle in teacher mode at "constant", so the
        predictive option forward-simulates the throttle that is really applied."""
        if throttle is not None and not (math.isfinite(throttle) and -1.0 <= throttle <= 1.0):
            raise SimConfigError(f"throttle must be within [-1, 1], got {throttle!r}")
        self.fixed_throttle = None if throttle is None else float(throttle)

    def _speed_profile(self, plan: SpeedPlan) -> np.ndarray:
        track = self.sim.track
        k = np.abs(track.curvature)
        v = np.minimum(plan.speed, np.sqrt(plan.lat_accel / np.maximum(k, 1e-6)))
        ds = track.step
        n = len(v)
        for _ in range(2):  # backwards pass, twice round the loop: brake in time for every corner
            for i in range(n - 1, -1, -1):
                nxt = v[(i + 1) % n]
                v[i] = min(v[i], math.sqrt(nxt * nxt + 2 * plan.brake_accel * ds))
        return v

    def target_speed(self, progress: float, speed: float) -> float:
        """Target speed (m/s) at a progress along the track, previewing the motor lag at the current speed.

        The plan's; times the operator's pace (`PaceWander`) at the sim's time when `LabVariance.pace` is on.
        """
        pace = 1.0 if self._pace is None else self._pace.factor(self.sim.time)
        if self._profile is None:
            return self.plan.speed * pace
        track = self.sim.track
        s = progress + 0.35 * max(speed, 0.0) * self._p.motor_tau + 0.1
        return pace * float(self._profile[int((s % track.length) / track.step) % len(self._profile)])

    def __call__(self, obs: Observation) -> Command:
        cmd = self._decide(record=True)
        return cmd

    def label(self, obs: Observation) -> float:
        """The steering the teacher would command for this frame, without counting it as sent."""
        return self._decide(record=False).steering

    def _decide(self, record: bool) -> Command:
        sim, p = self.sim, self._p
        car = sim.car
        x, y, yaw, v = car.x, car.y, car.yaw, car.v
        # It decides from the state now (ground truth), not from the frame's capture instant: the frame's age
        # is behind it, so its command's delay runs from now (sim time, whichever clock the frames are on).
        now = sim.physics_time
        if self.predictive:
            x, y, yaw, v = self._predict(now)
        track = sim.track
        s, _, _ = track.locate(x, y)
        ld = self.lookahead + self.lookahead_gain * abs(v)
        tx, ty, _ = track.pose_at(s + ld)
        dx, dy = tx - x, ty - y
        local_y = -math.sin(yaw) * dx + math.cos(yaw) * dy
        kappa = 2.0 * local_y / max(dx * dx + dy * dy, 1e-6)
        delta = p.steady_steer(kappa, v * v * kappa)  # the steady-state inverse of the dynamic model
        steering = max(-1.0, min(1.0, delta / p.max_steer))
        if self.fixed_throttle is not None:
            throttle = self.fixed_throttle
        else:
            throttle = self._throttle(self.target_speed(sim.progress, car.v), car.v, car.delta, record)
        cmd = Command(steering, throttle)
        if record and self.predictive:
            self._sent.append((now + self.latency_s, cmd))
        return cmd

    def _throttle(self, target: float, v: float, delta: float, record: bool) -> float:
        p = self._p
        err = target - v
        if err < -0.25:  # well above target: brake proportionally
            return max(-1.0, 2.0 * err)
        ue_guess = 0.3
        scale = self.sim.car.speed_scale(ue_guess)
        # Steady state: the motor's pull (free speed - v) / tau balances rolling, air and the front tyre's
        # induced drag in a turn (its lateral force m*a_y*lr/L tilted by the wheel angle).
        a_lat = target * target * math.tan(delta) / p.wheelbase
        induced = abs(a_lat * delta) * p.cg_to_rear / p.wheelbase
        resist = p.rolling_decel + p.aero_drag * target * target + induced
        ue = (target + p.motor_tau * resist) / (p.free_speed * scale)
        integral = self._integral
        if abs(err) < 0.2:  # conditional integration: no wind-up while accelerating from rest
            integral = min(0.15, max(-0.15, integral + 0.02 * err))
        if record:
            self._integral = integral
        ue = ue + min(0.12, max(-0.12, 0.35 * err)) + integral  # a bounded P term: no overshoot from rest
        return max(0.0, min(1.0, p.esc_deadband + ue * (1.0 - p.esc_deadband)))

    def _predict(self, start: float) -> tuple[float, float, float, float]:
        """Pose and speed when a command decided now (sim time `start`) reaches the actuators, after the
        commands in flight: those in the world's transport delay and those sent but not applied yet."""
        sim, sc = self.sim, self._scratch
        act = self._p.actuator_delay
        arrive = start + self.latency_s + act
        while self._sent and self._sent[0][0] + act < start - 1e-9:
            self._sent.popleft()
        timeline = [(due, c) for due, c in sim.pending()]
        timeline += [(t + act, c) for t, c in self._sent if t > start + 1e-9]
        timeline.sort(key=lambda item: item[0])
        sc.copy_state_from(sim.car)
        current = sim.actuator
        steps = max(0, round((arrive - start) / sc.p.dt))
        t = start
        i = 0
        for _ in range(steps):
            while i < len(timeline) and timeline[i][0] <= t + 1e-9:
                current = timeline[i][1]
                i += 1
            sc.step(current.steering, current.throttle, noise=False)
            t += sc.p.dt
        return sc.x, sc.y, sc.yaw, sc.v
