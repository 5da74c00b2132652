"""Lap records, derived from an event stream: the one place that turns lap crossings into a lap table.

A lap table is never stored: `derive_laps(events, ...)` replays a session's events (or a car's live stream,
`server.lap_tracker`) in order, so the table is reproducible from the recording alone and an operator's
correction is just one more event:

- `lap` events are crossings of the start/finish line, from three sources: `sim` (the simulator's ground
  truth, with its interpolated `lap_time_s`), `detector` (the car's start-line detector on camera frames) and
  `operator` (REST, the dashboard's hotkey). A lap's time is the event's `lap_time_s` when it has one, else
  the time since the previous crossing of the same source; a first crossing without a lap time only starts
  the clock (it is the start line, not a lap).
- **One source per table.** Several sources usually report the same crossing (the simulator and the
  detector on the same sim car; an operator pressing the hotkey as well). Counting them together would
  double laps, and merging them would need a matching window that is wrong at some speed. So a table is
  built from one source: the one asked for, or by default the best one present in the stream, in the order
  sim (ground truth) > detector (automatic, frame-accurate) > operator (a human's reaction time). Every
  source's crossings stay stored and `crossings` counts them, so `?source=detector` gives the detector's own
  table (how it compares with the simulator's is then one request away).
- `infraction` events of every source fall into the lap they happened in (by stream order); a `reset`
  (the car put back by the operator) makes the lap invalid.
- `lap_reject` (the lap does not count, with a reason) and `lap_split` (the lap was two: a missed crossing
  at `time`) name a lap by its number in their source's table at the moment they were made.
- The settings of each lap (mode, model, throttle, teacher speed, artificial delay) are those in force at
  its end: the session's metadata, updated by the operator's `mode` / `throttle` / `delay` /
  `pilot_options` events and the car's `model` events; the battery is the frame at the lap's end's
  `battery_v`, when the car measures it.

Statistics count valid laps (not rejected, no reset, time known): mean ± sd (sample), best, and, as in
DeepRacer's event manager, the best mean of three consecutive clean laps (valid and without infractions).
"""

from __future__ import annotations

import math
import statistics
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple, Protocol

from pydantic import BaseModel, ConfigDict

from drivelab.core.events import Event, EventKind, EventSource, Scalar, StoredEvent

# Which source a table uses when none is asked for: the first present in the stream.
LAP_SOURCE_PRIORITY: tuple[EventSource, ...] = (EventSource.SIM, EventSource.DETECTOR, EventSource.OPERATOR)
# The event kinds a lap table depends on (a live stream keeps only these).
LAP_EVENT_KINDS: frozenset[EventKind] = frozenset(
    {
        EventKind.LAP,
        EventKind.INFRACTION,
        EventKind.LAP_REJECT,
        EventKind.LAP_SPLIT,
        EventKind.RESET,
        EventKind.MODE,
        EventKind.THROTTLE,
        EventKind.DELAY,
        EventKind.PILOT_OPTIONS,
        EventKind.MODEL,
    }
)
CONSECUTIVE = 3  # laps in the "best consecutive" statistic (DeepRacer ranks by the best 3)


