"""The ONNX model pilot: a model artifact (model.onnx + card.json) run with onnxruntime, and its loading.

card.json (the trainer's `drivelab-model-card/1`, trainer/artifact.py) says in `input` how camera frames
become the model's input:

    {"layout": "NHWC" | "NFHWC" | "NCHW",   # NFHWC: (batch, frames, H, W, 3), oldest frame first
     "height": 60, "width": 160,           # what the model sees, after the crop
     "source_height": 120,                 # the camera frame (resized to source_height x width first)
     "crop_top": 60,                       # rows removed from the top of the camera frame
     "frames": 1 | 3, "frame_step": 1,     # the last `frames` frames, `frame_step` camera frames apart
     "channel_order": "RGB" | "BGR",
     "scaling": "x / 255 (range [0, 1])"}  # or "unit", "symmetric" (x/127.5 - 1), "raw"

`output.channels` lists the model's outputs ("steering", optionally "throttle") in the order of its first
output vector; `onnx.sha256` is the checksum of model.onnx. Loading checks the sha256 (the command's and
the card's), the card against the model's input shape, and warms up; anything wrong raises
ModelLoadError, and the caller keeps the model it had.
"""

from __future__ import annotations

import hashlib
import io
import json
import time
import urllib.error
import urllib.request
import zipfile
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urljoin, urlsplit

import cv2
import numpy as np

from car_agent import wire
from car_agent.core import STOP, Command, Observation

MAX_ARTIFACT_BYTES = 256 * 1024 * 1024


class ModelLoadError(RuntimeError):
    """A model artifact that cannot be used: download, checksum, card, shape or warm-up failed."""


@dataclass(frozen=True)
class InputSpec:
    """How camera frames become model input (card.json `input`)."""

    layout: str  # NHWC | NFHWC | NCHW
    height: int  # model input rows (after the crop)
    width: int
    source_height: int  # camera rows before the crop
    crop_top: int
    frames: int
    frame_step: int
    channel_order: str  # rgb | bgr
    scale: np.ndarray  # (3,) float32: x * scale + offset
    offset: np.ndarray

    @classmethod
    def from_card(cls, raw: Any) -> InputSpec:
        """Parse and check card.json `input`; raises ModelLoadError."""
        if not isinstance(raw, dict):
            raise ModelLoadError("card.json: 'input' must be an object")
        try:
            height, width = int(raw["height"]), int(raw["width"])
            crop_top = int(raw.get("crop_top", 0))
            source_height = int(raw.get("source_height", height + crop_top))
            frames, step = int(raw.get("frames", 1)), int(raw.get("frame_step", 1))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelLoadError(f"card.json: input needs integer height and width: {exc}") from None
        if not (8 <= height <= 2000 and 8 <= width <= 2000 and 1 <= frames <= 16 and 1 <= step <= 16):
            raise ModelLoadError(f"card.json: bad input size {height}x{width}, {frames} frame(s) step {step}")
        if crop_top < 0 or source_height != height + crop_top:
            raise ModelLoadError(
                f"card.json: source_height {source_height} != height {height} + crop_top {crop_top}"
            )
        layout = str(raw.get("layout", "NFHWC" if frames > 1 else "NHWC")).upper()
        if layout not in ("NHWC", "NFHWC", "NCHW"):
            raise ModelLoadError(f"card.json: unknown input layout {layout!r}")
        order = str(raw.get("channel_order", "RGB")).lower()
        if order not in ("rgb", "bgr"):
            raise ModelLoadError(f"card.json: channel_order must be RGB or BGR, got {order!r}")
        scale, offset = _scaling(raw.get("scaling", "unit"))
        return cls(layout, height, width, source_height, crop_top, frames, step, order, scale, offset)

    def expected_shape(self) -> list[int | None]:
        """The model input shape this spec implies (batch dimension None)."""
        c, h, w, f = 3, self.height, self.width, self.frames
        if self.layout == "NFHWC":
            return [None, f, h, w, c]
        if self.layout == "NCHW":
            return [None, c * f, h, w]
        return [None, h, w, c * f]


