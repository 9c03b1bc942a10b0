"""Building blocks shared by every perception network, written once for 1-D and 2-D inputs.

``dim`` selects ``Conv1d``/``BatchNorm1d`` (spectra) or ``Conv2d``/``BatchNorm2d`` (images), so
the ResNet blocks below serve the UNet encoder, the height regressor and the spectral baseline.
"""

from __future__ import annotations

import torch
from torch import nn

_CONV = {1: nn.Conv1d, 2: nn.Conv2d}
_BN = {1: nn.BatchNorm1d, 2: nn.BatchNorm2d}


def scaled(channels: int, width_mult: float, divisor: int = 4, minimum: int = 4) -> int:
    """``channels * width_mult`` rounded to a multiple of ``divisor`` (at least ``minimum``)."""
    return max(minimum, int(round(channels * width_mult / divisor)) * divisor)


class ConvBnAct(nn.Sequential):
    """Convolution (no bias) + batch norm + activation (ReLU, or SiLU as in YOLO-v5)."""

    def __init__(
        self,
        cin: int,
        cout: int,
        k: int = 3,
        stride: int = 1,
        *,
        dim: int = 2,
        act: str = "relu",
        groups: int = 1,
    ) -> None:
        layers: list[nn.Module] = [
            _CONV[dim](cin, cout, k, stride, k // 2, groups=groups, bias=False),
            _BN[dim](cout),
        ]
        if act == "relu":
            layers.append(nn.ReLU(inplace=True))
        elif act == "silu":
            layers.append(nn.SiLU(inplace=True))
        elif act != "none":
            raise ValueError(f"unknown activation {act!r}")
        super().__init__(*layers)


def _shortcut(cin: int, cout: int, stride: int, dim: int) -> nn.Module:
    if stride == 1 and cin == cout:
        return nn.Identity()
    return ConvBnAct(cin, cout, 1, stride, dim=dim, act="none")


class BasicBlock(nn.Module):
    """ResNet-18/34 block: two 3-wide convolutions and a residual connection."""

    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, *, dim: int = 2) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(
            ConvBnAct(cin, planes, 3, stride, dim=dim),
            ConvBnAct(planes, cout, 3, 1, dim=dim, act="none"),
        )
        self.shortcut = _shortcut(cin, cout, stride, dim)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.shortcut(x))


class Bottleneck(nn.Module):
    """ResNet-50 block: 1×1 reduce, 3×3 (strided), 1×1 expand by 4, residual connection."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, *, dim: int = 2) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.body = nn.Sequential(
            ConvBnAct(cin, planes, 1, 1, dim=dim),
            ConvBnAct(planes, planes, 3, stride, dim=dim),
            ConvBnAct(planes, cout, 1, 1, dim=dim, act="none"),
        )
        self.shortcut = _shortcut(cin, cout, stride, dim)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.shortcut(x))


BLOCKS: dict[str, type[BasicBlock] | type[Bottleneck]] = {"basic": BasicBlock, "bottleneck": Bottleneck}
