"""The model artifact format: card schema, sha256, folder and zip reading, clear errors for bad artifacts."""

from __future__ import annotations

import copy
import json
import zipfile
from pathlib import Path
from typing import Any

import pytest

from drivelab.core import artifact
from drivelab.core.artifact import ArtifactError, CardError, ChecksumError
from tests.unit.car.onnx_models import artifact_zip, card_for

ONNX = b"\x08\x08fake onnx bytes"  # the format module never runs the model; any bytes have a sha256


def folder(tmp_path: Path, card: dict[str, Any], onnx: bytes = ONNX) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    (d / "model.onnx").write_bytes(onnx)
    artifact.write_card(d, card)
    return d


def test_write_then_read_a_folder_and_its_zip(tmp_path: Path) -> None:
    card = card_for(ONNX, layout="NFHWC", frames=3, crop_top=60, height=60, frame_step=2)
    card["curves"] = {"val_loss": [0.5, 0.4]}  # extra fields survive
    d = folder(tmp_path, card)
    art = artifact.read_artifact(d)
    assert art.onnx == ONNX and art.card.raw == card and art.card.model_id == "m-test"
    spec = art.card.input
    assert (spec.layout, spec.height, spec.source_height, spec.frames, spec.frame_step) == (
        "NFHWC",
        60,
        120,
        3,
        2,
    )
    assert spec.scaling == "unit" and spec.scale_offset == (1 / 255.0, 0.0)
    assert spec.expected_shape() == [None, 3, 60, 160, 3] and not art.card.outputs_throttle
    z = artifact.zip_artifact(d, tmp_path / "a.zip")
    again = artifact.read_artifact(z)
    assert again.onnx == ONNX and again.card.raw == card


@pytest.mark.parametrize(
    "field", ["format", "model_id", "architecture", "input", "output", "label_shift_ms", "training_data_ids",
              "split", "seed", "metrics", "created_at", "onnx"]
)  # fmt: skip
def test_every_contract_field_is_required(field: str) -> None:
    card = card_for(ONNX)
    del card[field]
    with pytest.raises(CardError, match=field):
        artifact.validate_card(card)


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("input", "height"), "120", "input.height must be an integer"),
        (("input", "frames"), True, "input.frames must be an integer"),
        (("input", "frames"), 0, r"input.frames must be in \[1, 16\]"),
        (("input", "crop_top"), -1, "input.crop_top"),
        (("input", "source_height"), 99, "source_height 99"),
        (("input", "layout"), "CHW", "input.layout"),
        (("input", "channel_order"), "RGBA", "channel_order"),
        (("input", "scaling"), "log", "scaling"),
        (("output", "channels"), ["throttle"], "output.channels"),
        (("seed",), 1.5, "seed must be an integer"),
        (("label_shift_ms",), "50", "label_shift_ms must be"),
        (("training_data_ids",), [1, 2], "training_data_ids"),
        (("metrics",), [], "metrics must be an object"),
        (("onnx", "sha256"), "abc", "onnx.sha256"),
        (("format",), "drivelab-model-card/0", "format"),
    ],
)
def test_wrong_types_and_values_are_named(path: tuple[str, ...], value: Any, match: str) -> None:
    card = copy.deepcopy(card_for(ONNX))
    target = card
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    with pytest.raises(CardError, match=match):
        artifact.validate_card(card)


def test_a_card_that_is_not_an_object_or_not_json() -> None:
    with pytest.raises(CardError, match="object"):
        artifact.validate_card([1, 2])
    with pytest.raises(CardError, match="not JSON"):
        artifact.parse_card(b"{nope")


def test_sha_mismatch_in_folder_zip_and_push_command(tmp_path: Path) -> None:
    d = folder(tmp_path, card_for(ONNX))
    (d / "model.onnx").write_bytes(ONNX + b"tampered")
    with pytest.raises(ChecksumError, match="sha256"):
        artifact.read_artifact(d)
    with pytest.raises(ChecksumError, match="sha256"):
        artifact.artifact_from_zip(artifact_zip(b"other", card_for(ONNX)))
    card = artifact.validate_card(card_for(ONNX))
    artifact.check_onnx(card, ONNX, artifact.sha256_bytes(ONNX))
    with pytest.raises(ChecksumError, match="push command"):
        artifact.check_onnx(card, ONNX, "0" * 64)


def test_zip_without_model_or_card_and_junk_files(tmp_path: Path) -> None:
    only_card = tmp_path / "card-only.zip"
    with zipfile.ZipFile(only_card, "w") as z:
        z.writestr("card.json", json.dumps(card_for(ONNX)))
    with pytest.raises(ArtifactError, match=r"lacks model\.onnx"):
        artifact.read_artifact(only_card)
    with pytest.raises(ArtifactError, match=r"lacks card\.json"):
        artifact.artifact_from_zip(_zip({"model.onnx": ONNX}))
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"PK not really a zip")
    with pytest.raises(ArtifactError, match="not a readable zip"):
        artifact.read_artifact(junk)
    with pytest.raises(ArtifactError, match="no such"):
        artifact.read_artifact(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CardError, match=r"no card\.json"):
        artifact.read_artifact(empty)


def test_a_zip_with_the_files_in_one_folder_is_read() -> None:
    data = _zip({"run/card.json": json.dumps(card_for(ONNX)).encode(), "run/model.onnx": ONNX})
    assert artifact.artifact_from_zip(data).onnx == ONNX


def test_write_card_refuses_a_bad_card_and_leaves_no_file(tmp_path: Path) -> None:
    card = card_for(ONNX)
    del card["seed"]
    with pytest.raises(CardError, match="seed"):
        artifact.write_card(tmp_path, card)
    assert list(tmp_path.iterdir()) == []


def _zip(files: dict[str, bytes]) -> bytes:
    import io

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


def test_a_card_nested_too_deeply_is_a_card_error() -> None:
    from drivelab.core.artifact import CardError, parse_card

    with pytest.raises(CardError, match="nested too deeply"):
        parse_card('{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")