@dataclass(frozen=True)
class LapSettings:
    """The car's settings in force, replayed from the stream's setting events."""

    mode: str | None = None
    model_id: str | None = None
    throttle: float | None = None  # the operator's constant throttle, as last set (in force or not)
    teacher_speed_m_s: float | None = None  # the teacher's target speed, as last set
    artificial_delay_ms: float | None = None
    teacher_throttle: str | None = None  # "speed_plan" | "constant" once an event said so (None: not known)

    def after(self, event: Event) -> LapSettings:
        """These settings once `event` has happened (unchanged by events that set nothing)."""
        d = event.data
        if event.kind == EventKind.MODE and isinstance(d.get("mode"), str):
            return replace(self, mode=str(d["mode"]))
        if event.kind == EventKind.THROTTLE and _number(d.get("throttle")) is not None:
            return replace(self, throttle=_number(d.get("throttle")))
        if event.kind == EventKind.DELAY and _number(d.get("artificial_delay_ms")) is not None:
            return replace(self, artificial_delay_ms=_number(d.get("artificial_delay_ms")))
        if event.kind == EventKind.PILOT_OPTIONS:
            out = self
            if _number(d.get("teacher_speed_m_s")) is not None:
                out = replace(out, teacher_speed_m_s=_number(d.get("teacher_speed_m_s")))
            if d.get("teacher_throttle") in ("speed_plan", "constant"):
                out = replace(out, teacher_throttle=str(d["teacher_throttle"]))
            return out
        if event.kind == EventKind.MODEL and event.detail:
            return replace(self, model_id=event.detail)
        return self

    def throttle_source(self) -> str | None:
        """What decides the throttle (as wire.CarState.throttle_source); None when the stream does not say."""
        if self.mode == "teacher":
            return self.teacher_throttle
        return {"user": "user", "pilot_steering": "constant", "pilot": "model"}.get(self.mode or "")

    def in_force(self) -> tuple[float | None, float | None]:
        """(constant throttle, teacher speed) where each decides the throttle; both where it is not known."""
        source = self.throttle_source()
        return (
            self.throttle if source in ("constant", None) else None,
            self.teacher_speed_m_s if source in ("speed_plan", None) else None,
        )


def _number(v: object) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


class FrameFacts(NamedTuple):
    """What a lap record needs from one frame."""

    seq: int
    capture_time: float
    battery_v: float | None
    pose: tuple[float, float] | None  # x, y m


# (segment or None, seq) -> the frame with that seq (or the nearest before it), when known.
FrameLookup = Callable[[str | None, int], FrameFacts | None]


class LapRecord(BaseModel):
    """One lap of a table (derived; served as is)."""

    model_config = ConfigDict(frozen=True)

    lap: int  # 1, 2, ... in this table (after splits)
    source: EventSource
    source_lap: int | None  # the lap number the source gave (the simulator counts from its own start)
    start_time: float | None  # car clock, s
    end_time: float | None
    start_seq: int | None  # frame seqs of the crossings, when known
    end_seq: int | None
    lap_time_s: float | None
    infractions: int
    # their positions in the stream the table was derived from: a session's event index for a session's table,
    # the car's live lap-relevant stream (LAP_EVENT_KINDS only) for a car's live table
    infraction_events: list[int]
    valid: bool  # counts in the statistics: not rejected, no reset during it, time known
    clean: bool  # valid and without infractions
    reason: str | None  # why it is not valid (or not clean)
    split: bool  # one half of a lap the operator split
    event_index: int  # the crossing that ended it (a position in the same stream)
    mode: str | None
    model_id: str | None
    throttle: float | None
    teacher_speed_m_s: float | None
    artificial_delay_ms: float | None
    battery_v: float | None


class InfractionRecord(BaseModel):
    """An infraction as the table places it."""

    model_config = ConfigDict(frozen=True)

    event_index: int
    source: EventSource
    time: float | None
    seq: int | None
    # the lap of this table it happened in (the lap being driven); None: in none of its laps (before the
    # first start line, or in a lap a car reboot cut short)
    lap: int | None
    position: tuple[float, float] | None
    detail: str


class LapStats(BaseModel):
    """Statistics over a table's valid laps (None where there are too few)."""

    laps: int
    valid_laps: int
    clean_laps: int
    infractions: int
    mean_s: float | None
    sd_s: float | None  # sample standard deviation (n - 1), from two valid laps
    best_s: float | None
    best_lap: int | None
    best_consecutive_s: float | None  # best mean of CONSECUTIVE consecutive clean laps
    best_consecutive_laps: list[int]  # their lap numbers


class LapTable(BaseModel):
    """The lap table of a session or of a car's live stream."""

    source: EventSource | None  # the lap source used (None: no crossing yet)
    crossings: dict[str, int]  # lap events per source in the stream (each source is kept)
    current_lap: int  # the lap being driven now: stats.laps + 1
    first_lap: int  # the number of laps[0]: laps holds the newest `limit` laps (stats cover them all)
    laps: list[LapRecord]
    infractions: list[InfractionRecord]  # the newest `limit`
    stats: LapStats


