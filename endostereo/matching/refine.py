"""Photometric refinement of a disparity map near its depth edges.

STTR answers at every third pixel (its attention stride) and the context adjustment layer draws the
full-resolution map from those answers and the left image; along depth edges the two together place
the edge a few pixels off, which is where most of the shipped weights' remaining 3 px errors lie.
The images themselves say where the edge is. Each pixel near a depth edge of the map may take a
disparity from a small set of candidates (PatchMatch-style propagation, Bleyer et al., BMVC 2011):
its neighbours' at 1 - 13 px in the four directions, and the answers of the network's other sizes.
It takes the candidate whose matching cost is lowest, where the cost is aggregated by a guided
filter of the left image, an edge-preserving window (Hosni et al., "Fast cost-volume filtering",
CVPR 2011), so the window stops at the image's edges instead of fattening the foreground. Every
output value is the map's or a candidate's, a disparity the network gave nearby: the refinement
places edges, it invents no depth.

Three rules keep it where the evidence is strong:

* a pixel moves only where the map spans more than ``edge_range_px`` around it (a depth edge), and
  no further than ``max_shift_px`` from where the map first had one: on smooth tissue the
  photometric cost is decided by the views' noise, gain and specular highlights, not by the
  geometry;
* a candidate replaces the current disparity only where its cost is lower by ``min_gain`` (10 %);
* a pixel whose current match has no cost to compare (it leaves the right image, or lies outside
  the disparities the volume spans) keeps its value, and such candidates are never taken.

:class:`EdgeRefinedMatcher` refines another matcher's result so, at the size that matcher worked
at. docs/sttr.md, "Refinement near depth edges", has the measurements.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from endostereo.matching.result import Matcher, MatchResult

#: Distances to the neighbours whose disparities are candidates, px (in each of four directions).
DEFAULT_STEPS_PX = (1, 2, 3, 5, 8, 13)
#: Rounds of refinement STTR's disparity gets by default (0: none; docs/sttr.md, "Refinement near
#: depth edges").
DEFAULT_REFINE_ITERATIONS = 3


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine_disparity`.

    Attributes:
        iterations: rounds of propagation (each round a pixel may take a neighbour's new value);
            0 turns the refinement off.
        radius_px: radius of the guided filter's window, px.
        eps: the guided filter's regularisation, in squared intensity (intensities in 0..1):
            larger smooths the cost over more of the window.
        steps_px: distances to the neighbours whose disparities are candidates, px.
        edge_range_px: a pixel may move when the map spans more than this around it, px.
        edge_window: side of that neighbourhood, px (odd).
        max_shift_px: how far from the map's first depth edges a pixel may move, px (at least
            half the window): an edge can travel this far over the rounds.
        min_gain: a candidate replaces the current disparity only where its cost is lower by at
            least this fraction.
        colour_cap: per-pixel cost cap of the summed absolute RGB difference (0..3 scale).
        gradient_cap: per-pixel cost cap of the absolute difference of horizontal gradients.
        gradient_weight: weight of the gradient term (1 - it for the colour term).
        range_margin_px: the disparities of the cost volume span the map's 0.5 - 99.5 percentiles
            widened by this, px; candidates outside cost infinitely much.
    """

    iterations: int = DEFAULT_REFINE_ITERATIONS
    radius_px: int = 4
    eps: float = 1e-4
    steps_px: tuple[int, ...] = DEFAULT_STEPS_PX
    edge_range_px: float = 3.0
    edge_window: int = 7
    max_shift_px: int = 3
    min_gain: float = 0.1
    colour_cap: float = 30 / 255
    gradient_cap: float = 2 / 255
    gradient_weight: float = 0.9
    range_margin_px: int = 3

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise ValueError(f"iterations must be >= 0, got {self.iterations}")
        if self.radius_px < 1:
            raise ValueError(f"radius_px must be >= 1, got {self.radius_px}")
        if self.edge_window < 3 or self.edge_window % 2 == 0:
            raise ValueError(f"edge_window must be odd and at least 3, got {self.edge_window}")
        if self.max_shift_px < self.edge_window // 2:
            raise ValueError(f"max_shift_px must be at least half the edge window ({self.edge_window // 2}), "
                             f"got {self.max_shift_px}")
        if not 0.0 <= self.min_gain < 1.0:
            raise ValueError(f"min_gain must lie in [0, 1), got {self.min_gain}")
        if not self.steps_px or min(self.steps_px) < 1:
            raise ValueError(f"steps_px must be positive distances, got {self.steps_px}")


