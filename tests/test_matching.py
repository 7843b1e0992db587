"""The matchers: SGBM's disparity, left-right occlusion check and confidence; STTR's plumbing; the
multi-scale part's sizes, median and spread; what a result keeps when saved."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from endostereo.errors import InputError
from endostereo.io.images import read_rgb
from endostereo.io.pfm import read_pfm, write_pfm
from endostereo.matching import Matcher, MatchResult, MultiScaleMatcher, SgbmMatcher, SttrMatcher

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


def test_sgbm_matches_a_wide_pair_at_a_whole_fraction_of_its_size():
    # The square scene at four times its size: every disparity is four times as large (24 and
    # 64 px), and at half size SGBM sees the scene at twice its size.
    left, right, truth, occluded = square_scene()
    size = (4 * W, 4 * H)
    grow = lambda image: cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)  # noqa: E731
    left4, right4 = grow(left), grow(right)
    truth4 = 4 * cv2.resize(truth, size, interpolation=cv2.INTER_NEAREST)
    visible4 = cv2.resize((~occluded).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    matcher = SgbmMatcher(min_disparity_px=0, num_disparities=128, block_size=5, max_width_px=2 * W)
    assert matcher.scale_factor(4 * W, 4 * H) == 2 and matcher.scale_factor(2 * W, 2 * H) == 1
    assert matcher.scale_factor(4 * W, 200) == 1  # never below 128 px a side
    result = matcher.match(left4, right4)
    assert result.downscale == 2
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        arr = getattr(result, name)
        assert arr.shape == (4 * H, 4 * W) and arr.dtype == np.float32
    assert set(np.unique(result.occlusion_prob)) <= {0.0, 1.0}
    kept = (result.occlusion_prob <= 0.5) & np.isfinite(result.disparity_px)
    # Away from the square's edges (where the bilinear growth blends the two depths).
    inner = visible4 & (cv2.erode(truth4, np.ones((9, 9))) == cv2.dilate(truth4, np.ones((9, 9))))
    assert kept[inner].mean() >= 0.9
    err = np.abs(result.disparity_px - truth4)[inner & kept]
    assert np.median(err) < 0.5 and np.mean(err > 2.0) < 0.02
    # A window in the pair's px is searched at half of it: from 48 px up the wall's 24 px are
    # out of reach, the square's 64 px found.
    front = matcher.within(48, 80)
    assert front.max_width_px == 2 * W and front.describe()["max_width_px"] == 2 * W
    square = front.match(left4, right4)
    found = np.isfinite(square.disparity_px) & (square.occlusion_prob <= 0.5)
    assert np.all(square.disparity_px[found] >= 48 - 1)
    on_square = inner & (truth4 == 64)
    assert found[on_square].mean() >= 0.9
    assert np.median(np.abs(square.disparity_px - 64)[on_square & found]) < 0.5
    with pytest.raises(ValueError, match="max_width_px"):
        SgbmMatcher(max_width_px=-1)


def test_a_result_grown_back_to_the_pairs_size_is_exact_on_a_plane_and_keeps_its_holes():
    from endostereo.matching.sgbm import grow_result
    # A sloped plane at 40 x 30 px with a hole; grown to 80 x 60. cv2.resize maps output pixel x
    # to input (x + 0.5) / 2 - 0.5, and bilinear interpolation of a plane is the plane itself.
    ys, xs = np.mgrid[0:30, 0:40].astype(np.float64)
    plane = lambda x, y: 10.0 + 0.3 * x - 0.2 * y  # noqa: E731
    disparity = plane(xs, ys).astype(np.float32)
    disparity[10:14, 20:25] = np.nan
    occlusion = np.zeros((30, 40), np.float32)
    occlusion[:, 30:] = 1.0
    small = MatchResult(disparity, occlusion, np.full((30, 40), 0.5, np.float32))
    grown = grow_result(small, (80, 60))
    assert grown.disparity_px.shape == (60, 80) and grown.downscale == 1
    gy, gx = np.mgrid[0:60, 0:80].astype(np.float64)
    expected = 2 * plane(np.clip((gx + 0.5) / 2 - 0.5, 0, 39), np.clip((gy + 0.5) / 2 - 0.5, 0, 29))
    # Every output pixel whose four input neighbours all have a value is on the plane (in the
    # pair's px: twice the small one's), to float32 rounding.
    sx, sy = (gx + 0.5) / 2 - 0.5, (gy + 0.5) / 2 - 0.5
    x0, y0 = np.clip(np.floor(sx), 0, 39).astype(int), np.clip(np.floor(sy), 0, 29).astype(int)
    x1, y1 = np.clip(x0 + 1, 0, 39), np.clip(y0 + 1, 0, 29)
    whole = np.isfinite(disparity[y0, x0] + disparity[y0, x1] + disparity[y1, x0] + disparity[y1, x1])
    np.testing.assert_allclose(grown.disparity_px[whole], expected[whole], atol=1e-4)
    # Wherever a neighbour lies in the hole the grown value is NaN: nothing made up in it.
    assert np.isnan(grown.disparity_px[~whole]).all() and (~whole).sum() >= 4 * 20
    # Occlusion stays 0 or 1, the nearest pixel's: the boundary at column 30 lands at 60.
    assert set(np.unique(grown.occlusion_prob)) == {0.0, 1.0}
    assert (grown.occlusion_prob[:, 60:] == 1).all() and (grown.occlusion_prob[:, :60] == 0).all()
    np.testing.assert_allclose(grown.confidence, 0.5)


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
    assert loaded.spread_px is None and loaded.candidates_px == () and loaded.downscale == 1


def test_match_result_saves_and_loads_every_field(tmp_path):
    rng = np.random.default_rng(2)
    maps = [rng.random((4, 6), dtype=np.float32) for _ in range(6)]
    maps[0][1, 2] = np.nan
    rule = rng.integers(0, 7, size=(4, 6), dtype=np.uint8)
    result = MatchResult(*maps[:3], spread_px=maps[3], candidates_px=[maps[4], maps[5]], downscale=3,
                         sttr_offset_px=-0.625, rule=rule)
    assert isinstance(result.candidates_px, tuple)
    result.save(tmp_path / "pair.npz")
    loaded = MatchResult.load(tmp_path / "pair.npz")
    for name in ("disparity_px", "occlusion_prob", "confidence", "spread_px"):
        assert np.array_equal(getattr(loaded, name), getattr(result, name), equal_nan=True)
        assert getattr(loaded, name).dtype == np.float32
    assert len(loaded.candidates_px) == 2 and loaded.downscale == 3 and isinstance(loaded.downscale, int)
    assert loaded.sttr_offset_px == -0.625
    assert np.array_equal(loaded.rule, rule) and loaded.rule.dtype == np.uint8
    for got, given in zip(loaded.candidates_px, (maps[4], maps[5])):
        assert np.array_equal(got, given) and got.dtype == np.float32
    # A file with the three maps alone loads with the defaults.
    np.savez(tmp_path / "three.npz", disparity_px=maps[0], occlusion_prob=maps[1], confidence=maps[2])
    three = MatchResult.load(tmp_path / "three.npz")
    assert three.spread_px is None and three.candidates_px == () and three.downscale == 1 and three.rule is None
    with pytest.raises(ValueError, match="rule has shape"):
        MatchResult(*maps[:3], rule=rule[:2])
    assert three.sttr_offset_px is None


def test_match_result_refuses_fields_that_do_not_fit():
    d = np.zeros((4, 6), np.float32)
    with pytest.raises(ValueError, match=r"spread_px has shape \(4, 5\)"):
        MatchResult(d, d, d, spread_px=d[:, :5])
    with pytest.raises(ValueError, match=r"candidates_px\[1\] has shape \(3, 6\)"):
        MatchResult(d, d, d, candidates_px=(d, d[:3]))
    for bad in (0, 1.5, True, -2):
        with pytest.raises(ValueError, match="downscale must be a whole number >= 1"):
            MatchResult(d, d, d, downscale=bad)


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

    from endostereo.matching.multiscale import check_scales
    from endostereo.matching.settings import MatchingSettings
    from endostereo.options import options_of

    scales = next(f for f in options_of(MatchingSettings) if f.name == "sttr_scales").metadata["type"]  # the flag's parser

    assert check_scales([0.5, 1, 0.75, 1.0]) == (1.0, 0.75, 0.5)
    for bad in ([], [0.0], [1.5], [-0.5]):
        with pytest.raises(ValueError, match="scales"):
            check_scales(bad)
    assert scales("1,0.5") == (1.0, 0.5)
    with pytest.raises(argparse.ArgumentTypeError, match=r"e\.g\. 1,0\.75,0\.5"):
        scales("1,2")
    with pytest.raises(ValueError, match="scales"):
        MultiScaleMatcher(SttrMatcher(sttr_tiny()), scales=(2.0,))
    with pytest.raises(ValueError, match="max_width_px must be >= 0"):
        MultiScaleMatcher(SttrMatcher(sttr_tiny()), max_width_px=-1)


def sttr_tiny():
    from endostereo import sttr

    torch.manual_seed(0)
    return sttr.build(TINY_STTR)


class SizedStub:
    """A matcher whose answer depends on the width it is given: a constant disparity (px of that
    size), occlusion and confidence per width, so every resized answer is known exactly. It keeps
    the pairs it was asked to match."""

    name = "stub"

    def __init__(self, answers: dict[int, tuple[float, float, float]]) -> None:
        self.answers, self.pairs, self.results = answers, [], []

    def describe(self) -> dict:
        return {"name": self.name}

    def match(self, left_rect, right_rect):
        self.pairs.append((left_rect, right_rect))
        h, w = left_rect.shape[:2]
        d, o, c = (np.full((h, w), v, np.float32) for v in self.answers[w])
        self.results.append(MatchResult(d, o, c))
        return self.results[-1]


def _pair(w: int, h: int):
    rng = np.random.default_rng(4)
    return _texture(rng, h, w), _texture(rng, h, w)


def test_multi_scale_matches_at_each_scale_whose_sides_stay_at_128_px_or_more():
    inner = SizedStub({})
    assert MultiScaleMatcher(inner).sizes(640, 512) == [(640, 512), (480, 384), (320, 256)]
    assert MultiScaleMatcher(inner).sizes(200, 160) == [(200, 160)]  # 150 x 120 and 100 x 80 are too small
    assert MultiScaleMatcher(inner).sizes(300, 180) == [(300, 180), (225, 135)]
    # Scales are fractions of the working size, after a wide pair's whole-fraction shrink.
    assert MultiScaleMatcher(inner, max_width_px=1024).sizes(1280, 1024) == [(640, 512), (480, 384), (320, 256)]
    assert MultiScaleMatcher(inner, scales=(1,)).sizes(640, 512) == [(640, 512)]
    assert MultiScaleMatcher(inner, scales=(0.5,)).sizes(640, 512) == [(320, 256)]
    assert MultiScaleMatcher(inner, scales=(0.75, 0.5)).sizes(200, 160) == [(200, 160)]  # all too small: the pair's


def test_multi_scale_working_size_is_a_whole_fraction_of_a_wide_pair():
    inner = SizedStub({})
    assert MultiScaleMatcher(inner, max_width_px=1024).scale_factor(1280) == 2
    assert MultiScaleMatcher(inner, max_width_px=1024).scale_factor(1024) == 1
    assert MultiScaleMatcher(inner, max_width_px=1000).scale_factor(2100) == 3
    assert MultiScaleMatcher(inner).scale_factor(5000) == 1
    assert MultiScaleMatcher(inner, max_width_px=100).scale_factor(1000, 300) == 2  # 128 px a side at least


def test_multi_scale_result_is_the_median_of_the_sizes_with_their_spread_and_candidates():
    left, right = _pair(512, 384)
    # Width -> (disparity px of that size, occlusion, confidence): 10, 9 * 4/3 = 12 and 4 * 2 = 8 px
    # of the pair.
    inner = SizedStub({512: (10.0, 0.1, 0.5), 384: (9.0, 0.9, 0.2), 256: (4.0, 0.3, 0.8)})
    matcher = MultiScaleMatcher(inner, scales=(1.0, 0.75, 0.5))
    assert matcher.name == "stub" and isinstance(matcher, Matcher)
    assert matcher.describe() == {"name": "stub", "max_width_px": 0, "scales": [1.0, 0.75, 0.5]}
    out = matcher.match(left, right)
    # The pair itself at full size, then resized by INTER_AREA.
    assert inner.pairs[0][0] is left and inner.pairs[0][1] is right
    for (got_left, got_right), size in zip(inner.pairs[1:], ((384, 288), (256, 192))):
        np.testing.assert_array_equal(got_left, cv2.resize(left, size, interpolation=cv2.INTER_AREA))
        np.testing.assert_array_equal(got_right, cv2.resize(right, size, interpolation=cv2.INTER_AREA))
    for name, value in (("disparity_px", 10.0), ("occlusion_prob", 0.3), ("confidence", 0.5)):
        arr = getattr(out, name)
        assert arr.shape == (384, 512) and arr.dtype == np.float32
        np.testing.assert_allclose(arr, value, rtol=1e-6)  # not the means 10, 0.43, 0.5
    np.testing.assert_allclose(out.spread_px, 12.0 - 8.0, rtol=1e-6)
    assert [float(c[100, 100]) for c in out.candidates_px] == pytest.approx([10.0, 12.0, 8.0], rel=1e-6)
    assert out.candidates_px[0] is inner.results[0].disparity_px  # the full size's answer as it came
    assert out.downscale == 1


def test_multi_scale_with_one_size_at_the_pairs_size_returns_the_inner_answer():
    left, right = _pair(256, 192)
    inner = SizedStub({256: (7.0, 0.2, 0.6)})
    out = MultiScaleMatcher(inner, scales=(1.0,)).match(left, right)
    assert out is inner.results[0]
    # Sizes below 128 px a side are skipped: the pair alone is matched here too.
    inner = SizedStub({256: (7.0, 0.2, 0.6)})
    assert MultiScaleMatcher(inner, scales=(1.0, 0.5)).match(left, right) is inner.results[0]


def test_multi_scale_of_a_wide_pair_says_its_working_size():
    left, right = _pair(512, 384)
    inner = SizedStub({256: (4.0, 0.3, 0.8), 192: (2.5, 0.1, 0.4)})
    one = MultiScaleMatcher(inner, scales=(1.0,), max_width_px=300).match(left, right)
    assert [p[0].shape[:2] for p in inner.pairs] == [(192, 256)]
    assert one.downscale == 2 and one.spread_px is None and one.candidates_px == ()
    np.testing.assert_allclose(one.disparity_px, 8.0, rtol=1e-6)  # 4 px at half size
    assert one.disparity_px.shape == (384, 512)
    two = MultiScaleMatcher(inner, scales=(1.0, 0.75), max_width_px=300).match(left, right)
    assert two.downscale == 2 and len(two.candidates_px) == 2
    np.testing.assert_allclose(two.disparity_px, (8.0 + 2.5 * 512 / 192) / 2, rtol=1e-6)  # the median of two
    np.testing.assert_allclose(two.spread_px, 8.0 - 2.5 * 512 / 192, rtol=1e-5)


def test_median_of_sizes_takes_each_maps_middle_value():
    from endostereo.matching.multiscale import median_of_sizes

    def result(d, o, c):
        return MatchResult(np.array([[d]], np.float32), np.array([[o]], np.float32), np.array([[c]], np.float32))

    answers = [result(10.0, 0.1, 0.9), result(30.0, 0.8, 0.2), result(11.0, 0.2, 0.5)]
    m = median_of_sizes(answers)
    assert (m.disparity_px[0, 0], m.occlusion_prob[0, 0], m.confidence[0, 0]) == (
        np.float32(11.0), np.float32(0.2), np.float32(0.5))  # not the means 17, 0.37, 0.53
    assert m.spread_px[0, 0] == 20.0 and m.spread_px.dtype == np.float32
    assert [c[0, 0] for c in m.candidates_px] == [10.0, 30.0, 11.0]
    assert median_of_sizes(answers[:1]) is answers[0]
    assert median_of_sizes(answers[:1], downscale=2).downscale == 2
    with pytest.raises(ValueError, match="at least one answer"):
        median_of_sizes([])


def test_multi_scale_sttr_is_the_per_pixel_median_of_its_sizes_answers():
    from endostereo import sttr

    model = sttr_tiny()
    left, right, _, _ = square_scene()
    left, right = cv2.resize(left, (256, 192)), cv2.resize(right, (256, 192))
    result = MultiScaleMatcher(SttrMatcher(model), scales=(1.0, 0.75, 0.5)).match(left, right)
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
    np.testing.assert_allclose(result.spread_px, np.abs(maps[0][0] - maps[1][0]), atol=1e-4)


def test_shipped_sttr_at_three_sizes_finds_a_wall_at_its_full_size_disparity():
    """Each size's disparity is scaled back to the pair's pixels: a textured wall 24 px away in a
    512 px wide pair is seen at 24, 18 and 12 px and reported at 24."""
    from endostereo.matching import MatchingSettings, build_matcher

    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (128, 300, 3)).astype(np.uint8)
    wall = cv2.resize(noise, (600, 256), interpolation=cv2.INTER_LINEAR)
    left, right = wall[:, 40:552].copy(), wall[:, 64:576].copy()
    matcher = build_matcher(MatchingSettings(matcher="sttr", sttr_max_width=0), (0, 0), device="cpu")
    assert matcher.inner.inner.sizes(512, 256) == [(512, 256), (384, 192), (256, 128)]
    out = matcher.match(left, right)
    inner = (slice(None), slice(48, -8))
    visible = out.occlusion_prob[inner] < 0.5
    assert visible.mean() > 0.8
    assert abs(np.median(out.disparity_px[inner][visible]) - 24.0) < 1.0
