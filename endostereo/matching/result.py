"""What every matcher returns, and the protocol the pipeline, evaluation and benchmarks use.

A matcher takes a rectified pair (H x W x 3 uint8 RGB) and returns, for the rectified left view,
disparity in px, an occlusion probability and a confidence, all H x W float32. Matchers compose:
a part wraps another matcher and passes on what the next part needs in the same result (the
sizes' spread and answers of :class:`~endostereo.matching.multiscale.MultiScaleMatcher`, the
working size it matched at).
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
        spread_px: H x W float32, largest minus smallest disparity of the answers at several
            sizes that ``disparity_px`` is the median of, px of the pair; None when one size
            answered.
        candidates_px: those sizes' own disparity maps, largest size first, each H x W float32 in
            px of the pair (the edge refinement may pick from them); empty when one size answered.
        downscale: k >= 1: the matcher worked at 1/k of the pair's size, so its disparity errors
            are k times those at the working size (the consensus weighs its agreement with SGBM
            1 : k^2, the edge refinement runs at that working size).
        sttr_offset_px: the shift the consensus gave STTR's disparity to bring it onto SGBM's, px
            (:func:`~endostereo.matching.consensus.sttr_offset_px`); None where none was measured.
        rule: H x W uint8, which of the consensus's rules decided each pixel (an index into
            :data:`~endostereo.matching.consensus.RULES`); None from a single matcher.
    """

    disparity_px: np.ndarray
    occlusion_prob: np.ndarray
    confidence: np.ndarray
    spread_px: np.ndarray | None = None
    candidates_px: tuple[np.ndarray, ...] = ()
    downscale: int = 1
    sttr_offset_px: float | None = None
    rule: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "candidates_px", tuple(self.candidates_px))
        shape = np.shape(self.disparity_px)
        if self.spread_px is not None and np.shape(self.spread_px) != shape:
            raise ValueError(f"spread_px has shape {np.shape(self.spread_px)}, the disparity {shape}: "
                             "give the spread at the pair's size")
        if self.rule is not None and np.shape(self.rule) != shape:
            raise ValueError(f"rule has shape {np.shape(self.rule)}, the disparity {shape}: give it at the pair's size")
        for i, candidate in enumerate(self.candidates_px):
            if np.shape(candidate) != shape:
                raise ValueError(f"candidates_px[{i}] has shape {np.shape(candidate)}, the disparity {shape}: "
                                 "give every candidate at the pair's size")
        if isinstance(self.downscale, bool) or int(self.downscale) != self.downscale or self.downscale < 1:
            raise ValueError(f"downscale must be a whole number >= 1 (1: the pair's own size), got {self.downscale!r}")
        object.__setattr__(self, "downscale", int(self.downscale))

    def save(self, path: Path) -> None:
        """Write every field to ``path`` (.npz), whole or not at all: a run stopped while
        writing leaves no file that :meth:`load` would take for a finished one."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".partial.npz")
        h, w = np.shape(self.disparity_px)
        candidates = np.stack(self.candidates_px) if self.candidates_px else np.empty((0, h, w), np.float32)
        spread = {} if self.spread_px is None else {"spread_px": self.spread_px}
        if self.sttr_offset_px is not None:
            spread["sttr_offset_px"] = np.float64(self.sttr_offset_px)
        if self.rule is not None:
            spread["rule"] = self.rule
        np.savez(partial, disparity_px=self.disparity_px, occlusion_prob=self.occlusion_prob,
                 confidence=self.confidence, candidates_px=candidates, downscale=np.int64(self.downscale), **spread)
        partial.replace(path)

    @classmethod
    def load(cls, path: Path) -> "MatchResult":
        """Read what :meth:`save` wrote (a file with the three maps alone loads with the other
        fields' defaults)."""
        with np.load(path) as saved:
            names = set(saved.files)
            return cls(saved["disparity_px"], saved["occlusion_prob"], saved["confidence"],
                       spread_px=saved["spread_px"] if "spread_px" in names else None,
                       candidates_px=tuple(saved["candidates_px"]) if "candidates_px" in names else (),
                       downscale=int(saved["downscale"]) if "downscale" in names else 1,
                       sttr_offset_px=float(saved["sttr_offset_px"]) if "sttr_offset_px" in names else None,
                       rule=saved["rule"] if "rule" in names else None)


@runtime_checkable
class Matcher(Protocol):
    """Anything with a ``name``, ``match(left_rect, right_rect) -> MatchResult`` and
    ``describe() -> dict`` (what a run records about it: its name and the settings and weights
    that decide its results)."""

    name: str

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        ...

    def describe(self) -> dict:
        ...


@runtime_checkable
class WindowedMatcher(Matcher, Protocol):
    """A :class:`Matcher` with a disparity window that can be narrowed per pair (SGBM):
    ``within(smallest_px, largest_px)`` is the same matcher searching only that part of it."""

    def within(self, smallest_px: float, largest_px: float) -> "WindowedMatcher":
        ...
