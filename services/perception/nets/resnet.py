"""A ResNet encoder for 1-D or 2-D inputs (He et al. 2016), scaled by one ``width_mult``.

``layers=[3, 4, 6, 3]`` with :class:`BasicBlock` is ResNet-34, with :class:`Bottleneck` ResNet-50.
``width_mult=1`` gives the standard 64/128/256/512 planes; the slim CPU setting uses 1/8 of that.
"""

from __future__ import annotations

import torch
from torch import nn

from .blocks import _BN, _CONV, BLOCKS, scaled


class ResNetEncoder(nn.Module):
    """Stem (7-wide conv stride 2, max-pool stride 2) then four stages of residual blocks.

    ``forward`` returns the stem output and every stage output (strides 2, 4, 8, 16, 32 for the
    standard stem), so a UNet decoder can use them as skips. ``out_channels`` lists their widths.
    ``stem_stride=1`` with ``pool=False`` keeps full resolution for tiny inputs.
    """

    def __init__(
        self,
        *,
        block: str = "basic",
        layers: tuple[int, ...] = (3, 4, 6, 3),
        width_mult: float = 1.0,
        in_ch: int = 3,
        dim: int = 2,
        stem_stride: int = 2,
        pool: bool = True,
        stem_kernel: int = 7,
    ) -> None:
        super().__init__()
        block_cls = BLOCKS[block]
        stem_ch = scaled(64, width_mult)
        self.stem = nn.Sequential(
            _CONV[dim](in_ch, stem_ch, stem_kernel, stem_stride, stem_kernel // 2, bias=False),
            _BN[dim](stem_ch),
            nn.ReLU(inplace=True),
        )
        pool_cls = nn.MaxPool1d if dim == 1 else nn.MaxPool2d
        self.pool = pool_cls(3, 2, 1) if pool else nn.Identity()
        self.out_channels = [stem_ch]
        stages = []
        cin = stem_ch
        for i, n in enumerate(layers):
            planes = scaled(64 * 2**i, width_mult)
            blocks = []
            for j in range(n):
                blocks.append(block_cls(cin, planes, 2 if (j == 0 and i > 0) else 1, dim=dim))
                cin = planes * block_cls.expansion
            stages.append(nn.Sequential(*blocks))
            self.out_channels.append(cin)
        self.stages = nn.ModuleList(stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = [self.stem(x)]
        x = self.pool(feats[0])
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats
