"""Top-down pictures of tracks, and the generator of docs/tracks.md's pictures and facts table.

`track_picture(track)` draws the room seen from above (OpenCV only): walls, the track between its edge tapes,
the start tape, the driving direction, each turn numbered with its direction, and the borders of the turn
windows in which excursion margins are recorded (drivelab/sim/margins.py).

    python -m drivelab.sim.track_plot            # docs/img/track-NAME.png for each built-in + the facts table
    python -m drivelab.sim.track_plot --check    # exit 1 when docs/tracks.md's table is not the code's

The facts table is measured: the expert teacher (seed 0, the default world) drives four laps of each track;
its lap time is the mean of the three flying laps, its margin the smallest wall margin of any turn in them.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from drivelab.sim.margins import turn_windows
from drivelab.sim.track import Track

FLOOR = (222, 222, 216)  # RGB
WALL = (90, 90, 90)
SURFACE = (150, 150, 150)
EDGE_TAPE = (255, 255, 255)
CENTRE = (232, 196, 40)
WINDOW = (60, 60, 200)
TEXT = (20, 20, 20)


def _arrow_at(
    track: Track, s: float, length: float = 0.35
) -> tuple[tuple[float, float], tuple[float, float]]:
    x, y, h = track.pose_at(s)
    return (x, y), (x + length * math.cos(h), y + length * math.sin(h))


def track_picture(track: Track, *, px_per_m: float = 60.0) -> np.ndarray:
    """The room from above as an RGB image (H, W, 3) uint8; x to the right, y up, 1 m scale bar."""
    room = track.room
    pad = 30  # px of margin for the title and the scale bar
    w = round((room.xmax - room.xmin) * px_per_m) + 2 * pad
    h = round((room.ymax - room.ymin) * px_per_m) + 2 * pad + 20
    img = np.full((h, w, 3), FLOOR, np.uint8)

    def px(x: float, y: float) -> tuple[int, int]:
        return round(pad + (x - room.xmin) * px_per_m), round(pad + 20 + (room.ymax - y) * px_per_m)

    cv2.rectangle(img, px(room.xmin, room.ymax), px(room.xmax, room.ymin), WALL, 3)
    centre = np.array([px(x, y) for x, y in zip(track.x, track.y, strict=True)], np.int32)
    cv2.polylines(img, [centre], True, SURFACE, max(1, round(track.width * px_per_m)), cv2.LINE_AA)
    normal_x, normal_y = -np.sin(track.heading), np.cos(track.heading)
    for side in (-1.0, 1.0):
        off = side * track.width / 2
        edge = np.array(
            [
                px(x + off * nx, y + off * ny)
                for x, y, nx, ny in zip(track.x, track.y, normal_x, normal_y, strict=True)
            ],
            np.int32,
        )
        cv2.polylines(img, [edge], True, EDGE_TAPE, 2, cv2.LINE_AA)
    for i in range(0, len(track.s), 20):  # centre dashes every 20 cm
        j = min(i + 10, len(track.s) - 1)
        cv2.line(img, tuple(centre[i]), tuple(centre[j]), CENTRE, 1, cv2.LINE_AA)

    def across(s: float, colour: tuple[int, int, int], thickness: int) -> None:
        x, y, hd = track.pose_at(s)
        nx, ny, half = -math.sin(hd), math.cos(hd), track.width / 2
        cv2.line(img, px(x - half * nx, y - half * ny), px(x + half * nx, y + half * ny), colour, thickness)

    for window in turn_windows(track)[1:]:
        across(window.start, WINDOW, 1)
    across(track.tape.progress, track.tape.colour, max(2, round(track.tape.width * px_per_m)))
    a, b = _arrow_at(track, track.tape.progress + 0.4)
    cv2.arrowedLine(img, px(*a), px(*b), TEXT, 2, cv2.LINE_AA, tipLength=0.4)
    for window in turn_windows(track):
        turn = window.turn
        x, y, hd = track.pose_at((turn.start_s + turn.end_s) / 2)
        out = -window.sign * (track.width / 2 + 0.3)  # the label on the outside of the turn
        lx, ly = px(x - out * math.sin(hd), y + out * math.cos(hd))
        label = f"{window.number}{turn.direction[0].upper()}"
        cv2.putText(img, label, (lx - 10, ly + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.55, TEXT, 1, cv2.LINE_AA)
    x0, y0 = pad, h - 12
    cv2.line(img, (x0, y0), (x0 + round(px_per_m), y0), TEXT, 2)
    cv2.putText(img, "1 m", (x0 + round(px_per_m) + 6, y0 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, TEXT, 1)
    title = f"{track.name}: {track.length:.2f} m, {track.width:.2f} m wide"
    cv2.putText(img, title, (pad, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, TEXT, 1, cv2.LINE_AA)
    return img


def expert_figures(name: str, laps: int = 4) -> tuple[float, float, int]:
    """(mean flying-lap time s, smallest turn margin cm, wall hits) of the expert teacher, seed 0."""
    from drivelab.core.types import Observation
    from drivelab.sim.config import SimConfig
    from drivelab.sim.events import TurnEvent
    from drivelab.sim.teacher import Teacher
    from drivelab.sim.world import Simulator

    sim = Simulator(SimConfig(track=name))
    teacher = Teacher(sim, "expert")
    blank = np.zeros((1, 1, 3), np.uint8)
    seq = 0
    while len(sim.laps) < laps and sim.time < 60.0 * laps:
        seq += 1
        sim.actuate(teacher(Observation(blank, sim.time, seq)))
        sim.step(0.05)
    flying = [lap.lap_time for lap in sim.laps[1:]]
    margins = [e.margin_cm for e in sim.events if isinstance(e, TurnEvent) and e.lap > 1]
    return float(np.mean(flying)), min(margins), sim.infractions


def facts_table() -> str:
    """The built-in tracks' facts as a Markdown table: geometry from the specs, the expert's measured."""
    from drivelab.sim.docgen_core import table
    from drivelab.sim.tracks import BUILTIN_TRACKS, get_track

    rows = []
    for name in BUILTIN_TRACKS:
        track = get_track(name)
        turns = track.turns()
        lefts = sum(t.direction == "left" for t in turns)
        room = track.room
        lap, margin, hits = expert_figures(name)
        rows.append(
            [
                f"`{name}`",
                f"{track.length:.2f}",
                f"{track.width:.2f}",
                f"{lefts} left + {len(turns) - lefts} right",
                f"{track.min_radius:.2f}",
                f"{_start_straight(track):.2f}",
                f"{room.xmax - room.xmin:.2f} x {room.ymax - room.ymin:.2f}",
                f"{lap:.2f}",
                f"{margin:.1f}" + (f" ({hits} hits)" if hits else ""),
            ]
        )
    header = [
        "track",
        "length m",
        "width m",
        "turns",
        "min radius m",
        "longest straight m",
        "room m (walls)",
        "expert lap s",
        "expert's smallest margin cm",
    ]
    return table(header, rows)


def _start_straight(track: Track) -> float:
    """The longest straight, counting the two halves around the start line as one."""
    segs = track.segments
    joined = segs[0].length + (segs[-1].length if segs[-1].kind == "straight" else 0.0)
    return max(joined, track.longest_straight())


def main(argv: list[str] | None = None) -> int:
    from drivelab.sim.docgen_core import fill, stale
    from drivelab.sim.tracks import BUILTIN_TRACKS, get_track

    p = argparse.ArgumentParser(prog="python -m drivelab.sim.track_plot", description=__doc__.splitlines()[0])
    p.add_argument("--docs", type=Path, default=Path("docs"), help="the docs folder (default docs)")
    p.add_argument("--check", action="store_true", help="only check that tracks.md's table is current")
    args = p.parse_args(argv)
    doc = args.docs / "tracks.md"
    text = doc.read_text(encoding="utf-8")
    generators = {"tracks": facts_table}
    if args.check:
        old = stale(text, generators)
        if old:
            print(
                f"{doc}: stale block(s) {', '.join(old)}: run python -m drivelab.sim.track_plot",
                file=sys.stderr,
            )
        return 1 if old else 0
    for name in BUILTIN_TRACKS:
        out = args.docs / "img" / f"track-{name}.png"
        cv2.imwrite(str(out), cv2.cvtColor(track_picture(get_track(name)), cv2.COLOR_RGB2BGR))
        print(f"wrote {out}")
    doc.write_text(fill(text, generators), encoding="utf-8")
    print(f"wrote {doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