def box_mean(image: np.ndarray, radius: int) -> np.ndarray:
    """The mean over the (2 radius + 1)^2 window around each pixel (edges reflected)."""
    return cv2.boxFilter(image, -1, (2 * radius + 1, 2 * radius + 1), normalize=True, borderType=cv2.BORDER_REFLECT)


class _GuidedFilter:
    """He et al.'s guided filter (ECCV 2010) with a grey guide: an edge-preserving mean whose
    window follows the guide's intensity edges, at the cost of a few box filters per image."""

    def __init__(self, guide: np.ndarray, radius: int, eps: float) -> None:
        self.guide, self.radius = guide, radius
        self.mean = box_mean(guide, radius)
        self.var = box_mean(guide * guide, radius) - self.mean * self.mean + np.float32(eps)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        r = self.radius
        mean_p = box_mean(image, r)
        a = (box_mean(self.guide * image, r) - self.mean * mean_p) / self.var
        b = mean_p - a * self.mean
        return box_mean(a, r) * self.guide + box_mean(b, r)


def _shift_right_view(image: np.ndarray, d: int) -> np.ndarray:
    """The right view sampled at x - d for every left x (columns outside repeat the border)."""
    w = image.shape[1]
    out = np.empty_like(image)
    if d >= w or d <= -w:
        out[:] = image[:, :1] if d > 0 else image[:, -1:]
    elif d >= 0:
        out[:, d:] = image[:, :w - d]
        out[:, :d] = image[:, :1]
    else:
        out[:, :w + d] = image[:, -d:]
        out[:, w + d:] = image[:, -1:]
    return out


def near_depth_edges(disparity_px: np.ndarray, range_px: float, window: int) -> np.ndarray:
    """H x W bool: pixels whose ``window`` x ``window`` neighbourhood spans more than ``range_px``
    of finite disparity (NaN pixels are left out)."""
    kernel = np.ones((window, window), np.uint8)
    finite = np.isfinite(disparity_px)
    high = cv2.dilate(np.where(finite, disparity_px, -np.inf).astype(np.float32), kernel)
    low = cv2.erode(np.where(finite, disparity_px, np.inf).astype(np.float32), kernel)
    with np.errstate(invalid="ignore"):
        return (high - low) > range_px


def _rgb01(image: np.ndarray, name: str, shape: tuple[int, int]) -> np.ndarray:
    """H x W x 3 float32 in 0..1 (the costs' caps and the filter's eps are in those units)."""
    image = np.asarray(image)
    if image.shape[:2] != shape:
        raise ValueError(f"{name} image is {image.shape[1]}x{image.shape[0]} px, the disparity {shape[1]}x{shape[0]}")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} image must be H x W x 3 RGB or H x W grey, got shape {image.shape}")
    if image.dtype in (np.uint8, np.uint16):
        return image.astype(np.float32) * np.float32(1.0 / np.iinfo(image.dtype).max)
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"{name} image must be uint8, uint16 or float in 0..1, got {image.dtype}")
    if image.size and (float(np.nanmax(image)) > 1.0 + 1e-6 or float(np.nanmin(image)) < 0.0):
        raise ValueError(f"{name} image is float with values in {float(np.nanmin(image)):g}.."
                         f"{float(np.nanmax(image)):g}: scale it to 0..1 (or pass uint8)")
    return np.ascontiguousarray(image, np.float32)


