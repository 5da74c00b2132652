"""`drivelab sim drive` and `drivelab sim preview`, run in-process through the drivelab command."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import pytest

from drivelab.cli import main


def test_sim_drive_json(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["sim", "drive", "--laps", "2", "--speed", "expert", "--no-effects", "--variance", "none", "--json"]
    )
    captured = capsys.readouterr()
    assert code == 0
    out = json.loads(captured.out)
    assert [lap["lap"] for lap in out["laps"]] == [1, 2]
    assert 8.0 < out["lap_time_mean_s"] < 8.7
    assert out["infractions"] == 0 and out["completed"]
    loop = out["loop"]
    assert out["settings"]["speed"] == "expert" and 15.0 <= loop["frame_age_ms_p50"] <= 65.0
    # capture -> actuation: the frame's age when the loop took it (exposure and the camera's own clock)
    # plus the constant 24 ms compute
    assert loop["latency_ms_p50"] == pytest.approx(24.0 + loop["frame_age_ms_p50"], abs=0.01)
    assert "lap 1/2" in captured.err  # progress on stderr


def test_sim_drive_table_with_delay_and_hits(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", "drive", "--laps", "2", "--speed", "2.0", "--delay-ms", "150", "--no-effects", "--quiet"]
    argv += ["--variance", "none"]  # a constant 24 ms compute time
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0
    assert out.splitlines()[0].split() == ["lap", "time", "(s)", "infractions"]
    summary = out.splitlines()[-1]
    latency, age = re.search(r"latency p50 ([\d.]+) ms \(frame age ([\d.]+) ms\)", summary).groups()
    assert "infractions" in summary and float(latency) == pytest.approx(174.0 + float(age), abs=0.01)
    assert "infractions 0," not in summary  # 2 m/s with 174 ms latency: spatially far too late


def test_sim_drive_pipelined_keeps_20_hz(capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "sim",
        "drive",
        "--laps",
        "1",
        "--speed",
        "fast",
        "--delay-ms",
        "100",
        "--pipelined",
        "--no-effects",
        "--variance",
        "none",
    ]
    assert main([*argv, "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["loop"]["decision_hz"] == pytest.approx(20.0, rel=0.02)
    assert out["loop"]["latency_ms_p50"] == pytest.approx(124.0 + out["loop"]["frame_age_ms_p50"], abs=2.0)
    assert out["settings"]["pipelined"] is True


def test_sim_drive_variance_flag(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", "drive", "--laps", "1", "--speed", "expert", "--no-effects", "--json", "--quiet"]
    assert main([*argv, "--variance", "compute"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"]["variance"] == "compute"
    assert out["loop"]["latency_ms_p50"] != 24.0  # compute times drawn around the nominal 24 ms
    compute = out["loop"]["latency_ms_p50"] - out["loop"]["frame_age_ms_p50"]
    assert abs(compute - 24.0) < 3.0  # the lognormal's median is 23.4 ms
    assert main([*argv, "--variance", "weather"]) == 2
    assert "variance must be all, none or a comma-separated list" in capsys.readouterr().err


def test_bad_arguments_give_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "drive", "--speed", "warp"]) == 2
    assert "speed must be slow, fast, expert or a number" in capsys.readouterr().err
    bad = tmp_path / "t.json"
    bad.write_text('{"name": "x", "width": 0.7}')
    assert main(["sim", "drive", "--track", str(bad)]) == 2
    assert "'segments' must be a non-empty list" in capsys.readouterr().err
    assert main(["sim", "drive", "--laps", "0"]) == 2


def test_sim_preview_writes_pictures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", "preview", "--out", str(tmp_path), "--laps", "1", "--speed", "expert", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    sheet = cv2.imread(out["frames_png"])
    path = cv2.imread(out["path_png"])
    assert sheet is not None and sheet.shape[1] > 6 * 320
    assert path is not None and path.shape[0] > 400 and path.shape[1] > 400
    assert out["infractions"] == 0


def test_cli_module_and_package_import_no_numpy_or_opencv() -> None:
    import subprocess
    import sys

    code = "import sys, drivelab.sim.cli; print(sorted(m for m in ('numpy', 'cv2') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_package_exports_resolve() -> None:
    import drivelab.sim as sim

    for name in sim.__all__:
        assert getattr(sim, name) is not None
    with pytest.raises(AttributeError):
        _ = sim.NoSuchThing  # type: ignore[attr-defined]
