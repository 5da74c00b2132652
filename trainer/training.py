"""The training loop: MSE, AdamW, batch 128, early stopping (patience 5, best weights back), <= 100 epochs.

On CPU it trains under bf16 autocast with channels-last weights where the CPU has native bf16
(AVX512-BF16/AMX, checked through oneDNN), else fp32; on CUDA it uses bf16 autocast where supported.
Inputs come from a `FrameDataset` whose frames were decoded once, so an epoch only gathers uint8 rows.

Batch normalisation (the 3D CNN): the running statistics a BatchNorm layer keeps while training are an
exponential average with Keras' momentum 0.99 (torch 0.01), i.e. over the last ~100 steps, started at mean 0,
variance 1. On datasets of the paper's size or smaller that is only a few epochs of steps, and the layers'
inputs have a variance far below 1 (~2e-6 against a running_var still ~0.04 after a 4,000-frame run; the
same order with weight decay 0, so it is not AdamW's doing), so the eval-mode network, the one exported to
ONNX and driven, predicted a near constant (val MAE 0.32 in eval mode, 0.031 with batch statistics). A
larger momentum would only shorten the lag, by an amount that depends on dataset size and schedule, so
`recompute_batchnorm` replaces the running statistics with the exact mean and variance of each layer's
input over the training samples, in eval mode (dropout off, the earlier layers already recomputed): before
every validation (on a seeded subsample of at most BN_EPOCH_SAMPLES training samples, so early stopping
judges the network that will be deployed) and on the whole training set once training ends, before the
final validation and the ONNX export. Eval-mode predictions then match batch-statistics ones (that run:
val MAE 0.024 in eval mode and in ONNX).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from trainer.datasets import FrameDataset

Precision = Literal["auto", "bf16", "fp32"]
EpochCallback = Callable[[dict[str, Any]], None]
BN_EPOCH_SAMPLES = 1024  # training samples the per-epoch BatchNorm recompute uses (the final one uses all)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; the defaults are the paper's (Donkey's) and are stored in every card."""

    batch_size: int = 128
    max_epochs: int = 100
    patience: int = 5
    learning_rate: float = 1e-3  # AdamW defaults
    weight_decay: float = 1e-2
    seed: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda" | "cuda:N"
    precision: Precision = "auto"
    channels_last: bool = True
    threads: int | None = None  # torch intra-op threads; None = torch's default

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when available, else cpu."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def bf16_supported(device: torch.device) -> bool:
    """Whether bf16 autocast runs natively (not emulated) on this device."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def resolve_precision(precision: Precision, device: torch.device) -> Literal["bf16", "fp32"]:
    if precision == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    return precision


@dataclass
class TrainResult:
    """What a training run produced (the model holds the best weights)."""

    model: nn.Module
    epochs: list[int] = field(default_factory=list)
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float | None] = field(default_factory=list)  # None: trained without validation
    best_epoch: int = 0
    best_val_loss: float = math.inf  # stays inf without validation
    stopped_early: bool = False
    samples_per_s: float = 0.0  # median over epochs, training steps only
    precision: str = "fp32"
    device: str = "cpu"
    batchnorm_samples: int = 0  # training samples the final BatchNorm statistics were computed on (0: no BN)

    @property
    def validated(self) -> bool:
        return any(v is not None for v in self.val_loss)

    def curves(self) -> dict[str, list[float | None] | list[float] | list[int]]:
        return {"epoch": self.epochs, "train_loss": self.train_loss, "val_loss": self.val_loss}


def prepare_model(model: nn.Module, device: torch.device, channels_last: bool) -> nn.Module:
    """Move to device; channels-last weights for the convolutions when asked."""
    model = model.to(device)
    if channels_last:
        conv3d = any(isinstance(m, nn.Conv3d) for m in model.modules())
        fmt = torch.channels_last_3d if conv3d else torch.channels_last
        model = model.to(memory_format=fmt)  # type: ignore[call-overload]
    return model


def _autocast(device: torch.device, precision: str) -> torch.autocast:
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """The model's BatchNorm layers in the order a forward pass calls them (registration order otherwise)."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def _forward_order(model: nn.Module, layers: list[nn.Module], x: torch.Tensor) -> list[nn.Module]:
    called: list[nn.Module] = []
    hooks = [
        m.register_forward_pre_hook(lambda m, _: called.append(m) if m not in called else None)
        for m in layers
    ]
    try:
        with torch.no_grad():
            model(x)
    finally:
        for h in hooks:
            h.remove()
    return called + [m for m in layers if m not in called]


