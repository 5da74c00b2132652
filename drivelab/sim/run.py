"""The headless executor of an evaluation run: a `RunSpec` driven by the simulated car in virtual time.

`run_headless` is `drivelab run` (and the server's run job, which runs that command). It is
`drivelab.sim.record.record_session` — the car's `DriveLoop`, `ModePilot` and `OnnxPilot` under the
simulator's virtual clock — with the spec turned into a recording plan, and the session it records is the
run's session. The results come from that session: when the recording is closed, its events are read back
(`SessionReader`) and turned into laps by `drivelab.core.runs.results_from_events`; the `RunResult` is then
written into the session's provenance under "run" before the session folder appears, so the session alone
carries its results and they can be re-derived from its events at any time.

How the spec is driven
    pilot teacher + throttle        teacher mode, the teacher steers at the constant throttle ("constant")
    pilot teacher + teacher_speed   teacher mode on its speed plan at m_s
    pilot teacher + lap_time        teacher mode, its speed plan adjusted after each judged lap
    pilot model + throttle          pilot_steering at the constant throttle (the paper's setup)
    pilot model + lap_time          pilot_steering, the throttle adjusted after each judged lap
    The lap-time law is the server tuner's (`drivelab.core.runs.pace_step`, `PaceLaw` defaults): after each
    flying lap without an infraction, pace *= (lap / target) ** 0.8, at most 0.03 throttle (0.1 m/s) per
    lap, never below throttle 0.05; each change is a session event (`throttle` / `pilot_options`, source
    server). The out lap is never judged. A first pace not given in the spec (`LapTimeSpeed.start`) is
    guessed from the target: the teacher's speed = track length / target; a model's throttle from
    `THROTTLE_LAP_TIMES` (measured: the teacher steering at constant throttle on tartu17, seed 0).
    compute_ms is nominal (default 24 ms, the paper's Pi 4: a run is then a pure function of spec and seed;
    drawn per frame with the paper's spread, mean 24 / p99 40 ms, while spec.variance has compute on);
    None measures the host's compute time. spec.variance switches the world's lab variance. The run drives
    spec.laps + 1 crossings (the out lap is not counted), gives up after 120 sim seconds per lap, and stops
    once `max_infractions` wall hits happened.

Errors: RunSpecError (422: unknown track, a model pilot without its model or with another model's id),
RecordError (the session could not be written), SimError (a bad world).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from car_agent.drive import DelayConfig
from car_agent.pilots.onnx import OnnxPilot
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.recording import SessionLabels, SessionReader
from drivelab.core.runs import (
    LapTimeSpeed,
    ModelPilot,
    PaceLaw,
    RunResult,
    RunSpec,
    RunSpecError,
    TeacherPilot,
    TeacherSpeed,
    ThrottleSpeed,
    lap_time_error,
    pace_step,
    results_from_events,
)
from drivelab.sim.config import SimConfig
from drivelab.sim.physics import CarParams
from drivelab.sim.record import DriveControl, RecordPlan, RecordProgress, RecordResult, record_session
from drivelab.sim.teacher import SpeedPlan
from drivelab.sim.tracks import BUILTIN_TRACKS, get_track
from drivelab.sim.variance import parse_variance

DEFAULT_TRACK = SimConfig().track
RECORDED_BY = "drivelab run"
# (throttle, flying-lap time s) of the teacher steering at constant throttle on tartu17, seed 0, no lab
# variance (measured with `run_headless(RunSpec(speed=ThrottleSpeed(T), laps=2, variance="none"))`, the
# dynamic single-track car): the first throttle of a model's lap-time run. At 0.8 the teacher hits walls (2 in
# 3 laps): the table ends at 0.7; faster targets start at 0.7.
THROTTLE_LAP_TIMES: tuple[tuple[float, float], ...] = (
    (0.15, 69.95),
    (0.2, 35.37),
    (0.3, 17.94),
    (0.4, 12.20),
    (0.5, 9.47),
    (0.6, 8.02),
    (0.7, 7.21),
)


@dataclass(frozen=True)
class RunProgress:
    """Where a run is: after each crossing and every ~200 frames."""

    laps: int  # counted laps done (the out lap is not one)
    laps_total: int
    infractions: int  # every wall hit so far (the out lap's too)
    frames: int
    sim_time_s: float
    wall_s: float
    lap_times_s: tuple[float, ...] = ()  # the counted laps' times so far

    def to_dict(self) -> dict[str, Any]:
        return {
            "laps": self.laps,
            "laps_total": self.laps_total,
            "infractions": self.infractions,
            "frames": self.frames,
            "sim_time_s": round(self.sim_time_s, 3),
            "wall_s": round(self.wall_s, 3),
            "fraction": round(min(1.0, self.laps / self.laps_total), 4),
            "lap_times_s": [round(t, 3) for t in self.lap_times_s],
        }


def initial_throttle(target_s: float, track_length_m: float) -> float:
    """A model's first throttle for a target lap time: THROTTLE_LAP_TIMES interpolated in lap speed."""
    table = sorted(THROTTLE_LAP_TIMES, key=lambda p: p[0])
    speed = track_length_m / target_s
    speeds = [17.0 / t for _, t in table]  # the table's lap speeds on tartu17 (17.0 m)
    if speed <= speeds[0]:
        return table[0][0] * speed / speeds[0]
    for (t0, _), (t1, _), v0, v1 in zip(table, table[1:], speeds, speeds[1:], strict=False):
        if speed <= v1:
            return t0 + (t1 - t0) * (speed - v0) / (v1 - v0)
    return table[-1][0]


