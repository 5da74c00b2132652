"""The ONNX pilot follows the model card: crop, resize, scaling, frame history, checks at load."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator

import numpy as np
import pytest

from car_agent.pilots.onnx import ModelLoadError, build_pilot, load_model_dir, load_model_from_url
from drivelab.core import wire
from drivelab.core.types import STOP, Observation
from tests.unit.car.onnx_models import ArtifactServer, artifact_zip, card_for, mean_model


def obs(img: np.ndarray, seq: int) -> Observation:
    return Observation(image=img, capture_time=seq * 0.05, seq=seq)


def split_image(h: int = 120, w: int = 160) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2] = 255  # white top half, black bottom half
    return img


def test_crop_top_removes_rows_before_the_model() -> None:
    full = mean_model("NHWC", 1, 120, 160)
    pilot = build_pilot(full, card_for(full), "full", None)
    assert pilot(obs(split_image(), 1)).steering == pytest.approx(0.5, abs=1e-3)
    cropped = mean_model("NHWC", 1, 60, 160)
    pilot = build_pilot(cropped, card_for(cropped, height=60, crop_top=60), "crop", None)
    assert pilot(obs(split_image(), 1)).steering == pytest.approx(0.0, abs=1e-3)
    assert pilot.warmup_ms >= 0.0


def test_larger_camera_frames_are_resized_to_the_cards_size() -> None:
    model = mean_model("NHWC", 1, 60, 160)
    pilot = build_pilot(model, card_for(model, height=60, crop_top=60), "crop", None)
    assert pilot(obs(split_image(480, 640), 1)).steering == pytest.approx(0.0, abs=1e-2)


def test_multi_frame_window_is_oldest_first_and_restarts_after_a_gap() -> None:
    model = mean_model("NFHWC", 3, 120, 160, pick=0)  # answers the oldest frame's mean
    pilot = build_pilot(model, card_for(model, layout="NFHWC", frames=3), "m3", None)

    def frame(v: int) -> np.ndarray:
        return np.full((120, 160, 3), v, np.uint8)

    assert pilot(obs(frame(51), 1)) == STOP  # not enough history yet
    assert pilot(obs(frame(102), 2)) == STOP
    assert pilot(obs(frame(153), 3)).steering == pytest.approx(51 / 255, abs=1e-4)
    assert pilot(obs(frame(204), 4)).steering == pytest.approx(102 / 255, abs=1e-4)
    assert pilot(obs(frame(10), 9)) == STOP  # seq gap: the window would not be consecutive


def test_frame_step_spaces_the_window() -> None:
    model = mean_model("NFHWC", 3, 120, 160, pick=0)
    pilot = build_pilot(model, card_for(model, layout="NFHWC", frames=3, frame_step=2), "m3s2", None)
    outs = [pilot(obs(np.full((120, 160, 3), 10 * i, np.uint8), i)) for i in range(1, 7)]
    assert outs[3] == STOP
    assert outs[4].steering == pytest.approx(10 / 255, abs=1e-4)  # frames 1, 3, 5
    assert outs[5].steering == pytest.approx(20 / 255, abs=1e-4)  # frames 2, 4, 6


def test_throttle_output() -> None:
    model = mean_model("NHWC", 1, 120, 160, throttle=True)
    pilot = build_pilot(model, card_for(model, throttle=True), "thr", None)
    assert pilot.outputs_throttle
    assert pilot(obs(split_image(), 1)).throttle == pytest.approx(0.5)


def test_load_refuses_mismatched_shape_checksum_and_card() -> None:
    model = mean_model("NHWC", 1, 120, 160)
    with pytest.raises(ModelLoadError, match="shape"):
        build_pilot(model, card_for(model, height=60, crop_top=60), "x", None)
    with pytest.raises(ModelLoadError, match="sha256"):
        build_pilot(model, card_for(model), "x", "0" * 64)
    bad = card_for(model)
    bad["onnx"]["sha256"] = "1" * 64
    with pytest.raises(ModelLoadError, match="sha256"):
        build_pilot(model, bad, "x", None)
    weird = card_for(model)
    weird["input"]["scaling"] = "log"
    with pytest.raises(ModelLoadError, match="scaling"):
        build_pilot(model, weird, "x", None)
    with pytest.raises(ModelLoadError, match="onnxruntime"):
        build_pilot(b"not a model", card_for(b"not a model"), "x", None)


def test_load_model_dir_reads_a_run_folder(tmp_path: pytest.TempPathFactory) -> None:
    model = mean_model("NHWC", 1, 120, 160)
    folder = tmp_path / "run"  # type: ignore[operator]
    folder.mkdir()
    (folder / "model.onnx").write_bytes(model)
    (folder / "card.json").write_text(json.dumps(card_for(model, model_id="from-disk")))
    assert load_model_dir(folder).model_id == "from-disk"


@pytest.fixture
def artifact_server() -> Iterator[tuple[ArtifactServer, bytes]]:
    model = mean_model("NHWC", 1, 120, 160)
    srv = ArtifactServer(artifact_zip(model, card_for(model, model_id="pushed")), "car-secret")
    srv.thread.start()
    yield srv, model
    srv.httpd.shutdown()
    srv.httpd.server_close()


def test_download_with_car_token_and_checksum(artifact_server: tuple[ArtifactServer, bytes]) -> None:
    srv, model = artifact_server
    sha = hashlib.sha256(model).hexdigest()
    cmd = wire.LoadModel(model_id="pushed", url="/models/a.zip", sha256=sha)
    pilot = load_model_from_url(cmd, srv.url, "car-secret")
    assert pilot.model_id == "pushed" and srv.auth[-1] == "Bearer car-secret"
    with pytest.raises(ModelLoadError, match="401"):
        load_model_from_url(cmd, srv.url, "wrong")
    with pytest.raises(ModelLoadError, match="sha256"):
        bad = wire.LoadModel(model_id="pushed", url="/models/a.zip", sha256="a" * 64)
        load_model_from_url(bad, srv.url, "car-secret")
