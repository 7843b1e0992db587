"""ChArUco end to end: views of a board rendered through a known, strongly distorted stereo rig
(partial boards included) are solved back to the rig's intrinsics, distortion and baseline."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.calibration import load
from endostereo.calibration.boards import BoardSpec
from endostereo.calibration.detect import BoardDetector, Detection
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.render import normalized_rays, render_pair
from endostereo.calibration.report import build_report, coverage_mask
from endostereo.calibration.solve import SolveOptions, StereoView, solve_stereo
from endostereo.calibration.target import board_image
from tests.conftest import REPO

BOARD = BoardSpec("charuco", cols=9, rows=7, square_size=6.0, marker_size=4.5, dictionary="DICT_5X5_100")
SIZE = (640, 480)
SUPERSAMPLE = 2
# An endoscope-like rig: 5 mm baseline, barrel distortion (k1 = -0.28: ~20 px at the corners).
RIG = load(REPO / "calib" / "examples" / "synthetic_rig" / "calibration.yaml")
# Board centre pose in the left camera: rotations about x, y, z (deg) and position (mm).
# The first five show the whole board, then quadrants, then boards cut by the image border.
POSES = [
    (0, 0, 0, 0, 0, 90), (25, 0, 5, -5, 0, 85), (-25, 0, -5, 5, 0, 85), (0, 28, 0, 0, 5, 85),
    (0, -28, 10, 0, -5, 85), (15, 15, 0, -30, -22, 80), (-15, 15, 0, 30, -22, 80),
    (15, -15, 0, -30, 22, 80), (-15, -15, 0, 30, 22, 80), (10, -20, 30, -45, 0, 75),
    (-10, 20, -30, 45, 5, 75), (20, 10, 0, 0, -35, 75), (10, -10, 0, -38, -26, 70),
    (-10, -10, 0, 34, -26, 70), (10, 10, 0, -38, 26, 70), (-10, 10, 0, 34, 26, 70),
]


# A fisheye rig (wide angle: fx 330 px for 640 px) seen from closer.
FISHEYE_RIG = StereoCalibration(
    SIZE, K1=[[330, 0, 322], [0, 329, 241], [0, 0, 1]], D1=[0.05, -0.02, 0.01, -0.003],
    K2=[[328, 0, 317], [0, 327, 236], [0, 0, 1]], D2=[0.04, -0.01, 0.005, -0.002],
    R=RIG.R, T=RIG.T, distortion_model="fisheye",
)


def _render_views(rig: StereoCalibration, poses, distance_scale: float = 1.0) -> list[StereoView]:
    texture = board_image(BOARD, px_per_unit=10.0)
    rays = tuple(normalized_rays(K, D, rig.distortion_model, SIZE, SUPERSAMPLE) for K, D in ((rig.K1, rig.D1), (rig.K2, rig.D2)))
    centre = np.array([BOARD.board_size[0] / 2, BOARD.board_size[1] / 2, 0.0])
    detector = BoardDetector(BOARD)
    rng = np.random.default_rng(7)
    out = []
    for k, (rx, ry, rz, cx, cy, z) in enumerate(poses):
        Rb = cv2.Rodrigues(np.radians([rx, ry, 0.0]))[0] @ cv2.Rodrigues(np.radians([0.0, 0.0, rz]))[0]
        tvec = np.array([cx, cy, z]) * distance_scale - Rb @ centre
        left, right = render_pair(BOARD, texture, rig, cv2.Rodrigues(Rb)[0], tvec, rays, SUPERSAMPLE,
                                  noise_sigma=1.0, rng=rng)
        out.append(StereoView(f"view{k:02d}", detector(left), detector(right)))
    return out


@pytest.fixture(scope="module")
def views() -> list[StereoView]:
    return _render_views(RIG, POSES)


def _undistort(pts, K, D, model):
    if model == "fisheye":
        return cv2.fisheye.undistortPoints(pts, K, D.reshape(4, 1), P=K)
    return cv2.undistortPoints(pts, K, D, P=K)


def _distortion_field_error_px(K, D, K_true, D_true, points, model: str = "opencv") -> np.ndarray:
    """|difference| of the distortion displacement (undistorted - raw, px) at raw ``points``."""
    pts = points.reshape(-1, 1, 2).astype(np.float64)
    got = _undistort(pts, K, D, model) - pts
    true = _undistort(pts, K_true, D_true, model) - pts
    return np.linalg.norm((got - true).reshape(-1, 2), axis=1)


def _covered_points(solution, side: int, step_px: int = 16) -> np.ndarray:
    """Centres (px) of the coverage cells where the board was seen in camera ``side`` (0/1)."""
    mask = coverage_mask([pair[side] for pair in solution.used_pairs], SIZE, step_px=step_px)
    ys, xs = np.nonzero(mask)
    return np.stack([xs, ys], axis=1) * float(step_px) + step_px / 2.0


def test_detections_are_subpixel_accurate(views):
    # Ground truth corners: project the board through the true rig at the rendered pose.
    first = views[0].left
    assert first.count == BOARD.corner_count
    ok, rvec, tvec = cv2.solvePnP(first.object_points, first.image_points, RIG.K1, RIG.D1)
    proj, _ = cv2.projectPoints(first.object_points, rvec, tvec, RIG.K1, RIG.D1)
    err = np.linalg.norm(proj.reshape(-1, 2) - first.image_points, axis=1)
    assert err.max() < 0.4 and np.sqrt(np.mean(err ** 2)) < 0.2


def test_partial_boards_are_detected_and_used(views):
    solution = solve_stereo(views, BOARD, SIZE)
    used = {v.name: v for v in solution.views if v.used}
    partial = [v for v in used.values() if v.corners < 0.6 * BOARD.corner_count]
    assert len(partial) >= 5, f"only {len(partial)} partial views used"
    assert len(used) >= 15


def test_solves_back_the_rig(views):
    solution = solve_stereo(views, BOARD, SIZE)
    calib = solution.calibration
    assert solution.rms_px < 0.25
    for K, K_true in ((calib.K1, RIG.K1), (calib.K2, RIG.K2)):
        np.testing.assert_allclose(np.diag(K)[:2], np.diag(K_true)[:2], rtol=3e-3)  # fx, fy within 0.3 %
        np.testing.assert_allclose(K[:2, 2], K_true[:2, 2], atol=2.0)  # cx, cy within 2 px
    assert calib.baseline == pytest.approx(RIG.baseline, rel=5e-3)
    rot_err_deg = np.degrees(np.linalg.norm(cv2.Rodrigues(calib.R @ RIG.R.T)[0]))
    assert rot_err_deg < 0.1
    direction = calib.T / calib.baseline
    assert np.degrees(np.arccos(np.clip(direction @ (RIG.T / RIG.baseline), -1, 1))) < 0.5
    # Distortion: k1 itself, and the displacement field wherever the board was seen (the
    # polynomial coefficients trade off against each other; the field they describe does not).
    assert abs(calib.D1[0] - RIG.D1[0]) < 0.02 and abs(calib.D2[0] - RIG.D2[0]) < 0.02
    for side, (K, D, Kt, Dt) in enumerate(((calib.K1, calib.D1, RIG.K1, RIG.D1), (calib.K2, calib.D2, RIG.K2, RIG.D2))):
        err = _distortion_field_error_px(K, D, Kt, Dt, _covered_points(solution, side))
        assert len(err) > 400
        assert np.sqrt(np.mean(err ** 2)) < 0.3 and err.max() < 1.0
    report = build_report(solution, BOARD)
    assert report["rectification"]["vertical_error_px"]["mean"] < 0.15
    assert report["baseline_squares"] == pytest.approx(RIG.baseline / BOARD.square_size, rel=5e-3)
    # The reported standard deviations are consistent with the actual errors (within 4 sigma).
    for side, K_true in (("left", RIG.K1), ("right", RIG.K2)):
        intr = report["intrinsics"][side]
        assert abs(intr["fx"] - K_true[0, 0]) < 4 * intr["std"]["fx"] + 0.5


def test_rational_model_fits_the_same_rig(views):
    calib = solve_stereo(views, BOARD, SIZE, SolveOptions(distortion_model="rational")).calibration
    assert calib.distortion_model == "rational" and calib.D1.size == 8
    assert calib.baseline == pytest.approx(RIG.baseline, rel=1e-2)
    np.testing.assert_allclose(calib.K1[0, 0], RIG.K1[0, 0], rtol=1e-2)


def test_an_outlier_view_is_rejected_and_the_result_unharmed(views):
    bad = views[3]
    rng = np.random.default_rng(0)
    shifted = Detection(bad.right.ids, bad.right.image_points + rng.normal(0, 3.0, bad.right.image_points.shape).astype(np.float32),
                        bad.right.object_points)
    corrupted = views[:3] + [StereoView(bad.name, bad.left, shifted)] + views[4:]
    solution = solve_stereo(corrupted, BOARD, SIZE)
    by_name = {v.name: v for v in solution.views}
    assert not by_name[bad.name].used and "outlier" in by_name[bad.name].reason
    assert by_name[bad.name].rms_px > 5 * solution.rms_px
    assert sum(v.used for v in solution.views) == len(views) - 1
    assert solution.calibration.baseline == pytest.approx(RIG.baseline, rel=5e-3)
    kept = solve_stereo(corrupted, BOARD, SIZE, SolveOptions(reject_outliers=False))
    assert kept.rms_px > 2 * solution.rms_px


def test_fisheye_rig_is_solved_back():
    # Every other pose (partial boards included), closer, through a fisheye lens.
    views = _render_views(FISHEYE_RIG, POSES[::2] + POSES[9::4], distance_scale=0.6)
    solution = solve_stereo(views, BOARD, SIZE, SolveOptions(distortion_model="fisheye"))
    calib = solution.calibration
    assert calib.distortion_model == "fisheye" and calib.D1.size == 4
    assert solution.rms_px < 0.25
    assert solution.std == (None, None)  # OpenCV's fisheye solver gives no uncertainties
    for K, K_true in ((calib.K1, FISHEYE_RIG.K1), (calib.K2, FISHEYE_RIG.K2)):
        np.testing.assert_allclose(np.diag(K)[:2], np.diag(K_true)[:2], rtol=5e-3)
        np.testing.assert_allclose(K[:2, 2], K_true[:2, 2], atol=2.0)
    assert calib.baseline == pytest.approx(FISHEYE_RIG.baseline, rel=1e-2)
    for side, (K, D, Kt, Dt) in enumerate(((calib.K1, calib.D1, FISHEYE_RIG.K1, FISHEYE_RIG.D1),
                                           (calib.K2, calib.D2, FISHEYE_RIG.K2, FISHEYE_RIG.D2))):
        err = _distortion_field_error_px(K, D, Kt, Dt, _covered_points(solution, side), "fisheye")
        assert np.sqrt(np.mean(err ** 2)) < 0.5
    report = build_report(solution, BOARD)
    assert report["rectification"]["vertical_error_px"]["mean"] < 0.2
    assert report["intrinsics"]["left"]["std"] is None
