"""Priors for the pixels where the segmenter is unsure: what instruments look like on real footage.

Shafts, wrists and jaws of real instruments are black, grey or metal: far less saturated than
tissue, which is red, pink or yellow. Where the network's probability is below its threshold but
not negligible, a low saturation tips the pixel to instrument (``saturation``); a low-saturation
region that reaches the border (the frame's, or a field stop's edge:
:mod:`endostereo.instruments.view`), as a shaft through a trocar does, and that the mask already
touches joins it whole (``saturation+regions``). Both act before the segmenter's border rule, so
a wrist joined to the border through its shaft is kept. Both then drop every masked region whose
median saturation is tissue's (``tissue_saturation_min``): a network that learned that real
instruments are smooth can take smooth tissue for one, but not make it grey. Within what stays,
spots of tissue's saturation that cover ``tissue_spot_share`` of the frame leave as well: dark or
shadowed tissue the network masks with a black shaft, in one region whose median is the shaft's.

Within one frame the instruments also look alike, and unlike its tissue: ``saturation+regions+colour``
fits a colour model of each (:func:`colour_step`, OpenCV's GrabCut: Gaussian mixtures of the two
and a graph cut that follows the frame's edges) to the mask of ``saturation+regions`` and to every
unsaturated region from the border, and keeps what the model calls instrument, less the regions of
tissue's saturation. An instrument the network misses is often such a region; the tissue the
saturation prior took beside one leaves when its colours are the rest of the tissue's.

Instruments are also the nearest surfaces. The depth priors (:data:`DEPTH_PRIORS`) need the frame's
disparity and measure how much nearer than the tissue around it each pixel is
(:mod:`endostereo.instruments.depth_prior`): after the image part (the network's mask for ``depth``,
``saturation+regions`` for ``saturation+regions+depth``), unsaturated regions from the border that
are nearer than the tissue by ``near_disparity_px`` join, and every masked pixel that is not that
much nearer leaves. Pixels without a disparity are left as the image part decides them.

Saturation is OpenCV's HSV saturation, 0-255 (``255 * (max - min) / max`` of the RGB channels).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

from endostereo.instruments.depth_prior import relative_disparity
from endostereo.instruments.view import FieldStop

#: The priors that need the frame alone ("none": the network's mask alone); ``reconstruct`` offers these.
PRIORS: tuple[str, ...] = ("none", "saturation", "saturation+regions", "saturation+regions+colour")
#: The priors that also need the frame's disparity (``InstrumentSegmenter.segment(rgb, disparity_px)``).
DEPTH_PRIORS: tuple[str, ...] = ("depth", "saturation+regions+depth")
ALL_PRIORS: tuple[str, ...] = PRIORS + DEPTH_PRIORS
#: The priors that end with the colour step (:func:`colour_step`).
COLOUR_PRIORS: tuple[str, ...] = ("saturation+regions+colour",)
#: The image prior each depth or colour prior starts from.
IMAGE_PART = {"depth": "none", "saturation+regions+depth": "saturation+regions",
              "saturation+regions+colour": "saturation+regions"}
#: The prior a segmenter uses unless told otherwise (docs/instruments.md, "Priors").
DEFAULT_PRIOR = "saturation+regions"


@dataclass(frozen=True)
class PriorParameters:
    """Thresholds of the priors. Each prior's defaults (:func:`default_parameters`) are the best
    pooled IoU on the tuning half of the labelled real frames among the settings that mask at most
    2 % of its tissue (``benchmarks/instruments_real.py``).

    Attributes:
        unsure_probability: pixels with a network probability at or above this (and below the
            segmenter's threshold) are the unsure ones the saturation prior may turn; 0-1.
        saturation_max: HSV saturation (0-255) below which an unsure pixel is instrument.
        region_saturation_max: HSV saturation below which a pixel belongs to a low-saturation
            region (``saturation+regions``).
        near_disparity_px: disparity (px of the frame) by which a pixel must be nearer than the
            tissue around it to be an instrument (depth priors); > 0.
        near_saturation_max: HSV saturation below which near pixels form the regions that join the
            mask (depth priors); 0: none join, the depth prior only removes.
        tissue_window: width of the window the tissue disparity is taken over, fraction of the
            frame's width; in (0, 1].
        tissue_percentile: percentile (0-100) of the disparities in that window taken as the tissue's.
        tissue_saturation_min: a masked region (8-connected) whose median HSV saturation is at
            least this is tissue and leaves the mask (image priors other than ``none``); 256:
            never. Between the labelled instruments' median saturations on the tuning half
            (at most 60) and its frames' tissue (at least 92): their midpoint.
        tissue_spot_share: within the mask, a spot (8-connected) of pixels whose saturation is at
            least ``tissue_saturation_min`` leaves it too when it covers at least this share of
            the frame's pixels; 1: none leaves; 0: every masked pixel of that saturation leaves.
            Smaller spots (glints of tissue on metal, blood on a jaw) stay.
        colour_seed_saturation_max: HSV saturation below which the regions that reach the border
            are taken as probable instrument by the colour step (``saturation+regions+colour``).
        colour_tissue_saturation_min: HSV saturation from which a pixel outside the mask is
            certain tissue to the colour step; the other pixels outside it are probable tissue.
    """

    unsure_probability: float = 0.3
    saturation_max: int = 128
    region_saturation_max: int = 32
    near_disparity_px: float = 20.0
    near_saturation_max: int = 64
    tissue_window: float = 0.25
    tissue_percentile: float = 10.0
    tissue_saturation_min: int = 76
    tissue_spot_share: float = 0.001
    colour_seed_saturation_max: int = 32
    colour_tissue_saturation_min: int = 96

    def __post_init__(self) -> None:
        for name, low, high in (("unsure_probability", 0.0, 1.0), ("saturation_max", 0, 256),
                                ("region_saturation_max", 0, 256), ("near_saturation_max", 0, 256),
                                ("tissue_saturation_min", 0, 256), ("colour_seed_saturation_max", 0, 256),
                                ("colour_tissue_saturation_min", 0, 256),
                                ("tissue_percentile", 0.0, 100.0), ("tissue_spot_share", 0.0, 1.0)):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and low <= value <= high):
                raise ValueError(f"PriorParameters.{name} must be a number in [{low}, {high}], got {value!r}")
        if not (isinstance(self.near_disparity_px, numbers.Real) and math.isfinite(self.near_disparity_px)
                and self.near_disparity_px > 0):
            raise ValueError(f"PriorParameters.near_disparity_px must be a finite number of px > 0, "
                             f"got {self.near_disparity_px!r}")
        if not (isinstance(self.tissue_window, numbers.Real) and 0 < self.tissue_window <= 1):
            raise ValueError(f"PriorParameters.tissue_window must be a fraction of the frame's width in (0, 1], "
                             f"got {self.tissue_window!r}")


#: Per prior, its defaults where they are not :class:`PriorParameters`' own: the depth and colour
#: priors let the saturation part take more pale pixels, as they remove those at tissue depth or
#: of tissue's colours.
_DEFAULTS = {
    "depth": PriorParameters(near_disparity_px=15.0, near_saturation_max=64, tissue_window=0.25,
                             tissue_percentile=10.0),
    "saturation+regions+depth": PriorParameters(unsure_probability=0.02, saturation_max=64, region_saturation_max=48,
                                                near_disparity_px=20.0, near_saturation_max=64, tissue_window=0.25,
                                                tissue_percentile=10.0),
    "saturation+regions+colour": PriorParameters(region_saturation_max=48),
}


def default_parameters(prior: str) -> PriorParameters:
    """The parameters ``prior`` uses unless given others (docs/instruments.md, "Priors")."""
    return _DEFAULTS.get(prior, PriorParameters())


def check_prior(prior: str) -> None:
    """Raise ValueError naming the choices when ``prior`` is not one of :data:`ALL_PRIORS`."""
    if prior not in ALL_PRIORS:
        raise ValueError(f"unknown instrument prior {prior!r}; choose one of {', '.join(ALL_PRIORS)}")


def saturation(image_rgb: np.ndarray) -> np.ndarray:
    """H x W uint8 HSV saturation (0-255) of an H x W x 3 uint8 RGB frame."""
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2HSV)[..., 1]


def border_regions(mask: np.ndarray, touching: np.ndarray | None = None,
                   stop: FieldStop | None = None) -> np.ndarray:
    """The 8-connected regions of H x W bool ``mask`` that reach the image border (and, when
    ``touching`` is given, overlap it). With a field ``stop``
    (:func:`~endostereo.instruments.view.field_stop`) its outside leaves ``mask`` first and its
    edge counts as border."""
    if stop is not None:
        mask = mask & ~stop.outside
    if not mask.any():
        return mask.copy()
    _, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if stop is not None:
        edge = np.unique(labels[stop.edge])
    else:
        edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    keep = edge[edge > 0]
    if touching is not None:
        keep = np.intersect1d(keep, np.unique(labels[touching & mask]))
    return np.isin(labels, keep)


def drop_saturated_regions(mask: np.ndarray, sat: np.ndarray, saturation_min: int) -> np.ndarray:
    """H x W bool ``mask`` without its 8-connected regions whose median of H x W uint8 ``sat`` is at
    least ``saturation_min`` (a whole region goes or stays: a grey shaft with red reflections
    stays, as its median is the shaft's)."""
    if saturation_min > 255 or not mask.any():
        return mask
    count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    labelled = labels[mask]
    order = np.argsort(labelled, kind="stable")
    values, starts = np.unique(labelled[order], return_index=True)
    medians = np.array([np.median(part) for part in np.split(sat[mask][order], starts[1:])])
    tissue = values[medians >= saturation_min]
    return mask & ~np.isin(labels, tissue) if tissue.size else mask


def drop_saturated_spots(mask: np.ndarray, sat: np.ndarray, saturation_min: int, min_share: float) -> np.ndarray:
    """H x W bool ``mask`` without its spots of tissue's saturation: the 8-connected sets of masked
    pixels whose H x W uint8 ``sat`` is at least ``saturation_min`` and that cover at least
    ``min_share`` of the frame's pixels. A network that takes dark or shadowed tissue for a black
    shaft masks it with the shaft, in one region whose median is the shaft's; its pixels keep
    tissue's saturation."""
    if saturation_min > 255 or min_share >= 1 or not mask.any():
        return mask
    hot = (mask & (sat >= saturation_min)).astype(np.uint8)
    if not hot.any():
        return mask
    _, labels, stats, _ = cv2.connectedComponentsWithStats(hot, connectivity=8)
    spots = np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= min_share * mask.size)[0] + 1
    return mask & ~np.isin(labels, spots) if spots.size else mask


def drop_tissue(mask: np.ndarray, sat: np.ndarray, params: PriorParameters) -> np.ndarray:
    """The tissue rules of the image priors: ``mask`` without its regions of tissue's median
    saturation (:func:`drop_saturated_regions`), then without its spots of tissue's saturation
    (:func:`drop_saturated_spots`)."""
    mask = drop_saturated_regions(mask, sat, params.tissue_saturation_min)
    return drop_saturated_spots(mask, sat, params.tissue_saturation_min, params.tissue_spot_share)


def image_prior(prior: str, probability: np.ndarray, sat: np.ndarray | None, threshold: float,
                params: PriorParameters, stop: FieldStop | None = None) -> np.ndarray:
    """H x W bool mask of an image prior (one of :data:`PRIORS`) from H x W float ``probability``
    and H x W uint8 saturation ``sat`` (unused by "none"); the outside of a field ``stop`` is never
    masked."""
    mask = probability > threshold
    if prior != "none":
        unsure = (probability >= params.unsure_probability) & ~mask
        mask = mask | (unsure & (sat < params.saturation_max))
        if prior == "saturation+regions":
            mask = mask | border_regions(sat < params.region_saturation_max, touching=mask, stop=stop)
    if stop is not None:
        # Black is unsaturated, so the outside passes every saturation test; it also leaves before
        # the tissue rule takes its regions' medians.
        mask &= ~stop.outside
    return mask if prior == "none" else drop_tissue(mask, sat, params)


#: The colour step works on the frame resized to this width (aspect kept), the width the network
#: sees (:data:`~endostereo.instruments.segmenter.NETWORK_WIDTH_PX`): the masks hold no finer
#: detail, and GrabCut's time grows with the pixels.
COLOUR_WIDTH_PX = 320
#: GrabCut's iterations (each refits both colour models and cuts again).
COLOUR_ITERATIONS = 3


def colour_step(mask: np.ndarray, probability: np.ndarray, image_rgb: np.ndarray, sat: np.ndarray,
                threshold: float, params: PriorParameters, stop: FieldStop | None = None) -> np.ndarray:
    """H x W bool ``mask`` decided again by a colour model of this frame's instruments and tissue.

    GrabCut (:func:`cv2.grabCut`, initialised with a mask) fits a Gaussian mixture to each side and
    cuts the frame between them along its edges. Its sides, on the frame at
    :data:`COLOUR_WIDTH_PX` wide: certain instrument, the masked pixels the network itself calls
    instrument (``probability`` above ``threshold``); probable instrument, the rest of ``mask``
    and the regions of saturation under ``params.colour_seed_saturation_max`` that reach the
    border (``stop``'s edge too); certain tissue, the other pixels of saturation at least
    ``params.colour_tissue_saturation_min``; probable tissue, the rest. The result is what GrabCut
    calls instrument, brought back to H x W (nearest neighbour), without ``stop``'s outside. The
    same inputs give the same mask: OpenCV's random generator is seeded first.

    Args:
        mask: H x W bool mask of the image part (``saturation+regions``).
        probability: H x W float network probability.
        image_rgb: H x W x 3 uint8 RGB frame.
        sat: H x W uint8 HSV saturation of it.
    """
    h, w = mask.shape
    seeds = mask | border_regions(sat < params.colour_seed_saturation_max, stop=stop)
    if not seeds.any():
        return mask
    size = (min(COLOUR_WIDTH_PX, w), max(1, round(h * min(COLOUR_WIDTH_PX, w) / w)))
    small = cv2.resize(image_rgb, size, interpolation=cv2.INTER_AREA)

    def shrink(a: np.ndarray) -> np.ndarray:
        return cv2.resize(a.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0

    sure_instrument = shrink(mask & (probability > threshold))
    seeds_small, tissue = shrink(seeds), shrink(sat >= params.colour_tissue_saturation_min)
    labels = np.full(seeds_small.shape, cv2.GC_PR_BGD, np.uint8)
    labels[tissue] = cv2.GC_BGD
    labels[seeds_small] = cv2.GC_PR_FGD
    labels[sure_instrument] = cv2.GC_FGD
    instrument_side = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    if instrument_side.all() or not instrument_side.any():  # one side without samples: no model to fit
        return mask
    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's generator (this thread's)
    cv2.grabCut(cv2.cvtColor(small, cv2.COLOR_RGB2BGR), labels, None, np.zeros((1, 65)), np.zeros((1, 65)),
                COLOUR_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    kept = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    out = cv2.resize(kept.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return out & ~stop.outside if stop is not None else out


def depth_step(mask: np.ndarray, relative_px: np.ndarray, sat: np.ndarray, params: PriorParameters,
               stop: FieldStop | None = None) -> np.ndarray:
    """H x W bool ``mask`` decided again by depth: the unsaturated border regions nearer than the
    tissue by ``near_disparity_px`` join, masked pixels that are not that much nearer leave.

    Args:
        relative_px: H x W relative disparity (:func:`~endostereo.instruments.depth_prior.relative_disparity`),
            NaN where unknown: such pixels keep what ``mask`` says.
        sat: H x W uint8 HSV saturation.
    """
    with np.errstate(invalid="ignore"):  # NaN compares False both ways: unknown pixels are left alone
        near = relative_px > params.near_disparity_px
        at_tissue = relative_px <= params.near_disparity_px
    if params.near_saturation_max:
        mask = mask | border_regions(near & (sat < params.near_saturation_max), stop=stop)
    return mask & ~at_tissue


def check_disparity(prior: str, disparity_px: np.ndarray | None, shape: tuple[int, int]) -> None:
    """Raise ValueError when depth prior ``prior`` has no H x W ``disparity_px`` for a frame of ``shape``."""
    if disparity_px is None:
        raise ValueError(f"instrument prior {prior!r} needs the frame's disparity (disparity_px, H x W px); "
                         f"without one use {IMAGE_PART[prior]!r}")
    if disparity_px.shape != tuple(shape):
        raise ValueError(f"disparity_px is {disparity_px.shape[1]} x {disparity_px.shape[0]} px but the frame is "
                         f"{shape[1]} x {shape[0]} px: give the disparity of this frame, at its size")


def apply_prior(prior: str, probability: np.ndarray, image_rgb: np.ndarray, threshold: float,
                params: PriorParameters | None = None, disparity_px: np.ndarray | None = None,
                stop: FieldStop | None = None) -> np.ndarray:
    """H x W bool mask from H x W float ``probability`` and the H x W x 3 uint8 RGB frame.

    ``prior`` is one of :data:`ALL_PRIORS`; "none" gives ``probability > threshold``. ``params``
    default to the prior's own (:func:`default_parameters`). The depth priors need
    ``disparity_px`` (H x W px of the left frame, NaN where there is none; a map without any
    disparity leaves the image part's mask as it is); the others ignore it. The outside of a
    field ``stop`` (:func:`~endostereo.instruments.view.field_stop`) is never masked, and its edge is
    border to the region priors.

    Raises:
        ValueError: an unknown prior, or a depth prior without a disparity of the frame's size.
    """
    check_prior(prior)
    if prior == "none":
        return image_prior(prior, probability, None, threshold, PriorParameters(), stop)
    params = default_parameters(prior) if params is None else params
    if prior in DEPTH_PRIORS:
        check_disparity(prior, disparity_px, probability.shape)
    sat = saturation(image_rgb)
    mask = image_prior(IMAGE_PART.get(prior, prior), probability, sat, threshold, params, stop)
    if prior in COLOUR_PRIORS:
        return drop_tissue(colour_step(mask, probability, image_rgb, sat, threshold, params, stop), sat, params)
    if prior not in DEPTH_PRIORS:
        return mask
    relative = relative_disparity(disparity_px, params.tissue_window, params.tissue_percentile)
    return depth_step(mask, relative, sat, params, stop)
