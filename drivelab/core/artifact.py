"""The model artifact: a folder (or a .zip of it) holding ``model.onnx`` and ``card.json``; writer and reader.

The one module that owns the format (the trainer writes through it, the car's ONNX pilot and the server
read through it; nobody else parses card.json). Standard library only: the car must not need torch.

card.json (format ``drivelab-model-card/1``) must give::

    format, model_id, architecture, label_shift_ms, seed, created_at,
    input:  {name, layout: NHWC | NFHWC | NCHW, height, width, crop_top, frames, channel_order: RGB | BGR,
             scaling: "x / 255 (range [0, 1])" | "unit" | "symmetric" | "raw",
             optional source_height (= height + crop_top), frame_step (>= 1)}
    output: {channels: ["steering"] or ["steering", "throttle"], ...}
    training_data_ids: [str], split: {kind, ...}, metrics: {...}, onnx: {sha256, ...}

and may hold anything else (config, curves, data statistics, weights). The ONNX model takes float32
frames (oldest first), rows ``crop_top..`` of the camera image resized to ``source_height x width``.

Errors::

    ArtifactError            anything that makes an artifact unusable (a ValueError)
    ├── CardError            card.json missing, not JSON, or not satisfying the schema (names the field)
    └── ChecksumError        model.onnx does not match the sha256 of the card (or of a push command)
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivelab.core.errors import DrivelabError

CARD_FORMAT = "drivelab-model-card/1"
CARD_FILE = "card.json"
ONNX_FILE = "model.onnx"
LAYOUTS = ("NHWC", "NFHWC", "NCHW")
OUTPUT_CHANNELS = (("steering",), ("steering", "throttle"))
MAX_CARD_BYTES = 16 * 1024 * 1024


class ArtifactError(DrivelabError, ValueError):
    """A model artifact that cannot be used."""

    http_status = 422


class CardError(ArtifactError):
    """card.json missing, unreadable, or breaking the schema."""


class ChecksumError(ArtifactError):
    """model.onnx does not match an expected sha256."""


@dataclass(frozen=True)
class InputSpec:
    """How camera frames become the model's input (card.json `input`)."""

    name: str
    layout: str  # NHWC | NFHWC (batch, frames, H, W, 3) | NCHW
    height: int  # model input rows, after the crop
    width: int
    source_height: int  # camera rows (after resizing) before the crop
    crop_top: int
    frames: int
    frame_step: int  # camera frames between the frames of a window
    channel_order: str  # "RGB" | "BGR"
    scaling: str  # "unit" (x/255) | "symmetric" (x/127.5 - 1) | "raw"

    @property
    def scale_offset(self) -> tuple[float, float]:
        """(a, b) with model input = pixel * a + b."""
        return {"unit": (1 / 255.0, 0.0), "symmetric": (1 / 127.5, -1.0), "raw": (1.0, 0.0)}[self.scaling]

    def expected_shape(self) -> list[int | None]:
        """The model input shape this spec implies (batch dimension None)."""
        c, h, w, f = 3, self.height, self.width, self.frames
        if self.layout == "NFHWC":
            return [None, f, h, w, c]
        if self.layout == "NCHW":
            return [None, c * f, h, w]
        return [None, h, w, c * f]


@dataclass(frozen=True)
class ModelCard:
    """A checked card.json; `raw` is the whole JSON object, extra fields included."""

    model_id: str
    architecture: str
    input: InputSpec
    outputs: tuple[str, ...]
    label_shift_ms: float
    training_data_ids: tuple[str, ...]
    split: dict[str, Any]
    seed: int
    metrics: dict[str, Any]
    created_at: str
    onnx_sha256: str
    raw: dict[str, Any]

    @property
    def outputs_throttle(self) -> bool:
        return self.outputs == ("steering", "throttle")


