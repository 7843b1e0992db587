"""Priors for the pixels where the segmenter is unsure: what instruments look like on real footage.

Shafts, wrists and jaws of real instruments are black, grey or metal: far less saturated than
tissue, which is red, pink or yellow. Where the network's probability is below its threshold but
not negligible, a low saturation tips the pixel to instrument (``saturation``); a low-saturation
region that reaches the image border, as a shaft through a trocar does, and that the mask already
touches joins it whole (``saturation+regions``). Both act before the segmenter's border rule, so
a wrist joined to the border through its shaft is kept.

Saturation is OpenCV's HSV saturation, 0-255 (``255 * (max - min) / max`` of the RGB channels).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: The priors a segmenter can use ("none": the network's mask alone).
PRIORS: tuple[str, ...] = ("none", "saturation", "saturation+regions")
#: The prior a segmenter uses unless told otherwise (docs/instruments.md, "Priors").
DEFAULT_PRIOR = "saturation+regions"


@dataclass(frozen=True)
class PriorParameters:
    """Thresholds of the priors: the best pooled IoU on the tuning half of the labelled real frames
    among the settings that mask at most 2 % of its tissue (``benchmarks/instruments_real.py``).

    Attributes:
        unsure_probability: pixels with a network probability at or above this (and below the
            segmenter's threshold) are the unsure ones the saturation prior may turn.
        saturation_max: HSV saturation (0-255) below which an unsure pixel is instrument.
        region_saturation_max: HSV saturation below which a pixel belongs to a low-saturation
            region (``saturation+regions``).
    """

    unsure_probability: float = 0.3
    saturation_max: int = 128
    region_saturation_max: int = 32


def saturation(image_rgb: np.ndarray) -> np.ndarray:
    """H x W uint8 HSV saturation (0-255) of an H x W x 3 uint8 RGB frame."""
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV)[..., 1]


def border_regions(mask: np.ndarray, touching: np.ndarray | None = None) -> np.ndarray:
    """The 8-connected regions of H x W bool ``mask`` that reach the image border (and, when
    ``touching`` is given, overlap it)."""
    if not mask.any():
        return mask.copy()
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    keep = edge[edge > 0]
    if touching is not None:
        keep = np.intersect1d(keep, np.unique(labels[touching & mask]))
    return np.isin(labels, keep)


def apply_prior(prior: str, probability: np.ndarray, image_rgb: np.ndarray, threshold: float,
                params: PriorParameters = PriorParameters()) -> np.ndarray:
    """H x W bool mask from H x W float ``probability`` and the H x W x 3 uint8 RGB frame.

    ``prior`` is one of :data:`PRIORS`; "none" gives ``probability > threshold``.
    """
    if prior not in PRIORS:
        raise ValueError(f"unknown instrument prior {prior!r}; choose one of {', '.join(PRIORS)}")
    mask = probability > threshold
    if prior == "none":
        return mask
    sat = saturation(image_rgb)
    unsure = (probability >= params.unsure_probability) & ~mask
    mask = mask | (unsure & (sat < params.saturation_max))
    if prior == "saturation+regions":
        mask = mask | border_regions(sat < params.region_saturation_max, touching=mask)
    return mask
