"""Context adjustment layer (paper Sec. 3.4): refines the up-sampled raw disparity and
occlusion with the left image."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from endostereo.sttr.norm import WeightNormConv2d
from endostereo.sttr.runtime import activation_format


class ResBlock(nn.Module):
    """Residual block that sees the disparity at every step: ``x + conv(relu(conv([d, x])))``."""

    def __init__(self, feat_dim: int, expansion: int) -> None:
        super().__init__()
        self.module = nn.Sequential(
            WeightNormConv2d(feat_dim + 1, feat_dim * expansion),
            nn.ReLU(inplace=True),
            WeightNormConv2d(feat_dim * expansion, feat_dim),
        )

    def forward(self, x: Tensor, disp: Tensor) -> Tensor:
        return x + self.module(cat_channels([disp, x]))


def cat_channels(tensors: list[Tensor]) -> Tensor:
    """``torch.cat(tensors, dim=1)`` in channels-last memory (NCHW while a gradient is recorded:
    :func:`activation_format`). ``torch.cat`` of a 1-channel map with others returns NCHW, where
    the full-resolution forward convolutions here run several times slower."""
    n, _, h, w = tensors[0].shape
    first = tensors[0]
    out = torch.empty(n, sum(t.shape[1] for t in tensors), h, w, dtype=first.dtype, device=first.device,
                      memory_format=activation_format())
    c = 0
    for t in tensors:
        out[:, c:c + t.shape[1]] = t
        c += t.shape[1]
    return out


class ContextAdjustmentLayer(nn.Module):
    """Disparity head: residual blocks on [disparity, image]; occlusion head: a small CNN on
    [occlusion, image] ending in a sigmoid.

    All convolutions are 3x3 without normalisation, so the layer can run on any image tile.
    """

    def __init__(self, num_blocks: int = 8, feat_dim: int = 16, expansion: int = 4) -> None:
        super().__init__()
        self.in_conv = nn.Conv2d(4, feat_dim, kernel_size=3, padding=1)
        self.layers = nn.ModuleList(ResBlock(feat_dim, expansion) for _ in range(num_blocks))
        self.out_conv = nn.Conv2d(feat_dim, 1, kernel_size=3, padding=1)
        # No ReLU between the first two (and the last two) weight-normalised convolutions, as published.
        self.occ_head = nn.Sequential(
            WeightNormConv2d(4, feat_dim),
            WeightNormConv2d(feat_dim, feat_dim),
            nn.ReLU(inplace=True),
            WeightNormConv2d(feat_dim, feat_dim),
            WeightNormConv2d(feat_dim, feat_dim),
            nn.ReLU(inplace=True),
            nn.Conv2d(feat_dim, 1, kernel_size=3, padding=1),
            nn.Sigmoid(),
        )

    def forward(self, disp: Tensor, occ: Tensor, image: Tensor) -> tuple[Tensor, Tensor]:
        """disp, occ: N x 1 x H x W normalised raw disparity and occlusion (in [-1, 1]);
        image: N x 3 x H x W normalised left image. Returns (disparity, occlusion probability),
        each N x 1 x H x W, the disparity still normalised."""
        feat = self.in_conv(cat_channels([disp, image]))
        for layer in self.layers:
            feat = layer(feat, disp)
        disp_final = disp + self.out_conv(feat)
        occ_final = self.occ_head(cat_channels([occ, image]))
        return disp_final, occ_final
