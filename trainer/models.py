"""The paper's two steering networks, exactly as its tables give them (valid padding throughout).

Both take images as the camera gives them, RGB scaled to [0, 1], channels last, and return steering:

- `DonkeyLinear` (Table "architecture_single", the Donkey Car default "linear" model):
  (B, H, W, 3) -> (B, 1). Five convolutions with ReLU and dropout 0.2, dense 100 and 50 with ReLU and
  dropout 0.2, dense 1. With valid padding the stack needs H >= 61 rows: the paper's 60-row crop would
  leave the fifth convolution a 0-row input, so such heights raise ModelError (crop 59 rows instead).
- `Conv3DNet` (Table "architecture_multi"): (B, 3, H, W, 3) -> (B, 1). Conv3d/max-pool x3, then
  dense 128 and dense 256, each with batch normalisation, ReLU and dropout 0.2, and dense 1. The
  256-wide layer is the paper's "final embedding layer" for the OOD analysis (`embeddings`).

Batch normalisation uses Keras' defaults (momentum 0.99, epsilon 1e-3), which the paper's Donkey
setup trained with.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from trainer.errors import ModelError

Architecture = Literal["linear", "conv3d"]
ARCHITECTURES: tuple[Architecture, ...] = ("linear", "conv3d")
EMBEDDING_POINTS = ("dense", "batchnorm", "relu")  # the paper's three extraction points


def _valid(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


def _batchnorm(n: int) -> nn.BatchNorm1d:
    return nn.BatchNorm1d(n, eps=1e-3, momentum=0.01)  # Keras defaults (torch momentum = 1 - 0.99)


class DonkeyLinear(nn.Module):
    """Single-frame lateral-control CNN: (B, H, W, 3) in [0, 1] -> steering (B, 1)."""

    CONVS = ((24, 5, 2), (32, 5, 2), (64, 5, 2), (64, 3, 1), (64, 3, 1))  # filters, size, stride

    def __init__(self, height: int = 120, width: int = 160, dropout: float = 0.2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels, h, w = 3, height, width
        for filters, size, stride in self.CONVS:
            h, w = _valid(h, size, stride), _valid(w, size, stride)
            if h < 1 or w < 1:
                raise ModelError(
                    f"a {height}x{width} input is too small for the single-frame network (valid padding "
                    f"needs at least 61 rows and 61 columns)"
                )
            layers += [nn.Conv2d(channels, filters, size, stride), nn.ReLU(), nn.Dropout(dropout)]
            channels = filters
        self.features = nn.Sequential(*layers)  # (B, 3, H, W) -> (B, 64, h, w); 120x160 -> 8x13
        self.flat_features = channels * h * w  # 6656 at 120x160
        self.head = nn.Sequential(
            nn.Flatten(),
            nn.Linear(self.flat_features, 100),  # (B, 100)
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(100, 50),  # (B, 50)
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(50, 1),  # (B, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 3, 1, 2)  # (B, H, W, 3) -> (B, 3, H, W), channels-last in memory
        return self.head(self.features(x))


class Conv3DNet(nn.Module):
    """Multi-frame lateral-control 3D CNN: (B, F, H, W, 3) in [0, 1] -> steering (B, 1)."""

    def __init__(self, frames: int = 3, height: int = 60, width: int = 160, dropout: float = 0.2) -> None:
        super().__init__()
        d, h, w = _valid(frames, 3, 1), _valid(height, 3, 3), _valid(width, 3, 3)  # conv 16 (3,3,3) s (1,3,3)
        for _ in range(2):
            d, h, w = d, _valid(h // 2, 3, 1), _valid(w // 2, 3, 1)  # pool (1,2,2), conv (1,3,3)
        d, h, w = d, h // 2, w // 2
        if min(d, h, w) < 1:
            raise ModelError(f"a {frames}x{height}x{width} input is too small for the multi-frame network")
        self.features = nn.Sequential(
            nn.Conv3d(3, 16, (3, 3, 3), stride=(1, 3, 3)),  # (B, 16, F-2, (H-3)//3+1, (W-3)//3+1)
            nn.ReLU(),
            nn.MaxPool3d((1, 2, 2), stride=(1, 2, 2)),
            nn.Conv3d(16, 32, (1, 3, 3)),
            nn.ReLU(),
            nn.MaxPool3d((1, 2, 2), stride=(1, 2, 2)),
            nn.Conv3d(32, 32, (1, 3, 3)),
            nn.ReLU(),
            nn.MaxPool3d((1, 2, 2), stride=(1, 2, 2)),  # (B, 32, 1, 1, 5) at 3x60x160
        )
        self.flat_features = 32 * d * h * w  # 160 at 3x60x160
        self.dense1 = nn.Linear(self.flat_features, 128)
        self.bn1 = _batchnorm(128)
        self.dense2 = nn.Linear(128, 256)
        self.bn2 = _batchnorm(256)
        self.dropout = nn.Dropout(dropout)
        self.out = nn.Linear(256, 1)

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 4, 1, 2, 3)  # (B, F, H, W, 3) -> (B, 3, F, H, W), channels-last in memory
        x = self.features(x).flatten(1)  # (B, flat_features)
        x = self.dropout(torch.relu(self.bn1(self.dense1(x))))  # (B, 128)
        return self.dense2(x)  # (B, 256): the "dense" extraction point

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.bn2(self._hidden(x)))  # (B, 256)
        return self.out(self.dropout(x))  # (B, 1)

    def embeddings(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """The 256-wide embedding at the paper's three points: dense, batchnorm, relu; each (B, 256)."""
        dense = self._hidden(x)
        bn = self.bn2(dense)
        return {"dense": dense, "batchnorm": bn, "relu": torch.relu(bn)}


def build_model(architecture: str, input_shape: tuple[int, ...]) -> nn.Module:
    """The named network for one input of `input_shape` ((H, W, 3) or (F, H, W, 3)); raises ModelError."""
    if architecture == "linear":
        if len(input_shape) != 3:
            raise ModelError(f"the single-frame network takes (H, W, 3) inputs, got {input_shape}")
        return DonkeyLinear(input_shape[0], input_shape[1])
    if architecture == "conv3d":
        if len(input_shape) != 4:
            raise ModelError(f"the multi-frame network takes (F, H, W, 3) inputs, got {input_shape}")
        return Conv3DNet(input_shape[0], input_shape[1], input_shape[2])
    raise ModelError(f"unknown architecture {architecture!r}; choose one of {ARCHITECTURES}")


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (batch-norm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
