"""Evaluation runs and the fastest-safe-lap search: the specs, the results, and the two pure algorithms.

One contract for both executors of a run: `drivelab.sim.run.run_headless` (the simulated car in virtual time,
`drivelab run`, the server's run job) and the server's live executor (a connected car). Both take a
`RunSpec`, drive, record an ordinary session, and derive the `RunResult` from that session's events with
`results_from_events` — the one function that turns lap and infraction events into `LapResult`s, so a run's
figures can always be re-derived from its recording (`SessionReader(path).events()`).

A run spec
    pilot   `{"kind": "teacher"}` (the simulator's expert; sim only) or `{"kind": "model", "model_id": ...}`
            (a registry id; the model steers: mode `pilot_steering`).
    speed   `throttle` — a constant throttle (the paper's setup: the model steers, the operator's throttle
            drives; the teacher steers at that throttle, `teacher_throttle` "constant");
            `teacher_speed` — the teacher's speed plan holds `m_s`. A model has no speed plan (its throttle
            is the operator's, or its own in mode `pilot`), so a model with a teacher speed is refused at
            validation rather than silently driven some other way;
            `lap_time` — hold `target_s` per lap with the lap-time tuner's control law (`pace_step`): after
            each judged lap, `value <- value * (lap / target) ** gain`, bounded per lap; the value is the
            throttle of a model (and of nothing else) or the teacher's speed plan. Headless runs apply the
            per-lap law only (no within-lap correction), so a lap is driven at one pace and
            `RunResult.throttle_per_lap` / `teacher_speed_per_lap` say at which.
    delay_ms (artificial, added after compute), compute_ms (nominal compute time, the paper's Pi 4: 24 ms;
    None: measured, which makes a headless run depend on the host), pipelined (False: one frame at a time,
    the paper's setup), laps (flying laps to count), track (a simulator track name; None: the default;
    checked by the executor that knows the tracks), seed (the simulator's; the same spec and seed give the
    same result headless), variance (the simulator's lab variance, drivelab/core/variance.py: "all",
    "none" or a comma-separated list of sources; headless only, a real car has its lab's own),
    max_infractions (stop early once that many wall hits: a safety stop for live cars, and a search step's
    early end), name, tags.

Laps (how `results_from_events` counts them)
    - One lap source: the one asked for, else the best present in the events: sim (ground truth) > detector
      > operator (as server/laps.py). A lap's time is its event's `lap_time_s`, else the time since the
      previous crossing of that source.
    - **The out lap is never counted.** The run's first crossing closes the out lap — a standing start in
      the simulator, or the part lap a live car drove since the run began — so every counted lap is a
      flying lap, start line to start line at speed, as the paper's lap times are. A run of N laps therefore
      drives N + 1 crossings; the out lap is reported apart (`RunResult.out_lap`), never in the figures.
    - An infraction (of any source) belongs to the lap whose interval (previous crossing, crossing] holds
      its car-clock `time`; when a time is missing, or equals a crossing's, stream order decides.
      Infractions after the last counted crossing (the car stopping after its last lap) belong to no lap and
      are not counted.
    - A lap is clean when it has no infraction and no interruption (a `reset`, `estop` or `watchdog` event
      during it: the car was stopped or moved by hand).
    - A `turn` event (the simulator's excursion margins of one turn, drivelab/sim/margins.py) belongs to a
      lap as an infraction does, by its time (when the car entered the turn): `LapResult.turns`; one whose
      data is not a turn's is left out. `RunResult.turns` sums them up per turn over the counted laps
      (`turn_summary`): near misses beside the hit counts.

Figures: infractions = the sum over counted laps; infractions_per_10_laps = 10 x infractions / laps;
mean_clean_lap_s = the mean time of clean laps, **None meaning infinity** (no clean lap: the paper's ∞).

The fastest-safe-lap search (`fastest_safe_lap`), the paper's delay-study procedure as an algorithm:
    values v_k = start + k * step for throttle or teacher speed (raised), start - k * step for a target lap
    time (lowered), k = 0 .. max_steps - 1, never past `limit`.
    1. At each v_k drive `laps_per_step` flying laps (a fresh run with the same seed; the step ends early
       once it has `regular_hits` wall hits). A step's wall hits count its out lap too (the car accelerating
       to v_k is driving at v_k). Verdict: `clean` (no wall hit), `hits` (fewer than `regular_hits`),
       `regular` (at least `regular_hits` wall hits, or not one counted lap done).
    2. **Stop at the first `regular` step**: wall hits have become regular. The chosen value is `step_back`
       steps slower, never slower than the start. No regular step up to the limit: the last value tried.
    3. If the very first step (the start) is `regular` and drove no clean lap, the pilot has no safe pace in
       the range: the search ends with no final run and `fastest_safe_lap_s` None (∞).
    4. Otherwise drive `final_laps` (25) laps at the chosen value: `fastest_safe_lap_s` is that run's mean
       clean-lap time (None = ∞ when none of its laps was clean).
    Every step is reported (`on_step`, `SearchResult.steps`). With a deterministic executor (headless: same
    spec, same seed) the whole search is deterministic.

Errors: invalid specs raise pydantic's ValidationError (a ValueError: REST answers 422 with its message);
`RunSpecError` (422) for a spec an executor cannot drive (an unknown track, a teacher on a real car, ...).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from drivelab.core.errors import DrivelabError
from drivelab.core.events import Event, EventKind, EventSource
from drivelab.core.recording import MAX_NAME_CHARS, check_tags, check_text
from drivelab.core.variance import variance_sources, variance_text

MAX_RUN_LAPS = 1000
MAX_DELAY_MS = 1000.0
DEFAULT_COMPUTE_MS = 24.0  # the paper's Raspberry Pi 4 (its 99th percentile: 40 ms)
TEACHER_SPEED_LIMITS_M_S = (0.05, 6.0)  # the teacher's speed plan (drivelab.sim.teacher.SpeedPlan)
FINAL_LAPS = 25  # the paper: "the vehicle attempted around 25 laps at this highest speed"
_TRACK_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
# The lap sources in order of trust (as server/laps.py and server/tuner.py choose them).
LAP_SOURCES: tuple[EventSource, ...] = (EventSource.SIM, EventSource.DETECTOR, EventSource.OPERATOR)
# Events that make the lap they fall in not clean: the car was stopped or put back by hand.
INTERRUPTIONS: frozenset[EventKind] = frozenset({EventKind.RESET, EventKind.ESTOP, EventKind.WATCHDOG})


class RunSpecError(DrivelabError, ValueError):
    """A run spec that an executor cannot drive (unknown track, teacher on a real car, model not found)."""

    http_status = 422


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# ---- the spec ----------------------------------------------------------------------------------------------


class TeacherPilot(_Model):
    """The simulator's expert drives (pure pursuit); sim only. `predictive`: it forward-simulates its queued
    commands over the delay (the paper's preemptive action)."""

    kind: Literal["teacher"] = "teacher"
    predictive: bool = False


class ModelPilot(_Model):
    """A registered model steers (mode pilot_steering). Headless from an artifact folder, its card's id."""

    kind: Literal["model"] = "model"
    model_id: Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:-]*$")]


