"""The same study config on the local executor and on a local Ray instance gives identical tables.

A real (tiny) delay study: the simulator's expert records the data, models are trained per label shift and
each searched for its fastest safe lap, all twice: in local worker processes, and as Ray tasks whose files
travel through Ray's object store. Every table of the two reports must match row for row, exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from study.config import DelayStudyConfig, SearchSettings, TrainSettings
from study.executors import LocalExecutor
from study.ray_executor import RayExecutor
from study.run import run_study

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def tiny_delay_config() -> DelayStudyConfig:
    """Two label shifts, one compute time, one mode, a few hundred frames, one lap per search step."""
    return DelayStudyConfig(
        train_frames=400,
        test_frames=200,
        shifts_ms=[0, 100],
        compute_ms_list=[24.0],
        pipelined=[False],
        search=SearchSettings(start=0.5, step=0.1, limit=0.7, laps_per_step=1, final_laps=1),
        train=TrainSettings(max_epochs=2, patience=1, device="cpu"),
        threads=1,
    )


def tables(report_dir: Path) -> dict[str, dict]:
    return {
        p.name: json.loads(p.read_text(encoding="utf-8"))
        for p in sorted((report_dir / "tables").glob("*.json"))
    }


def test_local_and_ray_executors_give_identical_tables(tmp_path: Path) -> None:
    cfg = tiny_delay_config()
    local = LocalExecutor(2)
    try:
        a = run_study(cfg, tmp_path / "local", local, bars=False)
    finally:
        local.close()
    ray_ex = RayExecutor("local", 2)
    try:
        assert ray_ex.workers == 2
        b = run_study(cfg, tmp_path / "ray", ray_ex, bars=False)
    finally:
        ray_ex.close()
    assert a.stats.computed == b.stats.computed > 0 and a.stats.cached == b.stats.cached == 0
    assert b.stats.failed == 0
    ta, tb = tables(a.report_path.parent), tables(b.report_path.parent)
    ours = [name for name in ta if ".paper." not in name]
    assert ours and sum(len(ta[n]["rows"]) for n in ours) > 0  # there is something to compare
    assert sorted(ta) == sorted(tb)
    for name in ta:
        assert ta[name]["columns"] == tb[name]["columns"], name
        assert ta[name]["rows"] == tb[name]["rows"], name
    assert [f.to_json() for f in a.report.findings] == [f.to_json() for f in b.report.findings]
    assert "ray" in b.report.data["executor"] and "local" in a.report.data["executor"]
