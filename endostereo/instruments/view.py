"""Where the endoscope's view ends: the black outside a circular (or cropped) field stop.

Many laparoscopes image a disc: the corners of the frame are black, and an instrument enters the
view through the disc's edge, not through the frame's border. The segmenter's border rule and the
priors' border regions (:func:`~endostereo.instruments.priors.border_regions`) take "the border"
to be the frame's border and the edge of that outside; the outside itself is neither instrument
nor tissue and is never masked. A frame whose corners are not black has no outside, and the
border is the frame's alone.
"""
from __future__ import annotations

import cv2
import numpy as np

#: A pixel is black (possibly outside the view) when none of its RGB channels exceeds this
#: (0-255): a field stop is black but for sensor and compression noise of a few levels, while
#: tissue and instruments in shadow keep some light in at least one channel.
OUTSIDE_MAX_LEVEL = 12
#: The edge of the outside reaches this share of the frame's width into the view: the rim of a
#: field stop is a soft ramp from black, a few pixels wide, that no instrument pixel reaches.
EDGE_WIDTH_SHARE = 0.01


def outside_view(image_rgb: np.ndarray, max_level: int = OUTSIDE_MAX_LEVEL) -> np.ndarray:
    """H x W bool: the black pixels 8-connected to a corner of the H x W x 3 uint8 RGB frame (the
    outside of a field stop); all False when no corner is black."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 RGB image, got shape {image_rgb.shape}")
    black = (image_rgb.max(axis=2) <= max_level).astype(np.uint8)
    h, w = black.shape
    corner_pixels = black[[0, 0, h - 1, h - 1], [0, w - 1, 0, w - 1]]
    if not corner_pixels.any():
        return np.zeros((h, w), bool)
    _, labels = cv2.connectedComponents(black, connectivity=8)
    corners = labels[[0, 0, h - 1, h - 1], [0, w - 1, 0, w - 1]]
    return np.isin(labels, corners[corners > 0])


def view_edge(outside: np.ndarray) -> np.ndarray:
    """H x W bool: where a region must reach to enter the view: the frame's outermost pixels and,
    around an ``outside`` (H x W bool, :func:`outside_view`), the band of the view within
    :data:`EDGE_WIDTH_SHARE` of the frame's width from it."""
    h, w = outside.shape
    edge = np.zeros((h, w), bool)
    edge[[0, -1], :] = True
    edge[:, [0, -1]] = True
    if outside.any():
        radius = max(1, int(round(EDGE_WIDTH_SHARE * w)))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        edge |= cv2.dilate(outside.astype(np.uint8), kernel).astype(bool)
    return edge & ~outside
