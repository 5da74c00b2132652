"""The expert teacher: pure pursuit on ground truth with a speed-dependent look-ahead, at a target speed.

Speed: a constant target, or a curvature profile (corner speed sqrt(a_lat / curvature), braking ahead of
corners) capped at a maximum. Throttle: the inverse of the motor model (it knows the battery, being an expert
with ground truth) plus a PI correction. Predictive option: before deciding, it forward-simulates the car over
the delay its command will suffer (compute + artificial + actuator transport), applying the commands already
on their way, and steers from the predicted pose: the paper's preemptive action. The teacher reads the
Simulator's ground truth and is never a learned pilot's input.
"""

from __future__ import annotations

import math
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
    lat_accel: float = 5.2  # m/s^2 allowed in corners by the profile (mu*g = 7.8: a margin for errors)
    brake_accel: float = 2.5  # m/s^2 of planned braking ahead of a corner

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0.05 <= self.speed <= 6.0):
            raise SimConfigError(f"target speed must be within [0.05, 6] m/s, got {self.speed!r}")


# The paper's three regimes (lap times 24.25, 14.85 and 8.33 s on its 17 m track).
REGIMES: dict[str, SpeedPlan] = {
    "slow": SpeedPlan(0.70),
    "fast": SpeedPlan(1.14),
    "expert": SpeedPlan(2.2, profile=True, lat_accel=4.25),
}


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
        self._scratch = CarPhysics(replace(p, dt=0.01, servo_jitter=0.0))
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
        """Target speed (m/s) at a progress along the track, previewing the motor lag at the current speed."""
        if self._profile is None:
            return self.plan.speed
        track = self.sim.track
        s = progress + 0.35 * max(speed, 0.0) * self._p.motor_tau + 0.1
        return float(self._profile[int((s % track.length) / track.step) % len(self._profile)])

    def __call__(self, obs: Observation) -> Command:
        cmd = self._decide(obs.capture_time, record=True)
        return cmd

    def label(self, obs: Observation) -> float:
        """The steering the teacher would command for this frame, without counting it as sent."""
        return self._decide(obs.capture_time, record=False).steering

    def _decide(self, capture_time: float, record: bool) -> Command:
        sim, p = self.sim, self._p
        car = sim.car
        x, y, yaw, v = car.x, car.y, car.yaw, car.v
        if self.predictive:
            x, y, yaw, v = self._predict(capture_time)
        track = sim.track
        s, _, _ = track.locate(x, y)
        ld = self.lookahead + self.lookahead_gain * abs(v)
        tx, ty, _ = track.pose_at(s + ld)
        dx, dy = tx - x, ty - y
        local_y = -math.sin(yaw) * dx + math.cos(yaw) * dy
        kappa = 2.0 * local_y / max(dx * dx + dy * dy, 1e-6)
        delta = math.atan(kappa * p.wheelbase * (1.0 + p.understeer_gradient * v * v))
        steering = max(-1.0, min(1.0, delta / p.max_steer))
        if self.fixed_throttle is not None:
            throttle = self.fixed_throttle
        else:
            throttle = self._throttle(self.target_speed(sim.progress, car.v), car.v, record)
        cmd = Command(steering, throttle)
        if record and self.predictive:
            self._sent.append((capture_time + self.latency_s, cmd))
        return cmd

    def _throttle(self, target: float, v: float, record: bool) -> float:
        p = self._p
        err = target - v
        if err < -0.25:  # well above target: brake proportionally
            return max(-1.0, 2.0 * err)
        ue_guess = 0.3
        scale = self.sim.car.speed_scale(ue_guess)
        ue = (target + p.motor_tau * (p.rolling_decel + p.aero_drag * target * target)) / (
            p.free_speed * scale
        )
        integral = self._integral
        if abs(err) < 0.2:  # conditional integration: no wind-up while accelerating from rest
            integral = min(0.15, max(-0.15, integral + 0.02 * err))
        if record:
            self._integral = integral
        ue = ue + min(0.12, max(-0.12, 0.35 * err)) + integral  # a bounded P term: no overshoot from rest
        return max(0.0, min(1.0, p.esc_deadband + ue * (1.0 - p.esc_deadband)))

    def _predict(self, capture_time: float) -> tuple[float, float, float, float]:
        """Pose and speed when a command decided now reaches the actuators, after the commands in flight."""
        sim, sc = self.sim, self._scratch
        act = self._p.actuator_delay
        start = sim.physics_time
        arrive = capture_time + self.latency_s + act
        while self._sent and self._sent[0][0] + act < start - 1e-9:
            self._sent.popleft()
        timeline = [(due, c) for due, c in sim.pending()]
        timeline += [(t + act, c) for t, c in self._sent if t > capture_time + 1e-9]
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