PilotSpec = Annotated[TeacherPilot | ModelPilot, Field(discriminator="kind")]


class ThrottleSpeed(_Model):
    """A constant throttle (the paper's setup)."""

    kind: Literal["throttle"] = "throttle"
    throttle: Annotated[float, Field(gt=0.0, le=1.0)]


class TeacherSpeed(_Model):
    """The teacher's speed plan holds `m_s` (teacher pilot only: a model has no speed plan)."""

    kind: Literal["teacher_speed"] = "teacher_speed"
    m_s: Annotated[float, Field(ge=TEACHER_SPEED_LIMITS_M_S[0], le=TEACHER_SPEED_LIMITS_M_S[1])]


class LapTimeSpeed(_Model):
    """Hold `target_s` per lap: throttle (model) or teacher speed (teacher) adjusted after each lap.
    `start`: the first lap's throttle or teacher speed (None: the executor's guess from the target)."""

    kind: Literal["lap_time"] = "lap_time"
    target_s: Annotated[float, Field(gt=1.0, le=600.0)]
    start: Annotated[float, Field(gt=0.0, le=TEACHER_SPEED_LIMITS_M_S[1])] | None = None


SpeedSpec = Annotated[ThrottleSpeed | TeacherSpeed | LapTimeSpeed, Field(discriminator="kind")]


