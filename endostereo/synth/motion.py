"""Camera trajectories: camera-to-world poses of the raw left camera, the first one identity.

``static``: the scope held still. ``orbit``: it swings to and fro around a point on the tissue
(up to 6-12 deg each way, one swing every 4-8 s). ``handheld``: a smooth random drift of a few
mm and degrees, the sum of a few slow sinusoids per axis (0.1-1.2 Hz).
"""
from __future__ import annotations

import cv2
import numpy as np

MOTIONS: tuple[str, ...] = ("static", "orbit", "handheld")


def _pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def _sinusoids(rng: np.random.Generator, amplitude: float, times_s: np.ndarray, dims: int) -> np.ndarray:
    """len(times) x dims smooth random signal, zero at t = 0, about ``amplitude`` in size."""
    out = np.zeros((len(times_s), dims))
    for _ in range(3):
        freq = rng.uniform(0.1, 1.2, dims)
        phase = rng.uniform(0, 2 * np.pi, dims)
        amp = amplitude * rng.uniform(0.3, 1.0, dims) / 2.0
        out += amp * (np.sin(2 * np.pi * freq * times_s[:, None] + phase) - np.sin(phase))
    return out


def camera_poses(motion: str, times_s: np.ndarray, rng: np.random.Generator, pivot_depth_mm: float) -> np.ndarray:
    """N x 4 x 4 ``world_from_cam`` poses of the raw left camera at ``times_s``.

    Args:
        motion: one of :data:`MOTIONS`.
        times_s: (N,) times, s.
        rng: randomness source (the trajectory's shape).
        pivot_depth_mm: depth of the tissue the orbit turns around.
    """
    times_s = np.asarray(times_s, float)
    if motion == "static":
        return np.repeat(np.eye(4)[None], len(times_s), axis=0)
    if motion == "orbit":
        pivot = np.array([0.0, 0.0, pivot_depth_mm])
        direction = rng.uniform(0, 2 * np.pi)
        axis = np.array([np.cos(direction), np.sin(direction), 0.0])
        amplitude = np.deg2rad(rng.uniform(6.0, 12.0))
        period = rng.uniform(4.0, 8.0)
        poses = []
        for t in times_s:
            rot = cv2.Rodrigues(axis * amplitude * np.sin(2 * np.pi * t / period))[0]
            poses.append(_pose(rot, pivot - rot @ pivot))  # rotate about the pivot
        return np.stack(poses)
    if motion == "handheld":
        shift = _sinusoids(rng, 3.0, times_s, 3) * [1.0, 1.0, 1.5]
        turn = np.deg2rad(_sinusoids(rng, 2.0, times_s, 3))
        return np.stack([_pose(cv2.Rodrigues(r)[0], s) for r, s in zip(turn, shift)])
    raise ValueError(f"unknown motion {motion!r}; choose one of {', '.join(MOTIONS)}")
