"""Lap and infraction events of the simulated car: small frozen dataclasses with a JSON-able `to_dict()`."""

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


SimEvent = InfractionEvent | LapEvent