def _check_pilot_speed(pilot: TeacherPilot | ModelPilot, speed_kind: str, start: float | None) -> None:
    if isinstance(pilot, ModelPilot) and speed_kind == "teacher_speed":
        raise ValueError(
            "a model pilot has no teacher speed plan: give it a throttle ({'kind': 'throttle', ...}) or a "
            "target lap time ({'kind': 'lap_time', ...})"
        )
    if isinstance(pilot, ModelPilot) and start is not None and start > 1.0:
        raise ValueError(f"a model's lap_time start is a throttle in (0, 1], got {start}")
    if isinstance(pilot, TeacherPilot) and start is not None and start < TEACHER_SPEED_LIMITS_M_S[0]:
        raise ValueError(
            f"a teacher's lap_time start is a speed in [{TEACHER_SPEED_LIMITS_M_S[0]}, "
            f"{TEACHER_SPEED_LIMITS_M_S[1]}] m/s, got {start}"
        )


def _check_track(v: str | None) -> str | None:
    if v is not None and not _TRACK_RE.fullmatch(v):
        raise ValueError(f"track {v!r}: a track name of 1-64 letters, digits, '_', '.' or '-'")
    return v


Seed = Annotated[int, Field(ge=0, lt=2**32)]
DelayMs = Annotated[float, Field(ge=0.0, le=MAX_DELAY_MS)]
ComputeMs = Annotated[float, Field(ge=0.0, le=MAX_DELAY_MS)] | None
Tags = Annotated[list[str], Field(max_length=16)]


class _RunSettings(_Model):
    """What a run and a search share: everything but the pace and the laps."""

    pilot: PilotSpec
    delay_ms: DelayMs = 0.0
    compute_ms: ComputeMs = DEFAULT_COMPUTE_MS
    pipelined: bool = False
    track: str | None = None
    seed: Seed = 0
    variance: str = "all"  # the simulator's lab variance: all, none or sources (core/variance.py)
    name: str | None = None
    tags: Tags = Field(default_factory=list)

    @field_validator("track")
    @classmethod
    def _track(cls, v: str | None) -> str | None:
        return _check_track(v)

    @field_validator("variance")
    @classmethod
    def _variance(cls, v: str) -> str:
        return variance_text(variance_sources(v))  # the canonical text: 'all', 'none', 'compute,pace'

    @field_validator("name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        return None if v is None else check_text(v, "name", MAX_NAME_CHARS, one_line=True)

    @field_validator("tags")
    @classmethod
    def _tags(cls, v: list[str]) -> list[str]:
        return list(check_tags(v))


class RunSpec(_RunSettings):
    """One evaluation run: who drives, at what pace, with what delay, for how many flying laps, where."""

    model_config = ConfigDict(
        extra="forbid",
        frozen=True,
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [
                {
                    "pilot": {"kind": "model", "model_id": "m20260101-120000-1a2b3c"},
                    "speed": {"kind": "throttle", "throttle": 0.35},
                    "delay_ms": 50,
                    "laps": 10,
                }
            ]
        },
    )

    speed: SpeedSpec
    laps: Annotated[int, Field(ge=1, le=MAX_RUN_LAPS)]
    max_infractions: Annotated[int, Field(ge=1, le=100_000)] | None = None

    @model_validator(mode="after")
    def _combination(self) -> RunSpec:
        start = self.speed.start if isinstance(self.speed, LapTimeSpeed) else None
        _check_pilot_speed(self.pilot, self.speed.kind, start)
        return self

    @property
    def mode(self) -> Literal["teacher", "pilot_steering"]:
        """The car's drive mode for this spec."""
        return "teacher" if isinstance(self.pilot, TeacherPilot) else "pilot_steering"


