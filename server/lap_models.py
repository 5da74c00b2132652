"""REST bodies of the lap, infraction and erase routes (server/api/routes/laps.py); the lap table itself is
server.laps.LapTable, served as derived."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, StrictStr, model_validator

LapSourceName = Literal["sim", "detector", "operator"]
Reason = Annotated[StrictStr, Field(max_length=200)]
# Seconds are numbers: "5" or true are refused, and so is anything not positive or over an hour.
EraseSeconds = Annotated[StrictFloat | StrictInt, Field(gt=0, le=3600)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OperatorLapCreate(_Body):
    """The operator saw the car cross the start/finish line (now: at the car's latest frame)."""

    detail: Reason = ""


class InfractionCreate(_Body):
    """The operator saw an infraction (now: at the car's latest frame and position)."""

    detail: Reason = "operator"  # what happened ("wall", "cone", "off track", ...)


class LapReject(_Body):
    """Reject the last lap of a table: it stays listed, no longer counts."""

    reason: Reason = ""
    source: LapSourceName | None = None  # whose table (default: the car's table source)


class LapSplit(_Body):
    """The last lap was two (a crossing was missed): cut it `at_s` seconds after its start (default: half)."""

    at_s: Annotated[StrictFloat | StrictInt, Field(gt=0, le=1e6)] | None = None
    source: LapSourceName | None = None


class EraseLast(_Body):
    """Erase (mark deleted, restorable) the frames of a recording car's last `seconds`, by capture time."""

    seconds: EraseSeconds = 5.0
    # now: up to the car's latest frame; last_infraction: up to its session's latest infraction
    before: Literal["now", "last_infraction"] = "now"


class SessionErase(_Body):
    """Erase the `seconds` of frames before an event (its index), a capture time, or the last frame."""

    seconds: EraseSeconds = 5.0
    before_event: Annotated[StrictInt, Field(ge=0)] | None = None  # an event index (e.g. an infraction's)
    before_time: Annotated[StrictFloat | StrictInt, Field(ge=-1e12, le=1e12)] | None = None  # car clock s
    segment: Annotated[StrictStr, Field(min_length=1, max_length=128)] | None = None  # with before_time

    @model_validator(mode="after")
    def _one_end(self) -> SessionErase:
        if self.before_event is not None and self.before_time is not None:
            raise ValueError("give before_event or before_time, not both")
        if self.segment is not None and self.before_time is None:
            raise ValueError("segment goes with before_time (an event or the last frame names its own)")
        return self


class ErasePublic(BaseModel):
    """What an erase marked: the capture-time window, the frames in it, and the session's counts after."""

    session_id: str
    segment: str  # the car boot whose clock the times are on
    from_time: float  # car clock s: frames with from_time <= capture_time <= to_time
    to_time: float
    frames: int  # frames of the window this erase marked deleted
    already_deleted: int  # frames of the window deleted before (by other marks): left to those marks
    ranges: list[tuple[int, int]]  # [start, stop) of the frames it marked: POST .../frames/restore undoes it
    live_frames: int
    deleted_frames: int
