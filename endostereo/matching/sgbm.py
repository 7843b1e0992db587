"""Semi-global block matching (OpenCV) with a left-right check for occlusion and a ZNCC confidence."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from endostereo.matching.multiscale import working_factor
from endostereo.matching.result import MatchResult


def _sgbm_disparity(matcher: "cv2.StereoSGBM", left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """H x W float32 disparity of ``left`` against ``right`` (px), NaN where SGBM has none."""
    # SGBM leaves the first minDisparity + numDisparities columns without a value; padding
    # both images by that much on the left gives every real column its full search range.
    pad = matcher.getMinDisparity() + matcher.getNumDisparities() + matcher.getBlockSize()
    padded = [cv2.copyMakeBorder(img, 0, 0, pad, 0, cv2.BORDER_REPLICATE) for img in (left, right)]
    raw = matcher.compute(*padded)[:, pad:]
    disparity = raw.astype(np.float32) / 16.0  # SGBM returns fixed point with 4 fractional bits
    disparity[raw < matcher.getMinDisparity() * 16] = np.nan
    return disparity


def _local_zncc(a: np.ndarray, b: np.ndarray, window: int, eps: float) -> np.ndarray:
    """Zero-mean normalised cross-correlation of two H x W float32 images over a square window.

    ``eps`` (grey levels squared) is added to each variance so flat, textureless patches score
    low instead of dividing noise by noise.
    """
    box = (window, window)
    mean_a, mean_b = cv2.blur(a, box), cv2.blur(b, box)
    var_a = cv2.blur(a * a, box) - mean_a * mean_a
    var_b = cv2.blur(b * b, box) - mean_b * mean_b
    cov = cv2.blur(a * b, box) - mean_a * mean_b
    return cov / np.sqrt((np.maximum(var_a, 0) + eps) * (np.maximum(var_b, 0) + eps))


def grow_result(result: MatchResult, size: tuple[int, int]) -> MatchResult:
    """``result``, matched on a smaller copy of a pair, brought back to the pair's ``size``
    (width, height) px: disparity bilinear (pixel centres aligned, as ``cv2.resize`` maps them)
    times width / the result's width, in the pair's px; NaN wherever one of the four neighbours
    is NaN, so no disparity is blended across a hole or made up inside one; occlusion the nearest
    pixel's (stays 0 or 1); confidence bilinear."""
    w, h = size
    scale = np.float32(w / result.disparity_px.shape[1])
    disparity = cv2.resize(result.disparity_px, (w, h), interpolation=cv2.INTER_LINEAR) * scale
    occlusion = cv2.resize(result.occlusion_prob, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
    confidence = cv2.resize(result.confidence, (w, h), interpolation=cv2.INTER_LINEAR)
    return MatchResult(disparity_px=disparity, occlusion_prob=occlusion, confidence=confidence)


def _occlusion_band(disparity_px: np.ndarray, width_px: int, jump_px: float) -> np.ndarray:
    """H x W bool: the ``width_px`` pixels right of each rise of disparity by more than
    ``jump_px`` (left to right).

    Left of a foreground object's left edge the background is hidden from the right camera.
    Block matching fattens the foreground into that band by about half its window, and the
    fattened pixels pass the left-right check (they match the foreground in both views), so
    the band next to the apparent edge is marked occluded.
    """
    d = np.nan_to_num(disparity_px, nan=-np.inf)
    with np.errstate(invalid="ignore"):
        rise = (d[:, 1:] - d[:, :-1]) > jump_px  # between column x and x + 1
    band = np.zeros(disparity_px.shape, dtype=bool)
    w = disparity_px.shape[1]
    for k in range(1, width_px + 1):
        band[:, k:] |= rise[:, : w - k]
    return band


class SgbmMatcher:
    """OpenCV semi-global block matching with a left-right consistency check.

    * disparity: SGBM (3-way, colour) of the left view, NaN where SGBM finds no unique match.
    * occlusion_prob: 1 where the left-right check fails, i.e. the disparity SGBM finds for the
      right view at ``x - d`` differs from ``d`` by more than ``lr_tolerance_px``, where
      ``x - d`` falls outside the right image, or where either view has no match; else 0. This is
      the classical occlusion test: a left pixel hidden in the right view has no consistent match.
      Also 1 in a band of ``edge_band_px`` (default: half the block) right of each disparity
      rise of more than ``edge_jump_px``, where block matching fattens the foreground
      into the background that the foreground hides from the right camera.
    * confidence: the zero-mean normalised cross-correlation, over a ``confidence_window`` square,
      of the left image and the right image warped by the disparity, clipped to [0, 1]
      (0 where there is no disparity): how well the chosen match explains the image.

    SGBM has no fast/exact modes and no attention stride; the pipeline ignores both for it.

    Args:
        min_disparity_px: smallest disparity searched, px.
        num_disparities: size of the search range, px (rounded up to a multiple of 16).
        block_size: SGBM matching window (odd), px.
        lr_tolerance_px: left-right check tolerance, px.
        confidence_window: ZNCC window (odd), px.
        edge_band_px: width of the occlusion band at depth edges, px (None: block_size // 2).
        edge_jump_px: disparity rise between neighbouring pixels that counts as a depth edge, px.
        max_width_px: pairs wider than this are matched at 1/k of their size (k the smallest whole
            number that brings them within it, never below 128 px a side; INTER_AREA), the window
            at 1/k too, and the maps brought back to the pair's size (:func:`grow_result`): the
            result's :attr:`~MatchResult.downscale` is k. 0: always at the pair's size. Every
            parameter above, block and checks included, is then in px of that working size.
    """

    name = "sgbm"

    def __init__(self, min_disparity_px: int = 0, num_disparities: int = 128, block_size: int = 5,
                 lr_tolerance_px: float = 1.0, confidence_window: int = 7, edge_band_px: int | None = None,
                 edge_jump_px: float = 2.0, max_width_px: int = 0) -> None:
        if block_size < 1 or block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and positive, got {block_size}")
        num_disparities = max(16, int(np.ceil(num_disparities / 16.0)) * 16)
        self.min_disparity_px = int(min_disparity_px)
        self.num_disparities = num_disparities
        self.lr_tolerance_px = float(lr_tolerance_px)
        self.confidence_window = int(confidence_window)
        self.edge_band_px = block_size // 2 if edge_band_px is None else int(edge_band_px)
        self.edge_jump_px = float(edge_jump_px)
        if max_width_px < 0:
            raise ValueError(f"max_width_px must be >= 0 (0: always at the pair's size), got {max_width_px}")
        self.max_width_px = int(max_width_px)
        self._options = dict(block_size=block_size, lr_tolerance_px=lr_tolerance_px, confidence_window=confidence_window,
                             edge_band_px=edge_band_px, edge_jump_px=edge_jump_px)
        channels = 3
        self._params = dict(
            minDisparity=self.min_disparity_px, numDisparities=num_disparities, blockSize=block_size,
            # The smoothness penalties OpenCV's documentation recommends.
            P1=8 * channels * block_size ** 2, P2=32 * channels * block_size ** 2,
            disp12MaxDiff=-1,  # our own left-right check below also yields the occlusion map
            uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, preFilterCap=63,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    @classmethod
    def for_disparity_range(cls, smallest_px: float, largest_px: float, image_width: int | None = None,
                            **kwargs) -> "SgbmMatcher":
        """A matcher searching exactly ``smallest_px .. largest_px`` (e.g. the disparities of the
        depth range, :func:`endostereo.depth.disparity_range_px`), at most half the image width."""
        d_min = max(int(np.floor(smallest_px)), 0)
        count = int(np.ceil(largest_px)) - d_min + 1
        if image_width is not None:
            count = min(count, max(16, (image_width // 2) // 16 * 16))
        return cls(min_disparity_px=d_min, num_disparities=count, **kwargs)

    @property
    def largest_px(self) -> int:
        """The largest disparity searched, px."""
        return self.min_disparity_px + self.num_disparities - 1

    def within(self, smallest_px: float, largest_px: float) -> "SgbmMatcher":
        """This matcher searching only ``smallest_px .. largest_px`` of its own window (the same
        block, checks and confidence); itself when that is its whole window.

        Raises:
            ValueError: the range lies outside this matcher's window or is empty.
        """
        low = max(self.min_disparity_px, int(np.floor(smallest_px)))
        high = min(self.largest_px, int(np.ceil(largest_px)))
        if high < low:
            raise ValueError(f"disparities {smallest_px:g}..{largest_px:g} px lie outside SGBM's window "
                             f"{self.min_disparity_px}..{self.largest_px} px")
        if high - low + 1 >= self.num_disparities:  # no narrower than its own window
            return self
        return SgbmMatcher(min_disparity_px=low, num_disparities=high - low + 1, max_width_px=self.max_width_px,
                           **self._options)

    def describe(self) -> dict:
        return {"name": self.name, "min_disparity_px": self.min_disparity_px,
                "num_disparities": self.num_disparities, "block_size": self._params["blockSize"],
                "lr_tolerance_px": self.lr_tolerance_px, "confidence_window": self.confidence_window,
                "edge_band_px": self.edge_band_px, "edge_jump_px": self.edge_jump_px,
                # Only where set: a full-size matcher describes itself (and keys saved answers) as before.
                **({"max_width_px": self.max_width_px} if self.max_width_px else {})}

    def scale_factor(self, width_px: int, height_px: int | None = None) -> int:
        """k: a pair ``width_px`` x ``height_px`` is matched at 1/k of its size (the rule of STTR's
        working size, :func:`~endostereo.matching.multiscale.working_factor`)."""
        return working_factor(width_px, height_px, self.max_width_px)

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        h, w = left_rect.shape[:2]
        k = self.scale_factor(w, h)
        if k > 1:
            return self._match_downscaled(left_rect, right_rect, k)
        return self._match(left_rect, right_rect)

    def _match_downscaled(self, left_rect: np.ndarray, right_rect: np.ndarray, k: int) -> MatchResult:
        """The pair matched at 1/k of its size, the maps brought back to it (disparity in its px)."""
        h, w = left_rect.shape[:2]
        size = (max(1, round(w / k)), max(1, round(h / k)))
        low = self.min_disparity_px // k
        high = -(-self.largest_px // k)
        small = SgbmMatcher(min_disparity_px=low, num_disparities=high - low + 1, **self._options)
        pair = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (left_rect, right_rect)]
        return dataclasses.replace(grow_result(small._match(*pair), (w, h)), downscale=k)

    def _match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        h, w = left_rect.shape[:2]
        # Matchers are not thread-safe; build per call (cheap next to the matching itself).
        sgbm = cv2.StereoSGBM_create(**self._params)
        left_bgr = cv2.cvtColor(left_rect, cv2.COLOR_RGB2BGR)
        right_bgr = cv2.cvtColor(right_rect, cv2.COLOR_RGB2BGR)
        disp_left = _sgbm_disparity(sgbm, left_bgr, right_bgr)
        # The right view's disparity: SGBM on the mirrored pair (the right image becomes a left one).
        disp_right = _sgbm_disparity(sgbm, right_bgr[:, ::-1].copy(), left_bgr[:, ::-1].copy())[:, ::-1]

        xs = np.arange(w, dtype=np.float32)[None, :] - disp_left  # NaN propagates
        with np.errstate(invalid="ignore"):
            inside = (xs >= 0) & (xs <= w - 1)
        cols = np.clip(np.nan_to_num(np.rint(xs), nan=0.0), 0, w - 1).astype(np.intp)
        rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
        disp_back = disp_right[rows, cols]
        with np.errstate(invalid="ignore"):
            consistent = inside & (np.abs(disp_left - disp_back) <= self.lr_tolerance_px)
        occlusion = ~consistent
        if self.edge_band_px:
            occlusion |= _occlusion_band(disp_left, self.edge_band_px, self.edge_jump_px)
        occlusion = occlusion.astype(np.float32)

        grey_left = cv2.cvtColor(left_rect, cv2.COLOR_RGB2GRAY).astype(np.float32)
        grey_right = cv2.cvtColor(right_rect, cv2.COLOR_RGB2GRAY).astype(np.float32)
        warped = cv2.remap(grey_right, np.nan_to_num(xs, nan=-1.0).astype(np.float32),
                           np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1),
                           cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        zncc = _local_zncc(grey_left, warped, self.confidence_window, eps=4.0)
        confidence = np.where(np.isfinite(disp_left) & inside, np.clip(zncc, 0.0, 1.0), 0.0).astype(np.float32)
        return MatchResult(disparity_px=disp_left, occlusion_prob=occlusion, confidence=confidence)
