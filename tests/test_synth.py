"""The synthetic renderer's ground truth is exact: the rig, the rectified pair, occlusion."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from endostereo.synth.noise import NoiseField
from endostereo.synth.rig import sample_rig
from endostereo.synth.sensor import Effects
from endostereo.synth.truth import OCCLUDED, OUTSIDE, VISIBLE
from endostereo.synth.world import build_world

SIZE = (192, 160)


def _warp_right_to_left(right: np.ndarray, disparity_px: np.ndarray) -> np.ndarray:
    """The right image sampled at (x - d, y): what the left view sees, if the disparity is right."""
    h, w = disparity_px.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(disparity_px)).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    return cv2.remap(right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)


def _away_from_edges(truth) -> np.ndarray:
    """Visible pixels at least one pixel away from depth edges and occlusions (bilinear sampling
    across an edge mixes two surfaces)."""
    d = np.nan_to_num(truth.disparity_px)
    edges = np.abs(cv2.Laplacian(d, cv2.CV_32F)) > 0.5
    near = cv2.dilate((edges | (truth.occlusion != VISIBLE)).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return (truth.occlusion == VISIBLE) & ~near


@pytest.fixture(scope="module")
def ideal_pair():
    """A cluttered scene (two instruments, two organs) rendered without view-dependent effects."""
    world = build_world(3, SIZE, motion="handheld", effects=Effects.ideal(), instruments=2, organs=2)
    time_s = 0.4
    pose = world.poses(np.array([time_s]))[0]
    world.renderer.at(time_s)
    left_hits, right_hits, truth = world.rectified_truth(pose)
    rng = world.sensor_rng(0)
    left = world.renderer.image(left_hits, pose, rng)[0]
    right = world.renderer.image(right_hits, pose, rng)[0]
    return world, pose, left_hits, right_hits, truth, left, right


def test_rig_is_an_endoscope_and_its_rays_are_exact():
    for seed in range(5):
        rig = sample_rig(np.random.default_rng(seed), (320, 256))
        c = rig.calib
        assert 4.0 <= c.baseline <= 6.0
        assert 0.7 * 320 <= c.K1[0, 0] <= 0.9 * 320
        assert c.D1[0] < 0 and c.D2[0] < 0  # barrel distortion
        axis_right = c.R.T @ [0, 0, 1]
        vergence_deg = np.degrees(np.arccos(axis_right[2]))
        assert 0.2 < vergence_deg < 3.0 and axis_right[0] < 0  # toe-in, towards the left camera
        assert not np.allclose(rig.gain_rgb[0], rig.gain_rgb[1])
    views = rig.views
    # Raw rays project back through the lens model onto their own pixel centres.
    u, v = np.meshgrid(np.arange(320.0), np.arange(256.0))
    for name, K, D, R, t in (("raw_left", c.K1, c.D1, np.eye(3), np.zeros(3)), ("raw_right", c.K2, c.D2, c.R, c.T)):
        view = views[name]
        points = view.origin_mm + 50.0 * view.dirs.reshape(-1, 3)
        px, _ = cv2.projectPoints(points.astype(np.float64), cv2.Rodrigues(R)[0], t, K, D)
        assert np.abs(px.reshape(256, 320, 2) - np.stack([u, v], -1)).max() < 1e-3
    # Rectified rays project through P1 / P2 onto their pixel, and have z = 1 in their camera.
    for name, P, R_rect in (("rect_left", rig.rect.P1, rig.rect.R1), ("rect_right", rig.rect.P2, rig.rect.R2)):
        view = views[name]
        X = (view.origin_mm + 50.0 * view.dirs.reshape(-1, 3)) @ rig.rect.R1.T  # rectified-left frame
        proj = np.c_[X, np.ones(len(X))] @ P.T
        assert np.abs(proj[:, :2] / proj[:, 2:] - np.stack([u, v], -1).reshape(-1, 2)).max() < 1e-4  # float32 rays
        assert np.allclose((view.dirs.reshape(-1, 3) @ (R_rect @ (c.R if name == "rect_right" else np.eye(3))).T)[:, 2], 1.0, atol=1e-5)


def test_depth_is_focal_times_baseline_over_disparity(ideal_pair):
    world, _, _, _, truth, _, _ = ideal_pair
    rect = world.rig.rect
    valid = np.isfinite(truth.disparity_px)
    assert valid.mean() > 0.99  # the tissue fills the view
    assert rect.doffs_px == 0.0
    expected = rect.focal_px * rect.baseline_mm / truth.disparity_px[valid]
    np.testing.assert_allclose(truth.depth_mm[valid], expected, rtol=1e-5)
    valid_r = np.isfinite(truth.disparity_right_px)
    np.testing.assert_allclose(truth.depth_right_mm[valid_r], rect.focal_px * rect.baseline_mm / truth.disparity_right_px[valid_r], rtol=1e-5)
    assert 5.0 < np.nanmedian(truth.disparity_px) < 60.0


def test_disparity_is_where_the_point_lands_in_the_right_view(ideal_pair):
    world, pose, left_hits, _, truth, _, _ = ideal_pair
    rect = world.rig.rect
    # Surface points of the left pixels, back in the raw-left then rectified-left frame.
    cam_from_world = np.linalg.inv(pose)
    points = left_hits.hits.points.astype(np.float64) @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    X = points @ rect.R1.T
    proj = np.c_[X, np.ones(len(X))] @ rect.P2.T
    u_right = (proj[:, 0] / proj[:, 2]).reshape(truth.disparity_px.shape)
    v_right = (proj[:, 1] / proj[:, 2]).reshape(truth.disparity_px.shape)
    h, w = truth.disparity_px.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    valid = np.isfinite(truth.disparity_px)
    assert np.abs(u_right - (u - truth.disparity_px))[valid].max() < 2e-3
    assert np.abs(v_right - v)[valid].max() < 2e-3  # rectified: same row


def test_right_view_warped_with_ground_truth_matches_left(ideal_pair):
    _, _, _, _, truth, left, right = ideal_pair
    warped = _warp_right_to_left(right, truth.disparity_px)
    error = np.abs(warped - left.astype(np.float32)).mean(-1)
    interior = _away_from_edges(truth)
    assert interior.mean() > 0.6
    assert error[interior].mean() < 1.0, error[interior].mean()
    assert np.percentile(error[interior], 95) < 3.0
    # Occluded pixels see something else in the right view: the warp does not match there.
    occluded = truth.occlusion == OCCLUDED
    assert occluded.sum() > 100
    assert error[occluded].mean() > 5 * error[interior].mean()
    # The right view's own ground truth works the same way (warp the left with +d).
    h, w = truth.disparity_right_px.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] + truth.disparity_right_px).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    warped_left = cv2.remap(left.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    visible_r = truth.occlusion_right == VISIBLE
    assert np.median(np.abs(warped_left - right).mean(-1)[visible_r]) < 1.0


def test_occlusion_agrees_with_left_right_consistency(ideal_pair):
    _, _, _, _, truth, _, _ = ideal_pair
    h, w = truth.disparity_px.shape
    for disp, other, occ, sign in ((truth.disparity_px, truth.disparity_right_px, truth.occlusion, -1),
                                   (truth.disparity_right_px, truth.disparity_px, truth.occlusion_right, +1)):
        x_other = np.arange(w)[None, :] + sign * disp
        col = np.round(x_other).astype(int)
        inside = (col >= 0) & (col < w)
        rows = np.repeat(np.arange(h)[:, None], w, 1)
        back = np.full_like(disp, np.nan)
        back[inside] = other[rows[inside], col[inside]]
        consistent = inside & (np.abs(back - disp) < 1.0)
        # Agreement everywhere but along depth edges, where nearest sampling picks either side.
        assert ((occ == VISIBLE) == consistent).mean() > 0.99
        # OUTSIDE is exactly "the match falls off the other image".
        assert np.array_equal(occ == OUTSIDE, (x_other < -0.5) | (x_other >= w - 0.5))
        assert (occ == OCCLUDED).any() and (occ == OUTSIDE).any()


def test_specular_highlights_are_view_dependent_and_excluded():
    """With every effect on, the views still agree where there is no highlight (decision in
    docs/synthetic.md: highlights are view-dependent and excluded from photometric checks)."""
    world = build_world(1, SIZE, effects=Effects(noise=0.0), instruments=1)
    pose = np.eye(4)
    world.renderer.at(0.0)
    left_hits, right_hits, truth = world.rectified_truth(pose)
    rng = world.sensor_rng(0)
    left, spec_l = world.renderer.image(left_hits, pose, rng)
    right, spec_r = world.renderer.image(right_hits, pose, rng)
    spec_r_in_left = _warp_right_to_left(spec_r, truth.disparity_px)
    shiny = (spec_l > 0.01) | (spec_r_in_left > 0.01)
    assert shiny.any()
    shiny = cv2.dilate(shiny.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    error = np.abs(_warp_right_to_left(right, truth.disparity_px) - left.astype(np.float32)).mean(-1)
    interior = _away_from_edges(truth)
    # Only vignetting and the two cameras' gains differ: a few grey levels at most.
    assert np.median(error[interior & ~shiny]) < 8.0
    # Highlights differ between the views by far more.
    assert np.abs(spec_l - spec_r_in_left)[interior].max() > 0.1


def test_rectifying_the_raw_views_reproduces_the_rectified_render(ideal_pair):
    world, pose, _, _, truth, left, right = ideal_pair
    r = world.renderer
    rng = world.sensor_rng(0)
    raw_left = r.image(r.cast("raw_left", pose), pose, rng)[0]
    raw_right = r.image(r.cast("raw_right", pose), pose, rng)[0]
    rect_left, rect_right = world.rig.rect.rectify(raw_left, raw_right)
    for mine, direct in ((rect_left, left), (rect_right, right)):
        error = np.abs(mine.astype(np.float32) - direct).mean(-1)
        assert np.median(error) < 1.0
        assert error.mean() < 2.0


def test_same_seed_same_world_other_seed_other_world():
    def frame(seed):
        world = build_world(seed, (96, 64), instruments=1)
        world.renderer.at(0.2)
        pose = world.poses(np.array([0.0, 0.2]))[1]
        vh = world.renderer.cast("raw_left", pose)
        return world.renderer.image(vh, pose, world.sensor_rng(5))[0], world.rig.calib
    a, calib_a = frame(7)
    b, calib_b = frame(7)
    c, calib_c = frame(8)
    assert np.array_equal(a, b) and calib_a.allclose(calib_b)
    assert not np.array_equal(a, c) and not calib_a.allclose(calib_c)


def test_noise_field_is_smooth_periodic_and_normalised():
    noise = NoiseField(np.random.default_rng(0))
    rng = np.random.default_rng(1)
    p = rng.uniform(-200, 200, (20000, 3))
    values = noise.sample(p, 10.0)
    assert values.shape == (20000, 4)
    assert np.all(np.abs(values.mean(0)) < 0.15) and np.all(np.abs(values.std(0) - 1.0) < 0.25)
    near = noise.sample(p + 0.01, 10.0)
    assert np.abs(near - values).max() < 0.05  # continuous
    # Octaves are decorrelated.
    other = noise.sample(p, 10.0, octave=1)
    assert abs(np.corrcoef(values[:, 0], other[:, 0])[0, 1]) < 0.1
