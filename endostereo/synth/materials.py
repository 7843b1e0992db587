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


# EndoWrist-like tools (:mod:`endostereo.synth.endowrist`) add their own materials after the four
# above; scenes without them keep the four-row table, so they render exactly as before.
PLASTIC_DARK = 4  # black or charcoal matte shaft plastic
PLASTIC_GREY = 5  # light to mid grey shaft plastic, a broad sheen
BRUSHED = 6       # brushed metal shaft
POLISHED = 7      # wrist, clevis and jaws: bright polished metal, sharp highlights
SLEEVE = 8        # cream / white insulation near the tip
PRINT = 9         # printed marks and bands on the shaft
BLOOD = 10        # blood smeared on a tool
ENDOWRIST_MATERIALS = (PLASTIC_DARK, PLASTIC_GREY, BRUSHED, POLISHED, SLEEVE, PRINT, BLOOD)
INSTRUMENT_MATERIALS = (METAL, SHAFT, *ENDOWRIST_MATERIALS)


def with_endowrist_materials(table: MaterialTable, rng: np.random.Generator) -> MaterialTable:
    """``table`` (the four base rows) extended by the EndoWrist rows, ids :data:`ENDOWRIST_MATERIALS`.

    Reflectances (linear RGB) span real tools: shafts from black matte plastic (0.02-0.06) through
    charcoal and grey plastic (up to 0.45) to brushed metal; polished wrists and jaws with specular
    weights of 1-3 and Blinn-Phong exponents of 120-400 (small, saturating highlights).
    """
    grey = lambda lo, hi: rng.uniform(lo, hi) * rng.uniform(0.93, 1.07, 3)  # noqa: E731 - near-neutral
    dark = grey(0.02, 0.06) if rng.random() < 0.6 else grey(0.07, 0.16)
    cream = np.array([0.80, 0.76, 0.62]) * rng.uniform(0.8, 1.1) * rng.uniform(0.95, 1.05, 3)
    blood = np.array([0.30, 0.02, 0.02]) * rng.uniform(0.5, 1.2)
    # Polished metal mirrors the red tissue around it: a darker grey, tinted towards the wall.
    tissue = table.albedo[0] / table.albedo[0].max()
    polished = grey(0.15, 0.4) * (0.75 + 0.25 * tissue)
    rows = np.stack([dark, grey(0.18, 0.45), grey(0.25, 0.42), polished, cream, grey(0.55, 0.85), blood])
    specular = [rng.uniform(0.1, 0.5), rng.uniform(0.15, 0.6), rng.uniform(0.4, 0.9), rng.uniform(1.0, 3.0),
                rng.uniform(0.1, 0.4), rng.uniform(0.05, 0.3), rng.uniform(0.5, 1.5)]
    shininess = [rng.uniform(10, 50), rng.uniform(15, 60), rng.uniform(15, 40), rng.uniform(120, 400),
                 rng.uniform(20, 60), 20.0, rng.uniform(60, 200)]
    k = len(ENDOWRIST_MATERIALS)
    return MaterialTable(
        albedo=np.concatenate([table.albedo, np.clip(rows, 0.0, 0.95).astype(np.float32)]),
        vessel_rgb=np.concatenate([table.vessel_rgb, np.ones((k, 3), np.float32)]),
        fat_rgb=np.concatenate([table.fat_rgb, np.ones((k, 3), np.float32)]),
        fat_amount=np.concatenate([table.fat_amount, np.zeros(k, np.float32)]),
        vessel_density=np.concatenate([table.vessel_density, np.zeros(k, np.float32)]),
        mottling=np.concatenate([table.mottling, np.full(k, 0.03, np.float32)]),
        specular=np.concatenate([table.specular, np.asarray(specular, np.float32)]),
        shininess=np.concatenate([table.shininess, np.asarray(shininess, np.float32)]),
        textured=np.concatenate([table.textured, np.zeros(k, bool)]),
    )
