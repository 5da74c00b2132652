"""Headless recording (drivelab/sim/record.py): a real session on disk, read back with SessionReader."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivelab.core import recording
from drivelab.core.events import EventKind, EventSource
from drivelab.core.recording import SessionLabels
from drivelab.sim import SimConfig
from drivelab.sim.errors import RecordError
from drivelab.sim.record import STAGING_PREFIX, RecordPlan, load_model, record_session
from tests.unit.car.onnx_models import artifact_zip, card_for, mean_model


def test_two_laps_of_the_teacher_make_an_ordinary_session(tmp_path: Path) -> None:
    labels = SessionLabels(name="two fast laps", tags=("fast", "unit"), speed_label="fast")
    result = record_session(tmp_path, RecordPlan(laps=2), speed="expert", labels=labels, settings={"flag": 1})
    assert result.completed and len(result.lap_times_s) == 2 and result.path == tmp_path / result.session_id
    assert [p.name for p in tmp_path.iterdir()] == [result.session_id]  # no .rec- folder left behind
    with recording.SessionReader(result.path) as r:
        assert len(r) == result.frames > 150  # ~8.3 s laps at 20 Hz
        assert not r.damaged and not r.torn
        t = r.telemetry()
        meta = r.meta
        events = r.events()
        jpegs = [r.jpeg(i) for i in (0, len(r) // 2, len(r) - 1)]
        first = r.record(0, with_jpeg=False)
    # every frame as the live car sends it: teacher mode, its steering as the label, the applied command
    assert set(t["mode"]) == {"teacher"}
    np.testing.assert_array_equal(t["label"], t["steering"])
    np.testing.assert_array_equal(t["pilot_steering"], t["steering"])
    np.testing.assert_array_equal(t["seq"], np.arange(1, len(t["seq"]) + 1))
    np.testing.assert_allclose(np.diff(t["capture_time"]), 0.05, rtol=1e-3)  # 20 Hz on the camera's clock
    # no delay: the latency is the frame's age (recorded per frame) plus the compute time, drawn per frame
    # with the paper's spread (mean 24 ms)
    assert np.all((t["frame_age_ms"] >= 0.0) & (t["frame_age_ms"] <= 70.0))
    compute = t["latency_ms"] - t["frame_age_ms"]
    assert abs(float(np.mean(compute)) - 24.0) < 1.5 and float(np.std(compute)) > 2.0
    assert np.all(np.isfinite(t["speed"])) and np.all(t["battery_v"] > 6.0)
    assert np.all(np.isfinite(t["pose_x"])) and t["speed"].max() > 1.5
    np.testing.assert_allclose(t["wall_time"] - t["capture_time"], meta.created_at, atol=1e-3)
    assert len(set(t["segment"])) == 1 and first.segment == t["segment"][0]
    for jpeg in jpegs:
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None and image.shape == (120, 160, 3)
    # the simulator's laps as session events, numbered as a car's link numbers them
    laps = [e for e in events if e.kind == EventKind.LAP]
    assert [e.lap for e in laps] == [1, 2] and all(e.source == EventSource.SIM for e in laps)
    assert [e.eseq for e in events] == list(range(1, len(events) + 1)) == list(range(1, result.events + 1))
    assert all(e.segment == first.segment for e in events)
    assert [round(e.lap_time_s or 0, 3) for e in laps] == [round(x, 3) for x in result.lap_times_s]
    assert all(1 <= (e.seq or 0) <= len(t["seq"]) for e in laps)
    # the metadata: the settings in force and the operator's labels
    assert (meta.source, meta.mode, meta.car_id, meta.track) == ("sim", "teacher", "sim-record", "tartu17")
    assert meta.teacher_speed_m_s == pytest.approx(2.2) and meta.pipelined is False
    assert (meta.name, meta.tags, meta.speed_label) == ("two fast laps", ("fast", "unit"), "fast")
    assert meta.provenance["settings"] == {"flag": 1} and meta.throttle is None
    lab = meta.provenance["lab"]  # the lab's variance: the switches and what this world drew
    assert (lab["variance"], lab["seed"]) == ("all", 0)
    assert abs(lab["start_pose"]["across_m"]) <= 0.03 and 0.5 <= lab["servo"]["backlash_deg"] <= 2.0
    assert lab["friction"]["patches"] and lab["compute"]["seed"] > 0
    out = result.to_dict()
    assert out["frames"] == result.frames and out["laps"] == 2 and out["frames_per_s"] > 0
    assert out["realtime_factor"] == pytest.approx(result.sim_time_s / result.wall_time_s, rel=0.01)
    json.dumps(out)


def test_a_time_plan_records_exactly_its_frames(tmp_path: Path) -> None:
    config = SimConfig(seed=3).with_effects(False)
    result = record_session(tmp_path, RecordPlan(seconds=2.0, sync_every=7), config=config, session_id="t-1")
    assert result.completed and result.frames == 40 and result.session_id == "t-1"
    with recording.SessionReader(tmp_path / "t-1") as r:
        assert len(r) == 40


def test_a_stop_keeps_the_frames_so_far_as_a_session(tmp_path: Path) -> None:
    stop = threading.Event()
    seen: list[int] = []

    def progress(p: object) -> None:
        seen.append(p.frames)  # type: ignore[attr-defined]
        if p.frames >= 100:  # type: ignore[attr-defined]
            stop.set()

    result = record_session(tmp_path, RecordPlan(laps=5), stop=stop, on_progress=progress, progress_every=50)
    assert not result.completed and 100 <= result.frames <= 101 and seen[:2] == [50, 100]
    with recording.SessionReader(result.path) as r:
        assert len(r) == result.frames


def test_a_model_steers_in_pilot_steering_and_the_teacher_labels(tmp_path: Path) -> None:
    model = mean_model("NHWC", 1, 120, 160)
    artifact = tmp_path / "model.zip"
    artifact.write_bytes(artifact_zip(model, card_for(model, model_id="m-mean")))
    result = record_session(
        tmp_path / "sessions",
        RecordPlan(seconds=1.0, mode="pilot_steering", throttle=0.25),
        model=load_model(artifact),
    )
    with recording.SessionReader(result.path) as r:
        t = r.telemetry()
        meta = r.meta
    assert set(t["mode"]) == {"pilot_steering"} and (meta.mode, meta.model_id) == ("pilot_steering", "m-mean")
    np.testing.assert_allclose(t["throttle"], 0.25)
    assert meta.throttle == 0.25 and meta.teacher_speed_m_s is None
    # the model's steering (the mean brightness, ~0.3-0.6) drives; the label is the teacher's own
    assert np.all(t["steering"] > 0.2) and not np.allclose(t["label"], t["steering"], atol=0.05)
    assert np.all(np.isfinite(t["label"]))


@pytest.mark.parametrize(
    ("plan", "match"),
    [
        (dict(laps=1, seconds=1.0), "exactly one"),
        ({}, "exactly one"),
        (dict(laps=0), "laps"),
        (dict(laps=True), "laps"),
        (dict(seconds=math.nan), "seconds"),
        (dict(seconds=0.0), "seconds"),
        (dict(laps=1, jpeg_quality=0), "jpeg_quality"),
        (dict(laps=1, mode="user"), "mode"),
        (dict(laps=1, throttle=2.0), "throttle"),
        (dict(laps=1, car_id="../x"), "car id"),
        (dict(laps=1, sync_every=0), "sync_every"),
    ],
)
def test_bad_plans_are_refused(plan: dict[str, object], match: str) -> None:
    with pytest.raises(RecordError, match=match):
        RecordPlan(**plan)  # type: ignore[arg-type]


def test_refusals_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match="needs a model"):
        record_session(tmp_path, RecordPlan(laps=1, mode="pilot"))
    with pytest.raises(RecordError, match="session id"):
        record_session(tmp_path, RecordPlan(laps=1), session_id="a/b")
    with pytest.raises(ValueError, match="speed label"):
        SessionLabels(speed_label="Fast")
    with pytest.raises(ValueError, match="tag"):
        SessionLabels(tags=("slow", "slow"))
    (tmp_path / "taken").mkdir()
    with pytest.raises(RecordError, match="already exists"):
        record_session(tmp_path, RecordPlan(laps=1), session_id="taken")
    assert [p.name for p in tmp_path.iterdir()] == ["taken"]
    with pytest.raises(RecordError, match="cannot use model artifact"):
        load_model(tmp_path / "taken")


def test_a_failed_write_is_an_error_and_no_session_appears(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(self: recording.SessionWriter) -> int:
        raise OSError(28, "No space left on device")

    real_sync = recording.SessionWriter.sync
    syncs = 0

    def full_at_the_third_batch(self: recording.SessionWriter) -> int:
        nonlocal syncs
        syncs += 1
        if syncs >= 3:
            return disk_full(self)
        return real_sync(self)

    monkeypatch.setattr(recording.SessionWriter, "sync", full_at_the_third_batch)
    with pytest.raises(RecordError, match="No space left") as failed:
        record_session(tmp_path, RecordPlan(laps=3, sync_every=10), session_id="full")
    assert [p.name for p in tmp_path.iterdir()] == [f"{STAGING_PREFIX}full"]  # reported, never a session
    # It says how many frames reached the disk, and that is what a reader finds.
    assert "after 30 frames:" in str(failed.value) and "the 20 frames made durable" in str(failed.value)
    monkeypatch.setattr(recording.SessionWriter, "sync", real_sync)
    with recording.SessionReader(tmp_path / f"{STAGING_PREFIX}full") as r:
        assert len(r) >= 20
