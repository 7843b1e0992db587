"""Appearance: procedural tissue texture and the endoscope's light.

Tissue albedo is a function of the 3-D surface point (mottling, fat patches, a vessel network
and capillaries), so every view sees the same texture on the same point. Light comes from one
point at the endoscope tip: irradiance falls off with the square of the distance and with the
angle from the light's axis. Diffuse reflection depends on the light only (the same in both
views); the wet specular highlights (Blinn-Phong) depend on the viewing camera, so they differ
between the left and right images, as on real tissue.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endostereo.synth.materials import MaterialTable
from endostereo.synth.noise import NoiseField, octave_weight
from endostereo.synth.raycast import Hits

#: Feature sizes (mm) of the texture octaves: large variation, vessels and mottling, capillaries.
_LARGE_MM, _MID_MM, _FINE_MM = 30.0, 7.0, 2.0


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _ridge(n: np.ndarray, width: float, scale_mm: float, footprint_mm: np.ndarray) -> np.ndarray:
    """Thin lines along the zero crossings of ``n``, pre-filtered: a line narrower than a pixel
    is widened to the pixel and its contrast lowered in proportion (like a mip-map)."""
    wide = np.maximum(width, footprint_mm * (1.5 / scale_mm))
    return np.exp(-((n / wide) ** 2)) * (width / wide)


@dataclass(frozen=True)
class Surface:
    """Per-hit appearance: albedo (N x 3), specular weight (N,), perturbed normals (N x 3)."""

    albedo: np.ndarray
    specular: np.ndarray
    normals: np.ndarray


def _select(hits: Hits, idx: np.ndarray | slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points, normals, material ids as int64) of the hits ``idx``."""
    return hits.points[idx], hits.normals[idx], hits.material[idx].astype(np.int64)


def surface(hits: Hits, idx: np.ndarray | slice, materials: MaterialTable, noise: NoiseField,
            footprint_mm: np.ndarray) -> Surface:
    """Texture at hits ``idx`` (indices of hit rays, or a slice) seen with ``footprint_mm`` per pixel.

    The texture is looked up at the hits' material coordinates (``hits.rest_points`` where the
    tissue deforms), so it moves with the surface.
    """
    p, n, m = _select(hits, idx)
    if hits.rest_points is not None:
        p = hits.rest_points[idx]
    large = noise.sample(p, _LARGE_MM, 0)
    mid = noise.sample(p, _MID_MM, 1)
    fine = noise.sample(p, _FINE_MM, 2)
    w_mid = octave_weight(_MID_MM, footprint_mm)[:, None]
    w_fine = octave_weight(_FINE_MM, footprint_mm)[:, None]

    mottle = materials.mottling[m][:, None]
    albedo = materials.albedo[m] * (1.0 + mottle * (0.6 * large[:, 1:2] + 0.5 * w_mid * mid[:, 1:2]
                                                    + 0.3 * w_fine * fine[:, 1:2]))
    fat = _smoothstep(0.3, 1.0, large[:, 0] + 2.0 * materials.fat_amount[m] - 1.0)[:, None]
    albedo = albedo * (1.0 - fat) + materials.fat_rgb[m] * fat
    # Vessels follow zero crossings of the noise; masking them with more noise breaks the closed
    # contours into branches and segments.
    vessel_zone = (_smoothstep(-0.6, 0.6, large[:, 2]) * _smoothstep(-0.4, 0.6, mid[:, 3])
                   * materials.vessel_density[m] * (1.0 - 0.7 * fat[:, 0]))
    vessels = np.maximum(_ridge(mid[:, 0], 0.10, _MID_MM, footprint_mm),
                         0.6 * _ridge(fine[:, 0], 0.15, _FINE_MM, footprint_mm) * w_fine[:, 0])
    v = (vessels * vessel_zone)[:, None]
    albedo = albedo * (1.0 - v + v * materials.vessel_rgb[m])
    albedo = np.clip(albedo, 0.0, 1.0)

    textured = materials.textured[m][:, None]
    # Bumps: the normal leans along noise vectors (their tangential part); instruments are smooth
    # (their texture would be fixed in the world while they move).
    bump = (0.15 * w_mid * mid[:, [2, 3, 1]] + 0.08 * w_fine * fine[:, [2, 3, 1]]) * textured
    bump -= np.einsum("ij,ij->i", bump, n)[:, None] * n
    normals = n + bump
    normals /= np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    wet = np.where(materials.textured[m], _smoothstep(-1.2, 0.8, large[:, 3]), 1.0)
    return Surface(albedo.astype(np.float32), (materials.specular[m] * wet).astype(np.float32), normals.astype(np.float32))


@dataclass(frozen=True)
class Light:
    """The endoscope's light (world frame): position, axis, power and angular fall-off.

    Irradiance at distance r and angle a off the axis: ``power * cos(a) ** spot_exponent / r^2``.
    """

    position_mm: np.ndarray
    axis: np.ndarray
    power: float
    spot_exponent: float


@dataclass(frozen=True)
class Shaded:
    """Radiance towards the camera, N x 3 linear RGB, and its specular part (N,)."""

    radiance: np.ndarray
    specular: np.ndarray


def shade(hits: Hits, eye_mm: np.ndarray, light: Light, materials: MaterialTable, noise: NoiseField,
          focal_px: float, ambient: float = 0.03) -> Shaded:
    """Radiance of every ray (zero where nothing was hit)."""
    n_rays = len(hits.t)
    radiance = np.zeros((n_rays, 3), np.float32)
    specular = np.zeros(n_rays, np.float32)
    hit = hits.hit
    if not hit.any():
        return Shaded(radiance, specular)
    # Views are filled by tissue: a slice then spares copying every per-hit array.
    idx = slice(None) if hit.all() else np.flatnonzero(hit)
    p, normals, m = _select(hits, idx)
    to_eye = eye_mm.astype(np.float32) - p
    dist_eye = np.sqrt(np.einsum("ij,ij->i", to_eye, to_eye))
    view = to_eye / dist_eye[:, None]
    # Pixel footprint on the surface: distance / focal length, stretched on oblique surfaces.
    cos_view = np.abs(np.einsum("ij,ij->i", normals, view))
    footprint = dist_eye / focal_px / np.maximum(cos_view, 0.25)
    surf = surface(hits, idx, materials, noise, footprint)

    to_light = light.position_mm.astype(np.float32) - p
    r2 = np.einsum("ij,ij->i", to_light, to_light)
    l = to_light / np.sqrt(r2)[:, None]
    spot = np.clip(-np.einsum("ij,j->i", l, light.axis.astype(np.float32)), 0.0, 1.0) ** light.spot_exponent
    irradiance = light.power * spot / r2
    n = surf.normals
    n_dot_l = np.einsum("ij,ij->i", n, l)
    # A little wrap-around: tissue scatters light below its surface.
    diffuse = np.clip((n_dot_l + 0.15) / 1.15, 0.0, 1.0)
    half = l + view
    half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
    n_dot_h = np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0)
    spec = surf.specular * n_dot_h ** materials.shininess[m] * (n_dot_l > 0)
    radiance[idx] = surf.albedo * (irradiance * diffuse + ambient)[:, None] + (irradiance * spec)[:, None]
    specular[idx] = irradiance * spec
    return Shaded(radiance, specular)
