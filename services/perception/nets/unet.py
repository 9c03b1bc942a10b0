"""UNet (Ronneberger et al. 2015) with a ResNet-34 encoder: the illuminated-area segmenter.

Encoder: :class:`~.resnet.ResNetEncoder` with BasicBlocks [3, 4, 6, 3]. Decoder: five
upsampling stages (bilinear ×2, concatenate the matching encoder skip, two 3×3 conv-BN-ReLU),
then a 1×1 convolution to one logit per pixel at the input resolution. ``width_mult`` scales
encoder and decoder together (1.0: 64…512 encoder planes, 256…16 decoder channels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .blocks import ConvBnAct, scaled
from .resnet import ResNetEncoder

DECODER_CHANNELS = (256, 128, 64, 32, 16)


class DecoderStage(nn.Module):
    """Upsample ×2, concatenate a skip (if any), two conv-BN-ReLU."""

    def __init__(self, cin: int, skip: int, cout: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(ConvBnAct(cin + skip, cout), ConvBnAct(cout, cout))

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None) -> torch.Tensor:
        size = skip.shape[-2:] if skip is not None else (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
        if skip is not None:
            x = torch.cat([x, skip], dim=1)
        return self.convs(x)


class UNetResNet34(nn.Module):
    """Binary segmenter: (N, in_ch, H, W) image in [0, 1] → (N, 1, H, W) logits (H, W divisible by 32).

    ``input_norm``: standardise each input image per channel (zero mean, unit std over the
    image) before the encoder, so the segmentation depends on contrast, not on the tissue's
    brightness or tint (a darker sample than any seen in training gives the same input)."""

    def __init__(self, *, width_mult: float = 1.0, in_ch: int = 3, layers: tuple[int, ...] = (3, 4, 6, 3),
                 input_norm: bool = False) -> None:
        super().__init__()
        self.input_norm = input_norm
        self.encoder = ResNetEncoder(block="basic", layers=layers, width_mult=width_mult, in_ch=in_ch)
        enc = self.encoder.out_channels  # stem(/2), l1(/4), l2(/8), l3(/16), l4(/32)
        dec = [scaled(c, width_mult) for c in DECODER_CHANNELS]
        skips = [enc[3], enc[2], enc[1], enc[0], 0]
        stages, cin = [], enc[4]
        for skip, cout in zip(skips, dec, strict=True):
            stages.append(DecoderStage(cin, skip, cout))
            cin = cout
        self.decoder = nn.ModuleList(stages)
        self.head = nn.Conv2d(cin, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.input_norm:
            mean = x.mean(dim=(2, 3), keepdim=True)
            x = (x - mean) / (x.std(dim=(2, 3), keepdim=True) + 0.02)
        feats = self.encoder(x)
        y = feats[-1]
        skips: list[torch.Tensor | None] = [feats[3], feats[2], feats[1], feats[0], None]
        for stage, skip in zip(self.decoder, skips, strict=True):
            y = stage(y, skip)
        return self.head(y)