def refine_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray, disparity_px: np.ndarray,
                     candidates_px=(), config: RefineConfig = RefineConfig()) -> np.ndarray:
    """The disparity with its depth edges placed where the images put them.

    Args:
        left_rgb, right_rgb: H x W x 3 RGB (uint8, uint16, or float in 0..1) or H x W grey, rectified.
        disparity_px: H x W float left disparity, px; NaN pixels stay NaN and are no candidates.
        candidates_px: further H x W maps whose value at a pixel is a candidate there (e.g. the
            network's answers at other sizes).
        config: see :class:`RefineConfig`.
    Returns:
        H x W float32 disparity, px: every value is the input's or a candidate's.
    """
    if disparity_px.ndim != 2:
        raise ValueError(f"disparity must be H x W, got shape {disparity_px.shape}")
    shape = disparity_px.shape
    left, right = _rgb01(left_rgb, "left", shape), _rgb01(right_rgb, "right", shape)
    others = [np.asarray(c, np.float32) for c in candidates_px]
    for c in others:
        if c.shape != shape:
            raise ValueError(f"candidate map of shape {c.shape} differs from the disparity's {shape}")
    out = np.array(disparity_px, np.float32)
    finite = np.isfinite(out)
    if config.iterations == 0 or not finite.any():
        return out
    w = shape[1]
    edges = near_depth_edges(out, config.edge_range_px, config.edge_window)
    reach = config.max_shift_px - config.edge_window // 2  # beyond the window's own half
    if reach > 0:
        edges = cv2.dilate(edges.astype(np.uint8), np.ones((2 * reach + 1,) * 2, np.uint8)) > 0
    ys, xs = np.nonzero(edges)
    if ys.size == 0:
        return out
    low, high = np.percentile(out[finite], [0.5, 99.5])
    d_min = max(int(np.floor(low)) - config.range_margin_px, -(w - 1))
    d_max = min(int(np.ceil(high)) + config.range_margin_px, w - 1)
    if d_min > d_max:  # a map beyond the image's width: nothing to compare
        return out
    costs = _cost_volume(left, right, range(d_min, d_max + 1), ys * w + xs, config)
    _propagate(out, others, costs, d_min, ys, xs, config)
    return out


def _cost_volume(left: np.ndarray, right: np.ndarray, disparities: range, pixels: np.ndarray,
                 config: RefineConfig) -> np.ndarray:
    """n_disparities x n_pixels float16: the guided-filter aggregated matching cost of each listed
    pixel (flat index) at each whole disparity; infinite where the match leaves the right image.

    Kept for the listed pixels only (2 bytes each per disparity), so memory follows the pixels
    near depth edges, not the image."""
    grey_l, grey_r = (cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (left, right))
    grad_l, grad_r = (cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / np.float32(8) for g in (grey_l, grey_r))
    gf = _GuidedFilter(grey_l, config.radius_px, config.eps)
    weight_c, weight_g = np.float32(1 - config.gradient_weight), np.float32(config.gradient_weight)
    ones = np.ones((1, 3), np.float32)
    w = left.shape[1]
    columns = pixels % w
    costs = np.empty((len(disparities), pixels.size), np.float16)
    for i, d in enumerate(disparities):
        colour = cv2.transform(cv2.absdiff(left, _shift_right_view(right, d)), ones)
        gradient = cv2.absdiff(grad_l, _shift_right_view(grad_r, d))
        cost = weight_c * np.minimum(colour, np.float32(config.colour_cap)) \
            + weight_g * np.minimum(gradient, np.float32(config.gradient_cap))
        # The filter's linear fit can overshoot below zero; a cost is never negative (the 10 % rule
        # compares ratios).
        costs[i] = np.maximum(gf(cost).reshape(-1)[pixels], 0.0)
        costs[i][(columns < d) | (columns - d > w - 1)] = np.inf  # the match leaves the right image
    return costs


