"""Photometric sub-pixel correction: the slowly varying part of a disparity's error, read off the images.

Fusion averages each surface patch over its pixels and frames, so the pixel-to-pixel noise of a
disparity map averages away while an error that varies slowly across it does not: a bias of a
fraction of a pixel over a patch of tissue (STTR's regression where the scene is unlike its
training data, SGBM's sub-pixel interpolation) reaches the mesh whole. The two views measure it.
Where the left view and the right view sampled at ``x - d`` disagree, their difference along the
right view's horizontal gradient says how far ``d`` is off (Lucas and Kanade's linearisation,
a step along the epipolar line alone). Over a square window of ``2 r + 1`` px, each view's patch
brought to zero mean and unit contrast (an endoscope's two views differ in gain), the
least-squares step is

    delta = -sum(g * e) / sum(g^2),   e = L_n(x) - R_n(x - d),   g = dR_n/dx at x - d

over the window's valid pixels (n: normalised). It is taken ``rounds`` times, each step clipped to
1 px. Where ``x - d`` leaves the right view its border column is repeated, whose horizontal
gradient is 0: such a pixel adds nothing to the sums, though it still enters its window's mean
and contrast. The disparity keeps its own pixel-to-pixel detail: what it gets is the mean of those steps
over a second window of ``2 s + 1`` px (the slow part of the error, which is what fusion keeps).
Both radii are shares of the frame's width, so a rig's frames at 640 and 1280 px wide are
corrected over the same part of the scene. docs/reconstruct.md, "Decisions", has the
measurements.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from endostereo.matching.refine import box_mean
from endostereo.matching.result import Matcher, MatchResult

#: Rounds of the correction by default (0: none).
DEFAULT_SUBPIXEL_ROUNDS = 3
#: Radius of the window each step is fitted over, as a share of the frame's width (20 px at 640).
FIT_RADIUS_SHARE = 20 / 640
#: Radius of the window the steps are averaged over, as a share of the frame's width (15 px at 640).
SMOOTH_RADIUS_SHARE = 15 / 640
#: Largest step of one round, px.
MAX_STEP_PX = 1.0


def _grey(image: np.ndarray, name: str, shape: tuple[int, int]) -> np.ndarray:
    image = np.asarray(image)
    if image.shape[:2] != shape:
        raise ValueError(f"{name} image is {image.shape[1]}x{image.shape[0]} px, the disparity {shape[1]}x{shape[0]}")
    if image.ndim == 3:
        if image.shape[2] != 3:
            raise ValueError(f"{name} image must be H x W x 3 RGB or H x W grey, got shape {image.shape}")
        if image.dtype not in (np.uint8, np.uint16, np.float32):
            image = image.astype(np.float32)  # cvtColor takes these three
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32)


def radii_px(width_px: int) -> tuple[int, int]:
    """(fit radius, smoothing radius), px, for a frame ``width_px`` wide (each at least 1)."""
    return max(1, round(width_px * FIT_RADIUS_SHARE)), max(1, round(width_px * SMOOTH_RADIUS_SHARE))


def subpixel_correction_px(left_rgb: np.ndarray, right_rgb: np.ndarray, disparity_px: np.ndarray,
                           valid: np.ndarray, rounds: int = DEFAULT_SUBPIXEL_ROUNDS) -> np.ndarray:
    """H x W float32 correction to add to ``disparity_px``, px (the module docstring's method).

    Args:
        left_rgb, right_rgb: the rectified pair, H x W x 3 RGB or H x W grey, any one scale.
        disparity_px: H x W left disparity, px.
        valid: H x W bool, the pixels whose disparity the fit may trust (finite, not occluded):
            only they enter the windows' sums and only their steps are averaged.
        rounds: how many steps each pixel takes (0: a correction of 0 everywhere).
    Returns:
        The mean over the smoothing window of the valid pixels' summed steps (0 where the window
        holds no valid pixel; ``valid`` counts only where the disparity is finite): finite
        everywhere, at most ``rounds * MAX_STEP_PX`` in magnitude.
    """
    shape = disparity_px.shape
    if np.shape(valid) != shape:
        raise ValueError(f"valid has shape {np.shape(valid)}, the disparity {shape}")
    if rounds < 0:
        raise ValueError(f"rounds must be >= 0, got {rounds}")
    valid = np.asarray(valid, bool) & np.isfinite(disparity_px)
    if rounds == 0 or not valid.any():
        return np.zeros(shape, np.float32)
    left, right = _grey(left_rgb, "left", shape), _grey(right_rgb, "right", shape)
    h, w = shape
    fit_r, smooth_r = radii_px(w)
    gradient = cv2.Sobel(right, cv2.CV_32F, 1, 0, ksize=3) / np.float32(8)
    xs = np.broadcast_to(np.arange(w, dtype=np.float32), shape)
    ys = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], shape)
    weight = valid.astype(np.float32)
    count = np.maximum(box_mean(weight, fit_r), np.float32(1e-3))

    def window_mean(values: np.ndarray) -> np.ndarray:
        return box_mean(values * weight, fit_r) / count

    left_mean = window_mean(left)
    left_std = np.sqrt(np.maximum(window_mean((left - left_mean) ** 2), np.float32(1e-6)))
    left_n = (left - left_mean) / left_std
    disparity = np.where(valid, disparity_px, 0).astype(np.float32)
    total = np.zeros(shape, np.float32)
    for _ in range(rounds):
        map_x = np.ascontiguousarray(xs - disparity - total)
        warped = cv2.remap(right, map_x, np.ascontiguousarray(ys), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        slope = cv2.remap(gradient, map_x, np.ascontiguousarray(ys), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        right_mean = window_mean(warped)
        right_std = np.sqrt(np.maximum(window_mean((warped - right_mean) ** 2), np.float32(1e-6)))
        error = left_n - (warped - right_mean) / right_std
        g = slope / right_std
        num, den = window_mean(g * error), window_mean(g * g)
        step = np.where(den > 1e-4, -num / np.maximum(den, np.float32(1e-4)), 0).astype(np.float32)
        total += np.where(valid, np.clip(step, -MAX_STEP_PX, MAX_STEP_PX), 0).astype(np.float32)
    support = box_mean(weight, smooth_r)
    return np.where(support > 0, box_mean(total * weight, smooth_r) / np.maximum(support, np.float32(1e-6)),
                    0).astype(np.float32)


def correct_result(left_rect: np.ndarray, right_rect: np.ndarray, result: MatchResult,
                   rounds: int = DEFAULT_SUBPIXEL_ROUNDS) -> MatchResult:
    """``result`` with :func:`subpixel_correction_px` added to its disparity. The fit trusts the
    pixels with a finite disparity, positive confidence and an occlusion probability of at most
    0.5; every pixel with a disparity gets the correction of its smoothing window. Every other
    field stays as it is (``candidates_px`` too, uncorrected: the step runs after every part that
    reads them); ``rounds`` 0: ``result`` itself."""
    if rounds == 0:
        return result
    d = result.disparity_px
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (result.confidence > 0) & ~(result.occlusion_prob > 0.5)
    correction = subpixel_correction_px(left_rect, right_rect, d, valid, rounds)
    return dataclasses.replace(result, disparity_px=(d + correction).astype(np.float32))


class SubpixelMatcher:
    """``inner``'s result with its disparity's slow error corrected from the images
    (:func:`correct_result`); with ``rounds`` 0 the result is ``inner``'s unchanged.

    Args:
        inner: the matcher whose disparity is corrected (e.g. the consensus).
        rounds: steps of the fit (see the module docstring).
    """

    def __init__(self, inner: Matcher, rounds: int = DEFAULT_SUBPIXEL_ROUNDS) -> None:
        if rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {rounds}")
        self.inner, self.rounds = inner, int(rounds)
        self.name = inner.name

    def describe(self) -> dict:
        return {**self.inner.describe(), "subpixel_rounds": self.rounds}

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        return correct_result(left_rect, right_rect, self.inner.match(left_rect, right_rect), self.rounds)
