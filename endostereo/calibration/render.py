"""Render a board through a known (distorted) stereo rig: views with exact ground truth.

Used to test the solver end to end and to try out board layouts before printing. Every output
pixel is traced back through the camera model (undistortion, ray, board plane) and the board image
is sampled there; ``supersample`` x ``supersample`` rays per pixel are averaged, which is what a
real sensor's pixel area does to an edge.
"""
from __future__ import annotations

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.target import BoardImage

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
BACKGROUND = 90  # grey outside the board


def normalized_rays(K: np.ndarray, D: np.ndarray, model: str, image_size: tuple[int, int],
                    supersample: int) -> np.ndarray:
    """(H*ss, W*ss, 2) normalised image coordinates (x/z, y/z) of every sub-pixel sample."""
    w, h = image_size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    us = (np.arange(w)[:, None] + offsets[None, :]).ravel()
    vs = (np.arange(h)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu, vv], axis=-1).reshape(-1, 1, 2)
    if model == "fisheye":
        xy = cv2.fisheye.undistortPoints(pts, K, D[:4], criteria=_UNDISTORT_CRITERIA)
    else:
        xy = cv2.undistortPoints(pts, K, D, criteria=_UNDISTORT_CRITERIA)
    return xy.reshape(len(vs), len(us), 2)


def render_view(board: BoardSpec, texture: BoardImage, rays: np.ndarray, rvec: np.ndarray,
                tvec: np.ndarray, supersample: int) -> np.ndarray:
    """One camera's H x W uint8 image of the board at pose (rvec, tvec), board -> camera.

    Args:
        rays: output of :func:`normalized_rays` for this camera.
    """
    Rb, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    t = np.asarray(tvec, np.float64).ravel()
    n = Rb[:, 2]
    ray = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (n @ t) / (ray @ n)
    X = ray * depth[..., None] - t
    board_xy = X @ Rb[:, :2]
    tex = texture.texture_coords(board, board_xy).astype(np.float32)
    behind = ~(depth > 0)
    tex[behind] = -1e6
    img = cv2.remap(texture.pixels.astype(np.float32), tex[..., 0], tex[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=BACKGROUND)
    h, w = rays.shape[0] // supersample, rays.shape[1] // supersample
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def render_pair(board: BoardSpec, texture: BoardImage, rig: StereoCalibration, rvec: np.ndarray,
                tvec: np.ndarray, rays: tuple[np.ndarray, np.ndarray], supersample: int,
                noise_sigma: float = 0.0, rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Left and right H x W uint8 images of the board at pose (rvec, tvec) in the left camera."""
    R_left, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    R_right = rig.R @ R_left
    t_right = rig.R @ np.asarray(tvec, np.float64).ravel() + rig.T
    left = render_view(board, texture, rays[0], rvec, tvec, supersample)
    right = render_view(board, texture, rays[1], cv2.Rodrigues(R_right)[0], t_right, supersample)
    if noise_sigma > 0:
        rng = rng or np.random.default_rng(0)
        left, right = (np.clip(im + rng.normal(0, noise_sigma, im.shape), 0, 255).astype(np.uint8)
                       for im in (left, right))
    return left, right
