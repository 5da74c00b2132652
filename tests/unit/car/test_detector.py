"""The start-line detector alone: calibration on rendered frames, lighting, hysteresis, refractory period."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from car_agent.detector import (
    SIM_CALIBRATION,
    DetectedLap,
    DetectorError,
    LapDetector,
    LapDetectorConfig,
    load_detector_config,
    main,
)
from drivelab.sim import CameraParams, LabVariance, SimBackend, SimConfig, Simulator, get_track

FLOOR = np.array([122.0, 117.0, 108.0], np.float32)
TAPE = np.array([28.0, 94.0, 196.0], np.float32)
CAL_ROWS = np.array([r for r, _ in SIM_CALIBRATION])
CAL_M = np.array([m for _, m in SIM_CALIBRATION])
HZ = 20.0


def edge_row_of(distance_m: float) -> float:
    """Image row of a far edge `distance_m` ahead, by the default calibration (extrapolated at both ends)."""
    for i, j in ((-1, -2), (0, 1)):
        if (distance_m - CAL_M[i]) * (CAL_M[i] - CAL_M[j]) > 0:  # beyond this end of the table
            slope = (CAL_ROWS[i] - CAL_ROWS[j]) / (CAL_M[i] - CAL_M[j])
            return float(CAL_ROWS[i] + (distance_m - CAL_M[i]) * slope)
    return float(np.interp(distance_m, CAL_M[::-1], CAL_ROWS[::-1]))


def synthetic_frame(distance_m: float | None, rng: np.random.Generator, *, rows: float = 14.0) -> np.ndarray:
    """A grey floor with a band of tape whose far edge is `distance_m` ahead (None: no tape), plus noise."""
    img = np.empty((120, 160, 3), np.float32)
    img[:] = FLOOR
    if distance_m is not None:
        top = edge_row_of(distance_m)
        r = np.arange(120, dtype=np.float32)
        frac = np.clip(np.minimum(r + 0.5, top + rows) - np.maximum(r - 0.5, top), 0.0, 1.0)  # pixel rows
        img = img * (1 - frac)[:, None, None] + TAPE * frac[:, None, None]
    img += rng.normal(0.0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def drive(
    detector: LapDetector, distances: list[float | None], *, t0: float = 0.0, seq0: int = 1
) -> list[DetectedLap]:
    rng = np.random.default_rng(0)
    laps = []
    for k, d in enumerate(distances):
        lap = detector.update(synthetic_frame(d, rng), t0 + k / HZ, seq0 + k)
        if lap is not None:
            laps.append(lap)
    return laps


def approach(speed: float, *, start: float = 0.7, frames: int = 40) -> list[float | None]:
    """Far-edge distances of a tape approached at `speed` m/s, 20 Hz (None once it is out of view)."""
    out: list[float | None] = []
    for k in range(frames):
        d = start - speed * k / HZ
        out.append(d if d > 0.12 else None)  # far from the camera's view by then
    return out


# ---- calibration and the frame measurement ---------------------------------------------------------------


def _sim_frame(distance_m: float, *, effects: bool, lateral: float = 0.0) -> np.ndarray:
    """The simulated camera with the tape's far edge `distance_m` ahead of the car's body centre."""
    cam = (
        CameraParams() if effects else replace(CameraParams(), noise=False, motion_blur=False, lighting=False)
    )
    track = get_track("tartu17")
    half_tape = track.tape.width / 2
    # no lab variance: the car stands exactly where the test puts it (no hand-placed start offset)
    config = SimConfig(
        start_progress=track.length - distance_m + half_tape, camera=cam, variance=LabVariance.none()
    )
    sim = Simulator(config)
    if lateral:
        sim.car.place(sim.car.x, sim.car.y + lateral, sim.car.yaw)  # the start straight runs along +x
    return SimBackend(sim).read().image


@pytest.mark.parametrize("effects", [False, True])
def test_default_calibration_reads_the_simulated_tape_distance(effects: bool) -> None:
    """Redo the lab's calibration on the simulated car: the tape at known distances reads back within 4 mm."""
    det = LapDetector()
    errors = []
    for d in np.arange(0.50, 0.175, -0.025):
        s = det.sight(_sim_frame(float(d), effects=effects))
        assert s.present and s.distance_m is not None, d
        errors.append(s.distance_m - d)
    assert np.abs(errors).max() < 0.004, np.round(errors, 4)
    # Off the centreline (the teacher weaves by a few cm) the reading moves by well under a centimetre.
    for lateral in (-0.1, 0.1):
        s = det.sight(_sim_frame(0.3, effects=False, lateral=lateral))
        assert s.distance_m is not None and abs(s.distance_m - 0.3) < 0.008