def _scaling(raw: Any) -> tuple[np.ndarray, np.ndarray]:
    ones = np.ones(3, np.float32)
    text = str(raw).replace(" ", "").lower()
    if text in ("unit", "x/255") or text.startswith("x/255("):
        return ones / 255.0, ones * 0.0
    if text in ("symmetric", "x/127.5-1") or text.startswith("x/127.5-1("):
        return ones / 127.5, -ones
    if text in ("raw", "x"):
        return ones, ones * 0.0
    raise ModelLoadError(f"card.json: unknown input scaling {raw!r}")


class OnnxPilot:
    """Steering (and throttle) from the last `frames` camera frames through an onnxruntime session."""

    def __init__(self, model_bytes: bytes, card: dict[str, Any], model_id: str) -> None:
        import onnxruntime as ort  # imported here: a car without a model never pays for it

        self.model_id = model_id
        self.name = f"onnx:{model_id}"
        self.card = card
        self.spec = InputSpec.from_card(card.get("input"))
        outputs = card.get("output", {"channels": ["steering"]})
        names = list(outputs.get("channels", [])) if isinstance(outputs, dict) else list(outputs)
        if not names or names[0] != "steering":
            raise ModelLoadError(f"card.json: output must start with 'steering', got {outputs!r}")
        self.outputs_throttle = len(names) > 1 and names[1] == "throttle"
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for bad graphs
            raise ModelLoadError(f"onnxruntime cannot load the model: {exc}") from None
        self._input = self.session.get_inputs()[0]
        self._check_shape(list(self._input.shape))
        self._history: deque[np.ndarray] = deque(maxlen=(self.spec.frames - 1) * self.spec.frame_step + 1)
        self._last_seq: int | None = None
        self.warmup_ms = self._warm_up()

    def _check_shape(self, shape: list[Any]) -> None:
        want = self.spec.expected_shape()
        dims = [d if isinstance(d, int) else None for d in shape]
        if len(dims) != len(want) or any(
            a is not None and a != b for a, b in zip(dims[1:], want[1:], strict=True)
        ):
            raise ModelLoadError(
                f"model input shape {shape} does not match the card's {self.spec.layout} {want}"
            )

    def _warm_up(self) -> float:
        x = self._tensor([np.zeros((self.spec.height, self.spec.width, 3), np.float32)] * self.spec.frames)
        t0 = time.perf_counter()
        for _ in range(3):
            try:
                out = self.session.run(None, {self._input.name: x})
            except Exception as exc:
                raise ModelLoadError(f"model failed on a warm-up input: {exc}") from None
            vec = np.asarray(out[0], np.float64).reshape(-1)
            if vec.size < (2 if self.outputs_throttle else 1) or not np.all(np.isfinite(vec)):
                raise ModelLoadError(f"model gives {vec.size} output value(s) {vec[:4]} on a warm-up input")
        return (time.perf_counter() - t0) / 3 * 1e3

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB camera frame -> (h, w, 3) float32 as the model was trained."""
        s = self.spec
        if image.shape[:2] != (s.source_height, s.width):
            image = cv2.resize(image, (s.width, s.source_height), interpolation=cv2.INTER_AREA)
        image = image[s.crop_top :]
        if s.channel_order == "bgr":
            image = image[..., ::-1]
        return image.astype(np.float32) * s.scale + s.offset

    def _tensor(self, frames: list[np.ndarray]) -> np.ndarray:
        stack = np.stack(frames)  # (F, h, w, 3), oldest first
        if self.spec.layout == "NFHWC":
            x = stack[None]
        elif self.spec.layout == "NCHW":
            x = stack.transpose(0, 3, 1, 2).reshape(1, -1, stack.shape[1], stack.shape[2])
        else:
            x = stack.transpose(1, 2, 0, 3).reshape(1, stack.shape[1], stack.shape[2], -1)
        return np.ascontiguousarray(x, dtype=np.float32)

    def reset(self) -> None:
        """Forget the frame history."""
        self._history.clear()
        self._last_seq = None

    def __call__(self, obs: Observation) -> Command:
        if self._last_seq is not None and obs.seq != self._last_seq + 1:
            self._history.clear()  # a gap: the window must be consecutive frames, as in training
        self._last_seq = obs.seq
        self._history.append(self.preprocess(obs.image))
        if len(self._history) < self._history.maxlen:  # type: ignore[operator]
            return STOP  # the first frames of a multi-frame model: not enough past yet
        window = list(self._history)[:: self.spec.frame_step]
        out = np.asarray(self.session.run(None, {self._input.name: self._tensor(window)})[0])
        vec = out.reshape(-1)
        throttle = float(vec[1]) if self.outputs_throttle else 0.0
        return Command(float(vec[0]), throttle)


def _read_artifact(data: bytes) -> tuple[bytes, dict[str, Any]]:
    """(model.onnx bytes, card) from a zip of the artifact folder (files at the top or in one folder)."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            names = {Path(n).name: n for n in zf.namelist() if Path(n).name in ("model.onnx", "card.json")}
            if set(names) != {"model.onnx", "card.json"}:
                raise ModelLoadError(f"artifact zip lacks model.onnx or card.json (has {zf.namelist()[:8]})")
            return zf.read(names["model.onnx"]), _parse_card(zf.read(names["card.json"]))
    except zipfile.BadZipFile as exc:
        raise ModelLoadError(f"artifact is not a zip: {exc}") from None


