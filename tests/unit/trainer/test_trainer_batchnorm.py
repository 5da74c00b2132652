"""The 3D CNN's batch norm after training: the deployed network (eval mode, ONNX) predicts what the network
with batch statistics predicts, not a near constant, and the OOD "batchnorm" point is not "dense" rescaled."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from tests.unit.trainer.trainer_synthetic import self_labelled
from trainer.datasets import DatasetConfig, FrameDataset
from trainer.export import onnx_session
from trainer.models import Conv3DNet
from trainer.ood import activations, knn_mean_distance
from trainer.runs import RunSpec, load_run, prepare_data, train_run
from trainer.splits import Split, SplitConfig
from trainer.training import TrainConfig

# Largest |eval-mode - batch-statistics| prediction over the training set; labels here spread with a standard
# deviation of ~0.033, and before the fix the two differed by ~0.26 (eval mode predicted a near constant).
AGREEMENT_TOLERANCE = 0.005


@pytest.fixture(scope="module")
def conv3d_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path, FrameDataset, Split]:
    """A short conv3d run on 120 synthetic 60x60 frames (the network's smallest input)."""
    records = self_labelled(120, shape=(60, 60))
    spec = RunSpec(
        data=(),
        architecture="conv3d",
        dataset=DatasetConfig(frames=3),
        split=SplitConfig(kind="random"),
        train=TrainConfig(max_epochs=3, patience=3, batch_size=16, threads=2, precision="fp32"),
        speed="slow",
    )
    out = tmp_path_factory.mktemp("bn") / "run"
    card = train_run(spec, out, sources=[records], progress=False)
    ds, split = prepare_data(spec, [records])
    return card, out, ds, split


def _predict(model: nn.Module, x: torch.Tensor, *, batch_statistics: bool) -> np.ndarray:
    """Predictions in eval mode (dropout off); with batch_statistics the BatchNorm layers normalise with the
    statistics of x itself, as in training."""
    m = copy.deepcopy(model).eval()
    if batch_statistics:
        for layer in m.modules():
            if isinstance(layer, nn.BatchNorm1d):
                layer.train()
    with torch.no_grad():
        return m(x).numpy()[:, 0]


def test_eval_mode_agrees_with_batch_statistics_after_training(conv3d_run: Any) -> None:
    card, out, ds, split = conv3d_run
    _, model = load_run(out)
    x = ds.inputs(torch.from_numpy(split.train))
    deployed, batch = _predict(model, x, batch_statistics=False), _predict(model, x, batch_statistics=True)
    assert np.abs(deployed - batch).max() <= AGREEMENT_TOLERANCE
    assert card["metrics"]["batchnorm_stats_samples"] == len(split.train)
    # early stopping judged the same (recomputed) network that was finally validated and exported
    assert card["metrics"]["best_val_loss"] == pytest.approx(card["metrics"]["val_mse"], rel=1e-4)


def test_the_exported_onnx_model_is_not_a_near_constant(conv3d_run: Any) -> None:
    _, out, ds, split = conv3d_run
    x = ds.inputs(torch.from_numpy(split.val)).numpy()
    got = onnx_session(out / "model.onnx").run(["steering"], {"image": x})[0][:, 0]  # type: ignore[attr-defined]
    labels = ds.labels[torch.from_numpy(split.val)].numpy()
    assert got.std() >= 0.25 * labels.std()  # before the fix: 0.0009 against 0.037


def test_ood_batchnorm_point_is_not_the_dense_point_rescaled(conv3d_run: Any) -> None:
    # With stale running statistics (variance ~1 for every unit) batch norm was one scale for all units, so
    # the kNN distances at "batchnorm" were those at "dense" times a constant and every AUROC came out equal.
    _, out, ds, split = conv3d_run
    _, model = load_run(out)
    assert isinstance(model, Conv3DNet)
    ref, val = activations(model, ds, split.train), activations(model, ds, split.val)
    ratio = knn_mean_distance(ref["batchnorm"], val["batchnorm"]) / knn_mean_distance(
        ref["dense"], val["dense"]
    )
    assert ratio.std() / ratio.mean() > 0.02
    assert not torch.allclose(ref["batchnorm"].std(dim=0), ref["batchnorm"].std(dim=0).mean(), rtol=0.02)


def test_recompute_sets_each_layer_to_its_input_statistics_in_eval_mode() -> None:
    torch.manual_seed(0)
    model = nn.Sequential(
        nn.Flatten(),
        nn.Linear(16 * 16 * 3, 8),
        nn.BatchNorm1d(8, eps=1e-3, momentum=0.01),
        nn.ReLU(),
        nn.Dropout(0.5),
        nn.Linear(8, 4),
        nn.BatchNorm1d(4, eps=1e-3, momentum=0.01),
    )
    from trainer.datasets import build_dataset
    from trainer.training import recompute_batchnorm

    records = self_labelled(300, shape=(16, 16))
    ds = build_dataset([records], DatasetConfig())
    idx = np.arange(5, 290)
    assert recompute_batchnorm(model, ds, idx, device=torch.device("cpu"), batch_size=64) == len(idx)
    x = ds.inputs(torch.from_numpy(idx))
    with torch.no_grad():
        h1 = model[1](model[0](x))
        h2 = model[5](
            model[3](model[2](h1))
        )  # eval mode: the first layer already normalises with its new stats
    for bn, h in ((model[2], h1), (model[6], h2)):
        assert torch.allclose(bn.running_mean, h.mean(dim=0), atol=1e-5)
        assert torch.allclose(bn.running_var, h.var(dim=0), rtol=1e-4, atol=1e-7)
    assert not model.training