# ---- results -----------------------------------------------------------------------------------------------


Direction = Literal["left", "right"]


class TurnMargin(_Model):
    """One turn of one lap, from the simulator's `turn` event (drivelab/sim/margins.py): the largest
    excursions of the body centre towards the inside and the outside of the turn, and the smallest distance
    of a body corner to a track edge (cm; 0 with `hit` when it crossed one)."""

    turn: Annotated[int, Field(ge=1)]  # 1 = the first turn after the start line
    direction: Direction
    inside_cm: Annotated[float, Field(ge=0.0)]
    outside_cm: Annotated[float, Field(ge=0.0)]
    margin_cm: Annotated[float, Field(ge=0.0)]
    hit: bool


class LapResult(_Model):
    """One counted (flying) lap: its number in the session's lap source, time, infractions, cleanliness."""

    lap: int  # the lap's number as its source numbered it (the out lap is 1 in the simulator)
    lap_time_s: float
    infractions: int
    clean: bool  # no infraction and no interruption (reset, e-stop, watchdog) during it
    start_time: float | None = None  # car clock s of the crossing that began it
    end_time: float | None = None  # car clock s of the crossing that ended it
    end_seq: int | None = None  # the frame at the crossing, when known
    turns: list[TurnMargin] = Field(default_factory=list)  # its turns in driving order ([]: no turn events)


@dataclass(frozen=True)
class EventLaps:
    """What `results_from_events` derives from a session's events."""

    laps: list[LapResult]  # counted laps, oldest first (at most max_laps)
    out_lap: LapResult | None  # the out lap (first crossing), never counted; None when it had no time
    source: EventSource | None  # the lap source used (None: no lap event at all)
    uncounted_infractions: int  # in the out lap, after the last counted crossing, and in laps past max_laps


def choose_lap_source(events: Sequence[Event]) -> EventSource | None:
    """The most trusted lap source present: sim > detector > operator; None without lap events."""
    present = {e.source for e in events if e.kind == EventKind.LAP}
    return next((s for s in LAP_SOURCES if s in present), None)


def results_from_events(
    events: Iterable[Event],
    *,
    source: EventSource | str | None = None,
    max_laps: int | None = None,
) -> EventLaps:
    """Turn a session's (or a run's slice of a session's) lap, infraction and turn events into LapResults.

    The rules are the module docstring's: one lap source (asked for, or the most trusted present), the first
    crossing closes the uncounted out lap, infractions fall into laps by car-clock time (else stream order),
    a lap with an interruption is not clean. `max_laps`: count no more laps than this (a car that crossed
    once more before it stopped)."""
    evs = list(events)
    src = EventSource(source) if source is not None else choose_lap_source(evs)
    crossings = [(i, e) for i, e in enumerate(evs) if e.kind == EventKind.LAP and e.source == src]
    marks = [(i, e) for i, e in enumerate(evs) if e.kind == EventKind.INFRACTION or e.kind in INTERRUPTIONS]
    timed = all(e.time is not None for _, e in crossings)

    def lap_index(i: int, e: Event) -> int:
        """0: up to the first crossing (out lap), k: in (crossing k-1, crossing k]; len: after the last. A
        time equal to a crossing's is ordered by the stream (the simulator stores a crossing before a wall
        hit of the same physics step, which its own lap count gives to the next lap)."""
        if timed and e.time is not None:
            t = e.time
            return sum(
                1 for j, c in crossings if c.time is not None and (c.time < t or (c.time == t and j < i))
            )
        return sum(1 for j, _ in crossings if j < i)

    counts = [0] * (len(crossings) + 1)
    interrupted = [False] * (len(crossings) + 1)
    for i, e in marks:
        k = lap_index(i, e)
        if e.kind == EventKind.INFRACTION:
            counts[k] += 1
        else:
            interrupted[k] = True
    turns: list[list[TurnMargin]] = [[] for _ in range(len(crossings) + 1)]
    for i, e in enumerate(evs):
        if e.kind == EventKind.TURN and (margin := _turn_margin(e)) is not None:
            turns[lap_index(i, e)].append(margin)

    results: list[LapResult | None] = []  # per crossing; None: a first crossing without a time
    prev: Event | None = None
    for k, (_, e) in enumerate(crossings):
        lap_time = e.lap_time_s
        if lap_time is None and prev is not None and prev.time is not None and e.time is not None:
            lap_time = max(0.0, e.time - prev.time)
        if lap_time is None:  # a first crossing without a time only starts the clock: no timed out lap
            results.append(None)
        else:
            start = prev.time if prev is not None else (e.time - lap_time if e.time is not None else None)
            results.append(
                LapResult(
                    lap=e.lap if e.lap is not None else k + 1,
                    lap_time_s=float(lap_time),
                    infractions=counts[k],
                    clean=counts[k] == 0 and not interrupted[k],
                    start_time=start,
                    end_time=e.time,
                    end_seq=e.seq,
                    turns=turns[k],
                )
            )
        prev = e
    counted = [lap for lap in results[1:] if lap is not None]
    cut = counted if max_laps is None else counted[:max_laps]
    beyond = sum(lap.infractions for lap in counted[len(cut) :])
    uncounted = counts[0] + counts[len(crossings)] + beyond if crossings else counts[0]
    return EventLaps(
        laps=cut, out_lap=results[0] if results else None, source=src, uncounted_infractions=uncounted
    )