@dataclass(frozen=True)
class Artifact:
    """A checked card and the ONNX bytes it describes (sha256 verified)."""

    card: ModelCard
    onnx: bytes


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _field(obj: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str = "") -> Any:
    if key not in obj:
        raise CardError(f"card.json lacks {where}{key}")
    value = obj[key]
    # bool is an int in Python; a flag is never a valid size, seed or shift
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise CardError(f"card.json {where}{key} must be {_kind_name(kind)}, got {value!r}")
    if not isinstance(value, kind):
        raise CardError(f"card.json {where}{key} must be {_kind_name(kind)}, got {type(value).__name__}")
    return value


def _kind_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {str: "a string", int: "an integer", float: "a number", dict: "an object", list: "a list"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _int_in(obj: dict[str, Any], key: str, lo: int, hi: int, default: int | None = None) -> int:
    if default is not None and key not in obj:
        return default
    value = int(_field(obj, key, int, "input."))
    if not lo <= value <= hi:
        raise CardError(f"card.json input.{key} must be in [{lo}, {hi}], got {value}")
    return value


def _scaling(raw: str) -> str:
    text = raw.replace(" ", "").lower()
    if text in ("unit", "x/255") or text.startswith("x/255("):
        return "unit"
    if text in ("symmetric", "x/127.5-1") or text.startswith("x/127.5-1("):
        return "symmetric"
    if text in ("raw", "x"):
        return "raw"
    raise CardError(f"card.json input.scaling {raw!r} is unknown (x / 255, symmetric or raw)")


def _input_spec(inp: dict[str, Any]) -> InputSpec:
    height, width = _int_in(inp, "height", 8, 2000), _int_in(inp, "width", 8, 2000)
    crop_top = _int_in(inp, "crop_top", 0, 2000)
    frames = _int_in(inp, "frames", 1, 16)
    step = _int_in(inp, "frame_step", 1, 16, default=1)
    source_height = _int_in(inp, "source_height", 8, 4000, default=height + crop_top)
    if source_height != height + crop_top:
        raise CardError(
            f"card.json input: source_height {source_height} != height {height} + crop_top {crop_top}"
        )
    layout = _field(inp, "layout", str, "input.").upper()
    if layout not in LAYOUTS:
        raise CardError(f"card.json input.layout must be one of {LAYOUTS}, got {layout!r}")
    if layout == "NFHWC" and frames == 1:
        raise CardError("card.json input: layout NFHWC needs frames > 1")
    order = _field(inp, "channel_order", str, "input.").upper()
    if order not in ("RGB", "BGR"):
        raise CardError(f"card.json input.channel_order must be RGB or BGR, got {order!r}")
    scaling = _scaling(_field(inp, "scaling", str, "input."))
    name = _field(inp, "name", str, "input.")
    return InputSpec(name, layout, height, width, source_height, crop_top, frames, step, order, scaling)


def validate_card(card: Any) -> ModelCard:
    """The checked card; raises CardError naming the first missing or ill-typed field."""
    if not isinstance(card, dict):
        raise CardError("card.json must hold a JSON object")
    fmt = _field(card, "format", str)
    if fmt != CARD_FORMAT:
        raise CardError(f"card.json format {fmt!r} is not {CARD_FORMAT!r}")
    model_id = _field(card, "model_id", str)
    if not model_id.strip():
        raise CardError("card.json model_id is empty")
    spec = _input_spec(_field(card, "input", dict))
    channels = _field(_field(card, "output", dict), "channels", list, "output.")
    if tuple(channels) not in OUTPUT_CHANNELS:
        raise CardError(f"card.json output.channels must be one of {OUTPUT_CHANNELS}, got {channels!r}")
    ids = _field(card, "training_data_ids", list)
    if not all(isinstance(i, str) for i in ids):
        raise CardError("card.json training_data_ids must be a list of strings")
    split = _field(card, "split", dict)
    _field(split, "kind", str, "split.")
    sha = _field(_field(card, "onnx", dict), "sha256", str, "onnx.")
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise CardError("card.json onnx.sha256 must be 64 lower-case hex digits")
    return ModelCard(
        model_id=model_id,
        architecture=_field(card, "architecture", str),
        input=spec,
        outputs=tuple(channels),
        label_shift_ms=float(_field(card, "label_shift_ms", (int, float))),
        training_data_ids=tuple(ids),
        split=split,
        seed=_field(card, "seed", int),
        metrics=_field(card, "metrics", dict),
        created_at=_field(card, "created_at", str),
        onnx_sha256=sha,
        raw=card,
    )


def parse_card(data: bytes | str) -> ModelCard:
    """card.json text -> checked card; raises CardError."""
    try:
        return validate_card(json.loads(data))
    except RecursionError:
        raise CardError("card.json is nested too deeply") from None
    except (UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, CardError):
            raise
        raise CardError(f"card.json is not JSON: {exc}") from None


def write_card(folder: str | Path, card: dict[str, Any]) -> Path:
    """Check `card` and write it as folder/card.json atomically (tmp + rename); returns its path."""
    validate_card(card)
    path = Path(folder) / CARD_FILE
    tmp = path.with_name(f".{CARD_FILE}.tmp")
    tmp.write_text(json.dumps(card, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def check_onnx(card: ModelCard, onnx: bytes, expected_sha256: str | None = None) -> None:
    """Raise ChecksumError unless `onnx` matches the card's sha256 (and `expected_sha256` when given)."""
    digest = sha256_bytes(onnx)
    for where, want in (("a push command", expected_sha256), (CARD_FILE, card.onnx_sha256)):
        if want is not None and want != digest:
            raise ChecksumError(
                f"{ONNX_FILE} sha256 {digest[:12]}... does not match {where}'s {want[:12]}..."
            )


def artifact_from_zip(data: bytes, source: str = "artifact") -> Artifact:
    """A checked artifact from the bytes of a .zip (files at its top or in one folder)."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = {Path(n).name: n for n in z.namelist() if Path(n).name in (CARD_FILE, ONNX_FILE)}
            for needed in (CARD_FILE, ONNX_FILE):
                if needed not in names:
                    raise ArtifactError(f"{source}: the zip lacks {needed} (has {z.namelist()[:8]})")
            if z.getinfo(names[CARD_FILE]).file_size > MAX_CARD_BYTES:
                raise CardError(f"{source}: {CARD_FILE} is larger than {MAX_CARD_BYTES} bytes")
            card_bytes, onnx = z.read(names[CARD_FILE]), z.read(names[ONNX_FILE])
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise ArtifactError(f"{source}: not a readable zip ({exc})") from None
    card = parse_card(card_bytes)
    check_onnx(card, onnx)
    return Artifact(card, onnx)


def read_artifact(path: str | Path) -> Artifact:
    """A checked artifact from a folder or a .zip on disk (card validated, sha256 verified)."""
    p = Path(path)
    try:
        if p.is_dir():
            if not (p / CARD_FILE).is_file():
                raise CardError(f"{p}: no {CARD_FILE}")
            if not (p / ONNX_FILE).is_file():
                raise ArtifactError(f"{p}: no {ONNX_FILE}")
            card, onnx = parse_card((p / CARD_FILE).read_bytes()), (p / ONNX_FILE).read_bytes()
        elif p.is_file():
            return artifact_from_zip(p.read_bytes(), str(p))
        else:
            raise ArtifactError(f"{p}: no such artifact folder or .zip")
    except OSError as exc:
        raise ArtifactError(f"{p}: unreadable artifact ({exc})") from None
    check_onnx(card, onnx)
    return Artifact(card, onnx)


def zip_artifact(folder: str | Path, dest: str | Path) -> Path:
    """Pack card.json and model.onnx of a checked artifact folder into a .zip (what model push uploads)."""
    art = read_artifact(folder)
    dest = Path(dest)
    with zipfile.ZipFile(dest, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr(CARD_FILE, json.dumps(art.card.raw, indent=2, sort_keys=True) + "\n")
        z.writestr(ONNX_FILE, art.onnx)
    return dest