def _parse_card(raw: bytes) -> dict[str, Any]:
    try:
        card = json.loads(raw)
    except ValueError as exc:
        raise ModelLoadError(f"card.json is not JSON: {exc}") from None
    if not isinstance(card, dict):
        raise ModelLoadError("card.json must hold an object")
    return card


def build_pilot(model_bytes: bytes, card: dict[str, Any], model_id: str, sha256: str | None) -> OnnxPilot:
    """Check the checksum (the command's and the card's) and build the pilot; raises ModelLoadError."""
    digest = hashlib.sha256(model_bytes).hexdigest()
    onnx_info = card.get("onnx")
    card_sha = onnx_info.get("sha256") if isinstance(onnx_info, dict) else card.get("sha256")
    for where, want in (("command", sha256), ("card.json", card_sha)):
        if want is not None and want != digest:
            raise ModelLoadError(
                f"model.onnx sha256 {digest[:12]}... does not match the {where}'s {str(want)[:12]}..."
            )
    return OnnxPilot(model_bytes, card, model_id)


def load_model_dir(path: str | Path, model_id: str | None = None) -> OnnxPilot:
    """A pilot from an artifact folder or .zip on disk."""
    p = Path(path)
    try:
        if p.is_dir():
            model, card = (p / "model.onnx").read_bytes(), _parse_card((p / "card.json").read_bytes())
        else:
            model, card = _read_artifact(p.read_bytes())
    except OSError as exc:
        raise ModelLoadError(f"cannot read model artifact {p}: {exc}") from None
    return build_pilot(model, card, model_id or str(card.get("model_id") or p.stem), None)


def load_model_from_url(cmd: wire.LoadModel, server: str, token: str, timeout_s: float = 30.0) -> OnnxPilot:
    """Download the artifact zip (relative URLs are on `server`) with the car token, check and warm it up."""
    url = urljoin(server.rstrip("/") + "/", cmd.url)
    if urlsplit(url)[:2] != urlsplit(server)[:2]:
        # the car token goes to the car's own server only, never to wherever a URL points
        raise ModelLoadError(f"model URL {url} is not on the server {server}")
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            data = resp.read(MAX_ARTIFACT_BYTES + 1)
    except (urllib.error.URLError, OSError, ValueError) as exc:
        raise ModelLoadError(f"cannot download model {cmd.model_id} from {url}: {exc}") from None
    if len(data) > MAX_ARTIFACT_BYTES:
        raise ModelLoadError(f"model artifact is larger than {MAX_ARTIFACT_BYTES} bytes")
    model, card = _read_artifact(data)
    return build_pilot(model, card, cmd.model_id, cmd.sha256)
