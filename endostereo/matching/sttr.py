"""STTR (Li et al., ICCV 2021) behind the matcher protocol."""
from __future__ import annotations

import cv2
import numpy as np

from endostereo.errors import InputError
from endostereo.matching.refine import RefineConfig, refine_disparity
from endostereo.matching.result import MatchResult


def torch_device(name: str = "auto") -> str:
    """Torch device for the network: "auto" (CUDA when available), "cpu" or "cuda[:N]"."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError("--device cuda: torch sees no CUDA GPU; use --device cpu")
    return name


#: STTR's smallest image side, px (endostereo.sttr.predict refuses smaller pairs).
MIN_SIDE_PX = 128
#: Sizes, as fractions of the working size, at which STTR matches a pair; the per-pixel median of
#: the three answers is the result. The shipped weights err in different places at different
#: sizes (stride-3 sampling, distances the position encoding saw rarely, untextured areas wider
#: than its reach), so the median drops most errors that one size makes alone: 3 px error 45.8 ->
#: 38.5 % on Scene Flow, 13.6 -> 12.9 % on Middlebury, 10.8 -> 7.3 % on held-out flying shapes, for
#: 1.7 times the time of one size (docs/sttr.md, "Multi-scale matching").
DEFAULT_SCALES = (1.0, 0.75, 0.5)
#: Rounds of photometric refinement near the depth edges of STTR's disparity
#: (:mod:`endostereo.matching.refine`; 0: none): 3 px error 12.9 -> 7.2 % on Middlebury, 38.5 ->
#: 31.4 % on Scene Flow at three sizes, for about a fifth more time (docs/sttr.md, "Refinement near
#: depth edges").
DEFAULT_REFINE_ITERATIONS = 3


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


class SttrMatcher:
    """STTR (Li et al., ICCV 2021): disparity with an occlusion probability and a confidence
    (the optimal-transport matching mass around the chosen disparity).

    Args:
        model: an STTR module (see :func:`endostereo.sttr.load` / :func:`endostereo.sttr.build`).
        stride: attention stride (larger: faster, coarser); STTR-light ignores it.
        mode: "exact" (float32) or "fast" (bfloat16 matrix products).
        max_width_px: pairs wider than this are matched at 1/k of their size, the smallest
            whole k that brings them within it, and the outputs are resized back (disparity
            scaled by the same factor); 0 or None: always at full size. That size is the
            working size.
        scales: sizes, as fractions of the working size, at which the pair is matched; each
            answer is resized back to the pair's size and the result is the per-pixel median of
            the disparities, occlusion probabilities and confidences (:data:`DEFAULT_SCALES`;
            ``(1.0,)``: the working size alone, as the paper scores). Sizes with a side below
            STTR's 128 px are skipped (the working size is matched when all are).
        refine_iterations: rounds of photometric refinement of the result near its depth edges,
            the sizes' answers among the candidates (:mod:`endostereo.matching.refine`; 0: none).
    """

    name = "sttr"

    def __init__(self, model, stride: int = 3, mode: str = "exact", max_width_px: int | None = None,
                 scales=DEFAULT_SCALES, refine_iterations: int = DEFAULT_REFINE_ITERATIONS) -> None:
        if mode not in ("exact", "fast"):
            raise ValueError(f"mode must be 'exact' or 'fast', got {mode!r}")
        if max_width_px is not None and max_width_px < 0:
            raise ValueError(f"max_width_px must be >= 0, got {max_width_px}")
        self.model = model.eval()
        self.stride = int(stride)
        self.mode = mode
        self.max_width_px = int(max_width_px or 0)
        self.scales = check_scales(scales)
        self.refinement = RefineConfig(iterations=int(refine_iterations))

    @classmethod
    def load(cls, source: str = "default", stride: int = 3, mode: str = "exact", device: str = "auto",
             max_width_px: int | None = None, scales=DEFAULT_SCALES,
             refine_iterations: int = DEFAULT_REFINE_ITERATIONS) -> "SttrMatcher":
        """Load weights (``"default"``: the ones shipped with endostereo, or a checkpoint file).

        Raises:
            InputError: no shipped weights, or the file is missing or not an STTR checkpoint.
        """
        from endostereo import sttr

        return cls(sttr.load(source, device=torch_device(device)), stride=stride, mode=mode, max_width_px=max_width_px,
                   scales=scales, refine_iterations=refine_iterations)

    def describe(self) -> dict:
        config = getattr(self.model, "config", None)
        return {"name": self.name, "stride": self.stride, "mode": self.mode, "max_width_px": self.max_width_px,
                "scales": list(self.scales), "refine_iterations": self.refinement.iterations,
                "config": config.to_dict() if config is not None else None,
                "device": str(next(self.model.parameters()).device)}

    def scale_factor(self, width_px: int, height_px: int | None = None) -> int:
        """k: a pair ``width_px`` x ``height_px`` is matched at 1/k of its size (never below
        STTR's 128 px a side)."""
        if not self.max_width_px or width_px <= self.max_width_px:
            return 1
        k = -(-width_px // self.max_width_px)
        return max(1, min(k, width_px // MIN_SIDE_PX, (height_px or width_px) // MIN_SIDE_PX))

    def sizes(self, width_px: int, height_px: int) -> list[tuple[int, int]]:
        """(width, height) px of each size a ``width_px`` x ``height_px`` pair is matched at:
        those of :attr:`scales` with both sides at least 128 px, or the working size alone when
        none has."""
        k = self.scale_factor(width_px, height_px)
        working = (max(1, round(width_px / k)), max(1, round(height_px / k)))
        sizes = []
        for f in self.scales:
            size = (max(1, round(width_px * f / k)), max(1, round(height_px * f / k)))
            if min(size) >= MIN_SIDE_PX and size not in sizes:
                sizes.append(size)
        return sizes or [working]

    def match_sizes(self, left_rect: np.ndarray, right_rect: np.ndarray) -> list[MatchResult]:
        """One result per size of :meth:`sizes`, largest first, each resized back to the pair's
        size (disparity in the pair's px)."""
        from endostereo import sttr

        h, w = left_rect.shape[:2]
        answers = []
        for size in self.sizes(w, h):
            if size == (w, h):
                pair, grow = (left_rect, right_rect), (lambda m: m)
            else:
                pair = tuple(cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (left_rect, right_rect))
                grow = lambda m: cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)  # noqa: E731
            pred = sttr.predict(self.model, *pair, stride=self.stride, mode=self.mode)
            answers.append(MatchResult(grow(pred.disparity_px) * np.float32(w / size[0]), grow(pred.occlusion_prob),
                                       grow(pred.confidence)))
        return answers

    def refined(self, left_rect: np.ndarray, right_rect: np.ndarray, answers: list[MatchResult]) -> MatchResult:
        """The median of the sizes' ``answers`` (:meth:`match_sizes`) with its depth edges refined
        (the answers are candidates too); occlusion and confidence stay the median's.

        The refinement runs at the working size, where STTR matched: its cost grows with the
        pixels times the disparity range, eight times over at twice the size. There the maps are
        sampled (not averaged) down to that size, and the pixels it moves take their new value
        back at the pair's size by nearest neighbour (disparity scaled), so every value is still
        one of the answers'; the others keep the median's."""
        result = median_of_sizes(answers)
        if self.refinement.iterations == 0:
            return result
        h, w = left_rect.shape[:2]
        k = self.scale_factor(w, h)
        maps = [result.disparity_px] + ([a.disparity_px for a in answers] if len(answers) > 1 else [])
        if k == 1:
            disparity = refine_disparity(left_rect, right_rect, maps[0], maps[1:], self.refinement)
            return MatchResult(disparity, result.occlusion_prob, result.confidence)
        size = (max(1, round(w / k)), max(1, round(h / k)))
        factor = np.float32(w / size[0])
        small = [cv2.resize(m, size, interpolation=cv2.INTER_NEAREST) / factor for m in maps]
        pair = [cv2.resize(image, size, interpolation=cv2.INTER_AREA) for image in (left_rect, right_rect)]
        moved = refine_disparity(*pair, small[0], small[1:], self.refinement)
        changed = (moved != small[0]) & np.isfinite(moved)
        back = lambda m: cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)  # noqa: E731
        # A hole of the pair's map stays a hole, whatever its nearest working-size pixel did.
        take = (back(changed.astype(np.uint8)) > 0) & np.isfinite(result.disparity_px)
        disparity = np.where(take, back(moved) * factor, result.disparity_px)
        return MatchResult(disparity.astype(np.float32), result.occlusion_prob, result.confidence)

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        return self.refined(left_rect, right_rect, self.match_sizes(left_rect, right_rect))


def median_of_sizes(answers: list[MatchResult]) -> MatchResult:
    """The per-pixel median of each map over the answers at several sizes (the answer itself for
    one size)."""
    if len(answers) == 1:
        return answers[0]
    def median(name: str) -> np.ndarray:
        return np.median(np.stack([getattr(a, name) for a in answers]), axis=0).astype(np.float32)

    return MatchResult(median("disparity_px"), median("occlusion_prob"), median("confidence"))


def spread_px(answers: list[MatchResult]) -> np.ndarray | None:
    """H x W float32: how far apart the sizes' disparities are (largest - smallest), px; None for
    one size. Where the sizes agree within 1 px the shipped weights err (> 3 px) on 2 - 3 % of the
    pixels, where they spread by more than 10 px on 72 - 81 % (docs/sttr.md, "Multi-scale
    matching")."""
    if len(answers) < 2:
        return None
    stack = np.stack([a.disparity_px for a in answers])
    return (stack.max(axis=0) - stack.min(axis=0)).astype(np.float32)
