"""Lap, infraction and turn events of the simulated car: frozen dataclasses with a JSON-able `to_dict()`."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class InfractionEvent:
    """The car's body crossed a track edge at `time` (sim s); it was reset onto the centreline at rest."""

    time: float
    lap: int  # the lap being driven (1 = the first)
    x: float
    y: float
    progress: float  # m along the centreline where it happened
    lateral: float  # m off the centreline (> 0 left) when it was detected
    seq: int | None = None  # the last camera frame's sequence number, when a camera is attached
    kind: str = "wall"
    source: str = "sim"
    type: str = "infraction"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class LapEvent:
    """A forward crossing of the start/finish line at `time` (interpolated within the physics step)."""

    time: float
    lap: int  # the lap just completed (1 = the first)
    lap_time: float  # s since the previous crossing (or the start)
    infractions: int  # infractions during this lap
    x: float
    y: float
    seq: int | None = None
    source: str = "sim"
    type: str = "lap"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TurnEvent:
    """The car drove through a turn's window (drivelab/sim/margins.py): how far it strayed, how close it came.

    Excursions are of the body centre's lateral offset from the centreline, towards the inside (the side the
    turn bends to) and the outside, each >= 0. The margin is the smallest distance between the body's
    outermost corner and the nearer track edge, as the wall-hit test measures it: 0 with `hit` when the body
    crossed an edge in the window (an InfractionEvent was recorded then). `time` is when the car entered the
    window, so a turn falls into its lap by time exactly as the lap's infractions do.
    """

    time: float  # sim s when the car entered the turn's window
    lap: int  # the lap being driven (1 = the first)
    turn: int  # 1 = the first turn after the start line (Track.turns() order)
    direction: str  # "left" | "right"
    inside_cm: float
    outside_cm: float
    margin_cm: float
    hit: bool
    duration: float  # s in the window
    seq: int | None = None  # the last camera frame's sequence number when the car entered the window
    source: str = "sim"
    type: str = "turn"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


SimEvent = InfractionEvent | LapEvent | TurnEvent