def choose_source(events: Sequence[Event]) -> EventSource | None:
    """The default lap source of a stream: the first of LAP_SOURCE_PRIORITY that reported a crossing."""
    present = {e.source for e in events if e.kind == EventKind.LAP}
    return next((s for s in LAP_SOURCE_PRIORITY if s in present), None)


@dataclass
class _Lap:
    """A lap while the stream is replayed (mutable: rejects and splits change it)."""

    source_lap: int | None
    start_time: float | None
    end_time: float | None
    start_seq: int | None
    end_seq: int | None
    lap_time_s: float | None
    infractions: list[tuple[int, float | None]]  # (event index, time)
    reset: bool
    settings: LapSettings
    battery_v: float | None
    event_index: int
    segment: str | None = None  # the car boot of its end crossing
    rejected: str | None = None
    split: bool = False


def event_segment(event: Event) -> str | None:
    """The car boot an event belongs to: a stored car event's segment, or the one an operator's event was
    placed at (data.segment); None when not known."""
    if isinstance(event, StoredEvent) and event.segment is not None:
        return event.segment
    seg = event.data.get("segment")  # an operator's event names the boot of the frame it was placed at
    return seg if isinstance(seg, str) else None


def _split(lap: _Lap, at: float) -> tuple[_Lap, _Lap] | None:
    """Lap cut at car time `at` into two, or None when `at` is not inside it."""
    if lap.start_time is None or lap.end_time is None or not lap.start_time < at < lap.end_time:
        return None
    first: list[tuple[int, float | None]] = [(i, t) for i, t in lap.infractions if t is not None and t < at]
    second = [x for x in lap.infractions if x not in first]
    a = replace(lap, end_time=at, end_seq=None, lap_time_s=at - lap.start_time, infractions=first, split=True)
    b = replace(
        lap, start_time=at, start_seq=None, lap_time_s=lap.end_time - at, infractions=second, split=True
    )
    return a, b


def derive_laps(
    events: Sequence[Event],
    *,
    initial: LapSettings = LapSettings(),
    frames: FrameLookup | None = None,
    source: EventSource | None = None,
    limit: int | None = None,
) -> LapTable:
    """The lap table of an event stream (a session's events in stored order); `source` picks the lap source
    (default: choose_source). Positions in `events` are the records' `event_index`. `limit`: only the newest
    that many laps and infractions are listed (the statistics cover all): an answer stays small however
    long the stream."""
    src = source if source is not None else choose_source(events)
    crossings: dict[str, int] = {}
    laps: list[_Lap] = []
    settings = initial
    pending: list[tuple[int, float | None]] = []
    reset = False
    last: tuple[float | None, int | None] | None = None  # (time, seq) of the previous crossing
    last_segment: str | None = None  # the car boot of the previous crossing (None: not known)
    dropped: set[int] = set()  # infractions in no lap: before the start line, or of a lap a reboot cut
    reset_segment: str | None = None  # the boot of the last reset
    for i, e in enumerate(events):
        settings = settings.after(e)
        if e.kind == EventKind.LAP:
            crossings[e.source] = crossings.get(e.source, 0) + 1
            if e.source != src:
                continue
            seg = event_segment(e)
            if last is not None and None not in (seg, last_segment) and seg != last_segment:
                # The car rebooted (a new segment: its clock and seqs start again): no lap pairs crossings of
                # two boots. What the old boot had of its unfinished lap is dropped with it.
                last = None
                dropped.update(j for j, _ in pending if event_segment(events[j]) not in (seg, None))
                pending = [(j, t) for j, t in pending if event_segment(events[j]) in (seg, None)]
                reset = reset_segment in (seg, None) and reset
            last_segment = seg if seg is not None else last_segment
            lap_time = e.lap_time_s
            if lap_time is None and last is not None and last[0] is not None and e.time is not None:
                lap_time = e.time - last[0]
            if lap_time is None and last is None:  # the start line: the clock starts here
                dropped.update(j for j, _ in pending)
                last, pending, reset = (e.time, e.seq), [], False
                continue
            start_time = last[0] if last is not None else None
            if start_time is None and e.time is not None and lap_time is not None:
                start_time = e.time - lap_time
            frame = frames(event_segment(e), e.seq) if frames is not None and e.seq is not None else None
            laps.append(
                _Lap(
                    source_lap=e.lap,
                    start_time=start_time,
                    end_time=e.time,
                    start_seq=last[1] if last is not None else None,
                    end_seq=e.seq,
                    lap_time_s=lap_time,
                    infractions=pending,
                    reset=reset,
                    settings=settings,
                    battery_v=frame.battery_v if frame is not None else None,
                    event_index=i,
                    segment=seg,
                )
            )
            last, pending, reset = (e.time, e.seq), [], False
        elif e.kind == EventKind.INFRACTION:
            pending.append((i, e.time))
        elif e.kind == EventKind.RESET:
            reset, reset_segment = True, event_segment(e)
        elif e.kind in (EventKind.LAP_REJECT, EventKind.LAP_SPLIT):
            if e.data.get("source") != src:
                continue  # another source's table
            k = _target(laps, e)
            if k is None:
                continue  # a lap that is not there
            if e.kind == EventKind.LAP_REJECT:
                laps[k].rejected = e.detail or "rejected by the operator"
            elif e.time is not None and (halves := _split(laps[k], e.time)) is not None:
                laps[k : k + 1] = list(halves)
    return _table(src, crossings, laps, events, limit, dropped)


