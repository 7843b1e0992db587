"""Filtering, disparity -> depth, back-projection and resampling to the raw left image."""
from __future__ import annotations

import numpy as np
import pytest

from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import Rectification
from endostereo.depth import (
    DepthFilter, RawDepthResampler, backproject, disparity_range_px, remove_speckles, speckle_area_px,
)
from endostereo.matching import MatchResult


def rig(width: int = 160, height: int = 128) -> StereoCalibration:
    """A rig with distortion and a small rotation, so rectification is not the identity."""
    f = 150.0
    K1 = np.array([[f, 0, width / 2 + 3], [0, f, height / 2 - 2], [0, 0, 1]])
    K2 = np.array([[f * 1.01, 0, width / 2 - 4], [0, f * 1.01, height / 2 + 1], [0, 0, 1]])
    a = np.deg2rad(2.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return StereoCalibration((width, height), K1, [-0.1, 0.02, 0, 0, 0], K2, [-0.08, 0.01, 0, 0, 0], R, [-5.0, 0.2, 0.1])


def test_filter_drops_occluded_unconfident_out_of_range_and_invalid():
    rect = Rectification.from_calibration(rig())
    fb = rect.focal_px * rect.baseline_mm
    # Columns: fine, occluded, unconfident, too near, too far, NaN disparity, outside the valid area
    disparity = np.array([[fb / 50, fb / 50, fb / 50, fb / 10, fb / 400, np.nan, fb / 50]], np.float32)
    occlusion = np.array([[0.1, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1]], np.float32)
    confidence = np.array([[0.9, 0.9, 0.1, 0.9, 0.9, 0.9, 0.9]], np.float32)
    valid = np.array([[True] * 6 + [False]])
    keep, depth = DepthFilter(0.5, 0.3, (20.0, 250.0)).apply(MatchResult(disparity, occlusion, confidence), rect, valid)
    assert keep.tolist() == [[True, False, False, False, False, False, False]]
    assert depth[0, 0] == pytest.approx(50.0, rel=1e-5)
    assert np.isnan(depth[0, 1:]).all()
    # The threshold is "exceeds": a probability equal to it is kept.
    keep, _ = DepthFilter(0.1, 0.0).apply(MatchResult(disparity[:, :1], occlusion[:, :1], confidence[:, :1]), rect)
    assert keep.all()


def _slanted_plane(h: int = 120, w: int = 200) -> np.ndarray:
    """Disparity of a plane slanted sideways: 0.1 px more per column, from 20 px."""
    return np.tile(20.0 + 0.1 * np.arange(w, dtype=np.float32), (h, 1))


def test_speckles_are_small_islands_that_break_off_from_their_surroundings():
    disparity = _slanted_plane()
    disparity[30:35, 40:45] += 9.0     # 25 px island, 9 px in front of the plane: a speckle
    disparity[80:100, 100:140] += 9.0  # 800 px patch, as far off but large: an object
    disparity[60:63, 150:153] += 0.6   # 9 px bump within the range: part of the plane
    keep = np.ones(disparity.shape, bool)
    keep[0, :] = False                 # already dropped pixels stay dropped
    kept = remove_speckles(disparity, keep, max_area_px=100, range_px=1.0)
    assert not kept[30:35, 40:45].any()
    assert kept[80:100, 100:140].all() and kept[60:63, 150:153].all()
    assert (kept <= keep).all() and not kept[0].any()
    assert (~kept & keep).sum() == 25
    # A larger limit takes the 800 px patch too; 0 removes nothing.
    assert not remove_speckles(disparity, keep, max_area_px=1000)[80:100, 100:140].any()
    assert np.array_equal(remove_speckles(disparity, keep, max_area_px=0), keep)


def test_a_speckle_cut_off_by_dropped_pixels_is_removed_even_at_the_same_disparity():
    disparity = _slanted_plane()
    keep = np.ones(disparity.shape, bool)
    keep[20:30, 20:30] = False
    keep[24:26, 24:26] = True          # 4 px left inside a hole: nothing joins them to the plane
    kept = remove_speckles(disparity, keep, max_area_px=10)
    assert not kept[24:26, 24:26].any() and kept.sum() == keep.sum() - 4


def test_speckle_size_scales_with_the_image_and_the_filter_applies_it():
    assert speckle_area_px((1280, 1024), 400) == 524 and speckle_area_px((640, 512), 400) == 131
    rect = Rectification.from_calibration(rig())
    fb = rect.focal_px * rect.baseline_mm
    disparity = np.full((128, 160), fb / 60, np.float32)
    disparity[50:54, 70:74] = fb / 40  # 16 px nearer by 40 mm: off by far more than 1 px
    match = MatchResult(disparity, np.zeros_like(disparity), np.ones_like(disparity))
    keep, depth = DepthFilter().apply(match, rect)        # 400 px/Mpx of 160 x 128: regions up to 8 px
    assert keep[50:54, 70:74].all()
    keep, depth = DepthFilter(speckle_px_per_mpx=1000).apply(match, rect)  # up to 20 px
    assert not keep[50:54, 70:74].any() and np.isnan(depth[50:54, 70:74]).all()
    assert keep.sum() == keep.size - 16


def test_filter_rejects_bad_settings():
    with pytest.raises(ValueError):
        DepthFilter(depth_range_mm=(100.0, 50.0))
    with pytest.raises(ValueError):
        DepthFilter(occlusion_threshold=1.5)
    with pytest.raises(ValueError, match="speckle size"):
        DepthFilter(speckle_px_per_mpx=-1)
    with pytest.raises(ValueError, match="speckle range"):
        DepthFilter(speckle_range_px=0)
    with pytest.raises(ValueError, match="differ in shape"):
        remove_speckles(np.zeros((4, 4)), np.ones((4, 5), bool), 10)


def test_disparity_range_matches_depth_range():
    rect = Rectification.from_calibration(rig())
    d_small, d_large = disparity_range_px(rect, (25.0, 200.0))
    assert rect.depth_from_disparity(np.array([d_large]))[0] == pytest.approx(25.0, rel=1e-5)
    assert rect.depth_from_disparity(np.array([d_small]))[0] == pytest.approx(200.0, rel=1e-5)


def test_backproject_inverts_projection():
    K = np.array([[200.0, 0, 80], [0, 210.0, 60], [0, 0, 1]])
    depth = np.full((120, 160), np.nan, np.float32)
    depth[30, 100] = 70.0
    depth[90, 10] = 40.0
    pts = backproject(depth, K)
    assert pts.shape == (2, 3)
    uvw = (K @ pts.T).T
    assert np.allclose(uvw[:, :2] / uvw[:, 2:], [[100, 30], [10, 90]], atol=1e-4)
    assert np.allclose(pts[:, 2], [70.0, 40.0])


def test_raw_resampling_of_a_plane_in_the_raw_camera():
    """A plane z_raw = 80 mm seen through the rectified camera comes back as 80 mm per raw pixel."""
    calib = rig()
    rect = Rectification.from_calibration(calib, alpha=0.0)
    w, h = rect.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - rect.K[0, 2]) / rect.K[0, 0], (v - rect.K[1, 2]) / rect.K[1, 1], np.ones_like(u)], -1)
    z_raw_of_ray = rays @ rect.R1[:, 2]  # z of R1^T ray
    depth_rect = (80.0 / z_raw_of_ray).astype(np.float32)  # z_rect where the ray meets the plane
    assert np.ptp(depth_rect) > 0.5  # the rectified camera is tilted against the plane
    depth_raw = RawDepthResampler(calib, rect)(depth_rect)
    inside = np.isfinite(depth_raw)
    assert inside.mean() > 0.8  # alpha = 0 crops: raw corners fall outside the rectified view
    assert np.allclose(depth_raw[inside], 80.0, rtol=2e-3)
    # Dropped pixels stay dropped: nearest-neighbour sampling never blends a NaN away.
    depth_rect[:, : w // 2] = np.nan
    assert np.isnan(RawDepthResampler(calib, rect)(depth_rect)[:, :10]).all()


def test_disparity_and_depth_are_inverse_with_a_principal_point_offset():
    import dataclasses

    rect = Rectification.from_calibration(rig())
    P2 = rect.P2.copy()
    P2[0, 2] += 7.5  # cx_right - cx_left = 7.5 px, as without CALIB_ZERO_DISPARITY
    shifted = dataclasses.replace(rect, P2=P2)
    depth = np.array([25.0, 80.0, 240.0])
    d = shifted.disparity_from_depth(depth)
    assert np.allclose(d, shifted.focal_px * shifted.baseline_mm / depth - 7.5, rtol=1e-6)
    assert np.allclose(shifted.depth_from_disparity(d), depth, rtol=1e-5)
    assert np.isnan(shifted.disparity_from_depth(np.array([np.nan, 0.0]))).all()


def test_the_default_depth_range_follows_the_rig():
    from endostereo.depth import FARTHEST_TISSUE_MM, FilterSettings, plausible_depth_range_mm

    for width in (160, 320):
        rect = Rectification.from_calibration(rig(width, width * 4 // 5))
        near, far = plausible_depth_range_mm(rect)
        # Nearer than this the disparity exceeds half the width: f B / (W / 2).
        assert near == pytest.approx(rect.focal_px * rect.baseline_mm / (width / 2), rel=1e-9)
        assert rect.disparity_from_depth(np.array([near]))[0] == pytest.approx(width / 2, rel=1e-6)
        assert far == FARTHEST_TISSUE_MM
        assert FilterSettings().depth_range_for(rect) == (near, far)
        assert FilterSettings(depth_range_mm=(30, 90)).depth_range_for(rect) == (30.0, 90.0)  # a flag overrides
    assert FilterSettings(depth_range_mm="30 90").depth_range_mm == (30.0, 90.0)  # as a manifest may write it
    assert FilterSettings().relevant("sttr")["depth_range_mm"] == "rig"
