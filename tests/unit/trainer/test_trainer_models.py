"""The paper's two networks: parameter counts computed by hand from its tables, shapes, embeddings."""

from __future__ import annotations

import pytest
import torch

from trainer.errors import ModelError
from trainer.models import Conv3DNet, DonkeyLinear, build_model, count_parameters


def test_single_frame_parameter_count_matches_the_table() -> None:
    # 120x160 valid convs: 58x78 -> 27x37 -> 12x17 -> 10x15 -> 8x13, so flatten = 64 * 8 * 13 = 6656
    convs = (
        (5 * 5 * 3 * 24 + 24) + (5 * 5 * 24 * 32 + 32) + (5 * 5 * 32 * 64 + 64) + 2 * (3 * 3 * 64 * 64 + 64)
    )
    dense = (6656 * 100 + 100) + (100 * 50 + 50) + (50 * 1 + 1)
    assert convs + dense == 816_977
    assert count_parameters(DonkeyLinear(120, 160)) == 816_977


def test_multi_frame_parameter_count_matches_the_table() -> None:
    # 3x60x160: conv(3,3,3)/(1,3,3) -> 1x20x53, pool -> 1x10x26, conv -> 1x8x24, pool -> 1x4x12,
    # conv -> 1x2x10, pool -> 1x1x5, so flatten = 32 * 5 = 160
    convs = (3 * 3 * 3 * 3 * 16 + 16) + (3 * 3 * 16 * 32 + 32) + (3 * 3 * 32 * 32 + 32)
    dense = (160 * 128 + 128) + 2 * 128 + (128 * 256 + 256) + 2 * 256 + (256 * 1 + 1)  # BN: gamma and beta
    assert convs + dense == 69_857
    assert count_parameters(Conv3DNet(3, 60, 160)) == 69_857


def test_shapes_and_embedding_points() -> None:
    single = build_model("linear", (120, 160, 3)).eval()
    assert single(torch.rand(2, 120, 160, 3)).shape == (2, 1)
    multi = build_model("conv3d", (3, 60, 160, 3)).eval()
    x = torch.rand(4, 3, 60, 160, 3)
    emb = multi.embeddings(x)  # type: ignore[operator]
    assert {k: tuple(v.shape) for k, v in emb.items()} == {
        "dense": (4, 256),
        "batchnorm": (4, 256),
        "relu": (4, 256),
    }
    assert (emb["relu"] >= 0).all() and torch.allclose(emb["relu"], emb["batchnorm"].clamp(min=0))
    assert torch.allclose(multi(x), multi.out(emb["relu"]), atol=1e-6)  # type: ignore[operator]


def test_too_small_inputs_raise() -> None:
    with pytest.raises(ModelError, match="61 rows"):
        DonkeyLinear(60, 160)  # the paper's 60-row crop does not fit its own valid-padding table
    DonkeyLinear(61, 160)
    with pytest.raises(ModelError):
        Conv3DNet(3, 30, 160)
    with pytest.raises(ModelError):
        build_model("resnet", (120, 160, 3))
