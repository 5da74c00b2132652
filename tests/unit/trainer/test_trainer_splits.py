"""Splits: disjoint folds, gaps so no window straddles train and validation, seeded, random 80/20."""

from __future__ import annotations

import numpy as np
import pytest

from tests.unit.trainer.trainer_synthetic import self_labelled
from trainer.datasets import DatasetConfig, build_index
from trainer.errors import SplitError
from trainer.splits import SplitConfig, fold_of, make_split


def _spans(frames: int = 3, shift: int = 0, n: int = 400) -> np.ndarray:
    return build_index(
        [self_labelled(n, deleted=(100, 101))], DatasetConfig(frames=frames, label_shift=shift)
    ).spans


def _records(spans: np.ndarray, idx: np.ndarray) -> set[int]:
    return {r for lo, hi in spans[idx] for r in range(int(lo), int(hi) + 1)}


def test_blocks_are_five_contiguous_disjoint_folds() -> None:
    spans = _spans(frames=1)
    folds = fold_of(len(spans), SplitConfig(kind="blocks"))
    assert sorted(set(folds.tolist())) == [0, 1, 2, 3, 4]
    assert (np.diff(folds) >= 0).all()  # contiguous in time
    vals = [make_split(spans, SplitConfig(kind="blocks", fold=f)).val for f in range(5)]
    assert sum(len(v) for v in vals) == len(spans)
    assert len(np.unique(np.concatenate(vals))) == len(spans)


@pytest.mark.parametrize("shift", [0, 4, -2])
def test_interleaved_folds_leave_gaps_between_train_and_validation(shift: int) -> None:
    spans = _spans(frames=3, shift=shift)
    cfg = SplitConfig(kind="interleaved", n_periods=8, seed=3)
    folds = fold_of(len(spans), cfg)
    period = np.arange(len(spans)) * 8 // len(spans)
    for p in range(8):  # a fifth of every period in every fold
        counts = np.bincount(folds[period == p], minlength=5)
        assert counts.min() >= counts.max() - 1 and counts.min() > 0
    all_val = []
    for fold in range(5):
        split = make_split(spans, SplitConfig(kind="interleaved", n_periods=8, seed=3, fold=fold))
        assert not set(split.train.tolist()) & set(split.val.tolist())
        assert not _records(spans, split.train) & _records(spans, split.val), "a window straddles the split"
        assert split.purged > 0
        all_val.append(split.val)
    assert len(np.unique(np.concatenate(all_val))) == len(spans)  # folds partition the samples


def test_interleaved_assignment_is_seeded() -> None:
    n = 500
    a = fold_of(n, SplitConfig(kind="interleaved", seed=1))
    assert (a == fold_of(n, SplitConfig(kind="interleaved", seed=1))).all()
    assert (a != fold_of(n, SplitConfig(kind="interleaved", seed=2))).any()


def test_random_split_is_80_20_and_seeded() -> None:
    spans = _spans(frames=1)
    s1 = make_split(spans, SplitConfig(kind="random", seed=7))
    s2 = make_split(spans, SplitConfig(kind="random", seed=7))
    s3 = make_split(spans, SplitConfig(kind="random", seed=8))
    assert len(s1.val) == round(0.2 * len(spans)) and len(s1.train) + len(s1.val) == len(spans)
    assert (s1.val == s2.val).all() and not (s1.val == s3.val).all()
    assert s1.to_json()["seed"] == 7 and s1.to_json()["val_samples"] == len(s1.val)


def test_too_few_samples_raise() -> None:
    with pytest.raises(SplitError):
        make_split(_spans(frames=1, n=8)[:3], SplitConfig(kind="blocks"))
    with pytest.raises(SplitError):
        SplitConfig(fold=5)
