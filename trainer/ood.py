"""The paper's out-of-distribution analysis of multi-frame models (its appendix algorithm).

For each model of a cross-validation group, each extraction point (dense, batchnorm, relu) and each
metric (Euclidean, cosine): activations of the training samples are the reference set; every
same-speed validation sample and every novel-speed sample gets the mean distance to its 5 nearest
reference activations; the mean distances are reported and the AUROC of "distance separates novel
(label 1) from same speed (label 0)" is computed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from trainer.datasets import FrameDataset
from trainer.errors import EvaluationError
from trainer.models import EMBEDDING_POINTS, Conv3DNet

Metric = Literal["euclidean", "cosine"]
METRICS: tuple[Metric, ...] = ("euclidean", "cosine")
K_NEAREST = 5


def knn_mean_distance(
    reference: torch.Tensor, queries: torch.Tensor, *, k: int = K_NEAREST, metric: Metric = "euclidean"
) -> np.ndarray:
    """(Q,) mean distance of each query (Q, D) to its k nearest rows of reference (R, D)."""
    if len(reference) < k:
        raise EvaluationError(f"the reference set has {len(reference)} activations, fewer than k={k}")
    ref = reference.double()
    if metric == "cosine":
        ref = torch.nn.functional.normalize(ref, dim=1)
    out = []
    for start in range(0, len(queries), 1024):
        q = queries[start : start + 1024].double()
        if metric == "cosine":
            d = 1.0 - torch.nn.functional.normalize(q, dim=1) @ ref.T  # (q, R) cosine distance
        elif metric == "euclidean":
            d = torch.cdist(q, ref)  # (q, R)
        else:
            raise EvaluationError(f"unknown metric {metric!r}")
        out.append(d.topk(k, dim=1, largest=False).values.mean(dim=1))
    return torch.cat(out).numpy() if out else np.zeros(0)


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve of score > threshold => positive (Mann-Whitney U, ties count half)."""
    neg, pos = np.asarray(negatives, dtype=np.float64), np.asarray(positives, dtype=np.float64)
    if not len(neg) or not len(pos):
        raise EvaluationError("AUROC needs at least one negative and one positive score")
    scores = np.concatenate([neg, pos])
    order = np.argsort(scores, kind="mergesort")
    ranks = np.empty(len(scores), dtype=np.float64)
    sorted_scores = scores[order]
    # average ranks (1-based) over ties
    _, start, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = start + (counts + 1) / 2.0
    ranks[order] = np.repeat(avg, counts)
    u = ranks[len(neg) :].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(neg) * len(pos)))


def activations(
    model: Conv3DNet, ds: FrameDataset, idx: np.ndarray, batch_size: int = 256
) -> dict[str, torch.Tensor]:
    """Activations (len(idx), 256) at each extraction point, eval mode, fp32."""
    if not isinstance(model, Conv3DNet):
        raise EvaluationError("the OOD analysis needs a multi-frame (conv3d) model")
    model.eval()
    parts: dict[str, list[torch.Tensor]] = {p: [] for p in EMBEDDING_POINTS}
    with torch.no_grad():
        for start in range(0, len(idx), batch_size):
            emb = model.embeddings(ds.inputs(torch.from_numpy(idx[start : start + batch_size])))
            for p in EMBEDDING_POINTS:
                parts[p].append(emb[p].float())
    return {p: torch.cat(v) for p, v in parts.items()}


@dataclass(frozen=True)
class OodResult:
    """Distances and AUROC of one model at one extraction point with one metric."""

    point: str
    metric: Metric
    same: np.ndarray  # (V,) distances of same-speed validation samples
    novel: np.ndarray  # (N,) distances of novel-speed samples
    auroc: float


def ood_for_model(
    model: Conv3DNet,
    train: tuple[FrameDataset, np.ndarray],
    val: tuple[FrameDataset, np.ndarray],
    novel: tuple[FrameDataset, np.ndarray],
    *,
    k: int = K_NEAREST,
) -> list[OodResult]:
    """One model's results for every extraction point and metric."""
    ref, same, nov = (activations(model, ds, idx) for ds, idx in (train, val, novel))
    results = []
    for metric in METRICS:
        for point in EMBEDDING_POINTS:
            d_same = knn_mean_distance(ref[point], same[point], k=k, metric=metric)
            d_novel = knn_mean_distance(ref[point], nov[point], k=k, metric=metric)
            results.append(OodResult(point, metric, d_same, d_novel, auroc(d_same, d_novel)))
    return results
