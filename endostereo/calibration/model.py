"""The stereo calibration model shared by every stage."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

DistortionModel = Literal["opencv", "rational", "fisheye"]


def _as_matrix(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != int(np.prod(shape)):
        raise ValueError(f"{name} must have {int(np.prod(shape))} values, got shape {arr.shape}")
    arr = arr.reshape(shape).copy()
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class StereoCalibration:
    """Intrinsics and extrinsics of a stereo rig, OpenCV conventions.

    Camera 1 is the left camera. ``R``, ``T`` map points from camera 1 to camera 2:
    ``X2 = R @ X1 + T``. ``T`` is in ``units`` (millimetres unless stated otherwise).

    Attributes:
        image_size: (width, height) in px of both cameras.
        K1, K2: 3 x 3 camera matrices in px.
        D1, D2: distortion coefficients, 1-D: 5 (opencv), 8 (rational) or 4 (fisheye).
        R: 3 x 3 rotation, camera 1 -> camera 2.
        T: (3,) translation, camera 1 -> camera 2, in ``units``.
        distortion_model: "opencv" (k1 k2 p1 p2 k3), "rational" (k1..k6 with p1 p2) or "fisheye".
        units: length unit of ``T``; "mm" throughout endostereo.
    """

    image_size: tuple[int, int]
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    distortion_model: DistortionModel = "opencv"
    units: str = "mm"
    metadata: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        object.__setattr__(self, "image_size", (w, h))
        for name in ("K1", "K2", "R"):
            object.__setattr__(self, name, _as_matrix(getattr(self, name), (3, 3), name))
        object.__setattr__(self, "T", _as_matrix(self.T, (3,), "T"))
        for name in ("D1", "D2"):
            d = np.asarray(getattr(self, name), dtype=np.float64).ravel().copy()
            d.setflags(write=False)
            object.__setattr__(self, name, d)
        if self.distortion_model not in ("opencv", "rational", "fisheye"):
            raise ValueError(f"unknown distortion model {self.distortion_model!r}")

    @property
    def baseline(self) -> float:
        """Distance between the optical centres, in ``units``."""
        return float(np.linalg.norm(self.T))

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    def scaled(self, factor: float) -> "StereoCalibration":
        """The same rig for images resized by ``factor`` (both axes)."""
        S = np.diag([factor, factor, 1.0])
        w, h = self.image_size
        return StereoCalibration(
            image_size=(int(round(w * factor)), int(round(h * factor))),
            K1=S @ self.K1, D1=self.D1, K2=S @ self.K2, D2=self.D2, R=self.R, T=self.T,
            distortion_model=self.distortion_model, units=self.units, metadata=dict(self.metadata),
        )

    def allclose(self, other: "StereoCalibration", rtol: float = 1e-9, atol: float = 1e-12) -> bool:
        """Numerically equal (same model, sizes and every matrix within tolerance)."""
        if self.image_size != other.image_size or self.distortion_model != other.distortion_model:
            return False
        pairs = [(self.K1, other.K1), (self.K2, other.K2), (self.R, other.R), (self.T, other.T)]
        for a, b in [(self.D1, other.D1), (self.D2, other.D2)]:
            n = max(a.size, b.size)
            pairs.append((np.pad(a, (0, n - a.size)), np.pad(b, (0, n - b.size))))
        return all(np.allclose(a, b, rtol=rtol, atol=atol) for a, b in pairs)
