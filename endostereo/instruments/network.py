"""``InstrumentNet``: a small encoder-decoder that tells instrument pixels from tissue.

The network sees the left image 320 px wide (:mod:`endostereo.instruments.segmenter` resizes in
and out) and returns one logit per input pixel. Instruments are large, smooth-edged, grey or black
objects against red tissue, so colour and a receptive field of about a quarter of the image carry
the decision, and edges need no finer grid than half the input's: the first layer already strides
by 2, the decoder stops there and the logits are interpolated up. Five levels of 16-64 channels
cost 0.74 GFLOP (0.37 G multiply-adds, torch's ``FlopCounterMode``) per 320 x 256 input.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

#: Channels per level, from half the input resolution down to 1/32.
CHANNELS: tuple[int, ...] = (16, 24, 32, 48, 64)
#: Added to each image's standard deviation (RGB in [0, 1]) so a flat image does not blow up.
NORMALISATION_EPS = 1e-3


def _block(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class InstrumentNet(nn.Module):
    """Encoder (stride 2 per level) with a dilated context block, decoder with skip connections.

    Input: N x 3 x H x W float32, RGB in [0, 1] (H and W any size; padded to a multiple of 32).
    Output: N x 1 x H x W float32 logits (instrument where > 0).
    """

    def __init__(self, channels: tuple[int, ...] = CHANNELS) -> None:
        super().__init__()
        self.channels = tuple(channels)
        c = self.channels
        self.stem = nn.Sequential(_block(3, c[0], stride=2), _block(c[0], c[0]))
        self.down = nn.ModuleList(
            nn.Sequential(_block(c[i], c[i + 1], stride=2), _block(c[i + 1], c[i + 1])) for i in range(len(c) - 1))
        self.context = nn.Sequential(_block(c[-1], c[-1], dilation=2), _block(c[-1], c[-1], dilation=4))
        self.up = nn.ModuleList(_block(c[i + 1] + c[i], c[i]) for i in reversed(range(len(c) - 1)))
        self.head = nn.Conv2d(c[0], 1, 1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        h, w = image.shape[-2:]
        multiple = 2 ** len(self.channels)
        pad_h, pad_w = (-h) % multiple, (-w) % multiple
        x = F.pad(image, (0, pad_w, 0, pad_h), mode="replicate") if pad_h or pad_w else image
        # Per-image normalisation: the decision should not hang on exposure or white balance.
        mean = x.mean(dim=(2, 3), keepdim=True)
        std = x.std(dim=(2, 3), keepdim=True)
        x = (x - mean) / (std + NORMALISATION_EPS)
        skips = [self.stem(x)]
        for down in self.down:
            skips.append(down(skips[-1]))
        y = self.context(skips.pop())
        for up in self.up:
            skip = skips.pop()
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = up(torch.cat([y, skip], dim=1))
        logits = F.interpolate(self.head(y), scale_factor=2.0, mode="bilinear", align_corners=False)
        return logits[..., :h, :w]
