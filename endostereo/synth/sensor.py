"""The camera after the lens: vignetting, gain, blur, smoke, sensor noise, tone curve, 8 bits.

:class:`Effects` switches each effect; ``Effects.ideal()`` turns off everything that makes the
two views differ photometrically (for tests of the geometry).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from endostereo.synth.noise import NoiseField


@dataclass(frozen=True)
class Effects:
    """Photometric effects (all deterministic for a seed).

    Attributes:
        specular: scale of the specular highlights (0: matte, view-independent shading).
        vignetting: apply each camera's lens fall-off.
        camera_gain: apply each camera's own gain and white balance.
        noise: scale of the sensor noise (shot + read noise; 0: none).
        smoke: density of surgical smoke, 0 (none) .. 1 (thick).
        blur_px: Gaussian blur sigma in px (defocus), 0: sharp.
    """

    specular: float = 1.0
    vignetting: bool = True
    camera_gain: bool = True
    noise: float = 1.0
    smoke: float = 0.0
    blur_px: float = 0.0

    @classmethod
    def ideal(cls) -> "Effects":
        """No effect that differs between the views: matte, no vignetting, equal gains, no noise."""
        return cls(specular=0.0, vignetting=False, camera_gain=False, noise=0.0)

    def with_(self, **changes) -> "Effects":
        return replace(self, **changes)


#: Linear read noise and shot-noise gain at ``noise=1`` (fractions of full scale).
_READ_NOISE = 0.002
_SHOT_GAIN = 0.0006
_SMOKE_RGB = np.array([0.62, 0.60, 0.58], np.float32)
#: Gamma 1/2.2 tone curve from 4096 linear levels to 8 bits (a look-up is 5x faster than a power).
_TONE_LUT = np.round(np.linspace(0.0, 1.0, 4096) ** (1.0 / 2.2) * 255.0).astype(np.uint8)


def add_smoke(radiance: np.ndarray, points_mm: np.ndarray, distance_mm: np.ndarray, density: float,
              noise: NoiseField, time_s: float) -> np.ndarray:
    """Blend N x 3 radiance towards a lit haze; the haze is patchy and drifts with time.

    Transmittance ``exp(-sigma * distance)``, ``sigma`` up to 0.02/mm at ``density`` 1, modulated
    by noise at the surface point (the same point in both views, so the views agree up to the
    few mm by which their distances differ).
    """
    drift = np.array([3.0, 1.5, 0.0], np.float32) * time_s
    patch = np.clip(0.5 + 0.5 * noise.sample(points_mm + drift, 25.0, octave=5)[:, 0], 0.1, 1.0)
    transmit = np.exp(-0.02 * density * patch * np.nan_to_num(distance_mm, posinf=0.0))[:, None]
    return radiance * transmit + _SMOKE_RGB * (1.0 - transmit)


def expose(radiance: np.ndarray, vignetting: np.ndarray, gain_rgb: np.ndarray, effects: Effects,
           rng: np.random.Generator) -> np.ndarray:
    """H x W x 3 linear radiance (1 = full scale) to an H x W x 3 uint8 sRGB-like image."""
    x = radiance.astype(np.float32, copy=True)
    if effects.vignetting:
        x *= vignetting[..., None]
    if effects.camera_gain:
        x *= gain_rgb.astype(np.float32)
    if effects.blur_px > 0:
        x = cv2.GaussianBlur(x, (0, 0), effects.blur_px)
    if effects.noise > 0:
        sigma = effects.noise * np.sqrt(_SHOT_GAIN * np.clip(x, 0.0, None) + _READ_NOISE ** 2)
        x += sigma * rng.standard_normal(x.shape, dtype=np.float32)
    return _TONE_LUT[(np.clip(x, 0.0, 1.0) * (len(_TONE_LUT) - 1) + 0.5).astype(np.int32)]