class _Pace:
    """The run's on_event hook: the lap-time law, the infraction stop, and the pace of each lap."""

    def __init__(self, spec: RunSpec, control_kind: str | None, first: float | None, law: PaceLaw) -> None:
        self.spec, self.kind, self.law = spec, control_kind, law
        self.value = first
        self.per_lap: dict[int, float] = {1: first} if first is not None else {}  # lap number -> pace
        self.infractions = 0
        self.lap_times: list[float] = []  # flying laps (the out lap is lap 1)
        self.stopped: str | None = None

    def __call__(self, event: Event, control: DriveControl) -> None:
        if event.source != EventSource.SIM:
            return
        if event.kind == EventKind.INFRACTION:
            self.infractions += 1
            limit = self.spec.max_infractions
            if limit is not None and self.infractions >= limit:
                self.stopped = f"stopped at {self.infractions} infractions (max_infractions {limit})"
                control.stop(self.stopped)
            return
        if event.kind != EventKind.LAP or event.lap is None:
            return
        lap = event.lap
        if lap > 1 and event.lap_time_s is not None and len(self.lap_times) < self.spec.laps:
            self.lap_times.append(event.lap_time_s)
        if self.kind is not None and self.value is not None:
            self._adjust(event, control)
            self.per_lap[lap + 1] = self.value

    def _adjust(self, event: Event, control: DriveControl) -> None:
        assert isinstance(self.spec.speed, LapTimeSpeed) and self.value is not None
        if event.lap == 1 or event.lap_time_s is None or (event.data.get("infractions") or 0):
            return  # the out lap (a standing start), or a lap with a wall hit: not judged (as the tuner)
        target = self.spec.speed.target_s
        error = lap_time_error(event.lap_time_s, target)
        if abs(error) < self.law.deadband:
            return
        what = f"run: lap {event.lap} {event.lap_time_s:.3f} s vs target {target:.3f} s ({error:+.1%})"
        old = self.value
        if self.kind == "throttle":
            law = self.law
            new = pace_step(
                old, error, gain=law.gain, max_step=law.max_throttle_step, lo=law.min_throttle, hi=1.0
            )
            if new != old:
                control.set_throttle(new, f"{what}: throttle {old:.3f} -> {new:.3f}")
        else:
            new = pace_step(
                old, error, gain=self.law.gain, max_step=self.law.max_speed_step_m_s, lo=0.05, hi=6.0
            )
            if new != old:
                control.set_teacher_speed(new, f"{what}: teacher speed {old:.3f} -> {new:.3f} m/s")
        self.value = new


def _check(spec: RunSpec, model: OnnxPilot | None) -> str:
    """The track the run drives; RunSpecError for what the simulator cannot drive."""
    track = spec.track or DEFAULT_TRACK
    if track not in BUILTIN_TRACKS:
        raise RunSpecError(
            f"unknown track {track!r}: the simulator knows {', '.join(sorted(BUILTIN_TRACKS))}"
        )
    if isinstance(spec.pilot, ModelPilot):
        if model is None:
            raise RunSpecError(
                f"the run's pilot is model {spec.pilot.model_id!r}: give its ONNX model artifact"
            )
        if model.model_id != spec.pilot.model_id:
            raise RunSpecError(
                f"the run's pilot is model {spec.pilot.model_id!r} but the artifact is {model.model_id!r}"
            )
    elif model is not None:
        raise RunSpecError("the run's pilot is the teacher: it drives without a model")
    return track


