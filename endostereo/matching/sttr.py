"""STTR (Li et al., ICCV 2021) behind the matcher protocol, at the size of the pair it is given.

Several sizes and their median are :class:`~endostereo.matching.multiscale.MultiScaleMatcher`'s
job, the edge refinement :class:`~endostereo.matching.refine.EdgeRefinedMatcher`'s;
:func:`endostereo.matching.build_matcher` puts them together.
"""
from __future__ import annotations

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


class SttrMatcher:
    """STTR (Li et al., ICCV 2021): disparity with an occlusion probability and a confidence
    (the optimal-transport matching mass around the chosen disparity), all H x W float32 at the
    pair's own size. Pairs need both sides at least 128 px (``endostereo.sttr.predict``).

    Args:
        model: an STTR module (see :func:`endostereo.sttr.load` / :func:`endostereo.sttr.build`);
            put in eval mode.
        stride: attention stride (larger: faster, coarser); STTR-light ignores it.
        mode: "exact" (float32) or "fast" (bfloat16 matrix products).
    """

    name = "sttr"

    def __init__(self, model, stride: int = 3, mode: str = "exact") -> None:
        if mode not in ("exact", "fast"):
            raise ValueError(f"mode must be 'exact' or 'fast', got {mode!r}")
        self.model = model.eval()
        self.stride = int(stride)
        self.mode = mode

    @classmethod
    def load(cls, source: str = "default", stride: int = 3, mode: str = "exact", device: str = "auto") -> "SttrMatcher":
        """Load weights (``"default"``: the ones shipped with endostereo, or a checkpoint file)
        onto ``device`` (:func:`torch_device`).

        Raises:
            InputError: no shipped weights, or the file is missing or not an STTR checkpoint.
        """
        from endostereo import sttr

        return cls(sttr.load(source, device=torch_device(device)), stride=stride, mode=mode)

    def describe(self) -> dict:
        return {"name": self.name, "stride": self.stride, "mode": self.mode, "config": self.model.config.to_dict(),
                "device": str(next(self.model.parameters()).device)}

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        from endostereo import sttr

        pred = sttr.predict(self.model, left_rect, right_rect, stride=self.stride, mode=self.mode)
        return MatchResult(pred.disparity_px, pred.occlusion_prob, pred.confidence)
