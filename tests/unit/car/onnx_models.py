"""Tiny real ONNX models and artifacts for the pilot tests (built with onnx.helper, run by onnxruntime).

The models reveal how the pilot prepared their input: steering = mean of the (oldest) frame, so a test
can check the crop, scaling, resize, channel order and frame order from the output alone.
"""

from __future__ import annotations

import hashlib
import http.server
import io
import json
import threading
import zipfile
from typing import Any

import onnx
from onnx import TensorProto, helper


def mean_model(layout: str, frames: int, h: int, w: int, throttle: bool = False, pick: int = 0) -> bytes:
    """(batch, ...) image -> steering = mean of frame `pick` (NFHWC) or of everything; throttle = 0.5."""
    shape: list[Any] = {"NHWC": ["batch", h, w, 3 * frames], "NFHWC": ["batch", frames, h, w, 3]}[layout]
    nodes = []
    src = "image"
    if layout == "NFHWC":
        nodes.append(helper.make_node("Gather", ["image", "pick"], ["frame"], axis=1))
        src = "frame"
    nodes.append(helper.make_node("ReduceMean", [src], ["m"], axes=[1, 2, 3], keepdims=0))
    nodes.append(helper.make_node("Reshape", ["m", "col"], ["steer"]))
    inits = [
        helper.make_tensor("pick", TensorProto.INT64, [], [pick]),
        helper.make_tensor("col", TensorProto.INT64, [2], [-1, 1]),
    ]
    out = "steer"
    if throttle:
        inits.append(helper.make_tensor("half", TensorProto.FLOAT, [1, 1], [0.5]))
        nodes.append(helper.make_node("Mul", ["steer", "zero"], ["z"]))
        nodes.append(helper.make_node("Add", ["z", "half"], ["thr"]))
        nodes.append(helper.make_node("Concat", ["steer", "thr"], ["both"], axis=1))
        inits.append(helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]))
        out = "both"
    graph = helper.make_graph(
        nodes,
        "mean",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info(out, TensorProto.FLOAT, ["batch", 2 if throttle else 1])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model.SerializeToString()


def card_for(
    model: bytes,
    *,
    layout: str = "NHWC",
    height: int = 120,
    width: int = 160,
    crop_top: int = 0,
    frames: int = 1,
    frame_step: int = 1,
    throttle: bool = False,
    model_id: str = "m-test",
) -> dict[str, Any]:
    """A card.json in the trainer's format (drivelab-model-card/1)."""
    return {
        "format": "drivelab-model-card/1",
        "model_id": model_id,
        "architecture": "mean",
        "input": {
            "name": "image",
            "dtype": "float32",
            "layout": layout,
            "height": height,
            "width": width,
            "source_height": height + crop_top,
            "crop_top": crop_top,
            "frames": frames,
            "frame_step": frame_step,
            "channel_order": "RGB",
            "scaling": "x / 255 (range [0, 1])",
        },
        "output": {"name": "steering", "channels": ["steering", "throttle"] if throttle else ["steering"]},
        "label_shift_ms": 0.0,
        "training_data_ids": ["test-session"],
        "split": {"kind": "random", "seed": 0},
        "seed": 0,
        "metrics": {},
        "created_at": "2025-01-01T00:00:00+00:00",
        "onnx": {"sha256": hashlib.sha256(model).hexdigest()},
    }


def artifact_zip(model: bytes, card: dict[str, Any]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("card.json", json.dumps(card))
        z.writestr("model.onnx", model)
    return buf.getvalue()


class ArtifactServer:
    """Serves one artifact zip at /models/a.zip to requests with the right bearer token."""

    def __init__(self, data: bytes, token: str) -> None:
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                outer.auth.append(self.headers.get("Authorization", ""))
                if self.headers.get("Authorization") != f"Bearer {token}":
                    self.send_error(401)
                    return
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args: object) -> None:
                pass

        self.auth: list[str] = []
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
