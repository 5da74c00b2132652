"""Per-turn excursion margins: how far the car strays in each turn, and how close it comes to a wall.

Hit counts alone are a threshold effect (a car 19 cm out and one 27 cm out against a ~26 cm threshold differ
by one hit or none); these margins show the near misses beside them.

Turn windows. Every turn of the track (`Track.turns()`: a run of arcs bending the same way) owns a window of
progress that takes in its approach and its exit: from the middle of the straight before it to the middle of
the straight after it (the junction, where two turns meet with no straight between, as in an S-bend). The
first window begins at the start/finish line and the last ends there, so the windows tile each lap and every
turn of lap k is recorded by the time lap k's LapEvent is. So the window sees the paper's two failures: a car
turning late runs wide to the outside on the turn's exit, and one turning early cuts the inside on its
approach.

What a window records, per lap (a `TurnEvent`, emitted when the car drives on into the next window):
    inside_cm, outside_cm   the largest lateral offset of the body centre from the centreline towards the
                            inside of the turn (left for a left turn) and towards the outside, cm, each >= 0
    margin_cm               the smallest distance between the body's outermost corner and the nearer track
                            edge, cm: the wall-hit test's own quantity (world.py: a hit when |lateral| + the
                            body's half-extent across the track > half the width), so a margin below 0 is a
                            hit. A turn with a hit reports margin 0 and `hit` True (its excursions still say
                            how far out the car was when it crossed).

Only windows driven whole are recorded: entered over their start from the window before (or from a standing
start within 10 cm of the start line) and left over their end into the next. A car put down in the middle of
a window (a start part-way round, an operator's reset to another place) records nothing for that window;
steps behind the window being recorded (reversing, a reset backwards) are ignored, so each turn of each lap
is recorded at most once. A wall hit's reset keeps the car where it was along the track: its window goes on.

Cost: `MarginMonitor.step` runs once per physics step (200 times per sim second); inside a window it is a
few comparisons (measured 0.4 µs per physics step, 4-5 % of physics + teacher: docs/tracks.md), a window
change a bisect over the turns.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

from drivelab.sim.events import TurnEvent
from drivelab.sim.track import Track, Turn

START_TOLERANCE_M = 0.10  # a standing start this far past a window's start still drives it whole
JUMP_M = 0.25  # an odometer move larger than this within one physics step is a reset by hand, not driving
_NONE = -(1 << 62)  # no window recorded yet (a car put down behind the line starts in window -1)


@dataclass(frozen=True)
class TurnWindow:
    """The stretch of a lap [start, end) m of progress in which one turn's excursions are recorded."""

    number: int  # 1 = the first turn after the start line
    turn: Turn
    start: float  # m of progress from the start line
    end: float

    @property
    def sign(self) -> float:
        """+1 when the inside of the turn is left of the centreline (lateral > 0), -1 when it is right."""
        return 1.0 if self.turn.direction == "left" else -1.0


def turn_windows(track: Track) -> list[TurnWindow]:
    """The track's turn windows in driving order; they tile [0, length) (module docstring)."""
    turns = track.turns()
    bounds = [0.0]
    bounds += [(a.end_s + b.start_s) / 2 for a, b in itertools.pairwise(turns)]
    bounds.append(track.length)
    return [TurnWindow(i + 1, turn, bounds[i], bounds[i + 1]) for i, turn in enumerate(turns)]


class MarginMonitor:
    """Records each turn's excursions and wall margin as the car drives; one `step` per physics step."""

    __slots__ = (
        "_edge",
        "_hi",
        "_inside",
        "_last",
        "_length",
        "_lo",
        "_margin",
        "_open",
        "_outside",
        "_seq",
        "_sign",
        "_starts",
        "_t_enter",
        "_whole",
        "_windows",
    )

    def __init__(self, track: Track) -> None:
        self._windows = turn_windows(track)
        self._starts = [w.start for w in self._windows]
        self._length = track.length
        self._edge = track.width / 2
        self._open = _NONE  # the window being recorded: lap index * turns + window index
        self._lo = self._hi = math.inf  # its bounds in odometer metres (the fast path's test)
        self._sign = 1.0
        self._whole = False  # entered over its start: recorded when left over its end
        self._inside = self._outside = 0.0  # m
        self._margin = math.inf  # m
        self._last = 0.0  # odometer at the previous step
        self._t_enter = 0.0
        self._seq: int | None = None

    @property
    def windows(self) -> list[TurnWindow]:
        return list(self._windows)

    def step(
        self, t: float, odometer: float, lateral: float, reach: float, seq: int | None
    ) -> TurnEvent | None:
        """Observe the car after a physics step at sim time `t`: `odometer` m of progress since the start line
        (unwrapped, Truth.odometer), `lateral` m off the centreline (> 0 left), `reach` m of the body's
        half-extent across the track, `seq` the last camera frame. Returns the TurnEvent of a window the car
        has just driven out of, else None."""
        if self._lo <= odometer < self._hi:  # the fast path: still in the window being recorded
            side = lateral * self._sign
            if side > self._inside:
                self._inside = side
            elif -side > self._outside:
                self._outside = -side
            margin = self._edge - (abs(lateral) + reach)  # < 0 exactly when world.py counts a wall hit
            if margin < self._margin:
                self._margin = margin
            self._last = odometer
            return None
        return self._move(t, odometer, lateral, reach, seq)

    def _move(
        self, t: float, odometer: float, lateral: float, reach: float, seq: int | None
    ) -> TurnEvent | None:
        length, n = self._length, len(self._windows)
        k = math.floor(odometer / length)
        if odometer < k * length:  # the lap index exactly as world.py counts lap crossings
            k -= 1
        elif odometer >= (k + 1) * length:
            k += 1
        j = max(0, bisect.bisect_right(self._starts, odometer - k * length) - 1)
        number = k * n + j
        if number < self._open:  # behind the window being recorded: ignored
            self._last = odometer
            return None
        event = None
        if number > self._open:
            first = self._open == _NONE
            driven = not first and number == self._open + 1 and odometer - self._last <= JUMP_M
            if driven and self._whole:
                event = self._finish(t)
            window = self._windows[j]
            self._open = number
            self._lo = k * length + window.start
            # the last window ends exactly where world.py counts the lap crossing: its turn is in with its lap
            self._hi = (k + 1) * length if j == n - 1 else k * length + window.end
            self._sign = window.sign
            self._whole = driven or (first and odometer - self._lo <= START_TOLERANCE_M)
            self._inside = self._outside = 0.0
            self._margin = math.inf
            self._t_enter, self._seq = t, seq
        side = lateral * self._sign
        self._inside = max(self._inside, side)
        self._outside = max(self._outside, -side)
        self._margin = min(self._margin, self._edge - (abs(lateral) + reach))
        self._last = odometer
        return event

    def _finish(self, t: float) -> TurnEvent:
        n = len(self._windows)
        k, j = divmod(self._open, n)
        window = self._windows[j]
        hit = self._margin < 0
        return TurnEvent(
            time=self._t_enter,
            lap=k + 1,
            turn=window.number,
            direction=window.turn.direction,
            inside_cm=round(100 * self._inside, 2),
            outside_cm=round(100 * self._outside, 2),
            margin_cm=0.0 if hit else round(100 * self._margin, 2),
            hit=hit,
            duration=t - self._t_enter,
            seq=self._seq,
        )
