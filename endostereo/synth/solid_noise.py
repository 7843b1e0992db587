"""3-D gradient (Perlin) noise evaluated at surface points: the held-out family's solid textures.

Unlike :mod:`endostereo.synth.noise` (a smoothed white-noise lattice looked up by trilinear
interpolation, what the training renderer uses), this is classic gradient noise: a pseudo-random
unit gradient at every integer lattice point, quintic fade between them, value 0 on the lattice.
Both views and every frame evaluate it at the same 3-D point, so the texture sticks to the surface.

Each octave is band-limited by fading it out before it would alias (the same rule as
:func:`endostereo.synth.noise.octave_weight`: gone at 2 px per feature).
"""
from __future__ import annotations

import numpy as np

from endostereo.synth.noise import octave_weight

#: Twelve gradients: the edge midpoints of a cube (Perlin's improved noise).
_GRADIENTS = np.array([[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0], [1, 0, 1], [-1, 0, 1],
                       [1, 0, -1], [-1, 0, -1], [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1]], np.float32)
#: Gradient noise spans about [-1, 1]; this scales its standard deviation to about 1.
_UNIT_STD = 3.6


def _fade(t: np.ndarray) -> np.ndarray:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


class GradientNoise:
    """Seeded 3-D gradient noise of period 256 lattice cells.

    Args:
        rng: draws the permutation table and each octave's offset.
        octaves: how many differently offset copies :meth:`fbm` sums.
    """

    def __init__(self, rng: np.random.Generator, octaves: int = 8) -> None:
        perm = rng.permutation(256).astype(np.int64)
        self._perm = np.concatenate([perm, perm])
        self._offsets = rng.uniform(0.0, 256.0, (octaves, 3)).astype(np.float32)

    def _hash(self, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
        p = self._perm
        return p[p[p[ix & 255] + (iy & 255)] + (iz & 255)] % 12

    def value(self, points: np.ndarray) -> np.ndarray:
        """(N,) float32 noise at ``points`` (N x 3, lattice units), zero mean, std about 1."""
        points = np.asarray(points, np.float32)
        cell = np.floor(points)
        frac = points - cell
        i = cell.astype(np.int64)
        fade = _fade(frac)
        out = np.zeros(len(points), np.float32)
        for corner in range(8):
            c = np.array([(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1])
            grad = _GRADIENTS[self._hash(i[:, 0] + c[0], i[:, 1] + c[1], i[:, 2] + c[2])]
            d = frac - c.astype(np.float32)
            dot = np.einsum("ij,ij->i", grad, d)
            weight = np.prod(np.where(c.astype(bool), fade, 1.0 - fade), axis=1)
            out += weight * dot
        return out * _UNIT_STD

    def fbm(self, points_mm: np.ndarray, scale_mm: float, octaves: int, footprint_mm: np.ndarray,
            gain: float = 0.5, first_octave: int = 0) -> np.ndarray:
        """(N,) fractal sum: octave k has features ``scale_mm / 2^k`` across and weight ``gain^k``,
        each faded out before it aliases at ``footprint_mm`` (N,) per pixel. Normalised by the
        weights' root sum of squares, so the std stays about 1 where every octave is present."""
        points_mm = np.asarray(points_mm, np.float32)
        out = np.zeros(len(points_mm), np.float32)
        norm = 0.0
        for k in range(octaves):
            size_mm = scale_mm / 2.0 ** k
            fade = octave_weight(size_mm, footprint_mm)
            amp = gain ** k
            norm += amp * amp
            if not fade.any():
                continue
            offset = self._offsets[(first_octave + k) % len(self._offsets)]
            out += amp * fade * self.value(points_mm / np.float32(size_mm) + offset)
        return out / np.float32(np.sqrt(norm))
