"""A small simulator session recorded through the real recording writer trains through the normal dataset path
(read back with drivelab.core.recording.SessionReader), and the artifact drives the car's ONNX pilot."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from car_agent.drive import DriveLoop, StepRecord
from car_agent.pilots.onnx import load_model_dir
from drivelab.core.recording import SessionMeta, SessionReader, SessionWriter
from drivelab.sim import make_sim
from tests.recording_helpers import append_frame
from trainer.errors import EvaluationError
from trainer.evaluation import load_group
from trainer.runs import RunSpec, train_run
from trainer.splits import SplitConfig
from trainer.training import TrainConfig

FRAMES = 200


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """200 frames of the teacher driving the simulated car (virtual time), recorded as a session."""
    path = tmp_path_factory.mktemp("sim") / "session"
    car = make_sim(speed="fast")
    meta = SessionMeta(
        session_id="sim-200", car_id="sim-1", created_at=time.time(), source="sim", mode="teacher"
    )
    with SessionWriter.create(path, meta) as writer:

        def record(step: StepRecord) -> None:
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(step.obs.image, cv2.COLOR_RGB2BGR))
            assert ok
            append_frame(
                writer,
                segment="boot-1",
                seq=step.obs.seq,
                capture_time=step.obs.capture_time,
                wall_time=meta.created_at + step.obs.capture_time,
                steering=step.applied.steering,
                throttle=step.applied.throttle,
                mode="teacher",
                jpeg=jpeg.tobytes(),
                label=step.pilot_command.steering,
                speed=step.obs.speed,
            )

        DriveLoop(car.backend, car.teacher, car.clock, sinks=[record]).run(max_frames=FRAMES)
        writer.sync()
    with SessionReader(path) as reader:
        assert len(reader) == FRAMES
    return path


def _spec(session: Path, split: SplitConfig) -> RunSpec:
    train = TrainConfig(max_epochs=2, batch_size=32, threads=2)
    return RunSpec(data=(str(session),), split=split, train=train, label_field="label", speed="fast")


@pytest.mark.slow
def test_a_recorded_sim_session_trains_and_its_model_drives_the_pilot(
    sim_session: Path, tmp_path: Path
) -> None:
    card = train_run(_spec(sim_session, SplitConfig(kind="blocks", fold=4)), tmp_path / "run", progress=False)
    assert card["data"]["stats"]["samples"] == FRAMES and card["split"]["val_samples"] > 0
    assert card["training_data_ids"] and len(card["curves"]["val_loss"]) == 2
    assert card["metrics"]["val_mae"] is not None and card["metrics"]["onnx_max_abs_diff"] <= 1e-4
    pilot = load_model_dir(tmp_path / "run")
    car = make_sim()
    cmd = pilot(car.backend.read())
    assert np.isfinite(cmd.steering) and pilot.model_id == card["model_id"]


@pytest.mark.slow
def test_split_all_trains_on_every_sample_without_validation(sim_session: Path, tmp_path: Path) -> None:
    card = train_run(_spec(sim_session, SplitConfig(kind="all")), tmp_path / "all" / "run", progress=False)
    split, metrics = card["split"], card["metrics"]
    assert split["kind"] == "all" and split["train_samples"] == FRAMES and split["val_samples"] == 0
    assert metrics["val_mae"] is None and metrics["best_val_loss"] is None and metrics["epochs_run"] == 2
    assert (
        metrics["best_epoch"] == 2
        and not metrics["stopped_early"]
        and metrics["validation"].startswith("none")
    )
    assert card["curves"]["val_loss"] == [None, None]
    with pytest.raises(EvaluationError, match="split all"):
        load_group(tmp_path / "all" / "run")
