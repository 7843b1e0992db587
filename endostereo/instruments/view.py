"""Where the endoscope's view ends: the black outside a circular (or cropped) field stop.

Many laparoscopes image a disc: the corners of the frame are black, and an instrument enters the
view through the disc's edge, not through the frame's border. The segmenter's border rule and the
priors' border regions (:func:`~endostereo.instruments.priors.border_regions`) take "the border"
to be the frame's border and the edge of that outside; the outside itself is neither instrument
nor tissue and is never masked. A frame with fewer than two black corners has no outside (a dark
shaft or shadow in one corner is not a field stop), and the border is the frame's alone.
"""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

#: A pixel is black (possibly outside the view) when none of its RGB channels exceeds this
#: (0-255): a field stop is black but for sensor and compression noise of a few levels, while
#: tissue and instruments in shadow keep some light in at least one channel.
OUTSIDE_MAX_LEVEL = 12
#: A field stop blackens at least this many of the frame's four corners (a disc: all four).
MIN_BLACK_CORNERS = 2
#: Side of the square at each corner whose brightest pixel decides whether the corner is black, px.
CORNER_PATCH_PX = 3
#: The edge of the outside reaches this share of the frame's width into the view: the rim of a
#: field stop is a soft ramp from black, a few pixels wide, that no instrument pixel reaches.
EDGE_WIDTH_SHARE = 0.01


class FieldStop(NamedTuple):
    """A frame's field stop: ``outside`` (H x W bool, the black beyond it) and ``edge`` (H x W
    bool, where a region must reach to enter the view: the frame's outermost pixels and the band
    of the view within :data:`EDGE_WIDTH_SHARE` of the frame's width from the outside)."""

    outside: np.ndarray
    edge: np.ndarray


def _corners(image: np.ndarray, size: int) -> list[np.ndarray]:
    h, w = image.shape[:2]
    s = max(1, min(size, h, w))
    return [image[:s, :s], image[:s, w - s:], image[h - s:, :s], image[h - s:, w - s:]]


def field_stop(image_rgb: np.ndarray, max_level: int = OUTSIDE_MAX_LEVEL) -> FieldStop | None:
    """The field stop of an H x W x 3 uint8 RGB frame: the black pixels 8-connected to its black
    corners, or None when fewer than :data:`MIN_BLACK_CORNERS` corners are black."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"expected an H x W x 3 uint8 RGB image, got {image_rgb.dtype} of shape {image_rgb.shape}")
    black_corners = [int(patch.max()) <= max_level for patch in _corners(image_rgb, CORNER_PATCH_PX)]
    if sum(black_corners) < MIN_BLACK_CORNERS:  # the usual case, decided on 36 pixels
        return None
    black = cv2.inRange(image_rgb, (0, 0, 0), (max_level,) * 3)
    _, labels = cv2.connectedComponents(black, connectivity=8)
    seeds = np.concatenate([patch.ravel() for patch, is_black in zip(_corners(labels, CORNER_PATCH_PX), black_corners)
                            if is_black])
    outside = np.isin(labels, np.unique(seeds[seeds > 0]))
    h, w = outside.shape
    edge = np.zeros((h, w), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    radius = max(1, int(round(EDGE_WIDTH_SHARE * w)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    edge |= cv2.dilate(outside.astype(np.uint8), kernel).astype(bool)
    return FieldStop(outside, edge & ~outside)