def test_no_tape_no_sighting_on_the_rest_of_the_track() -> None:
    det = LapDetector()
    for progress in np.arange(0.5, 16.0, 0.5):  # the rest of the lap: edge tape, dashes, corners, walls
        sim = Simulator(SimConfig(start_progress=float(progress)))
        assert not det.sight(SimBackend(sim).read().image).present, progress


def test_lighting_gain_and_colour_cast_do_not_move_the_far_edge() -> None:
    img = _sim_frame(0.3, effects=True).astype(np.float32)
    det = LapDetector()
    base = det.sight(img.astype(np.uint8)).edge_row
    assert base is not None
    for gain in ([0.55, 0.55, 0.55], [1.35, 1.35, 1.35], [1.25, 1.0, 0.75], [0.8, 1.0, 1.3]):
        lit = np.clip(img * np.array(gain, np.float32), 0, 255).astype(np.uint8)
        got = det.sight(lit).edge_row
        assert got is not None and abs(got - base) < 0.5, (gain, got, base)


def test_other_frame_sizes_scale_the_region_and_the_calibration() -> None:
    import cv2

    img = _sim_frame(0.3, effects=False)
    big = cv2.resize(img, (320, 240), interpolation=cv2.INTER_LINEAR)
    s = LapDetector().sight(big)
    assert s.distance_m is not None and abs(s.distance_m - 0.3) < 0.006


# ---- the crossing decision -------------------------------------------------------------------------------


@pytest.mark.parametrize("speed", [0.4, 1.0, 2.5])
def test_one_lap_at_the_frame_the_reference_point_reaches_the_tape(speed: float) -> None:
    det = LapDetector()
    laps = drive(det, approach(speed))
    assert len(laps) == 1
    cross = (0.7 - 0.025) / speed  # far edge half a tape width ahead: the reference point is on its middle
    lap = laps[0]
    assert lap.lap == 1 and lap.lap_time_s is None
    assert lap.time == pytest.approx(cross, abs=0.006)
    assert lap.seq == 1 + int(cross * HZ)  # the last frame captured before the crossing
    assert lap.speed_m_s == pytest.approx(speed, rel=0.03)


def test_a_tape_seen_in_one_frame_only_is_no_lap() -> None:
    """Hysteresis on entry: a flash of tape colour (a shoe, a reflection) needs enter_frames sightings."""
    det = LapDetector()
    frames: list[float | None] = [None] * 5 + [0.3] + [None] * 10
    assert drive(det, frames) == []


def test_a_tape_lost_before_the_bottom_is_no_lap() -> None:
    """Gone in mid-image (occluded, or the car turned away) is not a crossing, and is forgotten."""
    det = LapDetector()
    frames = approach(1.0)[:6] + [None] * 10  # 0.70 .. 0.45 m, then nothing
    assert drive(det, frames) == []
    assert det.phase == "idle"


def test_backing_away_from_the_tape_is_no_lap() -> None:
    det = LapDetector()
    frames = list(reversed([d for d in approach(0.8) if d is not None])) + [None] * 10  # tape moves up
    assert drive(det, frames) == []


def test_refractory_period_gives_one_lap_per_crossing() -> None:
    cfg = LapDetectorConfig(refractory_s=3.0)
    det = LapDetector(cfg)
    one = approach(1.0, frames=30)
    # A second tape-like sighting 1.5 s after the crossing (within the refractory period) is ignored ...
    laps = drive(det, one + one)
    assert [lap.lap for lap in laps] == [1]
    # ... and one after it counts, with the lap time between the two crossings.
    laps += drive(det, one, t0=4.0, seq0=200)
    assert [lap.lap for lap in laps] == [1, 2]
    assert laps[1].lap_time_s == pytest.approx(laps[1].time - laps[0].time)
    assert laps[1].time == pytest.approx(4.0 + 0.675, abs=0.006)


def test_a_car_that_stops_short_of_the_line_counts_only_when_it_crosses() -> None:
    det = LapDetector()
    rng = np.random.default_rng(1)
    laps = []
    path = [0.6 - 0.05 * k for k in range(8)] + [0.25] * 30 + [0.25 - 0.05 * k for k in range(1, 6)]
    frames: list[float | None] = [*path, *[None] * 10]
    for k, d in enumerate(frames):
        lap = det.update(synthetic_frame(d if d is None or d > 0.12 else None, rng), k / HZ, k + 1)
        if lap:
            laps.append(lap)
    assert len(laps) == 1
    # It drives on from 0.25 m after frame 37 (t = 1.85 s) at 1 m/s: the tape's middle at t = 2.075 s.
    assert laps[0].time == pytest.approx(1.85 + 0.225, abs=0.01)
    assert laps[0].seq == 42  # captured at 2.05 s


