"""Where a run's instrument masks come from: the built-in segmenter, a folder, or nowhere."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from endostereo.calibration.rectify import Rectification
from endostereo.instruments.masks import MaskFolder

#: Masks grow by this many pixels before matched pixels are dropped: the matcher's depth edges
#: bleed a few pixels past an instrument's silhouette (docs/benchmarks.md, "Instrument masks").
DEFAULT_INSTRUMENT_MARGIN_PX = 4
MASK_MODES = ("auto", "off")


def grow(mask: np.ndarray, margin_px: int) -> np.ndarray:
    """``mask`` dilated by a disc of radius ``margin_px`` (a copy when 0)."""
    if margin_px <= 0 or not mask.any():
        return mask.copy()
    size = 2 * int(margin_px) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


class InstrumentMasks:
    """The instrument mask of each rectified left frame of a run.

    Args:
        setting: "auto" (the shipped segmenter), or a folder of masks per raw left frame.
        rect: the run's rectification (folder masks are rectified with their frames).
        frames: the frame indices the run selects (a folder must cover them all).
        device: torch device of the segmenter.
        segmenter: its weights ("default": the shipped ones, or a file written by
            ``endostereo train-instruments``).
        prior: the segmenter's prior for unsure pixels (:mod:`endostereo.instruments.priors`);
            None: the segmenter's default.
    Raises:
        InputError: a folder that is missing, empty, incomplete for ``frames``, or whose masks do
            not match the raw frames (checked on the first frame, named by file).
    """

    def __init__(self, setting: str, rect: Rectification, frames: list[int], device: str = "cpu",
                 segmenter: str = "default", prior: str | None = None) -> None:
        self.setting = str(setting)
        self.rect = rect
        self.folder: MaskFolder | None = None
        self.segmenter = None
        if self.setting == "auto":
            # torch only where the segmenter runs: a run with mask folders or "off" never needs it.
            from endostereo.instruments.segmenter import DEFAULT_PRIOR, InstrumentSegmenter

            self.segmenter = InstrumentSegmenter.load(segmenter, device=device, prior=prior or DEFAULT_PRIOR)
        else:
            self.folder = MaskFolder(Path(self.setting))
            self.folder.check_covers(frames)
            self.folder.read_raw(frames[0], rect.image_size)  # a wrong size fails before any work

    @classmethod
    def from_setting(cls, setting: str, rect: Rectification, frames: list[int], device: str = "cpu",
                     segmenter: str = "default", prior: str | None = None) -> "InstrumentMasks | None":
        """The masks ``--instrument-masks`` names (None for "off")."""
        return None if str(setting) == "off" else cls(setting, rect, frames, device, segmenter, prior)

    def rectified(self, index: int, left_rect: np.ndarray) -> np.ndarray:
        """H x W bool instrument mask of frame ``index`` in the rectified left view."""
        if self.segmenter is not None:
            return self.segmenter.segment(left_rect)
        return self.folder.read_rectified(index, self.rect)

    def describe(self) -> dict:
        if self.segmenter is not None:
            return {"source": "auto", "segmenter": self.segmenter.describe()}
        return {"source": "folder", "folder": str(self.folder.folder), "masks": len(self.folder.files)}
