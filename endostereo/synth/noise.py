"""Smooth, periodic 3-D noise: the source of every procedural texture and deformation.

Textures are functions of 3-D position, so the left and right views (and every frame) see the
same texture on the same surface point. The noise is white noise on a periodic lattice,
Gaussian-smoothed and trilinearly interpolated (``torch.nn.functional.grid_sample``, several
times faster than a numpy gather on this CPU): band-limited, so it can be faded out per octave
before it aliases (see :func:`octave_weight`).

The lattice is a constant (built once per process from a fixed seed); what differs between
scenes is each octave's random rotation and offset into it, which is cheap to draw.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F

#: Lattice cells per noise "feature": a feature of size ``scale_mm`` spans this many cells.
_CELLS_PER_FEATURE = 4.0
_LATTICE_SEED = 20190613


@lru_cache(maxsize=2)
def _lattice(size: int, channels: int) -> torch.Tensor:
    """1 x C x (n+1)^3 smoothed periodic white noise, zero mean, unit variance per channel.

    One wrapped cell more per axis: cell ``n`` equals cell 0, so interpolating over [0, n] with
    ``align_corners=True`` is periodic.
    """
    white = np.random.default_rng(_LATTICE_SEED).standard_normal((channels, size, size, size), dtype=np.float32)
    freq = np.fft.fftfreq(size).astype(np.float32)
    gauss = np.exp(-2.0 * (np.pi * 1.5 * freq) ** 2)  # Gaussian of sigma 1.5 cells, in Fourier space
    kernel = gauss[:, None, None] * gauss[None, :, None] * gauss[None, None, : size // 2 + 1]
    smooth = np.fft.irfftn(np.fft.rfftn(white, axes=(1, 2, 3)) * kernel, s=(size,) * 3, axes=(1, 2, 3))
    smooth = smooth.astype(np.float32)
    smooth -= smooth.mean(axis=(1, 2, 3), keepdims=True)
    smooth /= smooth.std(axis=(1, 2, 3), keepdims=True)
    padded = np.pad(smooth, ((0, 0), (0, 1), (0, 1), (0, 1)), mode="wrap")
    return torch.from_numpy(np.ascontiguousarray(padded))[None]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly distributed 3 x 3 rotation matrix (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


class NoiseField:
    """``channels`` independent noise fields of zero mean and unit variance.

    Args:
        rng: draws this field's per-octave rotations and offsets.
        octaves: how many differently rotated lattices :meth:`sample` can use (``octave`` arg).
        size: lattice cells per axis; the field repeats every ``size`` cells.
        channels: independent fields returned by one call.
    """

    def __init__(self, rng: np.random.Generator, octaves: int = 8, size: int = 64, channels: int = 4) -> None:
        self.size = size
        self.channels = channels
        self._lattice = _lattice(size, channels)
        # Rotating each octave's lattice hides the axis-aligned grid and decorrelates octaves.
        self._rotations = np.stack([random_rotation(rng) for _ in range(octaves)])
        self._offsets = rng.uniform(0, size, (octaves, 3))

    def sample(self, points_mm: np.ndarray, scale_mm: float, octave: int = 0) -> np.ndarray:
        """Noise at ``points_mm`` (N x 3, mm) with features about ``scale_mm`` across: N x C float32."""
        k = octave % len(self._rotations)
        # Columns reversed: grid_sample wants (x, y, z) = (last, middle, first) lattice axis.
        to_cells = torch.from_numpy((self._rotations[k].T * (_CELLS_PER_FEATURE / scale_mm))[:, ::-1].copy()).float()
        offset = torch.from_numpy(self._offsets[k][::-1].copy()).float()
        points = torch.from_numpy(np.ascontiguousarray(points_mm, dtype=np.float32)).reshape(-1, 3)
        cells = torch.addmm(offset, points, to_cells)
        grid = torch.remainder(cells, self.size).mul_(2.0 / self.size).sub_(1.0)
        out = F.grid_sample(self._lattice, grid.reshape(1, 1, 1, -1, 3),
                            mode="bilinear", padding_mode="border", align_corners=True)
        return out.reshape(self.channels, -1).T.numpy()


def octave_weight(scale_mm: float, footprint_mm: np.ndarray) -> np.ndarray:
    """Fade factor (N,) for an octave of feature size ``scale_mm`` seen at ``footprint_mm`` per pixel.

    1 while a feature covers 4 px or more, 0 at 2 px and below: texture never aliases, so both
    views and the raw and rectified renders agree up to interpolation.
    """
    return np.clip(scale_mm / np.maximum(footprint_mm, 1e-6) / 2.0 - 1.0, 0.0, 1.0).astype(np.float32)
