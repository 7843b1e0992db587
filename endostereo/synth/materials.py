"""Materials of the synthetic scene: tissue kinds and instrument metals and plastics.

Colours are linear RGB reflectances. Every scene draws its own tints around these bases, so no
two seeds have exactly the same tissue colour.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Material ids (index into MaterialTable arrays).
PERITONEUM = 0  # the background wall: pink, mottled, vessels, fat patches
ORGAN = 1       # an organ lying in front (liver-, bowel- or uterus-like)
METAL = 2       # instrument jaws and clevis: bright, glossy
SHAFT = 3       # instrument shaft: black insulation or brushed metal
INSTRUMENT_MATERIALS = (METAL, SHAFT)


@dataclass(frozen=True)
class MaterialTable:
    """Per-material parameters, each an array indexed by material id.

    Attributes:
        albedo: M x 3 base reflectance (linear RGB).
        vessel_rgb: M x 3 multiplicative tint inside vessels.
        fat_rgb: M x 3 colour of fat patches.
        fat_amount: (M,) 0..1 how much of the surface fat covers.
        vessel_density: (M,) 0..1 contrast of the vessel network.
        mottling: (M,) relative albedo variation.
        specular: (M,) specular reflectance of the wet or polished surface.
        shininess: (M,) Blinn-Phong exponent (sharpness of highlights).
        textured: (M,) bool, tissue texture (True) or near-uniform instrument finish (False).
    """

    albedo: np.ndarray
    vessel_rgb: np.ndarray
    fat_rgb: np.ndarray
    fat_amount: np.ndarray
    vessel_density: np.ndarray
    mottling: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray
    textured: np.ndarray


def sample_materials(rng: np.random.Generator) -> MaterialTable:
    """Draw the scene's materials: tissue tints, organ kind, shaft finish."""
    jitter = lambda: rng.uniform(0.85, 1.15, 3)  # noqa: E731 - per-channel tint
    peritoneum = np.array([0.70, 0.20, 0.15]) * jitter()
    organ_kind = rng.integers(3)
    organ = [np.array([0.40, 0.07, 0.04]),   # liver: dark red-brown
             np.array([0.80, 0.36, 0.28]),   # bowel: pale pink
             np.array([0.62, 0.14, 0.15])][organ_kind] * jitter()
    metal = np.array([0.36, 0.37, 0.38]) * rng.uniform(0.85, 1.1)
    black_shaft = rng.random() < 0.6
    shaft = np.array([0.035, 0.035, 0.04]) if black_shaft else metal * 0.8
    vessel = np.array([0.45, 0.10, 0.16])
    fat = np.array([0.80, 0.50, 0.20]) * jitter()
    return MaterialTable(
        albedo=np.clip(np.stack([peritoneum, organ, metal, shaft]), 0.0, 0.95).astype(np.float32),
        vessel_rgb=np.stack([vessel, vessel * [0.9, 1.1, 1.1], np.ones(3), np.ones(3)]).astype(np.float32),
        fat_rgb=np.stack([fat, fat, np.ones(3), np.ones(3)]).astype(np.float32),
        fat_amount=np.array([rng.uniform(0.0, 0.35), rng.uniform(0.0, 0.15), 0, 0], np.float32),
        vessel_density=np.array([rng.uniform(0.4, 1.0), rng.uniform(0.2, 0.7), 0, 0], np.float32),
        mottling=np.array([rng.uniform(0.15, 0.35), rng.uniform(0.1, 0.3), 0.04, 0.04], np.float32),
        specular=np.array([rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8), 0.6, 0.4 if black_shaft else 0.6], np.float32),
        shininess=np.array([rng.uniform(60, 200), rng.uniform(60, 200), 40.0, 60.0 if black_shaft else 30.0], np.float32),
        textured=np.array([True, True, False, False]),
    )