def test_red_tape_with_a_hue_range_that_wraps() -> None:
    rng = np.random.default_rng(2)
    red = np.array([200.0, 30.0, 40.0], np.float32)
    cfg = LapDetectorConfig(hue=(170, 8))
    det = LapDetector(cfg)
    for d in (0.4, 0.3):
        img = synthetic_frame(d, rng).astype(np.float32)
        blue = img[..., 2] - img[..., 0] > 60
        img[blue] = red
        s = det.sight(img.astype(np.uint8))
        assert s.distance_m is not None and abs(s.distance_m - d) < 0.01
    assert not LapDetector().sight(img.astype(np.uint8)).present  # the blue default does not see red


# ---- settings --------------------------------------------------------------------------------------------


def test_settings_file_errors_name_the_file_and_the_field(tmp_path: Path) -> None:
    good = tmp_path / "lap.toml"
    good.write_text(
        "[lap_detector]\nhue = [0, 10]\ncalibration = [[60, 0.5], [110, 0.2]]\nrefractory_s = 2.0\n"
    )
    cfg = load_detector_config(good)
    assert cfg.hue == (0, 10) and cfg.calibration == ((60, 0.5), (110, 0.2)) and cfg.refractory_s == 2.0
    cases = {
        "hue = [0, 200]\n": "hue.1",
        "roi_rows = [100, 50]\n": "roi_rows must satisfy",
        "calibration = [[60, 0.2], [110, 0.5]]\n": "metres must decrease",
        "colour = 'blue'\n": "colour",
        "hue = \n": "not valid TOML",
    }
    for text, expected in cases.items():
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(DetectorError) as err:
            load_detector_config(bad)
        assert str(bad) in str(err.value) and expected in str(err.value), str(err.value)
    with pytest.raises(DetectorError, match="cannot read"):
        load_detector_config(tmp_path / "missing.toml")


def test_calibration_helper_prints_the_tape_colour_and_row(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2

    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), cv2.cvtColor(_sim_frame(0.3, effects=False), cv2.COLOR_RGB2BGR))
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "HSV median of tape pixels: (10" in out and "far edge at row" in out and "-> 0.30" in out


def test_the_detector_imports_no_simulator_and_nothing_heavy() -> None:
    code = (
        "import sys\nimport car_agent.detector\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'fastapi', 'rerun', 'server', 'trainer') or m.startswith('drivelab.sim'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_drivelab_car_refuses_a_bad_detector_file_before_it_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from drivelab.cli import main as drivelab_main

    bad = tmp_path / "lap.toml"
    bad.write_text("[lap_detector]\nrefractory_s = -1\n")
    argv = ["car", "--server", "http://127.0.0.1:9", "--token", "t", "--lap-detector-config", str(bad)]
    assert drivelab_main(argv) == 2
    err = capsys.readouterr().err
    assert "lap detector" in err and str(bad) in err and "refractory_s" in err


def test_the_settings_file_in_the_docs_is_the_defaults() -> None:
    import tomllib

    doc = (Path(__file__).resolve().parents[3] / "docs" / "lap-detector.md").read_text()
    block = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    assert LapDetectorConfig.model_validate(tomllib.loads(block)["lap_detector"]) == LapDetectorConfig()


def test_drivelab_car_flags_build_the_detector(tmp_path: Path) -> None:
    from car_agent.cli import _lap_detector
    from drivelab.cli import build_parser

    base = ["car", "--server", "http://127.0.0.1:9", "--token", "t"]
    assert _lap_detector(build_parser().parse_args(base), True) is None
    det = _lap_detector(build_parser().parse_args([*base, "--lap-detector"]), True)
    assert isinstance(det, LapDetector) and det.config == LapDetectorConfig()
    cfg = tmp_path / "lap.toml"
    cfg.write_text("hue = [170, 8]\nrefractory_s = 5\n")
    det = _lap_detector(build_parser().parse_args([*base, "--lap-detector-config", str(cfg)]), False)
    assert isinstance(det, LapDetector) and det.config.hue == (170, 8) and det.config.refractory_s == 5