def _turn_margin(event: Event) -> TurnMargin | None:
    """A turn event's margins; None for one whose data is not a turn's (it is left out of the laps)."""
    d = event.data
    try:
        return TurnMargin.model_validate({k: d.get(k) for k in TurnMargin.model_fields})
    except ValueError:
        return None


class TurnSummary(_Model):
    """One turn over a run's counted laps: how close the car came to a wall in it, how far out it went."""

    turn: int
    direction: Direction
    laps: int  # counted laps with a record of this turn
    hits: int  # of those, the laps with a wall hit in this turn
    min_margin_cm: float  # 0 when it was hit
    mean_margin_cm: float
    max_inside_cm: float
    max_outside_cm: float


def turn_summary(laps: Sequence[LapResult]) -> list[TurnSummary]:
    """Per turn (in turn order) over `laps`: hits, smallest and mean wall margin, largest excursions."""
    by_turn: dict[tuple[int, Direction], list[TurnMargin]] = {}
    for lap in laps:
        for m in lap.turns:
            by_turn.setdefault((m.turn, m.direction), []).append(m)
    return [
        TurnSummary(
            turn=turn,
            direction=direction,
            laps=len(ms),
            hits=sum(m.hit for m in ms),
            min_margin_cm=min(m.margin_cm for m in ms),
            mean_margin_cm=round(math.fsum(m.margin_cm for m in ms) / len(ms), 2),
            max_inside_cm=max(m.inside_cm for m in ms),
            max_outside_cm=max(m.outside_cm for m in ms),
        )
        for (turn, direction), ms in sorted(by_turn.items())
    ]


@dataclass(frozen=True)
class LapFigures:
    """The figures of a list of counted laps (module docstring)."""

    infractions: int
    infractions_per_10_laps: float | None  # None: no lap
    mean_clean_lap_s: float | None  # None: no clean lap (infinity)
    clean_laps: int


def lap_figures(laps: Sequence[LapResult]) -> LapFigures:
    """Total infractions, infractions per 10 laps, mean clean-lap time (None = ∞) and clean laps."""
    infractions = sum(lap.infractions for lap in laps)
    clean = [lap.lap_time_s for lap in laps if lap.clean]
    return LapFigures(
        infractions=infractions,
        infractions_per_10_laps=10.0 * infractions / len(laps) if laps else None,
        mean_clean_lap_s=math.fsum(clean) / len(clean) if clean else None,
        clean_laps=len(clean),
    )


