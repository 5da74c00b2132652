"""ONNX export of a trained network and the check that onnxruntime reproduces PyTorch on it."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from trainer.errors import RunError

OPSET = 17
INPUT_NAME = "image"
OUTPUT_NAME = "steering"
MATCH_TOLERANCE = 1e-4


def export_onnx(model: nn.Module, input_shape: tuple[int, ...], path: str | Path) -> Path:
    """Write `model` (eval mode, fp32, contiguous weights) as ONNX with a dynamic batch axis."""
    m = copy.deepcopy(model).to("cpu", memory_format=torch.contiguous_format).float().eval()  # type: ignore[call-overload]
    example = torch.zeros((1, *input_shape), dtype=torch.float32)
    with warnings.catch_warnings():
        # The TorchScript exporter is the one that needs no onnxscript; its deprecation notice is noise here.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            m,
            (example,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    return Path(path)


def onnx_session(path: str | Path, threads: int = 1) -> object:
    """An onnxruntime CPU session with `threads` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def onnx_max_difference(path: str | Path, model: nn.Module, inputs: torch.Tensor) -> float:
    """Largest |onnxruntime - PyTorch fp32| over `inputs` (B, ...); raises RunError above 1e-4."""
    m = copy.deepcopy(model).to("cpu", memory_format=torch.contiguous_format).float().eval()  # type: ignore[call-overload]
    with torch.no_grad():
        want = m(inputs.float()).numpy()
    sess = onnx_session(path)
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: inputs.float().numpy()})[0]  # type: ignore[attr-defined]
    diff = float(np.max(np.abs(got - want))) if len(want) else 0.0
    if not diff <= MATCH_TOLERANCE:
        raise RunError(f"{path}: onnxruntime differs from PyTorch by {diff:.2e} (> {MATCH_TOLERANCE})")
    return diff
