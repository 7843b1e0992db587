"""Instrument masks a user brings: a folder with one mask image per raw left frame.

The EndoVis convention: a mask has the size of the raw frame, its file name ends in the frame's
number (``000012.png``, ``frame012.png``, ``12.png`` are all frame 12, counted from 0 as
endostereo counts frames), and any non-zero value is instrument (binary, part or type labels and
colour masks alike; an alpha channel is ignored). Scene-segmentation labels that also mark organs
(EndoVis 2018 scenes) must be reduced to the instrument classes first.
"""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from endostereo.calibration.rectify import Rectification
from endostereo.errors import InputError

#: Lossless formats only: JPEG noise around a mask's edges would read as instrument.
MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff")
_NUMBER = re.compile(r"(\d+)$")


def instrument_pixels(mask: np.ndarray) -> np.ndarray:
    """H x W bool: where a mask image (H x W, or H x W x C as OpenCV reads it) is non-zero in any
    colour channel; a fourth (alpha) channel says nothing about instruments and is ignored."""
    channels = mask.reshape(mask.shape[0], mask.shape[1], -1)
    if channels.shape[2] == 4:
        channels = channels[:, :, :3]
    return (channels != 0).any(axis=2)


class MaskFolder:
    """The masks of a folder, by frame index.

    Args:
        folder: the folder.
    Raises:
        InputError: the folder does not exist, holds no mask image, or two files name one frame.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"--instrument-masks {self.folder}: no such folder (give auto, off or a folder "
                             "of one mask image per raw left frame)")
        self.files: dict[int, Path] = {}
        for path in sorted(self.folder.iterdir()):
            match = _NUMBER.search(path.stem)
            if path.suffix.lower() not in MASK_SUFFIXES or match is None:
                continue
            index = int(match.group(1))
            if index in self.files:
                raise InputError(f"{path} and {self.files[index]} are both the mask of frame {index}")
            self.files[index] = path
        if not self.files:
            raise InputError(f"{self.folder}: no mask images (expected files such as 000000.png whose name ends "
                             f"in the frame number; suffixes {', '.join(MASK_SUFFIXES)})")

    def check_covers(self, indices: list[int]) -> None:
        """Raise InputError naming the frames among ``indices`` that have no mask."""
        missing = [i for i in indices if i not in self.files]
        if missing:
            shown = ", ".join(str(i) for i in missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise InputError(f"{self.folder}: no instrument mask for {len(missing)} of the {len(indices)} frames "
                             f"selected (frames {shown}); every frame needs one, or choose --instrument-masks auto")

    def read_raw(self, index: int, image_size: tuple[int, int]) -> np.ndarray:
        """H x W bool mask of frame ``index`` in the raw left image of ``image_size`` (width, height)."""
        path = self.files.get(index)
        if path is None:
            raise InputError(f"{self.folder}: no instrument mask for frame {index}")
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None:
            raise InputError(f"{path}: not a readable image")
        if mask.shape[1] != image_size[0] or mask.shape[0] != image_size[1]:
            raise InputError(f"{path} is {mask.shape[1]}x{mask.shape[0]} px but the raw frames are "
                             f"{image_size[0]}x{image_size[1]} px; masks must match the raw left frames")
        return instrument_pixels(mask)

    def read_rectified(self, index: int, rect: Rectification) -> np.ndarray:
        """The mask of frame ``index`` rectified with the left frame (nearest neighbour)."""
        raw = self.read_raw(index, rect.image_size).astype(np.uint8) * 255
        return rect.rectify_left(raw, interpolation=cv2.INTER_NEAREST) > 0
