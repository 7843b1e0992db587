"""Training augmentation: random crops and asymmetric photometric / geometric changes per view.

Photometric changes (RGB shift, Gaussian noise, brightness and contrast) are drawn independently
for the two views, as real stereo cameras differ in gain and noise. The right view alone also gets
a small vertical shift and rotation, the residual errors of a real rectification; the ground truth
is left as it is, so the network learns to tolerate them (as in the paper's recipe).
"""
from __future__ import annotations

from dataclasses import dataclass

import kornia
import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class AugmentConfig:
    crop: tuple[int, int] = (256, 192)  # (width, height), px
    rgb_shift: float = 0.05             # max per-channel shift, fraction of full range
    noise_std: float = 0.02             # max Gaussian noise std, fraction of full range
    brightness: float = 0.2
    contrast: float = 0.2
    vertical_shift_px: float = 1.0
    rotation_deg: float = 0.3
    probability: float = 0.8


def random_crop(sample: dict[str, np.ndarray], crop: tuple[int, int], rng: np.random.Generator) -> dict:
    """Crop every H x W (x C) array of a sample at one random window of ``crop`` = (w, h)."""
    h, w = sample["left"].shape[:2]
    cw, ch = min(crop[0], w), min(crop[1], h)
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    return {k: (v[y0:y0 + ch, x0:x0 + cw] if isinstance(v, np.ndarray) and v.ndim >= 2 else v)
            for k, v in sample.items()}


def _photometric(img: Tensor, cfg: AugmentConfig, gen: torch.Generator) -> Tensor:
    """img: N x 3 x H x W in [0, 1]."""
    n = img.shape[0]
    u = lambda *s: torch.rand(*s, generator=gen) * 2 - 1  # noqa: E731
    img = img + u(n, 3, 1, 1) * cfg.rgb_shift
    mean = img.mean(dim=(1, 2, 3), keepdim=True)
    img = (img - mean) * (1 + u(n, 1, 1, 1) * cfg.contrast) + mean + u(n, 1, 1, 1) * cfg.brightness * 0.5
    img = img + torch.randn(img.shape, generator=gen) * (torch.rand(n, 1, 1, 1, generator=gen) * cfg.noise_std)
    return img.clamp(0.0, 1.0)


def augment_pair(left: Tensor, right: Tensor, cfg: AugmentConfig, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """Asymmetric augmentation of a batch of pairs, N x 3 x H x W in [0, 1]."""
    if torch.rand(1, generator=gen).item() < cfg.probability:
        left = _photometric(left, cfg, gen)
        right = _photometric(right, cfg, gen)
    if torch.rand(1, generator=gen).item() < cfg.probability:
        n, _, h, w = right.shape
        angle = (torch.rand(n, generator=gen) * 2 - 1) * cfg.rotation_deg
        shift = torch.zeros(n, 2)
        shift[:, 1] = (torch.rand(n, generator=gen) * 2 - 1) * cfg.vertical_shift_px
        center = torch.tensor([[w / 2, h / 2]]).expand(n, 2)
        matrix = kornia.geometry.transform.get_rotation_matrix2d(center, angle, torch.ones(n, 2))
        matrix[:, :, 2] += shift
        right = kornia.geometry.transform.warp_affine(right, matrix, (h, w), padding_mode="border")
    return left, right
