"""Session events: one model for what happened during a drive, sent by cars, made by the server, stored.

The car sends an `Event` on the wire (car -> server, acknowledged like frames once durable); the server adds
the events it makes itself (operator commands, marks, deletions); the recording stores each as a
`StoredEvent` (the same fields plus the server's wall-clock time and the car boot it came from). Nobody
restates the fields: REST serves `StoredEvent` as it is, the viewer forwards it, the trainer reads it.

Deletion marks are events too (`delete` / `restore` with index ranges): the set of deleted frames is derived
by replaying them in order (`drivelab.core.recording.replay_deleted`), never read, modified and written back.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

Seq = Annotated[int, Field(ge=0, lt=2**63)]
Seconds = Annotated[float, Field(ge=-1e12, le=1e12)]
Text = Annotated[str, Field(max_length=1000)]
# Short strings only: a whole event must fit a stored record (64 KiB) even with every character escaped.
Scalar = float | int | bool | Annotated[str, Field(max_length=200)] | None
FrameIndex = Annotated[int, Field(ge=0, lt=2**40)]
MAX_RANGES = 2048  # per event; more marks in one request become several events in one durable batch


class EventKind(StrEnum):
    """What happened. The car sends lap/infraction (from the simulator or a detector), turn (the simulator),
    watchdog, fault, model, reset; the server records operator commands and marks."""

    LAP = "lap"
    INFRACTION = "infraction"
    # One turn of one lap driven (the simulator's ground truth, drivelab/sim/margins.py): data turn (1 = the
    # first after the start line), direction, inside_cm / outside_cm (largest excursions), margin_cm (closest
    # approach of a body corner to an edge; 0 on a hit), hit, duration_s; `time`: when the car entered it.
    TURN = "turn"
    MARK = "mark"  # an operator's mark on the timeline (e.g. "lap here", "bad frames")
    DELETE = "delete"  # frames marked deleted (restorable)
    RESTORE = "restore"  # deletion marks taken back
    MODE = "mode"
    THROTTLE = "throttle"
    DELAY = "delay"
    TRIM = "trim"
    PILOT_OPTIONS = "pilot_options"  # shadow, pipelined, compute, teacher speed
    MODEL = "model"
    WATCHDOG = "watchdog"
    ESTOP = "estop"
    ARM = "arm"
    RESET = "reset"
    FAULT = "fault"
    NOTE = "note"
    INFO = "info"
    # The operator's corrections of the lap table (server/laps.py replays them in order): `lap` names the lap
    # as numbered when the correction was made, data["source"] the lap source whose table it corrects.
    LAP_REJECT = "lap_reject"  # that lap does not count (detail: why)
    LAP_SPLIT = "lap_split"  # that lap was two: a crossing was missed at `time` (car clock)


# What a car may report. Marks, deletions and operator commands are the server's to record: a car that sends
# one is refused (4422), so a car can never delete frames.
CAR_EVENT_KINDS: frozenset[EventKind] = frozenset(
    {
        EventKind.LAP,
        EventKind.INFRACTION,
        EventKind.TURN,
        EventKind.WATCHDOG,
        EventKind.FAULT,
        EventKind.MODEL,
        EventKind.RESET,
        EventKind.INFO,
    }
)


# Who a car may say an event comes from: itself, the simulator it runs, or a detector on its frames.
CAR_EVENT_SOURCES: frozenset[str] = frozenset({"car", "sim", "detector"})


class EventSource(StrEnum):
    """Who says so: ground truth of the simulator, the operator, a detector on frames, the server, the car."""

    SIM = "sim"
    OPERATOR = "operator"
    DETECTOR = "detector"
    SERVER = "server"
    CAR = "car"


Range = tuple[FrameIndex, FrameIndex]  # [start, stop) frame indexes of a session


class Event(BaseModel):
    """Something that happened during a drive (on the wire from a car, or made by the server)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=False)

    type: Literal["event"] = "event"
    kind: EventKind
    source: EventSource
    eseq: Seq | None = None  # the car's event number within its boot: dedup and acks (None: server-made)
    time: Seconds | None = None  # car monotonic clock, when known
    seq: Seq | None = None  # the frame it happened at, when known
    lap: Annotated[int, Field(ge=0, le=1_000_000)] | None = None
    lap_time_s: Annotated[float, Field(ge=0.0, le=1e6)] | None = None
    position: tuple[Seconds, Seconds] | None = None  # x, y m on the track, when known
    ranges: Annotated[tuple[Range, ...], Field(max_length=MAX_RANGES)] | None = None  # delete / restore
    detail: Text = ""
    data: dict[Annotated[str, Field(max_length=64)], Scalar] = Field(default_factory=dict, max_length=32)


class StoredEvent(Event):
    """An event as a session stores and serves it: the event plus when the server got it and from whom."""

    wall_time: float  # unix seconds when the server stored it (server clock)
    segment: str | None = None  # the car boot it came from (None: made by the server)


def to_ranges(indexes: Iterable[int]) -> list[Range]:
    """Sorted, merged [start, stop) ranges covering exactly `indexes`."""
    out: list[list[int]] = []
    for i in sorted(set(indexes)):
        if out and out[-1][1] == i:
            out[-1][1] = i + 1
        else:
            out.append([i, i + 1])
    return [(a, b) for a, b in out]


def merge_ranges(ranges: Iterable[Range]) -> list[Range]:
    """Sorted [start, stop) ranges with overlapping and touching ones merged."""
    out: list[list[int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def chunk_ranges(ranges: Sequence[Range], size: int = MAX_RANGES) -> list[tuple[Range, ...]]:
    """Split ranges into event-sized tuples (each at most `size`)."""
    return [tuple(ranges[i : i + size]) for i in range(0, len(ranges), size)]