def _propagate(out: np.ndarray, others: list[np.ndarray], costs: np.ndarray, d_min: int,
               ys: np.ndarray, xs: np.ndarray, config: RefineConfig) -> None:
    """Rounds of candidate selection for the pixels (ys, xs) that lie near a depth edge of the
    current map, in place in ``out``."""
    h, w = out.shape
    n, columns = costs.shape[0], np.arange(ys.size)

    def cost_of(values: np.ndarray) -> np.ndarray:
        t = values - d_min
        inside = (t >= 0) & (t <= n - 1)  # False for NaN
        t = np.where(inside, t, 0.0)
        i0 = np.floor(t).astype(np.int64)
        f = (t - i0).astype(np.float32)
        low = costs[i0, columns].astype(np.float32)
        high = costs[np.minimum(i0 + 1, n - 1), columns].astype(np.float32)
        with np.errstate(invalid="ignore"):  # inf * 0 where the next slice leaves the right image
            value = np.where(f > 0, low * (1 - f) + high * f, low)
        return np.where(inside & ~np.isnan(value), value, np.float32(np.inf))

    keep = np.float32(1 - config.min_gain)
    fixed = [c[ys, xs] for c in others]
    for _ in range(config.iterations):
        current = out[ys, xs]
        best, best_cost = current.copy(), cost_of(current)
        # Only pixels near a depth edge of the map as it now is, and with a cost to compare.
        free = near_depth_edges(out, config.edge_range_px, config.edge_window)[ys, xs] & np.isfinite(best_cost)
        neighbours = [out[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
                      for s in config.steps_px for dy, dx in ((0, s), (0, -s), (s, 0), (-s, 0))]
        for values in fixed + neighbours:
            c = cost_of(values)
            better = free & (c < best_cost * keep)
            best = np.where(better, values, best)
            best_cost = np.where(better, c, best_cost)
        out[ys, xs] = best


def refine_result(left_rect: np.ndarray, right_rect: np.ndarray, result: MatchResult,
                  config: RefineConfig = RefineConfig()) -> MatchResult:
    """``result`` with its disparity refined near depth edges (:func:`refine_disparity`), its
    :attr:`~MatchResult.candidates_px` among the candidates; every other field stays as it is.

    The refinement runs at the working size, 1/k of the pair's (k = ``result.downscale``), where
    the matcher matched: its cost grows with the pixels times the disparity range, eight times
    over at twice the size. For k > 1 the maps are sampled (nearest neighbour, not averaged) down
    to that size and the pair resized by INTER_AREA; the pixels the refinement moves take their
    new value back at the pair's size by nearest neighbour (disparity times the pair's width over
    the working width), so every value is still the result's or a candidate's, and a hole (NaN)
    of the result stays a hole. ``config.iterations`` 0: ``result`` itself.

    Args:
        left_rect, right_rect: the rectified pair ``result`` answers, H x W x 3 RGB.
        result: H x W maps at the pair's size.
        config: see :class:`RefineConfig`.
    """
    if config.iterations == 0:
        return result
    h, w = left_rect.shape[:2]
    k = result.downscale
    maps = [result.disparity_px, *result.candidates_px]
    if k == 1:
        disparity = refine_disparity(left_rect, right_rect, maps[0], maps[1:], config)
        return dataclasses.replace(result, disparity_px=disparity)
    size = (max(1, round(w / k)), max(1, round(h / k)))
    factor = np.float32(w / size[0])
    small = [cv2.resize(m, size, interpolation=cv2.INTER_NEAREST) / factor for m in maps]
    pair = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (left_rect, right_rect)]
    moved = refine_disparity(*pair, small[0], small[1:], config)
    changed = (moved != small[0]) & np.isfinite(moved)
    back = lambda m: cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    # A hole of the pair's map stays a hole, whatever its nearest working-size pixel did.
    take = (back(changed.astype(np.uint8)) > 0) & np.isfinite(result.disparity_px)
    disparity = np.where(take, back(moved) * factor, result.disparity_px)
    return dataclasses.replace(result, disparity_px=disparity.astype(np.float32))


class EdgeRefinedMatcher:
    """``inner``'s result with its disparity refined near depth edges (:func:`refine_result`):
    at ``inner``'s working size (:attr:`MatchResult.downscale`), its sizes' answers
    (:attr:`MatchResult.candidates_px`) among the candidates. Occlusion, confidence, spread,
    candidates and downscale stay ``inner``'s; with ``config.iterations`` 0 the result is
    ``inner``'s unchanged.

    Args:
        inner: the matcher whose disparity is refined (e.g. a
            :class:`~endostereo.matching.multiscale.MultiScaleMatcher` of STTR).
        config: see :class:`RefineConfig`.
    """

    def __init__(self, inner: Matcher, config: RefineConfig = RefineConfig()) -> None:
        self.inner, self.config = inner, config
        self.name = inner.name

    def describe(self) -> dict:
        return {**self.inner.describe(), "refine_iterations": self.config.iterations}

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        return refine_result(left_rect, right_rect, self.inner.match(left_rect, right_rect), self.config)
