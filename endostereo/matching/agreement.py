"""How the consensus compares STTR's and SGBM's answers (:mod:`endostereo.matching.consensus`).

Each a small function of arrays, tested on its own: the limit within which two disparities
agree, STTR's weight in their mean, the shift that brings STTR onto SGBM, the window SGBM
searches, and the disparity from which a pixel counts as near tissue. Disparities are px at the
pair's size, H x W float32 maps with NaN where a matcher has no answer.
"""
from __future__ import annotations

import numpy as np

from endostereo.matching.result import MatchResult

#: Two disparities agree when they differ by at most this, px.
DEFAULT_AGREEMENT_PX = 2.0
#: The offset is measured only when at least this share of the pixels agree (fewer say too little).
_MIN_OFFSET_SHARE = 0.01
#: STTR's disparities that set SGBM's window: these percentiles of its finite ones, ...
_WINDOW_PERCENTILES = (0.5, 99.5)
#: ... widened by this share of the largest and this many px on each side.
_WINDOW_MARGIN = (0.25, 8.0)
#: The smallest noise either matcher is credited with, px at its working size (a plane fit's
#: residual can be 0 on a perfectly flat patch). 0.03 - 0.4 px all lower the tuning set's median
#: mesh error; 0.1 the most (docs/reconstruct.md, "Decisions").
_NOISE_FLOOR_PX = 0.1
#: A pixel counts as near tissue where STTR's disparity is at least this share of the frame's
#: width (:func:`near_tissue_disparity_px`; the consensus's ``near_disparity_share``, chosen on the
#: tuning recordings, docs/reconstruct.md, "Decisions").
DEFAULT_NEAR_DISPARITY_SHARE = 0.065


def local_sttr_weight(sttr_residual_px: np.ndarray, sgbm_residual_px: np.ndarray, downscale: int,
                      sgbm_downscale: int = 1) -> np.ndarray:
    """STTR's weight in the inverse-variance mean of the two disparities, per pixel.

    Each matcher's variance at a pixel is the square of its plane-fit residual there
    (:func:`plane_fit_residual_px` of its disparity: on a smooth surface both see the same shape,
    so what lies off the plane is mostly the matcher's own noise) plus the square of a floor,
    0.1 px times the factor its working size lies below the pair's (its errors are at that
    size). The weight is ``var_sgbm / (var_sttr + var_sgbm)``: on a patch where both are planar,
    j^2 / (j^2 + k^2) for STTR at 1/k and SGBM at 1/j (1 / (1 + k^2) with SGBM at the pair's
    size), as with ``agreed="mean"``. Where a residual is undefined (NaN: fewer than 6 answers
    around) the weight is that prior one too. What this cannot see is an error both share
    or one that is smooth (a bias over the patch): the offset rule (:func:`sttr_offset_px`) is
    there for STTR's.

    Args:
        sttr_residual_px, sgbm_residual_px: H x W plane-fit residuals of each one's disparity, px
            (NaN where undefined).
        downscale: k, the factor STTR's working size lies below the pair's.
        sgbm_downscale: the same factor for SGBM's (:class:`SgbmMatcher` ``max_width_px``).
    Returns:
        H x W float32 in (0, 1): STTR's weight (SGBM's is 1 minus it).
    """
    floor_sgbm, floor_sttr = (_NOISE_FLOOR_PX * sgbm_downscale) ** 2, (_NOISE_FLOOR_PX * downscale) ** 2
    var_sttr = np.square(sttr_residual_px, dtype=np.float64) + floor_sttr
    var_sgbm = np.square(sgbm_residual_px, dtype=np.float64) + floor_sgbm
    weight = var_sgbm / (var_sttr + var_sgbm)
    prior = sgbm_downscale ** 2 / (sgbm_downscale ** 2 + downscale ** 2)
    return np.where(np.isfinite(weight), weight, prior).astype(np.float32)


def agreement_limit_px(agreement_px: float, downscale: int, sgbm_downscale: int = 1) -> float:
    """The largest difference at which STTR's and SGBM's disparities agree, px of the pair:
    ``agreement_px`` times sqrt((k^2 + j^2) / (k^2 + 1)) for STTR at 1/k and SGBM at 1/j of the
    pair's size. Each one's errors grow with its working size's factor, so the limit grows with
    the noise of their difference that SGBM's working size adds; with SGBM at the pair's size
    (j = 1) it is ``agreement_px`` at every k (docs/reconstruct.md, "Decisions")."""
    k, j = float(downscale), float(sgbm_downscale)
    return float(agreement_px * np.sqrt((k * k + j * j) / (k * k + 1.0)))


def near_tissue_disparity_px(width_px: int, share: float = DEFAULT_NEAR_DISPARITY_SHARE) -> float:
    """The smallest disparity, px, at which a pixel of a frame ``width_px`` wide counts as near
    tissue: ``share`` of the width. For a depth Z, baseline B and horizontal field of view fov_x,
    d / W = B / (2 Z tan(fov_x / 2)): the baseline's share of what the view spans at that depth,
    so the threshold names the same depths at every resolution of a rig. There the two views see
    the surface from angles far enough apart that SGBM's fixed windows match it poorly
    (docs/reconstruct.md, "Decisions"). inf where ``share`` is 0 (no pixel is near).

    Raises:
        ValueError: ``share`` outside [0, 1).
    """
    if not 0 <= share < 1:
        raise ValueError(f"the near-tissue share of the width must be in [0, 1), got {share}")
    return float(share * width_px) if share > 0 else float("inf")


def sttr_window_px(sttr: MatchResult) -> tuple[float, float] | None:
    """(smallest, largest) disparity, px, that SGBM searches for a pair STTR answered with
    ``sttr``: the 0.5 and 99.5 percentiles of its finite disparities, widened by a quarter of the
    largest and 8 px on each side (STTR has no fixed range; a wrong island of STTR's beyond them
    is left to SGBM's silence, which the consensus does not trust). None when STTR has no finite
    disparity."""
    finite = sttr.disparity_px[np.isfinite(sttr.disparity_px)]
    if finite.size == 0:
        return None
    low, high = np.percentile(finite, _WINDOW_PERCENTILES)
    share, px = _WINDOW_MARGIN
    margin = share * max(float(high), 0.0) + px
    return max(0.0, float(low) - margin), float(high) + margin


def sttr_offset_px(sttr_px: np.ndarray, sgbm_px: np.ndarray, agreement_px: float = DEFAULT_AGREEMENT_PX) -> float:
    """The shift that brings STTR's disparity onto SGBM's, px: the median of ``sgbm - sttr`` over
    the pixels where the two differ by at most ``agreement_px``, taken twice, the second time over
    the pixels within ``agreement_px`` of the first median (a bias near the agreement limit would
    otherwise be cut off on one side and underestimated). 0 when fewer than 1 % of the pixels agree.

    Args:
        sttr_px, sgbm_px: H x W float disparities of the same pair, px; NaN where a matcher has no
            (trustworthy) answer.
        agreement_px: the agreement limit, px.
    Returns:
        The offset, px, at most ``2 * agreement_px`` in magnitude.
    """
    with np.errstate(invalid="ignore"):
        difference = (sgbm_px - sttr_px).ravel()
        difference = difference[np.isfinite(difference)]
    offset, needed = 0.0, _MIN_OFFSET_SHARE * sttr_px.size
    for _ in range(2):
        near = difference[np.abs(difference - offset) <= agreement_px]
        if near.size < needed:
            break
        offset = float(np.median(near))
    return offset
