"""Training signals without ground truth, for adapting STTR to the footage it runs on.

* :func:`classical_labels`: SGBM with its left-right check, uniqueness and speckle removal gives
  sparse disparities reliable enough to supervise through the paper's losses (distillation).
* :func:`photometric_error`: the right view warped into the left at the predicted disparity,
  SSIM + L1 per pixel (Godard et al., CVPR 2017), counted on the pixels the network calls visible.
* :func:`smoothness`: edge-aware first-order smoothness of the disparity.

Images are N x 3 x H x W tensors in [0, 1] unless named ``*_norm`` (ImageNet-normalised, what the
network takes); disparities N x H x W, px.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from endostereo.matching import SgbmMatcher

#: SSIM's share of the photometric error (the rest is L1), as in Monodepth.
SSIM_WEIGHT = 0.85


@dataclass(frozen=True)
class Labels:
    """Sparse supervision of one pair, H x W each.

    Attributes:
        disparity_px: float32, the classical match where it is reliable, 0 elsewhere (no label).
        occluded: bool, where the classical left-right check fails: occlusion candidates.
    """

    disparity_px: np.ndarray
    occluded: np.ndarray

    @property
    def density(self) -> float:
        return float((self.disparity_px > 0).mean())


def classical_labels(left_rgb: np.ndarray, right_rgb: np.ndarray, max_disparity_px: float) -> Labels:
    """Disparity labels from SGBM where its left-right check passes; its failures as candidates.

    SGBM's failures alone make poor occlusion labels: on SCARED they agree with the true
    occlusion less well than STTR's own (IoU 0.77 against 0.92), and they also fire on flat
    texture. Adaptation therefore labels a pixel occluded only where a candidate is also
    confidently occluded for the starting network.

    Args:
        left_rgb, right_rgb: H x W x 3 uint8 rectified pair.
        max_disparity_px: how many disparities are searched, from 0, px (at most half the width).
    """
    # Disparities 0 .. max - 1: max_disparity_px of them, as SGBM counts its search range.
    sgbm = SgbmMatcher.for_disparity_range(0, max_disparity_px - 1, image_width=left_rgb.shape[1], block_size=5)
    match = sgbm.match(left_rgb, right_rgb)
    failed = ~(match.occlusion_prob < 0.5)
    with np.errstate(invalid="ignore"):
        good = ~failed & np.isfinite(match.disparity_px) & (match.disparity_px > 0)
    return Labels(np.where(good, match.disparity_px, 0.0).astype(np.float32), failed)


def _ssim_distance(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM) / 2 over 3 x 3 windows, per pixel and channel, in [0, 1]."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mx, my = F.avg_pool2d(x, 3, 1, 1), F.avg_pool2d(y, 3, 1, 1)
    sx = F.avg_pool2d(x * x, 3, 1, 1) - mx * mx
    sy = F.avg_pool2d(y * y, 3, 1, 1) - my * my
    sxy = F.avg_pool2d(x * y, 3, 1, 1) - mx * my
    ssim = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx * mx + my * my + c1) * (sx + sy + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def warp_right_to_left(right: Tensor, disparity_px: Tensor) -> tuple[Tensor, Tensor]:
    """The right image sampled at ``x - d`` for every left pixel, and where that lies inside it.

    Returns:
        (N x C x H x W warped image, N x H x W bool inside the right image).
    """
    n, _, h, w = right.shape
    # A non-finite coordinate makes grid_sample's CPU backward read out of bounds.
    disparity_px = torch.nan_to_num(disparity_px, nan=0.0, posinf=0.0, neginf=0.0)
    xs = torch.arange(w, device=right.device, dtype=right.dtype).view(1, 1, w) - disparity_px
    ys = torch.arange(h, device=right.device, dtype=right.dtype).view(1, h, 1).expand_as(xs)
    grid = torch.stack([2 * xs / max(w - 1, 1) - 1, 2 * ys / max(h - 1, 1) - 1], dim=-1)
    warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return warped, (xs >= 0) & (xs <= w - 1)


def photometric_error(left: Tensor, right: Tensor, disparity_px: Tensor) -> tuple[Tensor, Tensor]:
    """Per-pixel SSIM + L1 error of the right view warped into the left (N x H x W), and where
    the warp lands inside the right image (N x H x W bool)."""
    warped, inside = warp_right_to_left(right, disparity_px)
    error = SSIM_WEIGHT * _ssim_distance(left, warped).mean(1) + (1 - SSIM_WEIGHT) * (left - warped).abs().mean(1)
    return error, inside


def smoothness(disparity_px: Tensor, left: Tensor) -> Tensor:
    """Edge-aware smoothness: |disparity gradient| weighted by exp(-|image gradient|), mean over
    pixels, on disparity divided by its mean (so the term does not favour shrinking it; the mean
    counts as at least 1 px, or a near-zero prediction would blow the term up)."""
    d = disparity_px / disparity_px.detach().mean(dim=(1, 2), keepdim=True).clamp(min=1.0)
    dx, dy = (d[:, :, 1:] - d[:, :, :-1]).abs(), (d[:, 1:] - d[:, :-1]).abs()
    ix = (left[..., 1:] - left[..., :-1]).abs().mean(1)
    iy = (left[..., 1:, :] - left[..., :-1, :]).abs().mean(1)
    return (dx * torch.exp(-10 * ix)).mean() + (dy * torch.exp(-10 * iy)).mean()
