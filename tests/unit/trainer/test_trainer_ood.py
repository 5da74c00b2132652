"""OOD analysis: kNN distances and AUROC on constructed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.errors import EvaluationError
from trainer.ood import auroc, knn_mean_distance


def test_auroc_known_values_and_ties() -> None:
    assert auroc(np.array([0.1, 0.2]), np.array([0.3, 0.4])) == 1.0
    assert auroc(np.array([0.3, 0.4]), np.array([0.1, 0.2])) == 0.0
    assert auroc(np.array([0.1, 0.5]), np.array([0.5, 0.9])) == pytest.approx(0.875)  # one tie counts half
    with pytest.raises(EvaluationError):
        auroc(np.array([]), np.array([1.0]))


def test_knn_distance_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    ref, q = torch.randn(50, 8, generator=g), torch.randn(7, 8, generator=g)
    d = torch.cdist(q, ref)
    assert np.allclose(knn_mean_distance(ref, q), d.sort(dim=1).values[:, :5].mean(dim=1).numpy(), atol=1e-6)
    cos = 1 - torch.nn.functional.normalize(q, dim=1) @ torch.nn.functional.normalize(ref, dim=1).T
    want = cos.sort(dim=1).values[:, :5].mean(dim=1).numpy()
    assert np.allclose(knn_mean_distance(ref, q, metric="cosine"), want, atol=1e-6)


@pytest.mark.parametrize("metric", ["euclidean", "cosine"])
def test_auroc_near_one_when_separable_and_near_half_when_identical(metric: str) -> None:
    g = torch.Generator().manual_seed(1)
    centre, other = torch.zeros(16), torch.zeros(16)
    centre[0], other[1] = 4.0, 4.0  # other: a different direction (cosine) and place (Euclidean)
    ref = torch.randn(400, 16, generator=g) + centre
    same = torch.randn(300, 16, generator=g) + centre
    shifted = torch.randn(300, 16, generator=g) + other
    d_same = knn_mean_distance(ref, same, metric=metric)  # type: ignore[arg-type]
    d_shift = knn_mean_distance(ref, shifted, metric=metric)  # type: ignore[arg-type]
    assert auroc(d_same, d_shift) > 0.97
    d_other = knn_mean_distance(ref, torch.randn(300, 16, generator=g) + centre, metric=metric)  # type: ignore[arg-type]
    assert abs(auroc(d_same, d_other) - 0.5) < 0.08
