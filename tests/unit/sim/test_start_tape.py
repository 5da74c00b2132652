"""The start tape: a coloured tape across the track in the floor texture, set by the track file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivelab.sim import SimBackend, SimConfig, Simulator, TrackError, load_track_file, track_from_spec
from drivelab.sim.textures import FLOOR_RES, build_atlas
from drivelab.sim.track import StartTape
from drivelab.sim.tracks import TARTU17

OVAL: dict[str, Any] = {
    "name": "oval",
    "width": 0.75,
    "segments": [
        {"type": "straight", "length": 2.0},
        {"type": "arc", "radius": 1.0, "angle_deg": 180},
        {"type": "straight", "length": 2.0},
        {"type": "arc", "radius": 1.0, "angle_deg": 180},
    ],
}


def floor_colour(track: Any, progress: float, lateral: float = 0.1) -> np.ndarray:
    """The floor texture's RGB at a point of the track."""
    x, y, h = track.pose_at(progress)
    x, y = x - math.sin(h) * lateral, y + math.cos(h) * lateral
    atlas = build_atlas(track, 0)
    r = track.room
    col, row = int((x - r.xmin) / FLOOR_RES), int((r.ymax - y) / FLOOR_RES)
    return atlas.image[row, col, :3].astype(int)


def test_the_default_tape_is_blue_on_the_start_line() -> None:
    track = track_from_spec(TARTU17)
    assert track.tape == StartTape() and track.tape.progress == 0.0
    on = floor_colour(track, 0.0)
    assert np.abs(on - np.array(StartTape().colour)).max() < 45
    off = floor_colour(track, 0.2)  # 20 cm along: bare floor again
    assert abs(int(off[2]) - int(off[0])) < 30


def test_a_track_file_moves_and_recolours_the_tape(tmp_path: Path) -> None:
    path = tmp_path / "oval.json"
    spec = {**OVAL, "start_tape": {"colour": "#d02020", "width": 0.08, "progress": 1.0}}
    path.write_text(json.dumps(spec))
    track = load_track_file(path)
    assert track.tape == StartTape((208, 32, 32), 0.08, 1.0)

    def red(progress: float) -> bool:
        r, _, b = floor_colour(track, progress)
        return bool(r - b > 100)

    assert red(1.0) and red(0.965) and red(1.035)  # 8 cm wide
    assert not red(0.93) and not red(1.07) and not red(0.0)  # nothing else, nothing on the line
    again = track_from_spec(track.to_spec())
    assert again.tape == track.tape
    # ... and the camera sees it: red across the lower image 0.35 m before it.
    cfg = SimConfig(track=str(path), start_progress=1.0 - 0.35).with_effects(False)
    img = SimBackend(Simulator(cfg)).read().image.astype(int)
    red = (img[..., 0] - img[..., 2] > 100).sum(axis=1)
    assert red[60:].max() > 60  # a band across the image


@pytest.mark.parametrize(
    ("tape", "message"),
    [
        ({"colour": [300, 0, 0]}, "start_tape: 'colour' must be [r, g, b]"),
        ({"colour": "blue"}, "start_tape: 'colour' must be [r, g, b]"),
        ({"colour": [230, 230, 230]}, "start_tape: 'colour' [230, 230, 230] is too grey"),
        ({"width": 0.5}, "start_tape: 'width' must be within [0.01, 0.3] m"),
        ({"width": "wide"}, "start_tape: field 'width' must be a finite number"),
        ({"progress": -1.0}, "start_tape: 'progress' must be >= 0 m"),
        ({"progress": 99.0}, "'start_tape.progress' must be within [0, 10.283) m"),
        ({"position": 1.0}, "start_tape: unknown field(s) ['position']"),
        ("blue", "start_tape must be an object"),
    ],
)
def test_bad_tapes_are_refused_naming_the_file_and_the_field(tmp_path: Path, tape: Any, message: str) -> None:
    path = tmp_path / "oval.json"
    path.write_text(json.dumps({**OVAL, "start_tape": tape}))
    with pytest.raises(TrackError) as err:
        load_track_file(path)
    assert str(path) in str(err.value) and message in str(err.value), str(err.value)
