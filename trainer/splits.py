"""Train/validation splits of a sample sequence (samples in time order), all seeded and reproducible.

- ``blocks``: 5 contiguous time blocks; fold f validates on block f (the paper's single-frame CV).
- ``interleaved``: the time axis is cut into periods and a fifth of each period goes to each fold, in a
  seeded order per period (the paper's multi-frame CV: every fold spans the whole recording).
- ``random``: a seeded random 80/20 split (the paper's delay study).
- ``all``: every sample trains, none validates (the on-policy model, after cross-validation chose the
  epoch count): no validation metrics, no early stopping (docs/trainer.md).

With ``purge`` (default for blocks and interleaved), training samples that share any record — a frame
or the label — with a validation stretch are dropped, which leaves the gaps that keep overlapping
3-frame windows (and shifted labels) from straddling train and validation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from trainer.errors import SplitError

SplitKind = Literal["blocks", "interleaved", "random", "all"]
SPLIT_KINDS: tuple[SplitKind, ...] = ("blocks", "interleaved", "random", "all")


@dataclass(frozen=True)
class SplitConfig:
    """Which split, which fold, which seed; stored in every model card."""

    kind: SplitKind = "blocks"
    n_folds: int = 5
    fold: int = 0
    n_periods: int = 10  # interleaved only: periods along time
    val_fraction: float = 0.2  # random only
    seed: int = 0
    purge: bool = True  # blocks/interleaved: drop training samples that touch a validation record

    def __post_init__(self) -> None:
        if self.kind not in SPLIT_KINDS:
            raise SplitError(f"unknown split kind {self.kind!r}; choose one of {SPLIT_KINDS}")
        if self.n_folds < 2 or not 0 <= self.fold < self.n_folds:
            raise SplitError(
                f"need n_folds >= 2 and 0 <= fold < n_folds, got fold {self.fold} of {self.n_folds}"
            )
        if self.n_periods < 1 or not 0.0 < self.val_fraction < 1.0:
            raise SplitError("need n_periods >= 1 and 0 < val_fraction < 1")


@dataclass(frozen=True)
class Split:
    """Sorted sample indexes for training and validation, and how many were purged for gaps."""

    config: SplitConfig
    train: np.ndarray  # (T,) int64
    val: np.ndarray  # (V,) int64
    purged: int

    def to_json(self) -> dict[str, Any]:
        return {
            **asdict(self.config),
            "train_samples": len(self.train),
            "val_samples": len(self.val),
            "purged_samples": self.purged,
        }


def fold_of(n: int, config: SplitConfig) -> np.ndarray:
    """(n,) fold number of each sample for blocks or interleaved folds."""
    if config.kind in ("random", "all"):
        raise SplitError(f"{config.kind} splits have no folds")
    i = np.arange(n)
    if config.kind == "blocks":
        return (i * config.n_folds // n).astype(np.int64)
    rng = np.random.default_rng(config.seed)
    period = i * config.n_periods // n
    folds = np.empty(n, dtype=np.int64)
    for p in range(config.n_periods):
        members = np.flatnonzero(period == p)
        if not len(members):
            continue
        part = (np.arange(len(members)) * config.n_folds) // len(members)
        folds[members] = rng.permutation(config.n_folds)[part]
    return folds


def _stretches(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of each run of True in mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def make_split(spans: np.ndarray, config: SplitConfig) -> Split:
    """Split samples whose record spans are `spans` (S, 2) in time order; raises SplitError."""
    n = len(spans)
    if config.kind == "all":
        if n < 1:
            raise SplitError("no samples to train on")
        return Split(config, np.arange(n, dtype=np.int64), np.empty(0, dtype=np.int64), 0)
    if config.kind == "random":
        n_val = round(n * config.val_fraction)
        if n_val < 1 or n_val >= n:
            raise SplitError(f"{n} samples are too few for a {config.val_fraction:.0%} validation split")
        perm = np.random.default_rng(config.seed).permutation(n)
        return Split(config, np.sort(perm[n_val:]), np.sort(perm[:n_val]), 0)
    if n < config.n_folds * (config.n_periods if config.kind == "interleaved" else 1):
        raise SplitError(f"{n} samples are too few for {config.n_folds} folds of this split")
    is_val = fold_of(n, config) == config.fold
    touched = np.zeros(n, dtype=bool)
    if config.purge:
        for start, end in _stretches(is_val):
            lo, hi = spans[start:end, 0].min(), spans[start:end, 1].max()
            touched |= (spans[:, 0] <= hi) & (spans[:, 1] >= lo)
    train = np.flatnonzero(~is_val & ~touched)
    val = np.flatnonzero(is_val)
    if not len(train) or not len(val):
        raise SplitError(f"fold {config.fold} leaves an empty training or validation set")
    return Split(config, train, val, int((~is_val & touched).sum()))
