"""Regressors from the seed system: ResNet-50 on the wrist image (contact height) and the 1-D
ResNet baseline on the DRS spectrum. Both end in global average pooling and a linear head and
output one normalised value per input (the caller maps it to millimetres)."""

from __future__ import annotations

import torch
from torch import nn

from .resnet import ResNetEncoder


class ResNetRegressor(nn.Module):
    """ResNet encoder + global average pool + linear head → (N,) normalised target.

    ``block="bottleneck", layers=(3, 4, 6, 3), dim=2``: ResNet-50 on an (N, 1, H, W) grey image.
    ``block="basic", layers=(2, 2, 2, 2), dim=1``: the 1-D ResNet on an (N, C, L) spectrum.
    """

    def __init__(
        self,
        *,
        block: str,
        layers: tuple[int, ...],
        width_mult: float,
        in_ch: int,
        dim: int,
        stem_kernel: int = 7,
    ) -> None:
        super().__init__()
        self.encoder = ResNetEncoder(
            block=block, layers=layers, width_mult=width_mult, in_ch=in_ch, dim=dim, stem_kernel=stem_kernel
        )
        self.pool = nn.AdaptiveAvgPool1d(1) if dim == 1 else nn.AdaptiveAvgPool2d(1)
        self.head = nn.Linear(self.encoder.out_channels[-1], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pool(self.encoder(x)[-1]).flatten(1)
        return self.head(y).squeeze(1)


class MeanEnsemble(nn.Module):
    """Regressors of one architecture, trained apart, run on the same input: the mean of their
    (N,) outputs. Averaging members whose errors are not fully correlated lowers the error's
    spread (a deep ensemble); each member keeps its own weights under ``members.<i>``. Exported
    to ONNX the members are independent branches of one graph, which ONNX Runtime can run in
    parallel with two or more inter-op threads (``num_interop_threads``; slower for the shipped
    members, docs/perception.md)."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        self.members = nn.ModuleList(members)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack([m(x) for m in self.members]).mean(0)


def resnet50_height(width_mult: float = 1.0, in_ch: int = 1) -> ResNetRegressor:
    """ResNet-50 (Bottleneck [3, 4, 6, 3]) with a linear head: wrist image → height."""
    return ResNetRegressor(block="bottleneck", layers=(3, 4, 6, 3), width_mult=width_mult, in_ch=in_ch, dim=2)


def resnet1d_spectral(width_mult: float = 1.0, in_ch: int = 1) -> ResNetRegressor:
    """1-D ResNet-18 (BasicBlock [2, 2, 2, 2]) with a linear head: spectrum → height."""
    return ResNetRegressor(block="basic", layers=(2, 2, 2, 2), width_mult=width_mult, in_ch=in_ch, dim=1)
