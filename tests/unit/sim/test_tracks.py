"""The built-in tracks: each passes the track checks, fits a room, and the expert teacher laps it cleanly."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivelab.core.types import Observation
from drivelab.sim import SimConfig, Simulator, Teacher, TrackError, get_track
from drivelab.sim.tracks import BUILTIN_TRACKS, DUCKIETOWN_TILE

BLANK = np.zeros((1, 1, 3), np.uint8)
ROOM_M = (10.5, 9.0)  # the largest room a built-in may need (walls included): a lab's room, not a hall


@pytest.mark.parametrize("name", sorted(BUILTIN_TRACKS))
def test_every_builtin_passes_the_checks_and_fits_a_room(name: str) -> None:
    track = get_track(name)  # built: closes within 2 cm at +360 deg, no part within the width + 15 cm
    assert track.name == name and BUILTIN_TRACKS[name]["description"]
    area = 0.5 * np.sum(track.x * np.roll(track.y, -1) - np.roll(track.x, -1) * track.y)
    assert area > 0  # counter-clockwise
    signed = sum(t.angle_deg if t.direction == "left" else -t.angle_deg for t in track.turns())
    assert signed == pytest.approx(360.0)
    r = track.room
    long_side, short_side = sorted((r.xmax - r.xmin, r.ymax - r.ymin), reverse=True)
    assert long_side <= ROOM_M[0] and short_side <= ROOM_M[1]
    assert r.xmin < track.x.min() - track.width / 2 and r.ymax > track.y.max() + track.width / 2
    assert track.min_radius >= 0.7  # the paper's car turns on a circle under 1.4 m across: leave it margin
    assert track.segments[0].kind == "straight"  # the start line lies on a straight


def test_duckietown25_is_the_loop_empty_tile_grid_at_1_5_m() -> None:
    track = get_track("duckietown25")
    tiles_straight, tiles_curve = 12, 6  # loop_empty.yaml: 12 straight tiles, 6 curve tiles
    quarter = math.pi / 2 * DUCKIETOWN_TILE / 2
    assert track.length == pytest.approx(tiles_straight * DUCKIETOWN_TILE + tiles_curve * quarter, abs=1e-9)
    assert track.length == pytest.approx(25.07, abs=0.01) and track.width == 0.75
    turns = track.turns()
    assert [t.direction for t in turns] == ["left", "left", "left", "right", "left", "left"]
    assert all(t.angle_deg == pytest.approx(90.0) and t.min_radius == 0.75 for t in turns)
    assert turns[2].end_s == pytest.approx(turns[3].start_s)  # the S-bend: right at once after a left
    # the tile grid: centreline 5 x 4 tiles between the outer straights' centres, the start mid-straight
    assert (track.x.max() - track.x.min(), track.y.max() - track.y.min()) == pytest.approx(
        (5 * DUCKIETOWN_TILE, 4 * DUCKIETOWN_TILE), abs=1e-3
    )
    # the start line in the middle of the four-tile straight, the longest
    assert track.segments[0].length == track.segments[-1].length == 2 * DUCKIETOWN_TILE
    assert track.segments[0].length * 2 > track.longest_straight()


@pytest.mark.parametrize("name", sorted(BUILTIN_TRACKS))
def test_the_expert_teacher_laps_every_builtin_cleanly(name: str) -> None:
    sim = Simulator(SimConfig(track=name))
    teacher = Teacher(sim, "expert")
    seq = 0
    while len(sim.laps) < 3 and sim.time < 90.0:
        seq += 1
        sim.actuate(teacher(Observation(BLANK, sim.time, seq)))
        sim.step(0.05)
    assert len(sim.laps) == 3 and sim.infractions == 0
    flying = [lap.lap_time for lap in sim.laps[1:]]
    speed = sim.track.length / float(np.mean(flying))
    assert 1.5 < speed < 2.6  # m/s: the expert's pace (capped at 2.2 m/s, slower in the turns)


def test_an_unknown_track_lists_the_builtins() -> None:
    with pytest.raises(TrackError) as info:
        get_track("nowhere")
    assert all(name in str(info.value) for name in BUILTIN_TRACKS) and "docs/tracks.md" in str(info.value)
