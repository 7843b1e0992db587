"""What every matcher returns, and the protocol the pipeline, evaluation and benchmarks use.

A matcher takes a rectified pair (H x W x 3 uint8 RGB) and returns, for the rectified left view,
disparity in px, an occlusion probability and a confidence, all H x W float32.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class MatchResult:
    """Per-pixel output of a matcher for the rectified left view.

    Attributes:
        disparity_px: H x W float32, x_left - x_right in px (NaN where the matcher has no answer).
        occlusion_prob: H x W float32 in [0, 1], probability the pixel is not visible in the right view.
        confidence: H x W float32 in [0, 1], how sure the matcher is of the disparity (0: a value
            the matcher gives but does not vouch for, such as the consensus's untrusted pixels;
            the depth filter drops it at any positive ``min_confidence``).
    """

    disparity_px: np.ndarray
    occlusion_prob: np.ndarray
    confidence: np.ndarray

    def save(self, path: Path) -> None:
        """Write the three maps to ``path`` (.npz), whole or not at all: a run stopped while
        writing leaves no file that :meth:`load` would take for a finished one."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".partial.npz")
        np.savez(partial, disparity_px=self.disparity_px, occlusion_prob=self.occlusion_prob,
                 confidence=self.confidence)
        partial.replace(path)

    @classmethod
    def load(cls, path: Path) -> "MatchResult":
        """Read what :meth:`save` wrote."""
        with np.load(path) as saved:
            return cls(saved["disparity_px"], saved["occlusion_prob"], saved["confidence"])


@runtime_checkable
class Matcher(Protocol):
    """Anything with a ``name`` and ``match(left_rect, right_rect) -> MatchResult``."""

    name: str

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        ...


def describe_matcher(matcher: Matcher) -> dict:
    """What a run records about its matcher: its ``describe()`` where it has one (settings, weights),
    else its name."""
    return matcher.describe() if hasattr(matcher, "describe") else {"name": matcher.name}
