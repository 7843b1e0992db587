"""``plane_fit_residual_px``: how far a disparity map lies off a plane around each pixel, the
roughness the consensus (:mod:`endostereo.matching.consensus`) reads for both matchers."""
from __future__ import annotations

import cv2
import numpy as np

#: Side of the neighbourhood of the plane fit, px.
DEFAULT_ROUGHNESS_WINDOW = 5
#: A plane fit needs at least this many finite disparities in the window.
_MIN_FIT_PIXELS = 6


def plane_fit_residual_px(disparity_px: np.ndarray, window: int = DEFAULT_ROUGHNESS_WINDOW) -> np.ndarray:
    """RMS residual of the least-squares plane through the disparity around every pixel.

    A slanted or gently curved surface has a small residual whatever its slope; a depth edge, an
    island of wrong matches or noise has a large one, which is why this (not the spread of the
    disparity) measures roughness.

    Args:
        disparity_px: H x W float disparity, px; NaN pixels are left out of the fits.
        window: odd side of the square neighbourhood, px (at least 3).
    Returns:
        H x W float32, px; NaN where fewer than 6 finite disparities (or only collinear ones) lie
        in the window.
    """
    if disparity_px.ndim != 2:
        raise ValueError(f"disparity must be H x W, got shape {disparity_px.shape}")
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window must be odd and at least 3, got {window}")
    finite = np.isfinite(disparity_px)
    m = finite.astype(np.float64)
    d = np.where(finite, disparity_px, 0.0).astype(np.float64)
    r = window // 2
    u = np.tile(np.arange(-r, r + 1, dtype=np.float64), (window, 1))  # column offset in the window
    v = u.T

    def window_sum(image: np.ndarray, weight: np.ndarray) -> np.ndarray:
        # filter2D correlates: out(x) = sum over the window of weight(o) * image(x + o).
        return cv2.filter2D(image, cv2.CV_64F, weight, borderType=cv2.BORDER_CONSTANT)

    ones = np.ones((window, window))
    s, su, sv = window_sum(m, ones), window_sum(m, u), window_sum(m, v)
    suu, suv, svv = window_sum(m, u * u), window_sum(m, u * v), window_sum(m, v * v)
    sd, sdu, sdv, sdd = window_sum(d, ones), window_sum(d, u), window_sum(d, v), window_sum(d * d, ones)
    # Normal equations [[s, su, sv], [su, suu, suv], [sv, suv, svv]] @ (a, b, c) = (sd, sdu, sdv),
    # solved by Cramer's rule for every pixel at once.
    det = s * (suu * svv - suv * suv) - su * (su * svv - suv * sv) + sv * (su * suv - suu * sv)
    ok = (s >= _MIN_FIT_PIXELS) & (np.abs(det) > 1e-9 * np.maximum(s, 1.0) ** 3)
    det = np.where(ok, det, 1.0)
    a = (sd * (suu * svv - suv * suv) - su * (sdu * svv - suv * sdv) + sv * (sdu * suv - suu * sdv)) / det
    b = (s * (sdu * svv - suv * sdv) - sd * (su * svv - suv * sv) + sv * (su * sdv - sdu * sv)) / det
    c = (s * (suu * sdv - sdu * suv) - su * (su * sdv - sdu * sv) + sd * (su * suv - suu * sv)) / det
    # Sum of squared residuals of the fit: sum d^2 - theta . (sum d, sum d u, sum d v).
    ssr = sdd - (a * sd + b * sdu + c * sdv)
    rms = np.sqrt(np.maximum(ssr, 0.0) / np.maximum(s, 1.0))
    return np.where(ok, rms, np.nan).astype(np.float32)