class RunResult(_Model):
    """A finished (or stopped) run: its spec, where it drove, its laps and figures, and its session."""

    spec: RunSpec
    executor: Literal["headless", "live"]
    car_id: str
    session_id: str
    model_id: str | None = None  # the model that drove (headless: from the artifact's card)
    lap_source: str | None = None  # the lap source the laps were taken from
    laps: list[LapResult]
    out_lap: LapResult | None = None  # the first crossing's lap: never counted (module docstring)
    infractions: int  # in the counted laps
    uncounted_infractions: int = 0  # in the out lap and after the last counted lap: in no figure
    infractions_per_10_laps: float | None  # None: no lap counted
    mean_clean_lap_s: float | None  # None means infinity: no clean lap
    clean_laps: int
    completed: bool  # all spec.laps counted laps driven
    detail: str = ""  # why not completed (stopped, infraction limit, time limit), or ""
    frames: int = 0  # frames recorded in the session (each one a pilot decision)
    decisions: int = 0  # pilot decisions (one frame at a time with a long delay: fewer than camera frames)
    sim_time_s: float | None = None  # headless: sim seconds driven
    drive_time_s: float  # car-clock seconds from the start to the end of the run
    wall_s: float  # wall-clock seconds the run took
    realtime_factor: float | None = None  # headless: sim_time_s / wall_s
    started_at: float  # unix s
    finished_at: float  # unix s
    throttle_per_lap: list[float] | None = None  # lap_time runs of a model: each counted lap's throttle
    teacher_speed_per_lap: list[float] | None = None  # lap_time runs of the teacher: each lap's speed m/s
    turns: list[TurnSummary] = Field(default_factory=list)  # per turn over the counted laps (sim only)

    @classmethod
    def build(cls, *, spec: RunSpec, derived: EventLaps, **fields: Any) -> RunResult:
        """A result whose laps and figures come from `derived` (results_from_events) and nowhere else."""
        fig = lap_figures(derived.laps)
        return cls(
            spec=spec,
            laps=derived.laps,
            out_lap=derived.out_lap,
            lap_source=derived.source.value if derived.source is not None else None,
            infractions=fig.infractions,
            uncounted_infractions=derived.uncounted_infractions,
            infractions_per_10_laps=fig.infractions_per_10_laps,
            mean_clean_lap_s=fig.mean_clean_lap_s,
            clean_laps=fig.clean_laps,
            turns=turn_summary(derived.laps),
            **fields,
        )


# ---- the lap-time control law (shared with server/tuner.py) ---------------------------------------------


@dataclass(frozen=True)
class PaceLaw:
    """The lap-time tuner's per-lap law and its bounds (server.tuner.TunerSettings has the same defaults)."""

    gain: float = 0.8  # fraction of the error corrected at once (speed is not quite proportional to throttle)
    deadband: float = 0.003  # no change while a lap is within 0.3 % of the target
    max_throttle_step: float = 0.03  # per adjustment
    max_speed_step_m_s: float = 0.1  # per adjustment of the teacher's speed
    min_throttle: float = 0.05  # never below (the ESC's deadband is ~0.08: the car would stop)


def pace_step(value: float, error: float, *, gain: float, max_step: float, lo: float, hi: float) -> float:
    """The tuner's control law: value * (1 + error) ** gain (error > 0: too slow), the step bounded by
    +-max_step, the result within [lo, hi]."""
    factor = (1.0 + error) ** gain if error > -1.0 else 0.5
    step = max(-max_step, min(max_step, value * factor - value))
    return max(lo, min(hi, value + step))


def lap_time_error(lap_time_s: float, target_s: float) -> float:
    """Pace error of a lap against a target lap time: > 0 too slow."""
    return lap_time_s / target_s - 1.0


# ---- the fastest-safe-lap search ---------------------------------------------------------------------------