class _Moments:
    """Per-channel count, shifted sum and sum of squares of a BatchNorm layer's input, in float64."""

    def __init__(self) -> None:
        self.shift: torch.Tensor | None = None
        self.s1 = self.s2 = torch.zeros(0, dtype=torch.float64)
        self.count = 0

    def __call__(self, _module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
        x = inputs[0].detach().double().transpose(0, 1).reshape(inputs[0].shape[1], -1)  # (C, samples...)
        if self.shift is None:  # shifted sums: no cancellation when the variance is << mean^2
            self.shift = x[:, :1].clone()
            self.s1, self.s2 = torch.zeros_like(x[:, 0]), torch.zeros_like(x[:, 0])
        d = x - self.shift
        self.s1 += d.sum(dim=1)
        self.s2 += d.square().sum(dim=1)
        self.count += x.shape[1]

    def mean_var(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, unbiased variance) per channel."""
        assert self.shift is not None and self.count > 1
        m = self.s1 / self.count
        var = (self.s2 / self.count - m.square()).clamp(min=0.0) * (self.count / (self.count - 1))
        return self.shift[:, 0] + m, var


def recompute_batchnorm(
    model: nn.Module, ds: FrameDataset, idx: np.ndarray, *, device: torch.device, batch_size: int = 256
) -> int:
    """Set every BatchNorm layer's running mean and variance (unbiased) to those of its input over samples
    idx, computed exactly in float64, one layer at a time in forward order with the model in eval mode, so
    each layer sees its input as the deployed (eval-mode, dropout-off, fp32) network computes it. Returns
    the number of samples used (0 when the model has no BatchNorm or idx is empty). Leaves eval mode on."""
    layers = batchnorm_layers(model)
    if not layers or len(idx) < 2:
        return 0
    model.eval()
    probe = ds.inputs(torch.from_numpy(idx[:2])).to(device)
    for bn in _forward_order(model, list(layers), probe):
        moments = _Moments()
        hook = bn.register_forward_pre_hook(moments)
        try:
            with torch.no_grad():
                for start in range(0, len(idx), batch_size):
                    model(ds.inputs(torch.from_numpy(idx[start : start + batch_size])).to(device))
        finally:
            hook.remove()
        mean, var = moments.mean_var()
        assert isinstance(bn.running_mean, torch.Tensor) and isinstance(bn.running_var, torch.Tensor)
        bn.running_mean.copy_(mean.to(bn.running_mean.dtype))
        bn.running_var.copy_(var.to(bn.running_var.dtype))
    return len(idx)


def evaluate_loss(
    model: nn.Module,
    ds: FrameDataset,
    idx: np.ndarray,
    *,
    batch_size: int,
    device: torch.device,
    precision: str,
) -> tuple[float, float]:
    """(MSE, MAE) of the model on samples idx, in eval mode."""
    model.eval()
    sq = ab = 0.0
    with torch.no_grad(), _autocast(device, precision):
        for start in range(0, len(idx), batch_size):
            x, y = ds.batch(torch.from_numpy(idx[start : start + batch_size]))
            err = model(x.to(device)).float() - y.to(device)
            sq += float(err.square().sum())
            ab += float(err.abs().sum())
    return sq / len(idx), ab / len(idx)


def train(
    model: nn.Module,
    ds: FrameDataset,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    config: TrainConfig,
    *,
    on_epoch: EpochCallback | None = None,
    progress: bool = True,
) -> TrainResult:
    """Fit `model` on train_idx, early-stopping on val_idx; returns the result with best weights restored.

    With an empty val_idx (split ``all``) it trains exactly max_epochs epochs and keeps the last weights.
    """
    from tqdm import tqdm

    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    precision = resolve_precision(config.precision, device)
    model = prepare_model(model, device, config.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(config.seed)
    result = TrainResult(model=model, precision=precision, device=str(device))
    best_state = copy.deepcopy(model.state_dict())
    rates: list[float] = []
    since_best = 0
    validate = len(val_idx) > 0
    with_bn = bool(batchnorm_layers(model))
    bn_rng = np.random.default_rng(config.seed)  # its own stream: shuffling stays as without BatchNorm
    started = time.perf_counter()
    train_t = torch.from_numpy(train_idx)
    for epoch in range(1, config.max_epochs + 1):
        model.train()
        order = train_t[torch.randperm(len(train_t), generator=gen)]
        total, seen = 0.0, 0
        t0 = time.perf_counter()
        bar = tqdm(
            range(0, len(order), config.batch_size),
            desc=f"epoch {epoch}/{config.max_epochs}",
            unit="batch",
            leave=False,
            disable=not progress,
        )
        for start in bar:
            x, y = ds.batch(order[start : start + config.batch_size])
            x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
            with _autocast(device, precision):
                loss = nn.functional.mse_loss(model(x).float(), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(y)
            seen += len(y)
            bar.set_postfix(train_loss=f"{total / seen:.4f}", val_loss=f"{result.best_val_loss:.4f}")
        rates.append(seen / (time.perf_counter() - t0))
        result.epochs.append(epoch)
        result.train_loss.append(total / seen)
        val_loss: float | None = None
        val_mae: float | None = None
        if validate:
            if with_bn:  # judge the network as it will be deployed: eval mode with population statistics
                sub = train_idx
                if len(sub) > BN_EPOCH_SAMPLES:
                    sub = np.sort(bn_rng.choice(train_idx, BN_EPOCH_SAMPLES, replace=False))
                recompute_batchnorm(model, ds, sub, device=device)
            val_loss, val_mae = evaluate_loss(
                model, ds, val_idx, batch_size=256, device=device, precision=precision
            )
        result.val_loss.append(val_loss)
        if val_loss is None:
            result.best_epoch = epoch  # no validation: the last epoch is the model
        elif val_loss < result.best_val_loss:
            result.best_val_loss, result.best_epoch, since_best = val_loss, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            since_best += 1
        elapsed = time.perf_counter() - started
        if on_epoch is not None:
            on_epoch(
                {
                    "epoch": epoch,
                    "max_epochs": config.max_epochs,
                    "train_loss": total / seen,
                    "val_loss": val_loss,
                    "val_mae": val_mae,
                    "best_val_loss": result.best_val_loss if validate else None,
                    "best_epoch": result.best_epoch,
                    "samples_per_s": rates[-1],
                    "elapsed_s": elapsed,
                    "eta_s": elapsed / epoch * (config.max_epochs - epoch),
                    "eta_if_no_improvement_s": (
                        elapsed / epoch * (config.patience - since_best) if validate else None
                    ),
                }
            )
        if progress:
            val_text = f"val_loss {val_loss:.5f}" if val_loss is not None else "no validation"
            tqdm.write(f"epoch {epoch}: train_loss {total / seen:.5f}  {val_text}  {rates[-1]:.0f} samples/s")
        if since_best >= config.patience:
            result.stopped_early = True
            break
    if validate:
        model.load_state_dict(best_state)
    result.batchnorm_samples = recompute_batchnorm(model, ds, train_idx, device=device)  # exact, all samples
    model.eval()
    result.samples_per_s = float(np.median(rates))
    return result
