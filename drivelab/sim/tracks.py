"""Built-in tracks, and `get_track(name_or_path)` that also loads JSON track files (docs/tracks.md).

tartu17 copies the paper's track (Fig. 2; thesis of Roosild 2022): a closed loop of 17.0 m centreline, 0.75 m
wide, driven counter-clockwise with five left turns and one right turn (an L-shaped room layout), minimum
radius 0.85 m, the start/finish line in the middle of the longest (3.55 m) straight.

duckietown25 is the tile layout of Duckietown's `loop_empty` map (gym-duckietown,
src/gym_duckietown/maps/loop_empty.yaml: a closed loop of 12 straight and 6 curve road tiles, the tiles
Duckietown labs lay on their floors, and no intersections), scaled up uniformly for a 1:10 car: the map's
0.585 m tiles become 1.5 m, so its quarter-circle curves (centreline radius half a tile) have a radius of
0.75 m. What is copied is the tile grid, hence the order, direction and spacing of the turns; what is not:
Duckietown's two lanes (the car drives the road's centreline on one 0.75 m lane, tartu17's width, so hit
counts compare) and its markings (the simulator's floor, tapes and lamps are tartu17's). The loop is driven
counter-clockwise, five left turns and one right turn like tartu17, but the right turn follows a left turn at
once (an S-bend) and the straights are longer (up to 6 m). The start/finish line (ours) is in the middle of
the longest straight.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

from drivelab.sim.errors import TrackError
from drivelab.sim.track import Track
from drivelab.sim.trackfile import load_track_file, track_from_spec

# Closure: the east-west straights sum to 3.55 m and the north-south ones differ by 2.0 m; the short 0.3196 m
# straight between the last two left turns makes the centreline exactly 17.00 m.
TARTU17: dict[str, Any] = {
    "name": "tartu17",
    "description": "Copy of the paper's track: 17.0 m, 0.75 m wide, 5 left + 1 right turns, anticlockwise",
    "width": 0.75,
    "room_margin": 1.0,
    "segments": [
        {"type": "straight", "length": 1.775},  # second half of the longest straight, from the start line
        {"type": "arc", "radius": 0.95, "angle_deg": 90},  # turn 1, left
        {"type": "straight", "length": 2.3196},
        {"type": "arc", "radius": 1.0, "angle_deg": 90},  # turn 2, left
        {"type": "straight", "length": 1.0},
        {"type": "arc", "radius": 0.85, "angle_deg": 90},  # turn 3, left
        {"type": "straight", "length": 0.45},
        {"type": "arc", "radius": 0.9, "angle_deg": -90},  # turn 4, right
        {"type": "straight", "length": 0.8},
        {"type": "arc", "radius": 0.85, "angle_deg": 90},  # turn 5, left
        {"type": "straight", "length": 0.3196},
        {"type": "arc", "radius": 0.9, "angle_deg": 90},  # turn 6, left
        {"type": "straight", "length": 1.775},  # first half of the longest straight, up to the line
    ],
}

# Duckietown's loop_empty in tiles of DUCKIETOWN_TILE m: a straight tile is one tile long, a curve tile a
# quarter circle of half a tile's radius (the grid closes by construction). From the middle of the four-tile
# straight, the tiles in driving order (the map's (row, column), its orientation letter in brackets).
DUCKIETOWN_TILE = 1.5  # m; the map's 0.585 m scaled x 2.56 so that the curves (radius 0.75 m) suit a 1:10 car
_T, _R = DUCKIETOWN_TILE, DUCKIETOWN_TILE / 2
DUCKIETOWN25: dict[str, Any] = {
    "name": "duckietown25",
    "description": "Duckietown's loop_empty tiles at 1.5 m: 25.1 m, 0.75 m wide, 5 left + 1 right turns",
    "width": 0.75,
    "room_margin": 1.0,
    "segments": [
        {"type": "straight", "length": 2 * _T},  # second half of row 1's four straight tiles [W]
        {"type": "arc", "radius": _R, "angle_deg": 90},  # turn 1, left: (1,1) curve_left [W]
        {"type": "straight", "length": 3 * _T},  # column 1 [S]
        {"type": "arc", "radius": _R, "angle_deg": 90},  # turn 2, left: (5,1) curve_left [S]
        {"type": "straight", "length": 2 * _T},  # row 5 [E]
        {"type": "arc", "radius": _R, "angle_deg": 90},  # turn 3, left: (5,4) curve_left [E] ...
        {"type": "arc", "radius": _R, "angle_deg": -90},  # turn 4, right: ... at once (4,4) curve_right [N]
        {"type": "straight", "length": _T},  # (4,5) [E]
        {"type": "arc", "radius": _R, "angle_deg": 90},  # turn 5, left: (4,6) curve_left [E]
        {"type": "straight", "length": 2 * _T},  # column 6 [N]
        {"type": "arc", "radius": _R, "angle_deg": 90},  # turn 6, left: (1,6) curve_left [N]
        {"type": "straight", "length": 2 * _T},  # first half of row 1's straight, up to the line [W]
    ],
}

BUILTIN_TRACKS: dict[str, dict[str, Any]] = {"tartu17": TARTU17, "duckietown25": DUCKIETOWN25}


@functools.lru_cache(maxsize=8)
def _builtin(name: str) -> Track:
    return track_from_spec(BUILTIN_TRACKS[name], f"built-in track {name!r}")


def get_track(name_or_path: str | Path) -> Track:
    """A built-in track by name (cached), or a track JSON file by path; TrackError when neither."""
    key = str(name_or_path)
    if key in BUILTIN_TRACKS:
        return _builtin(key)
    path = Path(key)
    if path.suffix.lower() == ".json" or path.exists():
        return load_track_file(path)
    raise TrackError(
        f"unknown track {key!r}: the built-in tracks are {', '.join(sorted(BUILTIN_TRACKS))} "
        "(docs/tracks.md); anything else must be the path of a track JSON file"
    )
