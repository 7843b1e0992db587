"""Solve a stereo calibration from board detections: each camera, then the pair, then outliers.

1. Each camera alone (``cv2.calibrateCameraExtended``, ``cv2.fisheye.calibrate``) on every corner it
   saw in the views both cameras share; this gives the intrinsics' standard deviations.
2. The pair (``cv2.stereoCalibrateExtended`` / ``cv2.fisheye.stereoCalibrate``) on the corners both
   cameras saw, starting from step 1 and refining all intrinsics with R and T.
3. Per-view error: RMS over both images of the reprojection of that view's corners with its board
   pose. Views above ``max(outlier_factor x median, outlier_floor_px)`` are dropped and 1-2 repeated,
   up to ``max_rounds`` times, never below ``min_views`` views.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import Detection
from endostereo.calibration.model import DistortionModel, StereoCalibration
from endostereo.errors import CalibrationError

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
#: Names of OpenCV's intrinsic parameters in the order of ``stdDeviationsIntrinsics``.
_STD_NAMES = ("fx", "fy", "cx", "cy")
_N_COEFFS = {"opencv": 5, "rational": 8, "fisheye": 4}


@dataclass(frozen=True)
class StereoView:
    """What the detector found in one stereo pair (None: no board in that image)."""

    name: str
    left: Detection | None
    right: Detection | None


@dataclass(frozen=True)
class SolveOptions:
    """How to solve.

    Attributes:
        distortion_model: "opencv" (k1 k2 p1 p2 k3), "rational" (8) or "fisheye" (4).
        reject_outliers: drop views whose error is far above the rest and solve again.
        outlier_factor: a view is an outlier above this multiple of the median view error ...
        outlier_floor_px: ... and above this error (px), so that a uniformly good set keeps all views.
        min_views: fewer usable views than this is an error (and rejection never goes below it).
        max_rounds: rejection rounds at most.
    """

    distortion_model: DistortionModel = "opencv"
    reject_outliers: bool = True
    outlier_factor: float = 3.0
    outlier_floor_px: float = 0.5
    min_views: int = 4
    max_rounds: int = 3


@dataclass(frozen=True)
class ViewResult:
    """One view in the solution. ``rms_px`` is over both images; ``reason`` says why it is unused."""

    name: str
    used: bool
    rms_px: float | None = None
    rms_left_px: float | None = None
    rms_right_px: float | None = None
    corners: int = 0
    reason: str = ""


@dataclass
class Solution:
    """Result of :func:`solve_stereo`.

    Attributes:
        calibration: the solved rig (T in board units).
        rms_px: stereo reprojection RMS over every corner of the used views, px.
        views: every input view, in input order.
        std: per camera ({"fx", "fy", "cx", "cy": px, "distortion": [...]}) standard deviations
            from the single-camera solve (None for fisheye, which OpenCV does not estimate).
        mono_rms_px: (left, right) single-camera RMS, px.
        used_pairs: (left points, right points) per used view, matching corners, px.
        rounds: how many times the pair was solved.
    """

    calibration: StereoCalibration
    rms_px: float
    views: list[ViewResult]
    std: tuple[dict | None, dict | None]
    mono_rms_px: tuple[float, float]
    used_pairs: list[tuple[np.ndarray, np.ndarray]] = field(repr=False)
    detections: dict[str, StereoView] = field(repr=False, default_factory=dict)
    rounds: int = 1


@dataclass(frozen=True)
class _Pair:
    name: str
    obj: np.ndarray  # (N, 3) float32, common corners
    left: np.ndarray  # (N, 2) float32
    right: np.ndarray
    left_all: Detection
    right_all: Detection


def _chessboard_order(left: Detection, right: Detection) -> Detection:
    """Right detection reordered to match the left one.

    ``findChessboardCorners`` may start a symmetric board from the opposite corner in one image;
    both cameras of a stereo rig see the board the same way up, so the first-to-last corner
    direction must agree.
    """
    dl = left.image_points[-1] - left.image_points[0]
    dr = right.image_points[-1] - right.image_points[0]
    if float(dl @ dr) >= 0:
        return right
    return Detection(right.ids, right.image_points[::-1].copy(), right.object_points)


def _pair_up(view: StereoView, board: BoardSpec) -> tuple[_Pair | None, str]:
    if view.left is None and view.right is None:
        return None, "no board in either image"
    if view.left is None or view.right is None:
        return None, f"no board in the {'left' if view.left is None else 'right'} image"
    left, right = view.left, view.right
    if board.kind == "chessboard":
        right = _chessboard_order(left, right)
        common = left.ids
    else:
        common = np.intersect1d(left.ids, right.ids)
    if common.size < 6:
        return None, f"only {common.size} corners seen by both cameras"
    l, r = left.subset(common), right.subset(common)
    return _Pair(view.name, l.object_points, l.image_points, r.image_points, left, right), ""


def _mono(objs, imgs, size, model: str) -> tuple[float, np.ndarray, np.ndarray, dict | None]:
    """Single-camera solve -> (rms px, K, D, std or None)."""
    if model == "fisheye":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        rms, K, D, _, _ = cv2.fisheye.calibrate(
            [o.reshape(-1, 1, 3).astype(np.float64) for o in objs],
            [i.reshape(-1, 1, 2).astype(np.float64) for i in imgs], size, None, None, flags=flags,
            criteria=_CRITERIA,
        )
        return float(rms), K, D.ravel(), None
    flags = cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0
    rms, K, D, _, _, std, _, _ = cv2.calibrateCameraExtended(
        objs, imgs, size, None, None, flags=flags, criteria=_CRITERIA
    )
    n = _N_COEFFS[model]
    std = std.ravel()
    out = {name: float(std[i]) for i, name in enumerate(_STD_NAMES)}
    out["distortion"] = [float(v) for v in std[4:4 + n]]
    return float(rms), K, D.ravel()[:n], out


def _fisheye_stereo(pairs: list[_Pair], K1, D1, K2, D2):
    """Fisheye pair -> (K1, D1, K2, D2, R, T, rvecs, tvecs).

    ``cv2.fisheye.stereoCalibrate`` (OpenCV 5.1) fails unless every view has the same number of
    corners, which partial ChArUco views do not: those solve R, T on the corners undistorted by
    each camera's fisheye model, keeping the single-camera intrinsics.
    """
    objs = [p.obj.reshape(-1, 1, 3).astype(np.float64) for p in pairs]
    if len({p.obj.shape[0] for p in pairs}) == 1:
        flags = (cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
                 | cv2.fisheye.CALIB_FIX_SKEW)
        _, K1, D1, K2, D2, R, T, rvecs, tvecs = cv2.fisheye.stereoCalibrate(
            objs, [p.left.reshape(-1, 1, 2).astype(np.float64) for p in pairs],
            [p.right.reshape(-1, 1, 2).astype(np.float64) for p in pairs],
            K1, D1.reshape(4, 1), K2, D2.reshape(4, 1), None, flags=flags, criteria=_CRITERIA,
        )
        return K1, D1, K2, D2, R, T, rvecs, tvecs
    undistorted = [[cv2.fisheye.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, D.reshape(4, 1))
                    for pts in side] for side, K, D in (([p.left for p in pairs], K1, D1), ([p.right for p in pairs], K2, D2))]
    eye, none = np.eye(3), np.zeros(5)
    out = cv2.stereoCalibrateExtended(objs, undistorted[0], undistorted[1], eye, none, eye, none, (2, 2), None, None,
                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=_CRITERIA)
    return K1, D1, K2, D2, out[5], out[6], out[9], out[10]


def _stereo(pairs: list[_Pair], K1, D1, K2, D2, size, model: str):
    """Joint stereo refinement -> (K1, D1, K2, D2, R, T, rvecs, tvecs)."""
    if model == "fisheye":
        K1, D1, K2, D2, R, T, rvecs, tvecs = _fisheye_stereo(pairs, K1, D1, K2, D2)
    else:
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | (cv2.CALIB_RATIONAL_MODEL if model == "rational" else 0)
        out = cv2.stereoCalibrateExtended(
            [p.obj for p in pairs], [p.left for p in pairs], [p.right for p in pairs], K1, D1, K2, D2, size,
            None, None, flags=flags, criteria=_CRITERIA,
        )
        K1, D1, K2, D2, R, T = out[1:7]
        rvecs, tvecs = out[9], out[10]
    n = _N_COEFFS[model]
    return K1, np.ravel(D1)[:n], K2, np.ravel(D2)[:n], R, np.ravel(T), rvecs, tvecs


def project(obj: np.ndarray, rvec, tvec, K, D, model: str) -> np.ndarray:
    """(N, 2) px image of board points (N, 3) at pose (rvec, tvec) through one camera."""
    obj = np.asarray(obj, np.float64).reshape(-1, 1, 3)
    if model == "fisheye":
        img, _ = cv2.fisheye.projectPoints(obj, np.asarray(rvec, np.float64).reshape(3, 1),
                                           np.asarray(tvec, np.float64).reshape(3, 1), K, np.asarray(D).reshape(4, 1))
    else:
        img, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    return img.reshape(-1, 2)


def _view_errors(pair: _Pair, calib: StereoCalibration, rvec, tvec) -> tuple[float, float, float]:
    """(stereo, left, right) RMS px of one view at board pose (rvec, tvec) in the left camera."""
    m = calib.distortion_model
    el = project(pair.obj, rvec, tvec, calib.K1, calib.D1, m) - pair.left
    R_l, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    rvec_r, _ = cv2.Rodrigues(calib.R @ R_l)
    tvec_r = calib.R @ np.asarray(tvec, np.float64).ravel() + calib.T
    er = project(pair.obj, rvec_r, tvec_r, calib.K2, calib.D2, m) - pair.right
    sl, sr = (float(np.mean(np.sum(e ** 2, axis=1))) for e in (el, er))
    return float(np.sqrt((sl + sr) / 2)), float(np.sqrt(sl)), float(np.sqrt(sr))


def _left_pose(pair: _Pair, calib: StereoCalibration) -> tuple[np.ndarray, np.ndarray]:
    """Board pose from the left image alone (for views the stereo solve did not use)."""
    if calib.distortion_model == "fisheye":
        ok, rvec, tvec = cv2.fisheye.solvePnP(pair.obj.reshape(-1, 1, 3).astype(np.float64),
                                              pair.left.reshape(-1, 1, 2).astype(np.float64),
                                              calib.K1, calib.D1.reshape(4, 1))
    else:
        ok, rvec, tvec = cv2.solvePnP(pair.obj, pair.left, calib.K1, calib.D1)
    return rvec, tvec


def _solve_once(pairs: list[_Pair], size, model: str):
    # Each camera uses all its own corners of a view (ChArUco: more than the shared ones).
    (rms1, K1, D1, std1), (rms2, K2, D2, std2) = (
        _mono([d.object_points for d in dets], [d.image_points for d in dets], size, model)
        for dets in ([p.left_all for p in pairs], [p.right_all for p in pairs])
    )
    K1, D1, K2, D2, R, T, rvecs, tvecs = _stereo(pairs, K1, D1, K2, D2, size, model)
    calib = StereoCalibration(size, K1, D1, K2, D2, R, T, distortion_model=model)
    errors = [_view_errors(p, calib, rv, tv) for p, rv, tv in zip(pairs, rvecs, tvecs)]
    return calib, errors, (std1, std2), (rms1, rms2)


def solve_stereo(views: list[StereoView], board: BoardSpec, image_size: tuple[int, int],
                 options: SolveOptions = SolveOptions(), units: str | None = None) -> Solution:
    """Calibrate a stereo rig from per-view detections.

    Args:
        views: detections of every stereo pair considered, in order.
        board: the board they show.
        image_size: (width, height) px of every image.
        units: unit of the result's T (default: the board's unit).

    Raises:
        CalibrationError: no board in any view, too few usable views, or OpenCV failing to converge.
    """
    if options.distortion_model not in _N_COEFFS:
        raise CalibrationError(f"unknown distortion model {options.distortion_model!r}: use opencv, rational or fisheye")
    paired = [_pair_up(v, board) for v in views]
    pairs = [p for p, _ in paired if p is not None]
    if not any(v.left is not None or v.right is not None for v in views):
        raise CalibrationError(
            f"no board found in any of the {len(views)} views; is the board right? ({board.describe()}; "
            "a chessboard counts INNER corners, a ChArUco board squares)"
        )
    if len(pairs) < options.min_views:
        raise CalibrationError(
            f"too few usable views: the board was found in both images of {len(pairs)} of {len(views)} "
            f"pairs, at least {options.min_views} are needed (15-30 well-spread views are best)"
        )
    active = list(pairs)
    rejected: dict[str, int] = {}
    rounds = 0
    try:
        while True:
            rounds += 1
            calib, errors, std, mono_rms = _solve_once(active, tuple(image_size), options.distortion_model)
            stereo_err = np.array([e[0] for e in errors])
            if not options.reject_outliers or rounds > options.max_rounds:
                break
            limit = max(options.outlier_factor * float(np.median(stereo_err)), options.outlier_floor_px)
            worst_first = [i for i in np.argsort(-stereo_err) if stereo_err[i] > limit]
            worst_first = worst_first[: max(0, len(active) - options.min_views)]
            if not worst_first:
                break
            for i in worst_first:
                rejected[active[i].name] = rounds
            active = [p for i, p in enumerate(active) if i not in set(worst_first)]
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV could not solve the calibration ({exc.err}); views may be degenerate "
                               "(board always at the same angle) or detections wrong") from exc
    calib = StereoCalibration(calib.image_size, calib.K1, calib.D1, calib.K2, calib.D2, calib.R, calib.T,
                              distortion_model=calib.distortion_model, units=units or board.units)
    by_name = {p.name: e for p, e in zip(active, errors)}
    results = []
    for view, (pair, reason) in zip(views, paired):
        if pair is None:
            results.append(ViewResult(view.name, False, reason=reason))
        elif view.name in by_name:
            s, l, r = by_name[view.name]
            results.append(ViewResult(view.name, True, s, l, r, pair.obj.shape[0]))
        else:
            s, l, r = _view_errors(pair, calib, *_left_pose(pair, calib))
            results.append(ViewResult(view.name, False, s, l, r, pair.obj.shape[0],
                                      reason=f"outlier (rejected in round {rejected[view.name]})"))
    total = sum(by_name[p.name][0] ** 2 * p.obj.shape[0] for p in active)
    rms = float(np.sqrt(total / sum(p.obj.shape[0] for p in active)))
    return Solution(calib, rms, results, std, mono_rms, [(p.left, p.right) for p in active],
                    {v.name: v for v in views}, rounds)
