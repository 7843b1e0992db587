"""The matchers: SGBM's disparity, left-right occlusion check and confidence; STTR's plumbing."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endostereo.errors import InputError
from endostereo.io.images import read_rgb
from endostereo.io.pfm import read_pfm, write_pfm
from endostereo.matching import Matcher, MatchResult, SgbmMatcher, SttrMatcher

H, W = 96, 160
D_BACK, D_FRONT = 6, 16
X0, X1 = 70, 120  # the foreground square's columns in the left image


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    noise = rng.integers(0, 255, (h // 2, w // 2, 3)).astype(np.uint8)
    return cv2.resize(noise, (w, h), interpolation=cv2.INTER_LINEAR)


def square_scene():
    """A textured wall at disparity 6 px and a square in front at 16 px, with exact truth."""
    rng = np.random.default_rng(0)
    back, front = _texture(rng, H, W + 40), _texture(rng, H, W + 40)
    xs = np.arange(W)
    rows = slice(20, 76)
    left = back[:, xs + 20].copy()
    left[rows, X0:X1] = front[rows, X0 + 20:X1 + 20]
    right = back[:, xs + 20 + D_BACK].copy()
    xr = xs[(xs >= X0 - D_FRONT) & (xs < X1 - D_FRONT)]
    right[rows, xr] = front[rows, xr + 20 + D_FRONT]
    truth = np.full((H, W), float(D_BACK))
    truth[rows, X0:X1] = D_FRONT
    occluded = np.zeros((H, W), bool)
    occluded[rows, X0 - (D_FRONT - D_BACK):X0] = True  # wall hidden from the right camera
    occluded[:, :D_BACK] = True  # outside the right image
    return left, right, truth, occluded


def test_sgbm_finds_disparities_and_occlusions_of_a_square_scene():
    left, right, truth, occluded = square_scene()
    matcher = SgbmMatcher(min_disparity_px=0, num_disparities=32, block_size=5)
    assert isinstance(matcher, Matcher)
    result = matcher.match(left, right)
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        arr = getattr(result, name)
        assert arr.shape == (H, W) and arr.dtype == np.float32
    assert set(np.unique(result.occlusion_prob)) <= {0.0, 1.0}
    assert 0.0 <= result.confidence.min() and result.confidence.max() <= 1.0
    dropped = (result.occlusion_prob > 0.5) | ~np.isfinite(result.disparity_px)
    assert dropped[occluded].mean() >= 0.9
    visible = ~occluded
    assert dropped[visible].mean() <= 0.05
    err = np.abs(result.disparity_px - truth)[visible & ~dropped]
    assert np.median(err) < 0.25 and np.mean(err > 1.0) < 0.02
    # Confidence: a good match correlates; against an unrelated image it does not.
    other = _texture(np.random.default_rng(5), H, W)
    worse = matcher.match(left, other)
    assert np.mean(result.confidence[visible & ~dropped]) > 0.8
    assert np.mean(worse.confidence) < 0.5 * np.mean(result.confidence)


def test_sgbm_search_range_covers_the_disparity_range():
    m = SgbmMatcher.for_disparity_range(16.0, 200.0)  # f B = 4000 px mm, 20..250 mm
    assert m.min_disparity_px == 16
    assert m.min_disparity_px + m.num_disparities >= 201
    assert m.num_disparities % 16 == 0
    narrow = SgbmMatcher.for_disparity_range(16.0, 200.0, image_width=160)
    assert narrow.num_disparities <= 80


def test_sgbm_on_middlebury_motorcycle(shared):
    folder = shared("data", "middlebury2014_motorcycle_quarter")
    left, right = read_rgb(folder / "im0.png"), read_rgb(folder / "im1.png")
    truth = read_pfm(folder / "disp0GT.pfm")
    mask = cv2.imread(str(folder / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
    result = SgbmMatcher(min_disparity_px=0, num_disparities=80, block_size=5).match(left, right)
    kept = (result.occlusion_prob <= 0.5) & np.isfinite(result.disparity_px)
    visible, occluded = mask == 255, mask == 128
    err = np.abs(result.disparity_px - truth)[kept & visible]
    assert kept[visible].mean() > 0.9
    assert (~kept[occluded]).mean() > 0.6
    assert err.mean() < 1.0 and np.mean(err > 2.0) < 0.06


def test_pfm_round_trip(tmp_path):
    a = np.random.default_rng(0).normal(size=(5, 7)).astype(np.float32)
    assert np.array_equal(read_pfm(write_pfm(tmp_path / "a.pfm", a)), a)
    (tmp_path / "b.pfm").write_bytes(b"P6\n1 1\n255\n")
    with pytest.raises(InputError, match="not a PFM"):
        read_pfm(tmp_path / "b.pfm")


def test_match_result_saves_and_loads_whole(tmp_path):
    rng = np.random.default_rng(1)
    result = MatchResult(*(rng.random((4, 6), dtype=np.float32) for _ in range(3)))
    path = tmp_path / "cache" / "pair.npz"
    result.save(path)
    loaded = MatchResult.load(path)
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        assert np.array_equal(getattr(loaded, name), getattr(result, name))
        assert getattr(loaded, name).dtype == np.float32
    assert sorted(p.name for p in path.parent.iterdir()) == ["pair.npz"]  # the partial file was renamed


TINY_STTR = {"channel_dim": 16, "num_attn_layers": 1, "nheads": 2, "cal_num_blocks": 1, "cal_feat_dim": 8,
             "cal_expansion_ratio": 2}


def test_sttr_matcher_plumbing_with_a_random_model(tmp_path):
    from endostereo import sttr

    torch.manual_seed(0)
    model = sttr.build(TINY_STTR)
    left, right, _, _ = square_scene()
    left, right = cv2.resize(left, (160, 128)), cv2.resize(right, (160, 128))
    result = SttrMatcher(model, stride=3, mode="exact").match(left, right)
    assert isinstance(result, MatchResult)
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        arr = getattr(result, name)
        assert arr.shape == (128, 160) and arr.dtype == np.float32
    assert np.nanmin(result.occlusion_prob) >= 0 and np.nanmax(result.occlusion_prob) <= 1
    # A saved checkpoint loads back through the matcher and predicts the same.
    path = sttr.save(model, tmp_path / "tiny.pt")
    again = SttrMatcher.load(str(path), stride=3, device="cpu").match(left, right)
    assert np.allclose(np.nan_to_num(again.disparity_px), np.nan_to_num(result.disparity_px), atol=1e-4)


def test_sttr_default_weights_load_or_fail_clearly():
    from endostereo.sttr.checkpoint import DEFAULT_WEIGHTS

    if DEFAULT_WEIGHTS.exists():
        assert SttrMatcher.load("default", device="cpu").model is not None
    else:
        with pytest.raises(InputError, match="no default STTR weights"):
            SttrMatcher.load("default", device="cpu")
    with pytest.raises(InputError, match="does not exist"):
        SttrMatcher.load("/nonexistent/weights.pt", device="cpu")


def test_sttr_scales_are_checked_and_put_largest_first():
    import argparse

    from endostereo.cli._args import scales
    from endostereo.matching.sttr import check_scales

    assert check_scales([0.5, 1, 0.75, 1.0]) == (1.0, 0.75, 0.5)
    for bad in ([], [0.0], [1.5], [-0.5]):
        with pytest.raises(ValueError, match="scales"):
            check_scales(bad)
    assert scales("1,0.5") == (1.0, 0.5)
    with pytest.raises(argparse.ArgumentTypeError, match=r"e\.g\. 1,0\.75,0\.5"):
        scales("1,2")
    with pytest.raises(ValueError, match="scales"):
        SttrMatcher(sttr_tiny(), scales=(2.0,))


def sttr_tiny():
    from endostereo import sttr

    torch.manual_seed(0)
    return sttr.build(TINY_STTR)


def test_sttr_matches_at_each_scale_whose_sides_stay_at_128_px_or_more():
    model = sttr_tiny()
    assert SttrMatcher(model).sizes(640, 512) == [(640, 512), (480, 384), (320, 256)]
    assert SttrMatcher(model).sizes(200, 160) == [(200, 160)]  # 150 x 120 and 100 x 80 are too small
    assert SttrMatcher(model).sizes(300, 180) == [(300, 180), (225, 135)]
    # Scales are fractions of the working size, after a wide pair's whole-fraction shrink.
    assert SttrMatcher(model, max_width_px=1024).sizes(1280, 1024) == [(640, 512), (480, 384), (320, 256)]
    assert SttrMatcher(model, scales=(1,)).sizes(640, 512) == [(640, 512)]
    assert SttrMatcher(model, scales=(0.5,)).sizes(640, 512) == [(320, 256)]
    assert SttrMatcher(model, scales=(0.75, 0.5)).sizes(200, 160) == [(200, 160)]  # all too small: the pair's


def test_median_of_sizes_takes_each_maps_middle_value():
    from endostereo.matching.sttr import median_of_sizes, spread_px

    def result(d, o, c):
        return MatchResult(np.array([[d]], np.float32), np.array([[o]], np.float32), np.array([[c]], np.float32))

    answers = [result(10.0, 0.1, 0.9), result(30.0, 0.8, 0.2), result(11.0, 0.2, 0.5)]
    m = median_of_sizes(answers)
    assert (m.disparity_px[0, 0], m.occlusion_prob[0, 0], m.confidence[0, 0]) == (
        np.float32(11.0), np.float32(0.2), np.float32(0.5))  # not the means 17, 0.37, 0.53
    assert spread_px(answers)[0, 0] == 20.0


def test_multi_scale_sttr_is_the_per_pixel_median_of_its_sizes_answers():
    from endostereo import sttr

    model = sttr_tiny()
    left, right, _, _ = square_scene()
    left, right = cv2.resize(left, (256, 192)), cv2.resize(right, (256, 192))
    result = SttrMatcher(model, scales=(1.0, 0.75, 0.5), refine_iterations=0).match(left, right)
    maps = []
    for size in ((256, 192), (192, 144), (128, 96)):
        if size[1] < 128:
            continue  # 128 x 96 is below STTR's smallest side
        small = [cv2.resize(v, size, interpolation=cv2.INTER_AREA) for v in (left, right)]
        pred = sttr.predict(model, *small, stride=3, mode="exact")
        up = lambda m: cv2.resize(m, (256, 192), interpolation=cv2.INTER_LINEAR)  # noqa: E731
        maps.append((up(pred.disparity_px) * 256 / size[0], up(pred.occlusion_prob), up(pred.confidence)))
    assert len(maps) == 2
    for got, answers in zip((result.disparity_px, result.occlusion_prob, result.confidence), zip(*maps)):
        np.testing.assert_allclose(got, (answers[0] + answers[1]) / 2, atol=1e-4)  # the median of two
        assert got.dtype == np.float32


def test_shipped_sttr_at_three_sizes_finds_a_wall_at_its_full_size_disparity():
    """Each size's disparity is scaled back to the pair's pixels: a textured wall 24 px away in a
    512 px wide pair is seen at 24, 18 and 12 px and reported at 24."""
    from endostereo import sttr

    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (128, 300, 3)).astype(np.uint8)
    wall = cv2.resize(noise, (600, 256), interpolation=cv2.INTER_LINEAR)
    left, right = wall[:, 40:552].copy(), wall[:, 64:576].copy()
    matcher = SttrMatcher(sttr.load("default"))
    assert matcher.sizes(512, 256) == [(512, 256), (384, 192), (256, 128)]
    out = matcher.match(left, right)
    inner = (slice(None), slice(48, -8))
    visible = out.occlusion_prob[inner] < 0.5
    assert visible.mean() > 0.8
    assert abs(np.median(out.disparity_px[inner][visible]) - 24.0) < 1.0
