"""Datasets: label shift alignment, windows that never cross gaps, skip, crop, statistics, decode once."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from tests.unit.trainer.trainer_synthetic import self_labelled
from trainer.datasets import DatasetConfig, build_dataset, build_index, runs_of
from trainer.errors import DatasetError

DELETED = (10, 11, 25)
SEGMENT_BREAKS = (40,)
SEQ_GAPS = (55,)


def _recording(n: int = 70) -> object:
    return self_labelled(n, deleted=DELETED, segment_breaks=SEGMENT_BREAKS, seq_gaps=SEQ_GAPS)


def _run_id(n: int = 70) -> np.ndarray:
    """Which run every record belongs to, by construction (deleted -> -1)."""
    rid = np.full(n, -1)
    bounds = [0, 10, 12, 25, 26, 40, 55, n]  # deleted 10, 11, 25; segment at 40; dropped frame before 55
    for k, (a, b) in enumerate(itertools.pairwise(bounds)):
        rid[a:b] = k
    rid[list(DELETED)] = -1
    return rid


def test_runs_break_at_deletions_segments_and_seq_gaps() -> None:
    runs = runs_of(_recording())  # type: ignore[arg-type]
    assert [(int(r[0]), int(r[-1])) for r in runs] == [(0, 9), (12, 24), (26, 39), (40, 54), (55, 69)]


@pytest.mark.parametrize("shift_ms", [-100, -50, 0, 50, 100, 150, 200])
@pytest.mark.parametrize("frames", [1, 3])
def test_label_shift_pairs_frame_t_with_label_t_plus_k(shift_ms: int, frames: int) -> None:
    rs = _recording()
    cfg = DatasetConfig.with_shift_ms(shift_ms, frames=frames)
    k = shift_ms // 50
    idx = build_index([rs], cfg)  # type: ignore[list-item]
    rid = _run_id()
    # The label encodes its own record index, so alignment can be read off the label.
    assert np.allclose(idx.labels * 1000.0, idx.frame_records[:, -1] + k, atol=1e-3)
    assert (idx.label_records == idx.frame_records[:, -1] + k).all()
    touched = np.concatenate([idx.frame_records, idx.label_records[:, None]], axis=1)
    assert (rid[touched] >= 0).all(), "a deleted record was used"
    assert (rid[touched] == rid[touched[:, :1]]).all(), "a sample crosses a run boundary"
    assert (np.diff(idx.frame_records, axis=1) == 1).all()
    # every possible sample is there: per run of length L, t runs over max(F-1, -k) .. L-1-max(k, 0)
    lengths = [10, 13, 14, 15, 15]
    assert len(idx.labels) == sum(max(0, n - max(frames - 1, -k) - max(k, 0)) for n in lengths)


def test_windows_never_cross_recordings() -> None:
    a, b = self_labelled(12, source_id="a"), self_labelled(12, source_id="b")
    idx = build_index([a, b], DatasetConfig(frames=3, label_shift=1))
    source = idx.frame_records // 12
    assert (source == source[:, :1]).all() and ((idx.label_records // 12) == source[:, 0]).all()
    assert len(idx.labels) == 2 * (12 - 2 - 1)


def test_skip_every_other_frame_makes_synthetic_fast_windows() -> None:
    idx = build_index([self_labelled(30)], DatasetConfig(frames=3, skip=2, label_shift=1))
    assert (np.diff(idx.frame_records, axis=1) == 2).all()
    assert (idx.label_records == idx.frame_records[:, -1] + 2).all()
    assert (idx.frame_records % 2 == 0).all()


def test_dataset_decodes_each_frame_once_crops_and_scales() -> None:
    rs = self_labelled(20, shape=(24, 16))
    ds = build_dataset([rs], DatasetConfig(frames=3, crop_top=8))
    assert ds.frames.dtype == torch.uint8 and ds.frames.shape == (20, 16, 16, 3)
    x, y = ds.batch(torch.arange(len(ds)))
    assert x.shape == (18, 3, 16, 16, 3) and y.shape == (18, 1)
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    # pixels encode the record index: the last frame of sample s is record s + 2
    assert torch.allclose(x[:, -1, 0, 0, 0] * 255, torch.arange(18.0) + 2, atol=1.5)


def test_interframe_difference_statistic() -> None:
    # pixel value = index, so consecutive kept frames differ by 1 (or 2 with skip=2), never across the gap
    slow = build_dataset([self_labelled(30, deleted=(15,))], DatasetConfig()).stats()
    fast = build_dataset([self_labelled(30, deleted=(15,))], DatasetConfig(skip=2)).stats()
    assert slow["frame_pairs"] == 14 + 13
    assert slow["interframe_mean_abs_diff"] == pytest.approx(1.0, abs=0.3)
    assert fast["interframe_mean_abs_diff"] == pytest.approx(2.0, abs=0.3)
    assert fast["interframe_mean_sq_diff"] == pytest.approx(4.0, abs=1.2)


def test_bad_configs_raise() -> None:
    with pytest.raises(DatasetError):
        DatasetConfig(frames=2)
    with pytest.raises(DatasetError):
        DatasetConfig.with_shift_ms(30)
    with pytest.raises(DatasetError):
        build_index([self_labelled(3)], DatasetConfig(frames=3, label_shift=2))
    with pytest.raises(DatasetError):
        build_dataset([self_labelled(5)], DatasetConfig(crop_top=16))
