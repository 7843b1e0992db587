"""Choose sharp, well-spread calibration views among many candidate frames (a video).

Each candidate with the board in both images is described by where the board is in the left
image and how it is held: centre (x/W, y/H), apparent size (sqrt of hull area / image area) and
tilt (the perspective terms of the board-to-image homography, times the board size). Blurred
candidates (Laplacian variance under ``min_sharpness_ratio`` x the median) are dropped; then views
are picked greedily, the sharpest first, each next one the candidate farthest from all picked ones,
until ``max_views`` are picked or the rest are near-duplicates (closer than ``min_distance``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import Detection
from endostereo.calibration.solve import StereoView


@dataclass(frozen=True)
class Candidate:
    """A frame with the board in both images. ``sharpness``: the lower of the two images'."""

    view: StereoView
    sharpness: float
    descriptor: np.ndarray


def pose_descriptor(det: Detection, board: BoardSpec, image_size: tuple[int, int]) -> np.ndarray:
    """(5,) where and how the board appears in one image (see the module docstring)."""
    w, h = image_size
    pts = det.image_points.astype(np.float64)
    centre = pts.mean(axis=0) / (w, h)
    area = cv2.contourArea(cv2.convexHull(pts.astype(np.float32)))
    size = np.sqrt(max(area, 0.0) / (w * h))
    H, _ = cv2.findHomography(det.object_points[:, :2].astype(np.float64), pts)
    tilt = np.zeros(2)
    if H is not None and abs(H[2, 2]) > 1e-12:
        bw, bh = board.board_size
        tilt = H[2, :2] / H[2, 2] * (bw, bh)
    # Tilt grows fast for strongly oblique boards; tanh keeps it comparable to position.
    return np.concatenate([centre, [size], np.tanh(tilt)])


def select_views(candidates: list[Candidate], max_views: int, min_sharpness_ratio: float = 0.5,
                 min_distance: float = 0.03) -> list[StereoView]:
    """The chosen views, in their original order."""
    if not candidates:
        return []
    sharp = np.array([c.sharpness for c in candidates])
    keep = [c for c, s in zip(candidates, sharp) if s >= min_sharpness_ratio * np.median(sharp)]
    desc = np.stack([c.descriptor for c in keep])
    chosen = [int(np.argmax([c.sharpness for c in keep]))]
    nearest = np.linalg.norm(desc - desc[chosen[0]], axis=1)
    while len(chosen) < max_views:
        nxt = int(np.argmax(nearest))
        if nearest[nxt] < min_distance:
            break
        chosen.append(nxt)
        nearest = np.minimum(nearest, np.linalg.norm(desc - desc[nxt], axis=1))
    order = {id(c): i for i, c in enumerate(candidates)}
    return [c.view for c in sorted((keep[i] for i in chosen), key=lambda c: order[id(c)])]