SearchVariable = Literal["throttle", "teacher_speed", "lap_time"]
Verdict = Literal["clean", "hits", "regular"]
_DEFAULT_LIMIT: dict[str, float] = {
    "throttle": 1.0,
    "teacher_speed": TEACHER_SPEED_LIMITS_M_S[1],
    "lap_time": 2.0,
}


class SearchSpec(_RunSettings):
    """The paper's fastest-safe-lap search (module docstring): raise the pace in steps until wall hits are
    regular, step back, drive `final_laps` laps."""

    variable: SearchVariable  # throttle up / teacher speed up / target lap time down
    start: Annotated[float, Field(gt=0.0, le=600.0)]
    step: Annotated[float, Field(gt=0.0, le=100.0)]
    limit: Annotated[float, Field(gt=0.0, le=600.0)] | None = (
        None  # fastest value to try (default by variable)
    )
    max_steps: Annotated[int, Field(ge=1, le=200)] = 30
    laps_per_step: Annotated[int, Field(ge=1, le=100)] = 3
    regular_hits: Annotated[int, Field(ge=1, le=100)] = 2  # infractions in one step that make hits regular
    step_back: Annotated[int, Field(ge=0, le=100)] = 1
    final_laps: Annotated[int, Field(ge=1, le=MAX_RUN_LAPS)] = FINAL_LAPS

    @model_validator(mode="after")
    def _combination(self) -> SearchSpec:
        _check_pilot_speed(self.pilot, self.variable, None)
        lim = self.limit_value
        if self.variable == "throttle" and not (self.start <= 1.0 and lim <= 1.0):
            raise ValueError("a throttle search's start and limit are throttles in (0, 1]")
        if self.variable == "teacher_speed":
            lo, hi = TEACHER_SPEED_LIMITS_M_S
            if not (lo <= self.start <= hi and lo <= lim <= hi):
                raise ValueError(f"a teacher-speed search's start and limit are speeds in [{lo}, {hi}] m/s")
        if self.variable == "lap_time" and not (self.start > 1.0 and lim > 1.0):
            raise ValueError("a lap-time search's start and limit are lap times over 1 s")
        faster_ok = lim >= self.start if self.variable != "lap_time" else lim <= self.start
        if not faster_ok:
            word = "at least" if self.variable != "lap_time" else "at most"
            raise ValueError(f"limit {lim} must be {word} the start {self.start} (the search goes faster)")
        return self

    @property
    def limit_value(self) -> float:
        return self.limit if self.limit is not None else _DEFAULT_LIMIT[self.variable]

    def values(self) -> list[float]:
        """The paces the search may try, slowest first (rounded to 1e-9 so steps add up exactly)."""
        sign = -1.0 if self.variable == "lap_time" else 1.0
        out: list[float] = []
        for k in range(self.max_steps):
            v = round(self.start + sign * k * self.step, 9)
            if (v > self.limit_value + 1e-9) if sign > 0 else (v < self.limit_value - 1e-9):
                break
            out.append(v)
        return out

    def run_spec(self, value: float, laps: int, *, max_infractions: int | None = None) -> RunSpec:
        """The RunSpec that drives `laps` laps at pace `value`."""
        speed: ThrottleSpeed | TeacherSpeed | LapTimeSpeed
        if self.variable == "throttle":
            speed = ThrottleSpeed(throttle=value)
        elif self.variable == "teacher_speed":
            speed = TeacherSpeed(m_s=value)
        else:
            speed = LapTimeSpeed(target_s=value)
        return RunSpec(
            pilot=self.pilot,
            speed=speed,
            delay_ms=self.delay_ms,
            compute_ms=self.compute_ms,
            pipelined=self.pipelined,
            laps=laps,
            max_infractions=max_infractions,
            track=self.track,
            seed=self.seed,
            variance=self.variance,
            name=self.name,
            tags=self.tags,
        )


class SearchStep(_Model):
    """One step of the search: the pace tried, what its laps did, and the verdict."""

    index: int
    value: float
    session_id: str
    laps: list[LapResult]
    lap_times_s: list[float]
    infractions: int  # in the counted laps
    uncounted_infractions: int  # in the out lap (accelerating to this pace) and after the last lap
    mean_clean_lap_s: float | None  # None: no clean lap in this step
    completed: bool
    verdict: Verdict