def lap_identity(lap: LapRecord, segment: str | None) -> dict[str, Scalar]:
    """What a reject or split event names its lap by, besides its number: the end crossing's car time and
    boot. A live table that dropped its oldest events numbers laps differently from the session's."""
    out: dict[str, Scalar] = {"lap_end_time": lap.end_time}
    if segment is not None:
        out["lap_segment"] = segment
    return out


def _target(laps: list[_Lap], e: Event) -> int | None:
    """Index of the lap a reject or split event names: by its end crossing when the event says it, else by
    its number."""
    end = e.data.get("lap_end_time")
    if isinstance(end, float | int) and not isinstance(end, bool):
        seg = e.data.get("lap_segment")
        for k in range(len(laps) - 1, -1, -1):
            lap = laps[k]
            if lap.end_time == end and (seg is None or lap.segment in (seg, None)):
                return k
        return None
    if e.lap is None or not 1 <= e.lap <= len(laps):
        return None
    return e.lap - 1


def _reason(lap: _Lap) -> str | None:
    if lap.rejected is not None:
        return f"rejected: {lap.rejected}"
    if lap.reset:
        return "the car was reset during the lap"
    if lap.lap_time_s is None:
        return "lap time unknown"
    if lap.lap_time_s <= 0:
        return "lap time not positive (two crossings at one instant, or the car's clock stepped back)"
    if lap.infractions:
        return f"{len(lap.infractions)} infraction(s)"
    return None


def _table(
    src: EventSource | None,
    crossings: dict[str, int],
    laps: list[_Lap],
    events: Sequence[Event],
    limit: int | None,
    dropped: set[int],
) -> LapTable:
    rows: list[_Row] = []
    lap_of: dict[int, int] = {}
    for n, lap in enumerate(laps, start=1):
        valid = lap.rejected is None and not lap.reset and lap.lap_time_s is not None and lap.lap_time_s > 0
        rows.append(_Row(n, valid, valid and not lap.infractions, lap.lap_time_s))
        for i, _ in lap.infractions:
            lap_of[i] = n
    first = max(1, len(laps) - limit + 1) if limit is not None else 1
    lap_source = src or EventSource.SIM  # laps exist only when a source was chosen
    records = [
        _record(n, lap, rows[n - 1], lap_source) for n, lap in enumerate(laps[first - 1 :], start=first)
    ]
    current = len(laps) + 1
    hits = [i for i, e in enumerate(events) if e.kind == EventKind.INFRACTION]
    shown = hits[-limit:] if limit is not None else hits
    infractions = [
        InfractionRecord(
            event_index=i,
            source=events[i].source,
            time=events[i].time,
            seq=events[i].seq,
            lap=lap_of.get(i, None if i in dropped else current),
            position=events[i].position,
            detail=events[i].detail,
        )
        for i in shown
    ]
    return LapTable(
        source=src,
        crossings=crossings,
        current_lap=current,
        first_lap=first,
        laps=records,
        infractions=infractions,
        stats=lap_stats(rows, len(hits)),
    )


