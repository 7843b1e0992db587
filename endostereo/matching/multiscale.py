"""A matcher run at several sizes of the pair, and the per-pixel median of its answers.

The shipped STTR weights err in different places at different sizes (stride-3 sampling,
distances the position encoding saw rarely, untextured areas wider than its reach), so the median
over a few sizes drops most errors that one size makes alone (docs/sttr.md, "Multi-scale
matching"). Where the sizes' answers lie far apart the network guesses; the consensus reads that
spread from the result (:attr:`MatchResult.spread_px`), and the edge refinement takes the sizes'
answers as candidates (:attr:`MatchResult.candidates_px`).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from endostereo.matching.result import Matcher, MatchResult

#: STTR's smallest image side, px (endostereo.sttr.predict refuses smaller pairs): no size is
#: matched below it.
MIN_SIDE_PX = 128
#: Sizes, as fractions of the working size, at which STTR matches a pair by default
#: (docs/sttr.md, "Multi-scale matching").
DEFAULT_SCALES = (1.0, 0.75, 0.5)


def working_factor(width_px: int, height_px: int | None, max_width_px: int, coarser_by: int = 0) -> int:
    """k: a pair ``width_px`` x ``height_px`` wider than ``max_width_px`` is matched at 1/k of its
    size, k the smallest whole number that brings it within the width, plus ``coarser_by``; never
    a side below :data:`MIN_SIDE_PX`. 1 for narrower pairs, or where ``max_width_px`` is 0."""
    if not max_width_px or width_px <= max_width_px:
        return 1
    k = -(-width_px // max_width_px) + coarser_by
    return max(1, min(k, width_px // MIN_SIDE_PX, (height_px or width_px) // MIN_SIDE_PX))


def check_scales(scales) -> tuple[float, ...]:
    """The scales as a tuple of floats in (0, 1], largest first, without repeats (so equal sets
    compare equal). ``scales``: numbers, one number, or text such as ``"1,0.75,0.5"`` (a flag's or
    endostereo.yaml's).

    Raises:
        ValueError: none given, one outside (0, 1], or not numbers.
    """
    given, hint = scales, "(fractions of the working size, e.g. 1,0.75,0.5)"
    if isinstance(scales, str):
        scales = [v for v in scales.split(",") if v.strip()]
    elif isinstance(scales, (int, float)) and not isinstance(scales, bool):  # YAML's yes / no is no size
        scales = [scales]
    try:
        values = tuple(float(f) for f in scales)
    except (TypeError, ValueError):
        raise ValueError(f"scales must be numbers, got {given!r} {hint}") from None
    if not values:
        raise ValueError(f"scales: give at least one size {hint}")
    bad = [f for f in values if not 0.0 < f <= 1.0]
    if bad:
        raise ValueError(f"scales must lie in (0, 1], got {', '.join(f'{f:g}' for f in bad)} {hint}")
    return tuple(sorted(set(values), reverse=True))


def median_of_sizes(answers: list[MatchResult], downscale: int = 1) -> MatchResult:
    """The per-pixel median of the disparities, occlusion probabilities and confidences of the
    answers at several sizes, each H x W at the pair's size (disparity in its px), largest size
    first; with their spread (:attr:`MatchResult.spread_px`), their disparities as candidates and
    ``downscale`` (k: the working size is 1/k of the pair's). One answer is returned as it is
    (with ``downscale`` set)."""
    if not answers:
        raise ValueError("median_of_sizes needs at least one answer")
    if len(answers) == 1:
        one = answers[0]
        return one if one.downscale == downscale else dataclasses.replace(one, downscale=downscale)

    def median(name: str) -> np.ndarray:
        return np.median(np.stack([getattr(a, name) for a in answers]), axis=0).astype(np.float32)

    disparities = np.stack([a.disparity_px for a in answers])
    spread = (disparities.max(axis=0) - disparities.min(axis=0)).astype(np.float32)
    return MatchResult(median("disparity_px"), median("occlusion_prob"), median("confidence"), spread_px=spread,
                       candidates_px=tuple(a.disparity_px for a in answers), downscale=downscale)


class MultiScaleMatcher:
    """``inner`` at several sizes of the pair, and the per-pixel median of its answers.

    A pair wider than ``max_width_px`` is first brought to the working size, 1/k of its own
    (k the smallest whole number that brings it within ``max_width_px``, never a side below
    :data:`MIN_SIDE_PX`); each size is a fraction of that working size. The pair is resized to a
    size by INTER_AREA, the answer back to the pair's size by INTER_LINEAR, its disparity times
    the pair's width over the size's. The result has :attr:`MatchResult.spread_px`,
    :attr:`MatchResult.candidates_px` (several sizes) and :attr:`MatchResult.downscale` (k) set;
    with one size at the pair's own size it is ``inner``'s answer unchanged.

    Args:
        inner: a matcher answering at the size of the pair it is given (e.g.
            :class:`~endostereo.matching.sttr.SttrMatcher`).
        scales: sizes, as fractions of the working size (:func:`check_scales`;
            :data:`DEFAULT_SCALES`; ``(1.0,)``: the working size alone, as the paper scores STTR).
            Sizes with a side below :data:`MIN_SIDE_PX` are skipped (the working size is matched
            when all are).
        max_width_px: pairs wider than this are matched at 1/k of their size; 0 or None: always
            at full size.
        coarser_by: added to k for the pairs that ``max_width_px`` downscales (:meth:`coarser`).
    """

    def __init__(self, inner: Matcher, scales=DEFAULT_SCALES, max_width_px: int | None = None,
                 coarser_by: int = 0) -> None:
        if max_width_px is not None and max_width_px < 0:
            raise ValueError(f"max_width_px must be >= 0 (0: always at full size), got {max_width_px}")
        if coarser_by < 0:
            raise ValueError(f"coarser_by must be >= 0, got {coarser_by}")
        self.inner = inner
        self.name = inner.name
        self.scales = check_scales(scales)
        self.max_width_px = int(max_width_px or 0)
        self.coarser_by = int(coarser_by)

    def describe(self) -> dict:
        coarser = {"coarser_by": self.coarser_by} if self.coarser_by else {}
        return {**self.inner.describe(), "max_width_px": self.max_width_px, "scales": list(self.scales), **coarser}

    def coarser(self) -> "MultiScaleMatcher":
        """The same matcher with the working size one step smaller (k + 1) for the pairs that
        ``max_width_px`` downscales; pairs matched at their own size stay at it."""
        return MultiScaleMatcher(self.inner, self.scales, self.max_width_px, self.coarser_by + 1)

    def scale_factor(self, width_px: int, height_px: int | None = None) -> int:
        """k: a pair ``width_px`` x ``height_px`` is matched at 1/k of its size (never below
        :data:`MIN_SIDE_PX` a side)."""
        return working_factor(width_px, height_px, self.max_width_px, self.coarser_by)

    def sizes(self, width_px: int, height_px: int) -> list[tuple[int, int]]:
        """(width, height) px of each size a ``width_px`` x ``height_px`` pair is matched at,
        largest first: those of :attr:`scales` with both sides at least :data:`MIN_SIDE_PX`, or
        the working size alone when none has."""
        k = self.scale_factor(width_px, height_px)
        working = (max(1, round(width_px / k)), max(1, round(height_px / k)))
        sizes = []
        for f in self.scales:
            size = (max(1, round(width_px * f / k)), max(1, round(height_px * f / k)))
            if min(size) >= MIN_SIDE_PX and size not in sizes:
                sizes.append(size)
        return sizes or [working]

    def match_sizes(self, left_rect: np.ndarray, right_rect: np.ndarray) -> list[MatchResult]:
        """``inner``'s answer at each size of :meth:`sizes`, largest first, each resized back to
        the pair's size (disparity in the pair's px)."""
        h, w = left_rect.shape[:2]
        answers = []
        for size in self.sizes(w, h):
            if size == (w, h):
                answers.append(self.inner.match(left_rect, right_rect))
                continue
            pair = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (left_rect, right_rect)]
            answer = self.inner.match(*pair)
            grow = lambda m: cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)  # noqa: E731
            answers.append(MatchResult(grow(answer.disparity_px) * np.float32(w / size[0]),
                                       grow(answer.occlusion_prob), grow(answer.confidence)))
        return answers

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        h, w = left_rect.shape[:2]
        return median_of_sizes(self.match_sizes(left_rect, right_rect), self.scale_factor(w, h))
