"""The model artifact: a run folder (or a .zip of it) holding model.onnx and card.json, writer and reader.

Standard library only, so the server's registry and push code can validate artifacts without torch.
card.json (format ``drivelab-model-card/1``) holds: model_id, architecture, parameters, input (layout,
height, width, crop_top, frames, channel order, dtype, scaling), output, label_shift_ms, training data
ids, split, seed, config, metrics, curves, created_at, and the sha256 of model.onnx and of the weights.
The ONNX model takes ``image`` float32 in [0, 1], RGB, channels last: (batch, H, W, 3) for one frame,
(batch, F, H, W, 3) for F frames (oldest first), rows ``crop_top``.. of the camera image; it returns
``steering`` (batch, 1).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

from trainer.errors import ArtifactError

CARD_FORMAT = "drivelab-model-card/1"
CARD_FILE = "card.json"
ONNX_FILE = "model.onnx"
WEIGHTS_FILE = "weights.pt"
REQUIRED_KEYS = (
    "format",
    "model_id",
    "architecture",
    "input",
    "output",
    "label_shift_ms",
    "training_data_ids",
    "split",
    "seed",
    "metrics",
    "created_at",
    "onnx",
)
REQUIRED_INPUT_KEYS = ("name", "layout", "height", "width", "crop_top", "frames", "channel_order", "scaling")


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_card(run_dir: str | Path, card: dict[str, Any]) -> Path:
    """Write card.json atomically (tmp + rename) after checking it; returns its path."""
    validate_card(card)
    path = Path(run_dir) / CARD_FILE
    tmp = path.with_name(f".{CARD_FILE}.tmp")
    tmp.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def validate_card(card: Any) -> dict[str, Any]:
    """Check the fields every consumer relies on; raises ArtifactError naming what is wrong."""
    if not isinstance(card, dict):
        raise ArtifactError("card.json must hold a JSON object")
    missing = [k for k in REQUIRED_KEYS if k not in card]
    if missing:
        raise ArtifactError(f"card.json lacks {missing}")
    if card["format"] != CARD_FORMAT:
        raise ArtifactError(f"card.json format {card['format']!r} is not {CARD_FORMAT!r}")
    inp = card["input"]
    if not isinstance(inp, dict) or any(k not in inp for k in REQUIRED_INPUT_KEYS):
        raise ArtifactError(f"card.json input must give {list(REQUIRED_INPUT_KEYS)}")
    for k in ("height", "width", "frames", "crop_top"):
        if not isinstance(inp[k], int) or inp[k] < (0 if k == "crop_top" else 1):
            raise ArtifactError(f"card.json input.{k} must be a positive integer, got {inp[k]!r}")
    onnx = card["onnx"]
    if not isinstance(onnx, dict) or not isinstance(onnx.get("sha256"), str) or len(onnx["sha256"]) != 64:
        raise ArtifactError("card.json onnx.sha256 must be a hex sha256")
    return card


def read_artifact(path: str | Path) -> tuple[dict[str, Any], bytes]:
    """(card, ONNX bytes) of a run folder or .zip, with the card checked and the sha256 verified."""
    p = Path(path)
    try:
        if p.is_dir():
            card_text, onnx = (p / CARD_FILE).read_text(encoding="utf-8"), (p / ONNX_FILE).read_bytes()
        elif zipfile.is_zipfile(p):
            with zipfile.ZipFile(p) as z:
                names = {Path(n).name: n for n in z.namelist()}
                if CARD_FILE not in names or ONNX_FILE not in names:
                    raise ArtifactError(f"{p}: the zip must hold {CARD_FILE} and {ONNX_FILE}")
                card_text, onnx = z.read(names[CARD_FILE]).decode("utf-8"), z.read(names[ONNX_FILE])
        else:
            raise ArtifactError(f"{p}: not a run folder or a .zip of one")
        card = json.loads(card_text)
    except (OSError, UnicodeDecodeError, ValueError, zipfile.BadZipFile) as exc:
        raise ArtifactError(f"{p}: unreadable artifact ({exc})") from exc
    validate_card(card)
    if sha256_bytes(onnx) != card["onnx"]["sha256"]:
        raise ArtifactError(f"{p}: {ONNX_FILE} does not match the sha256 in {CARD_FILE}")
    return card, onnx


def zip_artifact(run_dir: str | Path, dest: str | Path) -> Path:
    """Pack card.json and model.onnx of a run folder into a .zip (what model push uploads)."""
    read_artifact(run_dir)
    dest = Path(dest)
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name in (CARD_FILE, ONNX_FILE):
            z.write(Path(run_dir) / name, name)
    return dest
