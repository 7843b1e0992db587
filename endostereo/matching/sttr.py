"""STTR (Li et al., ICCV 2021) behind the matcher protocol."""
from __future__ import annotations

import cv2
import numpy as np

from endostereo.errors import InputError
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


class SttrMatcher:
    """STTR (Li et al., ICCV 2021): disparity with an occlusion probability and a confidence
    (the optimal-transport matching mass around the chosen disparity).

    Args:
        model: an STTR module (see :func:`endostereo.sttr.load` / :func:`endostereo.sttr.build`).
        stride: attention stride (larger: faster, coarser); STTR-light ignores it.
        mode: "exact" (float32) or "fast" (bfloat16 matrix products).
        max_width_px: pairs wider than this are matched at 1/k of their size, the smallest
            whole k that brings them within it, and the outputs are resized back (disparity
            scaled by the same factor); 0 or None: always at full size.
    """

    name = "sttr"

    def __init__(self, model, stride: int = 3, mode: str = "exact", max_width_px: int | None = None) -> None:
        if mode not in ("exact", "fast"):
            raise ValueError(f"mode must be 'exact' or 'fast', got {mode!r}")
        if max_width_px is not None and max_width_px < 0:
            raise ValueError(f"max_width_px must be >= 0, got {max_width_px}")
        self.model = model.eval()
        self.stride = int(stride)
        self.mode = mode
        self.max_width_px = int(max_width_px or 0)

    @classmethod
    def load(cls, source: str = "default", stride: int = 3, mode: str = "exact", device: str = "auto",
             max_width_px: int | None = None) -> "SttrMatcher":
        """Load weights (``"default"``: the ones shipped with endostereo, or a checkpoint file).

        Raises:
            InputError: no shipped weights, or the file is missing or not an STTR checkpoint.
        """
        from endostereo import sttr

        return cls(sttr.load(source, device=torch_device(device)), stride=stride, mode=mode, max_width_px=max_width_px)

    def describe(self) -> dict:
        config = getattr(self.model, "config", None)
        return {"name": self.name, "stride": self.stride, "mode": self.mode, "max_width_px": self.max_width_px,
                "config": config.to_dict() if config is not None else None,
                "device": str(next(self.model.parameters()).device)}

    def scale_factor(self, width_px: int, height_px: int | None = None) -> int:
        """k: a pair ``width_px`` x ``height_px`` is matched at 1/k of its size (never below
        STTR's 128 px a side)."""
        if not self.max_width_px or width_px <= self.max_width_px:
            return 1
        k = -(-width_px // self.max_width_px)
        return max(1, min(k, width_px // MIN_SIDE_PX, (height_px or width_px) // MIN_SIDE_PX))

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        from endostereo import sttr

        h, w = left_rect.shape[:2]
        k = self.scale_factor(w, h)
        if k == 1:
            pred = sttr.predict(self.model, left_rect, right_rect, stride=self.stride, mode=self.mode)
            return MatchResult(disparity_px=pred.disparity_px, occlusion_prob=pred.occlusion_prob,
                               confidence=pred.confidence)
        small = (max(1, round(w / k)), max(1, round(h / k)))
        shrink = lambda image: cv2.resize(image, small, interpolation=cv2.INTER_AREA)  # noqa: E731
        pred = sttr.predict(self.model, shrink(left_rect), shrink(right_rect), stride=self.stride, mode=self.mode)
        grow = lambda m: cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)  # noqa: E731
        return MatchResult(disparity_px=(grow(pred.disparity_px) * np.float32(w / small[0])).astype(np.float32),
                           occlusion_prob=grow(pred.occlusion_prob), confidence=grow(pred.confidence))
