"""Appearance of the held-out family: solid gradient-noise textures and Cook-Torrance highlights.

Everything here differs on purpose from :mod:`endostereo.synth.shading` (the training family's
look): the albedo is a blend of two colours by 3-D gradient noise (:mod:`solid_noise`, not the
smoothed lattice noise), veins are a band around a noise level set (thresholded noise) inside
patchy zones, speckles are high noise peaks; reflection is Lambert plus a GGX / Smith / Schlick
microfacet lobe (Cook-Torrance) with low roughness, so highlights are small and strong, the light
sits close to the lenses and the exposure and palette are drawn from their own ranges.

The texture is a function of the 3-D material point only (the rest position where tissue deforms),
so both views and every frame see the same texture on the same point; highlights are
view-dependent, as in the training family.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endostereo.synth.materials import METAL, ORGAN, PERITONEUM, SHAFT
from endostereo.synth.raycast import Hits
from endostereo.synth.shading import Light, Shaded
from endostereo.synth.solid_noise import GradientNoise

#: Feature sizes of the texture layers, mm: colour zones, mottling, veins, bumps, speckles.
_ZONE_MM, _MOTTLE_MM, _VEIN_MM, _BUMP_MM, _SPECK_MM = 28.0, 6.0, 11.0, 2.5, 0.9
#: Gradient magnitude of the vein noise, per mm (about 2.5 / feature size): turns a band of noise
#: values into a width on the surface, for pre-filtering veins narrower than a pixel.
_VEIN_SLOPE_PER_MM = 2.5 / _VEIN_MM
_AMBIENT = 0.015

_WALL_PALETTE = np.array([[0.78, 0.42, 0.30], [0.62, 0.30, 0.38], [0.74, 0.52, 0.40]])
_ZONE_PALETTE = np.array([[0.85, 0.62, 0.28], [0.50, 0.16, 0.20], [0.80, 0.55, 0.50]])
_ORGAN_PALETTE = np.array([[0.36, 0.10, 0.18], [0.55, 0.22, 0.10], [0.70, 0.42, 0.44]])
_VEIN_RGB = np.array([0.22, 0.06, 0.26])


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class SolidAppearance:
    """Per-material appearance, arrays indexed by material id (see :mod:`materials`).

    Attributes:
        noise: the gradient noise all texture layers sample.
        base_rgb, zone_rgb: M x 3 linear albedos blended by the large-scale noise.
        vein_rgb: M x 3 multiplicative tint inside veins; vein_density: (M,) 0..1 their contrast.
        roughness: (M,) GGX alpha (0.05-0.12 on wet tissue: small, intense highlights).
        f0: (M,) Fresnel reflectance at normal incidence.
        bump_mm: (M,) height of the bump relief, mm (0: smooth; shading only, never geometry).
        textured: (M,) bool, tissue (True) or instrument finish (False).
        exposure: light power relative to the training family's (white facing the light at the
            scene's typical depth reaches 0.85 x exposure of full scale).
    """

    noise: GradientNoise
    base_rgb: np.ndarray
    zone_rgb: np.ndarray
    vein_rgb: np.ndarray
    vein_density: np.ndarray
    roughness: np.ndarray
    f0: np.ndarray
    bump_mm: np.ndarray
    textured: np.ndarray
    exposure: float

    def albedo(self, points_mm: np.ndarray, material: np.ndarray, footprint_mm: np.ndarray) -> np.ndarray:
        """N x 3 float32 linear albedo at ``points_mm`` (N x 3 material points) of ``material`` (N,)."""
        m = material.astype(np.int64)
        fbm = self.noise.fbm
        zone = _smoothstep(-0.5, 0.9, fbm(points_mm, _ZONE_MM, 2, footprint_mm, first_octave=0))[:, None]
        rgb = self.base_rgb[m] * (1.0 - zone) + self.zone_rgb[m] * zone
        mottle = fbm(points_mm, _MOTTLE_MM, 3, footprint_mm, gain=0.6, first_octave=2)
        rgb = rgb * (1.0 + 0.22 * mottle * self.textured[m])[:, None]
        # Veins: the band |n| < width of a noise (a level set), pre-filtered: a band narrower than
        # 1.5 px is widened to it and its contrast lowered in proportion.
        vein_noise = fbm(points_mm, _VEIN_MM, 3, footprint_mm, gain=0.45, first_octave=4)
        width = 0.09
        wide = np.maximum(width, 1.5 * footprint_mm * _VEIN_SLOPE_PER_MM)
        band = (1.0 - _smoothstep(0.5, 1.0, np.abs(vein_noise) / wide)) * (width / wide)
        patch = _smoothstep(-0.3, 0.6, fbm(points_mm, 2.5 * _ZONE_MM, 1, footprint_mm, first_octave=6))
        v = (band * patch * self.vein_density[m])[:, None]
        rgb = rgb * (1.0 - v + v * self.vein_rgb[m])
        # Speckles: the highest peaks of a fine noise (fade with it before they alias).
        speck = _smoothstep(1.3, 1.9, fbm(points_mm, _SPECK_MM, 1, footprint_mm, first_octave=7))
        rgb = rgb * (1.0 - 0.25 * speck * self.textured[m])[:, None]
        return np.clip(rgb, 0.0, 1.0).astype(np.float32)

    def _bumped(self, points_mm: np.ndarray, normals: np.ndarray, m: np.ndarray,
                footprint_mm: np.ndarray) -> np.ndarray:
        """Normals tilted by the gradient of a bump height field (central differences)."""
        step = 0.15 * _BUMP_MM
        grad = np.zeros_like(normals)
        for axis in range(3):
            shift = np.zeros(3, np.float32)
            shift[axis] = step
            hi = self.noise.fbm(points_mm + shift, _BUMP_MM, 2, footprint_mm, first_octave=1)
            lo = self.noise.fbm(points_mm - shift, _BUMP_MM, 2, footprint_mm, first_octave=1)
            grad[:, axis] = (hi - lo) / (2.0 * step)
        grad *= self.bump_mm[m][:, None]
        grad -= np.einsum("ij,ij->i", grad, normals)[:, None] * normals  # tangential part only
        out = normals - grad
        return out / np.sqrt(np.einsum("ij,ij->i", out, out))[:, None]

    def shade(self, hits: Hits, eye_mm: np.ndarray, light: Light, focal_px: float,
              specular_scale: float = 1.0) -> Shaded:
        """Radiance of every ray towards ``eye_mm`` (zero where nothing was hit), N x 3 linear RGB.

        ``specular_scale`` scales the microfacet lobe (0: matte, the same in both views).
        """
        n_rays = len(hits.t)
        radiance = np.zeros((n_rays, 3), np.float32)
        specular = np.zeros(n_rays, np.float32)
        idx = np.flatnonzero(hits.hit)
        if not len(idx):
            return Shaded(radiance, specular)
        p, n, m = hits.points[idx], hits.normals[idx], hits.material[idx].astype(np.int64)
        texture_p = p if hits.rest_points is None else hits.rest_points[idx]
        to_eye = eye_mm.astype(np.float32) - p
        dist_eye = np.sqrt(np.einsum("ij,ij->i", to_eye, to_eye))
        view = to_eye / dist_eye[:, None]
        footprint = dist_eye / focal_px / np.maximum(np.abs(np.einsum("ij,ij->i", n, view)), 0.25)
        albedo = self.albedo(texture_p, m, footprint)
        n = self._bumped(texture_p, n, m, footprint)

        to_light = light.position_mm.astype(np.float32) - p
        r2 = np.einsum("ij,ij->i", to_light, to_light)
        l = to_light / np.sqrt(r2)[:, None]
        spot = np.clip(-np.einsum("ij,j->i", l, light.axis.astype(np.float32)), 0.0, 1.0) ** light.spot_exponent
        irradiance = self.exposure * light.power * spot / r2
        n_dot_l = np.clip(np.einsum("ij,ij->i", n, l), 0.0, 1.0)
        n_dot_v = np.clip(np.einsum("ij,ij->i", n, view), 1e-3, 1.0)
        half = l + view
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
        n_dot_h = np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0)
        v_dot_h = np.clip(np.einsum("ij,ij->i", view, half), 0.0, 1.0)
        # Wet patches: the roughness varies over the surface (drier tissue, broader highlights).
        wet = 1.0 + 0.6 * self.noise.fbm(texture_p, 15.0, 1, footprint, first_octave=5) * self.textured[m]
        alpha = np.clip(self.roughness[m] * wet, 0.03, 0.8)
        a2 = alpha * alpha
        ggx = a2 / (np.pi * (n_dot_h ** 2 * (a2 - 1.0) + 1.0) ** 2)
        k = alpha / 2.0
        smith = n_dot_l / (n_dot_l * (1.0 - k) + k) * n_dot_v / (n_dot_v * (1.0 - k) + k)
        fresnel = self.f0[m] + (1.0 - self.f0[m]) * (1.0 - v_dot_h) ** 5
        # BRDF x pi x cos, the same normalisation as the diffuse term (albedo x irradiance x cos).
        lobe = specular_scale * np.pi * ggx * fresnel * smith / (4.0 * n_dot_v)
        radiance[idx] = albedo * (irradiance * n_dot_l + _AMBIENT)[:, None] + (irradiance * lobe)[:, None]
        specular[idx] = irradiance * lobe
        return Shaded(radiance, specular)


def sample_appearance(rng: np.random.Generator) -> SolidAppearance:
    """Draw the held-out palette, roughness, exposure and the texture noise."""
    jitter = lambda: rng.uniform(0.9, 1.1, 3)  # noqa: E731 - per-channel tint
    wall = _WALL_PALETTE[rng.integers(len(_WALL_PALETTE))] * jitter()
    zone = _ZONE_PALETTE[rng.integers(len(_ZONE_PALETTE))] * jitter()
    organ = _ORGAN_PALETTE[rng.integers(len(_ORGAN_PALETTE))] * jitter()
    organ_zone = organ * rng.uniform(1.2, 1.6) * jitter()
    steel = np.full(3, rng.uniform(0.08, 0.14))
    black_shaft = rng.random() < 0.5
    shaft = np.full(3, 0.03) if black_shaft else steel
    n = max(PERITONEUM, ORGAN, METAL, SHAFT) + 1
    table = lambda values: np.asarray(values, np.float32)[:n]  # noqa: E731
    return SolidAppearance(
        noise=GradientNoise(rng),
        base_rgb=table(np.clip([wall, organ, steel, shaft], 0.0, 0.95)),
        zone_rgb=table(np.clip([zone, organ_zone, steel, shaft], 0.0, 0.95)),
        vein_rgb=table([_VEIN_RGB, _VEIN_RGB * [0.8, 1.0, 1.1], np.ones(3), np.ones(3)]),
        vein_density=table([rng.uniform(0.5, 1.0), rng.uniform(0.3, 0.8), 0.0, 0.0]),
        roughness=table([rng.uniform(0.05, 0.12), rng.uniform(0.05, 0.12), 0.25, 0.35 if black_shaft else 0.22]),
        f0=table([rng.uniform(0.025, 0.05), rng.uniform(0.025, 0.05), 0.65, 0.04 if black_shaft else 0.6]),
        bump_mm=table([rng.uniform(0.12, 0.3), rng.uniform(0.06, 0.15), 0.0, 0.0]),
        textured=np.array([True, True, False, False]),
        exposure=float(rng.uniform(0.6, 1.25)),
    )