class SearchResult(_Model):
    """The search: every step, why it stopped, the chosen pace, the final run, the fastest safe lap."""

    spec: SearchSpec
    steps: list[SearchStep]
    stop_reason: str
    chosen_value: float | None  # None: no safe pace in the range (no final run)
    final: RunResult | None
    fastest_safe_lap_s: float | None  # the final run's mean clean-lap time; None means infinity
    wall_s: float = 0.0


def _hits(step: SearchStep) -> str:
    hits = step.infractions + step.uncounted_infractions
    return f"{hits} wall hits in the out lap and {len(step.laps)} counted laps"


def _failed(step: SearchStep, regular_hits: int) -> str:
    """Why a regular step is regular: its wall hits, or no lap done at all (too slow, stuck, stopped)."""
    if step.infractions + step.uncounted_infractions >= regular_hits:
        return f"wall hits regular at {step.value:g} ({_hits(step)})"
    return f"not one lap completed at {step.value:g} ({_hits(step)})"


def step_verdict(result: RunResult, regular_hits: int) -> Verdict:
    """regular: at least regular_hits wall hits in the step (out lap included) or not one lap done; hits:
    some wall hit; clean: none."""
    hits = result.infractions + result.uncounted_infractions
    if hits >= regular_hits or not result.laps:
        return "regular"
    return "clean" if hits == 0 else "hits"


def fastest_safe_lap(
    spec: SearchSpec,
    execute: Callable[[RunSpec], RunResult],
    on_step: Callable[[SearchStep], None] | None = None,
    *,
    clock: Callable[[], float] | None = None,
) -> SearchResult:
    """Run the search with `execute` driving each RunSpec (module docstring: the stopping rule). Pure: the
    result depends only on the spec and what `execute` returns (and `clock`, for wall_s only)."""
    import time

    now = clock or time.perf_counter
    t0 = now()
    values = spec.values()
    steps: list[SearchStep] = []
    failed_at: int | None = None
    for k, value in enumerate(values):
        res = execute(spec.run_spec(value, spec.laps_per_step, max_infractions=spec.regular_hits))
        step = SearchStep(
            index=k,
            value=value,
            session_id=res.session_id,
            laps=res.laps,
            lap_times_s=[lap.lap_time_s for lap in res.laps],
            infractions=res.infractions,
            uncounted_infractions=res.uncounted_infractions,
            mean_clean_lap_s=res.mean_clean_lap_s,
            completed=res.completed,
            verdict=step_verdict(res, spec.regular_hits),
        )
        steps.append(step)
        if on_step is not None:
            on_step(step)
        if step.verdict == "regular":
            failed_at = k
            break
    if failed_at is None:
        chosen_i = len(values) - 1
        reason = (
            f"no regular wall hits up to {values[-1]:g} (the limit or max_steps): the last value is chosen"
        )
    elif failed_at == 0 and steps[0].mean_clean_lap_s is None:
        return SearchResult(
            spec=spec,
            steps=steps,
            stop_reason=f"{_failed(steps[0], spec.regular_hits)}, the start, with no clean lap: no safe pace",
            chosen_value=None,
            final=None,
            fastest_safe_lap_s=None,
            wall_s=now() - t0,
        )
    else:
        chosen_i = max(0, failed_at - spec.step_back)
        reason = (
            f"{_failed(steps[failed_at], spec.regular_hits)}; "
            f"stepped back {failed_at - chosen_i} to {values[chosen_i]:g}"
        )
    chosen = values[chosen_i]
    final = execute(spec.run_spec(chosen, spec.final_laps))
    return SearchResult(
        spec=spec,
        steps=steps,
        stop_reason=reason,
        chosen_value=chosen,
        final=final,
        fastest_safe_lap_s=final.mean_clean_lap_s,
        wall_s=now() - t0,
    )
