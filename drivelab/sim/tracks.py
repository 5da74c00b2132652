"""Built-in tracks, and `get_track(name_or_path)` that also loads JSON track files.

tartu17 copies the paper's track (Fig. 2; thesis of Roosild 2022): a closed loop of 17.0 m centreline, 0.75 m
wide, driven counter-clockwise with five left turns and one right turn (an L-shaped room layout), minimum
radius 0.85 m, the start/finish line in the middle of the longest (3.55 m) straight.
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

BUILTIN_TRACKS: dict[str, dict[str, Any]] = {"tartu17": TARTU17}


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
        f"unknown track {key!r}: not a built-in ({', '.join(sorted(BUILTIN_TRACKS))}) nor a file"
    )
