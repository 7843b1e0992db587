"""Find board corners in one image, with subpixel refinement.

Chessboard: ``cv2.findChessboardCorners`` (the whole board must be visible) refined by
``cv2.cornerSubPix``. ChArUco: ``cv2.aruco.CharucoDetector`` (partially visible boards count; the
detector interpolates the chessboard corners between found markers and refines them to subpixel),
object points through ``CharucoBoard.matchImagePoints``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec

#: Half-size (px) of OpenCV's classic cornerSubPix window (11 -> 23 x 23 px), the largest we use.
SUBPIX_HALF_WINDOW_PX = 11
#: The half-size is at most this fraction of the smallest corner spacing: a wider window reaches
#: the next corner or, at the board's outer corners, the edge of the paper, and pulls the corner
#: off (OpenCV's 9 x 6 sample set: stereo RMS 0.30 px with 0.5, 0.19 px with 0.4).
SUBPIX_SPACING_FRACTION = 0.4
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)

#: A ChArUco view needs at least this many corners (and not all on one line) to constrain a pose.
MIN_CHARUCO_CORNERS = 6


@dataclass(frozen=True)
class Detection:
    """Corners of one board seen in one image.

    Attributes:
        ids: (N,) int32 corner ids (index into ``BoardSpec.object_points()``), ascending for ChArUco,
            OpenCV's order for a chessboard.
        image_points: (N, 2) float32 corner positions, px.
        object_points: (N, 3) float32 the same corners on the board, board units.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray

    @property
    def count(self) -> int:
        return int(self.ids.size)

    def subset(self, ids: np.ndarray) -> "Detection":
        """The corners whose id is in ``ids``, in the order of ``ids``."""
        index = {int(i): k for k, i in enumerate(self.ids)}
        take = np.array([index[int(i)] for i in ids], dtype=np.int64)
        return Detection(self.ids[take], self.image_points[take], self.object_points[take])


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 single-channel image from gray, RGB, RGBA or 16-bit input."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        scale = 255.0 / 65535.0 if img.dtype == np.uint16 else 255.0 / max(float(img.max()), 1e-12)
        img = np.clip(img.astype(np.float32) * scale, 0, 255).astype(np.uint8)
    if img.ndim == 3:
        code = cv2.COLOR_RGBA2GRAY if img.shape[2] == 4 else cv2.COLOR_RGB2GRAY
        img = cv2.cvtColor(img, code) if img.shape[2] in (3, 4) else img[..., 0]
    return np.ascontiguousarray(img)


def _subpix_half_window(corners: np.ndarray, grid: tuple[int, int]) -> int:
    nx, ny = grid
    pts = corners.reshape(ny, nx, 2)
    spacing = min(
        np.linalg.norm(np.diff(pts, axis=1), axis=2).min() if nx > 1 else np.inf,
        np.linalg.norm(np.diff(pts, axis=0), axis=2).min() if ny > 1 else np.inf,
    )
    return int(max(2, min(SUBPIX_HALF_WINDOW_PX, np.floor(SUBPIX_SPACING_FRACTION * spacing) - 1)))


def detect_chessboard(gray: np.ndarray, board: BoardSpec, fast: bool = False) -> Detection | None:
    """Whole-board chessboard corners, subpixel-refined; ``fast`` first checks cheaply that a
    board is there at all (worth it on video frames, most of which may show none)."""
    grid = board.corner_grid
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | (cv2.CALIB_CB_FAST_CHECK if fast else 0)
    found, corners = cv2.findChessboardCorners(gray, grid, flags=flags)
    if not found:
        return None
    win = _subpix_half_window(corners, grid)
    corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), _SUBPIX_CRITERIA)
    ids = np.arange(board.corner_count, dtype=np.int32)
    return Detection(ids, corners.reshape(-1, 2).astype(np.float32),
                     board.object_points().astype(np.float32))


class CharucoFinder:
    """Reusable ChArUco detector (building the OpenCV detector once per board, not per image)."""

    def __init__(self, board: BoardSpec) -> None:
        self.spec = board
        self.board = board.cv_board()
        self.detector = cv2.aruco.CharucoDetector(self.board)

    def __call__(self, gray: np.ndarray) -> Detection | None:
        corners, ids, _, _ = self.detector.detectBoard(gray)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = ids.ravel().astype(np.int32)
        order = np.argsort(ids)
        ids, corners = ids[order], corners.reshape(-1, 1, 2)[order]
        obj, img = self.board.matchImagePoints(corners, ids)
        nx = self.spec.corner_grid[0]
        if len(np.unique(ids % nx)) < 2 or len(np.unique(ids // nx)) < 2:
            return None  # all corners on one line: no pose
        return Detection(ids, img.reshape(-1, 2).astype(np.float32), obj.reshape(-1, 3).astype(np.float32))


class BoardDetector:
    """Callable ``image (gray or RGB) -> Detection | None`` for a board spec."""

    def __init__(self, board: BoardSpec, fast: bool = False) -> None:
        self.board = board
        self.fast = fast
        self._charuco = CharucoFinder(board) if board.kind == "charuco" else None

    def __call__(self, image: np.ndarray) -> Detection | None:
        gray = to_gray(image)
        if self._charuco is not None:
            return self._charuco(gray)
        return detect_chessboard(gray, self.board, self.fast)


def sharpness(image: np.ndarray, detection: Detection) -> float:
    """Variance of the Laplacian inside the detected board's bounding box (higher = sharper)."""
    gray = to_gray(image)
    x0, y0 = np.floor(detection.image_points.min(axis=0)).astype(int)
    x1, y1 = np.ceil(detection.image_points.max(axis=0)).astype(int)
    h, w = gray.shape
    crop = gray[max(y0, 0):min(y1 + 1, h), max(x0, 0):min(x1 + 1, w)]
    if crop.size < 9:
        return 0.0
    return float(cv2.Laplacian(crop, cv2.CV_64F).var())