class _Row(NamedTuple):
    """What the statistics need of a lap."""

    lap: int
    valid: bool
    clean: bool
    lap_time_s: float | None


def _record(n: int, lap: _Lap, row: _Row, source: EventSource) -> LapRecord:
    s = lap.settings
    throttle, teacher_speed = s.in_force()
    return LapRecord(
        lap=n,
        source=source,
        source_lap=lap.source_lap,
        start_time=lap.start_time,
        end_time=lap.end_time,
        start_seq=lap.start_seq,
        end_seq=lap.end_seq,
        lap_time_s=lap.lap_time_s,
        infractions=len(lap.infractions),
        infraction_events=[i for i, _ in lap.infractions],
        valid=row.valid,
        clean=row.clean,
        reason=_reason(lap),
        split=lap.split,
        event_index=lap.event_index,
        mode=s.mode,
        model_id=s.model_id,
        throttle=throttle,
        teacher_speed_m_s=teacher_speed,
        artificial_delay_ms=s.artificial_delay_ms,
        battery_v=lap.battery_v,
    )


class _StatsRow(Protocol):
    @property
    def lap(self) -> int: ...
    @property
    def valid(self) -> bool: ...
    @property
    def clean(self) -> bool: ...
    @property
    def lap_time_s(self) -> float | None: ...


def lap_stats(laps: Sequence[_StatsRow], infractions: int = 0) -> LapStats:
    """Mean ± sd, best and best consecutive clean laps over `laps` (numbered consecutively)."""
    valid = [(r.lap, r.lap_time_s) for r in laps if r.valid and r.lap_time_s is not None]
    times = [t for _, t in valid]
    best = min(valid, key=lambda x: x[1]) if valid else None
    best_run: tuple[float, list[int]] | None = None
    for k in range(len(laps) - CONSECUTIVE + 1):
        run = laps[k : k + CONSECUTIVE]
        run_times = [r.lap_time_s for r in run if r.clean and r.lap_time_s is not None]
        if len(run_times) == CONSECUTIVE:
            mean = math.fsum(run_times) / CONSECUTIVE
            if best_run is None or mean < best_run[0]:
                best_run = (mean, [r.lap for r in run])
    return LapStats(
        laps=len(laps),
        valid_laps=len(valid),
        clean_laps=sum(r.clean for r in laps),
        infractions=infractions,
        mean_s=statistics.fmean(times) if times else None,
        sd_s=statistics.stdev(times) if len(times) >= 2 else None,
        best_s=best[1] if best else None,
        best_lap=best[0] if best else None,
        best_consecutive_s=best_run[0] if best_run else None,
        best_consecutive_laps=best_run[1] if best_run else [],
    )


class TableCache:
    """The lap tables derived lately (a session's is replayed from all its events, and dashboards ask again
    after each lap), by a key that changes with what they are derived from; the oldest go first."""

    def __init__(self, size: int = 32) -> None:
        self.size = size
        self._tables: OrderedDict[Hashable, LapTable] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable, derive: Callable[[], LapTable]) -> LapTable:
        with self._lock:
            table = self._tables.get(key)
        if table is None:
            table = derive()
            with self._lock:
                self._tables[key] = table
                while len(self._tables) > self.size:
                    self._tables.popitem(last=False)
        return table
