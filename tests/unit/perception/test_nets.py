"""Network shapes, architecture (block counts) and the width setting."""

from __future__ import annotations

import pytest
import torch

from services.perception.config import ModelSpecs, full_profile
from services.perception.nets import TipDetector, UNetResNet34, resnet1d_spectral, resnet50_height
from services.perception.nets.blocks import BasicBlock, Bottleneck


def _count(model: torch.nn.Module, cls: type) -> int:
    return sum(isinstance(m, cls) for m in model.modules())


def _params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_unet_encoder_is_resnet34_and_output_matches_input_size() -> None:
    net = UNetResNet34(width_mult=0.125).eval()
    assert _count(net.encoder, BasicBlock) == 3 + 4 + 6 + 3
    with torch.no_grad():
        out = net(torch.rand(2, 3, 96, 64))
    assert out.shape == (2, 1, 96, 64)


def test_height_regressor_is_resnet50_with_linear_head() -> None:
    net = resnet50_height(0.125).eval()
    assert _count(net.encoder, Bottleneck) == 16
    assert isinstance(net.head, torch.nn.Linear)
    with torch.no_grad():
        assert net(torch.rand(3, 1, 64, 64)).shape == (3,)


def test_spectral_baseline_is_one_dimensional() -> None:
    net = resnet1d_spectral(0.25).eval()
    assert any(isinstance(m, torch.nn.Conv1d) for m in net.modules())
    assert not any(isinstance(m, torch.nn.Conv2d) for m in net.modules())
    with torch.no_grad():
        assert net(torch.rand(4, 1, 128)).shape == (4,)


@pytest.mark.parametrize("stride", [4, 8])
def test_tip_detector_grid_matches_head_stride(stride: int) -> None:
    net = TipDetector(width_mult=0.125, depth_mult=0.33, head_stride=stride).eval()
    with torch.no_grad():
        out = net(torch.rand(1, 3, 120, 160))
    assert out.shape == (1, 7, 120 // stride, 160 // stride)


def test_width_mult_scales_the_same_architecture() -> None:
    slim, wide = resnet50_height(0.125), resnet50_height(0.5)
    assert _count(slim, Bottleneck) == _count(wide, Bottleneck)
    assert _params(wide) > 8 * _params(slim)


def test_full_profile_is_seed_sized_and_slim_is_default() -> None:
    full, slim = full_profile(), ModelSpecs()
    assert full.light.width_mult == 1.0 and full.height.width_mult == 1.0
    assert slim.light.width_mult < full.light.width_mult
    assert slim.tip.input_hw[0] * slim.tip.input_hw[1] < full.tip.input_hw[0] * full.tip.input_hw[1]
    # width 1: the standard ResNet-50 widths (2048 features into the head)
    assert resnet50_height(1.0).head.in_features == 2048