def run_headless(
    spec: RunSpec,
    sessions_dir: str | os.PathLike[str],
    model: OnnxPilot | None = None,
    stop: threading.Event | None = None,
    on_progress: Callable[[RunProgress], None] | None = None,
    *,
    session_id: str | None = None,
    car_id: str = "sim-run",
    jpeg_quality: int = 90,
    sync_every: int = 500,
    law: PaceLaw | None = None,
    car: CarParams | None = None,
) -> RunResult:
    """Drive `spec` on the simulated car in virtual time into a new session of `sessions_dir`; its result.

    `stop` ends the run early (the result says completed False); `on_progress` is called after each
    crossing and every 200 frames. `car` replaces the default car (a study's noise-injected servo for recovery
    data); the spec's lab variance still draws on top of it. Raises RunSpecError, RecordError or SimError
    (module docstring)."""
    track = _check(spec, model)
    law = law or PaceLaw()
    speed = spec.speed
    plan_speed: SpeedPlan | str = "fast"
    teacher_throttle = "speed_plan"
    throttle = 0.3
    control_kind: str | None = None
    first: float | None = None
    if isinstance(speed, ThrottleSpeed):
        throttle = speed.throttle
        teacher_throttle = "constant" if isinstance(spec.pilot, TeacherPilot) else "speed_plan"
    elif isinstance(speed, TeacherSpeed):
        plan_speed = SpeedPlan(speed.m_s)
    else:
        length = get_track(track).length
        if isinstance(spec.pilot, TeacherPilot):
            control_kind = "teacher_speed"
            first = (
                speed.start
                if speed.start is not None
                else round(min(6.0, max(0.05, length / speed.target_s)), 4)
            )
            plan_speed = SpeedPlan(first)
        else:
            control_kind = "throttle"
            first = (
                speed.start if speed.start is not None else round(initial_throttle(speed.target_s, length), 4)
            )
            throttle = first
    delay = DelayConfig(
        artificial_delay_s=spec.delay_ms / 1000.0,
        compute="measured" if spec.compute_ms is None else "nominal",
        nominal_compute_s=(spec.compute_ms or 0.0) / 1000.0,
        pipelined=spec.pipelined,
    )
    plan = RecordPlan(
        laps=spec.laps + 1,  # the out lap is not counted
        mode=spec.mode,
        throttle=throttle,
        jpeg_quality=jpeg_quality,
        car_id=car_id,
        sync_every=sync_every,
    )
    pace = _Pace(spec, control_kind, first, law)
    stop = stop or threading.Event()
    started = time.time()
    results: list[RunResult] = []

    def finalize(staging: Path, rec: RecordResult) -> dict[str, Any]:
        derived = results_from_events(
            SessionReader(staging).events(), source=EventSource.SIM, max_laps=spec.laps
        )
        finished = time.time()
        completed = rec.completed and len(derived.laps) >= spec.laps
        if completed:
            detail = ""
        elif pace.stopped is not None:
            detail = pace.stopped
        elif stop.is_set():
            detail = "stopped before its laps were done"
        else:
            detail = f"gave up after {rec.sim_time_s:.0f} sim s with {len(derived.laps)} of {spec.laps} laps"
        per_lap = [pace.per_lap.get(lap.lap, math.nan) for lap in derived.laps] if control_kind else None
        result = RunResult.build(
            spec=spec,
            derived=derived,
            executor="headless",
            car_id=car_id,
            session_id=rec.session_id,
            model_id=model.model_id if model is not None else None,
            completed=completed,
            detail=detail,
            frames=rec.frames,
            decisions=int(rec.loop.get("decisions", 0)),
            sim_time_s=rec.sim_time_s,
            drive_time_s=rec.sim_time_s,
            wall_s=rec.wall_time_s,
            realtime_factor=rec.sim_time_s / max(rec.wall_time_s, 1e-9),
            started_at=started,
            finished_at=finished,
            throttle_per_lap=per_lap if control_kind == "throttle" else None,
            teacher_speed_per_lap=per_lap if control_kind == "teacher_speed" else None,
        )
        results.append(result)
        return {"run": result.model_dump(mode="json")}

    def progress(p: RecordProgress) -> None:
        if on_progress is not None:
            counted = min(spec.laps, max(0, p.laps - 1))
            times = tuple(pace.lap_times)
            on_progress(
                RunProgress(counted, spec.laps, p.infractions, p.frames, p.sim_time_s, p.wall_time_s, times)
            )

    record_session(
        sessions_dir,
        plan,
        config=SimConfig(
            track=track, seed=spec.seed, variance=parse_variance(spec.variance), car=car or CarParams()
        ),
        speed=plan_speed,
        delay=delay,
        predictive=isinstance(spec.pilot, TeacherPilot) and spec.pilot.predictive,
        model=model,
        session_id=session_id,
        labels=SessionLabels(name=spec.name, tags=tuple(spec.tags)),
        settings={"spec": spec.model_dump(mode="json")},
        stop=stop,
        on_progress=progress if on_progress is not None else None,
        teacher_throttle="constant" if teacher_throttle == "constant" else "speed_plan",
        on_event=pace,
        finalize=finalize,
        recorded_by=RECORDED_BY,
    )
    return results[0]
