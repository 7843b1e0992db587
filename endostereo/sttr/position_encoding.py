"""Relative sine position encoding (paper Sec. 3.2.1)."""
from __future__ import annotations

import torch
from torch import Tensor

TEMPERATURE = 10000.0


def relative_sine_table(width: int, channels: int, scale: float = 1.0, device=None) -> Tensor:
    """Sine/cosine encodings of every relative distance between ``width`` positions.

    Row ``m`` encodes the distance ``(width - 1 - m) * scale``, so row ``width - 1 - i + j``
    encodes ``i - j``: query position i minus key position j. Channels interleave sine (even)
    and cosine (odd) of the distance over ``TEMPERATURE ** (2 * (c // 2) / channels)``.

    Args:
        width: number of positions W along the epipolar line (after stride sampling).
        channels: encoding channels C (the feature channels).
        scale: distance of neighbouring positions in full-resolution px (the stride for STTR,
            1 for STTR-light, which measures in feature pixels).

    Returns:
        (2W - 1) x C float32.
    """
    distance = torch.linspace(width - 1, -width + 1, 2 * width - 1, dtype=torch.float32, device=device)
    if scale != 1.0:
        distance = distance * scale
    c = torch.arange(channels, dtype=torch.float32, device=device)
    freq = TEMPERATURE ** (2 * torch.div(c, 2, rounding_mode="floor") / channels)
    angle = distance[:, None] / freq
    return torch.stack((angle[:, 0::2].sin(), angle[:, 1::2].cos()), dim=2).flatten(1)
