"""Check a calibration on ordinary footage (no board): has it drifted?

Each sampled frame is rectified with the calibration (``Rectification.from_calibration``, the
default alpha ``endostereo rectify`` uses); SIFT features are matched left to right (Lowe's ratio
test, mutual best matches), gross mismatches are removed with a RANSAC fundamental matrix (it
assumes nothing about the calibration being right) and matches with negative disparity beyond a
pixel are dropped. With a good calibration the surviving matches lie on the same image row:
their vertical offset ``y_left - y_right`` is the number reported.
"""
from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
from tqdm import tqdm

from endostereo.calibration.detect import to_gray
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import DEFAULT_ALPHA, Rectification
from endostereo.errors import InputError

#: Median |vertical offset| above this (px) calls the calibration drifted.
DRIFT_THRESHOLD_PX = 1.0
_RATIO = 0.75
_RANSAC_PX = 3.0
_MIN_MATCHES = 20


def match_rectified(left: np.ndarray, right: np.ndarray, sift: cv2.SIFT,
                    masks: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) left and right positions (px) of reliable feature matches of a rectified pair.

    Args:
        masks: uint8 masks (255 = valid) of the rectified images, so that the edge of the black
            border is not taken for a feature.
    """
    gl, gr = to_gray(left), to_gray(right)
    kl, dl = sift.detectAndCompute(gl, None if masks is None else masks[0])
    kr, dr = sift.detectAndCompute(gr, None if masks is None else masks[1])
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    forward = [m for m, n in (p for p in bf.knnMatch(dl, dr, k=2) if len(p) == 2) if m.distance < _RATIO * n.distance]
    backward = {m.queryIdx: m.trainIdx for m in bf.match(dr, dl)}
    good = [m for m in forward if backward.get(m.trainIdx) == m.queryIdx]
    pl = np.array([kl[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    pr = np.array([kr[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    if len(good) >= 8:
        _, inliers = cv2.findFundamentalMat(pl, pr, cv2.FM_RANSAC, _RANSAC_PX, 0.999)
        if inliers is not None:
            keep = inliers.ravel().astype(bool)
            pl, pr = pl[keep], pr[keep]
    keep = pl[:, 0] - pr[:, 0] > -1.0
    return pl[keep], pr[keep]


def _stats(dy: np.ndarray) -> dict:
    a = np.abs(dy)
    return {"median": float(np.median(a)), "mean": float(a.mean()), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "signed_mean": float(dy.mean())}


def check_calibration(calib: StereoCalibration, frames: Iterable[tuple[str, np.ndarray, np.ndarray]],
                      total: int | None = None, progress: bool = True,
                      threshold_px: float = DRIFT_THRESHOLD_PX) -> dict:
    """Vertical offsets of feature matches after rectification, per frame and overall.

    Args:
        frames: (name, left, right) raw frames at the calibration's image size.
        threshold_px: median |offset| above which ``drifted`` is True.

    Returns:
        dict with ``vertical_offset_px`` (``median``, ``mean``, ``p95``, ``max`` of |y_l - y_r|,
        ``signed_mean``), ``matches``, ``frames`` (the same per frame), ``threshold_px``, ``drifted``.
    Raises:
        InputError: a frame of another size than the calibration, or too few matches overall.
    """
    rect = Rectification.from_calibration(calib)
    sift = cv2.SIFT_create(nfeatures=4000)
    white = np.full((calib.height, calib.width), 255, np.uint8)
    # Valid rectified pixels, shrunk so that the border's edge is outside every feature's support.
    masks = tuple(cv2.erode((m == 255).astype(np.uint8) * 255, np.ones((9, 9), np.uint8))
                  for m in rect.rectify(white, white, cv2.INTER_NEAREST))
    per_frame, all_dy = [], []
    for name, left, right in tqdm(frames, total=total, desc="checking", unit="frame", disable=not progress):
        if (left.shape[1], left.shape[0]) != calib.image_size:
            raise InputError(f"{name}: frames are {left.shape[1]}x{left.shape[0]} px, the calibration is for "
                             f"{calib.width}x{calib.height} px")
        pl, pr = match_rectified(*rect.rectify(left, right), sift, masks)
        dy = pl[:, 1] - pr[:, 1]
        entry = {"name": name, "matches": int(dy.size)}
        if dy.size:
            entry.update(_stats(dy))
            all_dy.append(dy)
        per_frame.append(entry)
    dy = np.concatenate(all_dy) if all_dy else np.zeros(0)
    if dy.size < _MIN_MATCHES:
        raise InputError(f"only {dy.size} feature matches in {len(per_frame)} frame(s): the footage needs "
                         "texture both cameras see (at least 20 matches)")
    overall = _stats(dy)
    return {
        "alpha": DEFAULT_ALPHA,
        "matches": int(dy.size),
        "vertical_offset_px": overall,
        "threshold_px": float(threshold_px),
        "drifted": bool(overall["median"] > threshold_px),
        "frames": per_frame,
    }


def check_summary(result: dict) -> str:
    v = result["vertical_offset_px"]
    verdict = ("DRIFTED: recalibrate (or the footage is not from this rig)" if result["drifted"]
               else "ok: matches lie on the same rows")
    return "\n".join([
        f"{result['matches']} feature matches in {len(result['frames'])} frame(s)",
        f"vertical offset |y_left - y_right|: median {v['median']:.3f} px, mean {v['mean']:.3f} px, "
        f"95% {v['p95']:.3f} px; signed mean {v['signed_mean']:+.3f} px",
        f"{verdict} (threshold: median {result['threshold_px']:g} px)",
    ])
