"""Track geometry: the paper's tartu17, nearest-point lookup, and JSON files with clear errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivelab.sim import Track, TrackError, get_track, load_track_file, track_from_spec
from drivelab.sim.tracks import TARTU17


def test_tartu17_matches_the_paper(tartu17: Track) -> None:
    assert tartu17.length == pytest.approx(17.0, abs=1e-3)
    assert tartu17.width == 0.75
    turns = tartu17.turns()
    assert [t.direction for t in turns].count("left") == 5
    assert [t.direction for t in turns].count("right") == 1
    assert sum(t.angle_deg if t.direction == "left" else -t.angle_deg for t in turns) == pytest.approx(360.0)
    assert tartu17.min_radius == pytest.approx(0.85)
    # The start line lies on the longest straight: the first and last segments are its two halves.
    first, last = tartu17.segments[0], tartu17.segments[-1]
    assert first.kind == last.kind == "straight"
    assert first.length + last.length >= max(s.length for s in tartu17.segments[1:-1] if s.kind == "straight")


def test_centreline_samples_are_continuous_and_closed(tartu17: Track) -> None:
    steps = np.hypot(np.diff(tartu17.x, append=tartu17.x[0]), np.diff(tartu17.y, append=tartu17.y[0]))
    assert steps.max() == pytest.approx(tartu17.step, abs=1e-6)
    # Counter-clockwise: the signed (shoelace) area is positive.
    area = 0.5 * np.sum(tartu17.x * np.roll(tartu17.y, -1) - np.roll(tartu17.x, -1) * tartu17.y)
    assert area > 0


@pytest.mark.parametrize("s", [0.0, 1.0, 2.7, 5.3, 8.0, 11.1, 13.9, 16.5])
@pytest.mark.parametrize("offset", [-0.3, 0.0, 0.2])
def test_locate_inverts_pose_at(tartu17: Track, s: float, offset: float) -> None:
    x, y, h = tartu17.pose_at(s)
    px, py = x - math.sin(h) * offset, y + math.cos(h) * offset
    prog, lat, heading = tartu17.locate(px, py)
    assert math.remainder(prog - s, tartu17.length) == pytest.approx(0.0, abs=0.012)
    assert lat == pytest.approx(offset, abs=0.006)
    assert math.remainder(heading - h, 2 * math.pi) == pytest.approx(0.0, abs=0.02)


def test_room_walls_surround_the_track(tartu17: Track) -> None:
    r = tartu17.room
    assert r.xmin < tartu17.x.min() - 1.0 and r.xmax > tartu17.x.max() + 1.0
    assert r.ymin < tartu17.y.min() - 1.0 and r.ymax > tartu17.y.max() + 1.0


def test_json_file_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(TARTU17))
    track = get_track(str(path))
    assert track.length == pytest.approx(17.0, abs=1e-3)
    again = track_from_spec(track.to_spec())
    assert again.length == pytest.approx(track.length)


def _square(**over: object) -> dict[str, object]:
    segs: list[dict[str, object]] = []
    for _ in range(4):
        segs += [{"type": "straight", "length": 2.0}, {"type": "arc", "radius": 0.8, "angle_deg": 90}]
    spec: dict[str, object] = {"name": "square", "width": 0.6, "segments": segs}
    spec.update(over)
    return spec


def test_a_valid_custom_track_loads() -> None:
    track = track_from_spec(_square())
    assert track.length == pytest.approx(8 + 4 * math.pi / 2 * 0.8, abs=1e-6)
    assert len(track.turns()) == 4


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("{not json", "not valid JSON (line 1"),
        ("[1, 2]", "must be a JSON object"),
        (json.dumps(_square(name="")), "'name' must be a non-empty string"),
        (json.dumps(_square(width=-1)), "field 'width' must be > 0"),
        (json.dumps(_square(width="wide")), "field 'width' must be a finite number"),
        (json.dumps(_square(colour="red")), "unknown field(s) ['colour']"),
        (json.dumps(_square(segments=[])), "'segments' must be a non-empty list"),
        (
            json.dumps(_square(segments=[{"type": "spiral"}])),
            "segments[0]: 'type' must be 'straight' or 'arc'",
        ),
        (
            json.dumps(_square(segments=[{"type": "straight", "length": 1, "radius": 2}])),
            "segments[0]: unknown field(s) ['radius']",
        ),
        (
            json.dumps(_square(segments=[{"type": "arc", "radius": 1, "angle_deg": 360}])),
            "segments[0] must be a straight",
        ),
        (json.dumps(_square(segments=[{"type": "straight", "length": 3}])), "does not close"),
    ],
)
def test_bad_track_files_name_what_is_wrong(tmp_path: Path, content: str, needle: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(TrackError) as info:
        load_track_file(path)
    assert needle in str(info.value)
    assert str(path) in str(info.value)


def test_clockwise_tight_and_overlapping_tracks_are_refused() -> None:
    segments: list[dict[str, object]] = []
    for _ in range(4):
        segments += [{"type": "straight", "length": 2.0}, {"type": "arc", "radius": 0.8, "angle_deg": -90}]
    cw = _square(segments=segments)
    with pytest.raises(TrackError, match="counter-clockwise"):
        track_from_spec(cw)
    with pytest.raises(TrackError, match="tighter than half the width"):
        spec = _square()
        spec["segments"][1]["radius"] = 0.2  # type: ignore[index]
        track_from_spec(spec)
    # A figure that doubles back on itself within the width.
    hairpin = {
        "name": "hairpin",
        "width": 0.9,
        "segments": [
            {"type": "straight", "length": 3.0},
            {"type": "arc", "radius": 0.5, "angle_deg": 180},
            {"type": "straight", "length": 3.0},
            {"type": "arc", "radius": 0.5, "angle_deg": 180},
        ],
    }
    with pytest.raises(TrackError, match="comes within"):
        track_from_spec(hairpin)


def test_unknown_track_name_and_missing_file() -> None:
    with pytest.raises(
        TrackError, match=r"unknown track .nowhere.: the built-in tracks are duckietown25, tartu17"
    ):
        get_track("nowhere")
    with pytest.raises(TrackError, match="cannot read track file"):
        get_track("/nonexistent/track.json")


def test_an_open_loop_says_where_it_ends() -> None:
    spec = json.loads(json.dumps(TARTU17))
    spec["segments"][2]["length"] += 0.05  # the straight after turn 1 runs along +y: the end lands 5 cm left
    with pytest.raises(
        TrackError, match=r"ends 0\.050 m from the start \(x [+-]0\.000 m along .*y \+0\.050 m"
    ):
        track_from_spec(spec)


def test_a_track_larger_than_a_lab_is_refused_before_it_is_built() -> None:
    """A typo of 1e6 m once ran numpy out of memory (11 PiB for the overlap check); now a clear TrackError."""

    def oval(straight: float, radius: float) -> dict[str, object]:
        arc = {"type": "arc", "radius": radius, "angle_deg": 180}
        return {
            "name": "oval",
            "width": 0.75,
            "segments": [
                {"type": "straight", "length": straight},
                arc,
                {"type": "straight", "length": straight},
                arc,
            ],
        }

    with pytest.raises(TrackError, match="at most 100 m"):
        track_from_spec(oval(1e6, 1.0))
    with pytest.raises(TrackError, match=r"room would be 32\.7 x 22\.8 m"):
        track_from_spec(oval(10.0, 10.0))
    assert track_from_spec(oval(8.0, 3.0)).length == pytest.approx(16.0 + 6.0 * math.pi, abs=0.01)
