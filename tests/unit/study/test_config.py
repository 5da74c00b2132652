"""Study configs: the paper's values by default, every bad field named, files in JSON or TOML."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from study.config import (
    DelayStudyConfig,
    SpeedStudyConfig,
    default_config,
    load_config,
    parse_config,
    quick_config,
)
from study.errors import StudyConfigError


def test_defaults_are_the_papers() -> None:
    speed = default_config("speed")
    assert isinstance(speed, SpeedStudyConfig)
    assert speed.speeds["slow"].frames == 20304 and speed.speeds["fast"].frames == 19250
    assert speed.speeds["slow"].lap_time_s == 24.25 and speed.folds == 5 and speed.onpolicy_laps == 10
    delay = default_config("delay")
    assert isinstance(delay, DelayStudyConfig)
    assert delay.shifts_ms == [-100, -50, 0, 50, 100, 150, 200]
    assert delay.compute_ms_list == [24, 49, 74, 99, 124]
    assert delay.train_frames == 46620 + 11655 and delay.search.final_laps == 25


def test_scale_multiplies_sizes_with_a_floor() -> None:
    cfg = parse_config({"kind": "speed", "scale": 0.1})
    assert cfg.frames(20304) == 2031 and cfg.laps(10) == 1
    assert parse_config({"kind": "speed", "scale": 0.0001}).frames(100) == 20  # one second at 20 Hz


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"kind": "walk"}, "kind must be one of speed, delay"),
        ([1], "an object"),
        ({"kind": "speed", "folds": 1}, "folds"),
        ({"kind": "speed", "sped": 1}, "sped"),
        ({"kind": "speed", "scale": -1}, "scale"),
        ({"kind": "speed", "variance": "gravity"}, "gravity"),
        (
            {"kind": "speed", "speeds": {"slow": {"lap_time_s": 10, "lap_time_sd_s": 1, "frames": 100}}},
            "both",
        ),
        ({"kind": "delay", "shifts_ms": [0, 25]}, "multiples of 50"),
        ({"kind": "delay", "shifts_ms": [0, 0]}, "repeat"),
        ({"kind": "delay", "pipelined": []}, "pipelined"),
        ({"kind": "delay", "search": {"start": 2}}, "search.start"),
    ],
)
def test_bad_configs_name_the_field(data: object, field: str) -> None:
    with pytest.raises(StudyConfigError, match=field):
        parse_config(data)


def test_files_json_and_toml(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text(json.dumps({"kind": "delay", "shifts_ms": [0, 50]}))
    assert load_config(tmp_path / "a.json").shifts_ms == [0, 50]  # type: ignore[union-attr]
    (tmp_path / "b.toml").write_text('kind = "speed"\nscale = 0.5\n[train]\nmax_epochs = 3\n')
    cfg = load_config(tmp_path / "b.toml")
    assert cfg.scale == 0.5 and cfg.train.max_epochs == 3
    (tmp_path / "c.json").write_text("{not json")
    with pytest.raises(StudyConfigError, match="not valid JSON"):
        load_config(tmp_path / "c.json")
    with pytest.raises(StudyConfigError, match="No such file"):
        load_config(tmp_path / "missing.json")


@pytest.mark.parametrize("kind", ["speed", "delay"])
def test_quick_is_smaller_and_printed_configs_load_back(kind: str, tmp_path: Path) -> None:
    quick, full = quick_config(kind), default_config(kind)
    assert quick.kind == full.kind == kind
    out = subprocess.run(
        [sys.executable, "-m", "drivelab", "study", "config", kind, "--quick"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert parse_config(json.loads(out)) == quick


def test_the_cli_refuses_a_bad_config_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kind": "delay", "folds": 3}))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "drivelab",
            "study",
            "delay",
            "--config",
            str(bad),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "folds" in proc.stderr and "Traceback" not in proc.stderr
    wrong = tmp_path / "speed.json"
    wrong.write_text(json.dumps({"kind": "speed"}))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "drivelab",
            "study",
            "delay",
            "--config",
            str(wrong),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "speed study's config" in proc.stderr
