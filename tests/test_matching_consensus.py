"""STTR cross-checked by SGBM: the plane-fit roughness and the rules that combine two matchers."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from endostereo.errors import InputError
from endostereo.matching import (
    MATCHERS, ConsensusMatcher, EdgeRefinedMatcher, Matcher, MatchingSettings, MatchResult, MultiScaleMatcher,
    SgbmMatcher, SttrMatcher, plane_fit_residual_px,
)
from endostereo.matching.consensus import (
    DEFAULT_NEAR_DISPARITY_SHARE, RULES, TRUSTED_RULES, agreement_limit_px, local_sttr_weight, near_tissue_disparity_px,
    rule_shares, sttr_offset_px, sttr_window_px,
)
from endostereo.matching.refine import RefineConfig
from endostereo.pipeline import ReconstructSettings

from tests.test_matching import square_scene, sttr_tiny


def _lstsq_rms(d: np.ndarray, y: int, x: int, r: int) -> float:
    """The plane fit of one window, by numpy's least squares (finite pixels inside the image)."""
    rows, cols = np.mgrid[y - r:y + r + 1, x - r:x + r + 1]
    inside = (rows >= 0) & (rows < d.shape[0]) & (cols >= 0) & (cols < d.shape[1])
    rows, cols = rows[inside], cols[inside]
    values = d[rows, cols]
    ok = np.isfinite(values)
    if ok.sum() < 6:
        return float("nan")  # too few for a fit the function trusts
    a = np.stack([np.ones(ok.sum()), cols[ok], rows[ok]], axis=1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(a, values[ok].astype(np.float64), rcond=None)
    return float(np.sqrt(np.mean((a @ coef - values[ok]) ** 2)))


def test_plane_fit_residual_matches_least_squares_with_missing_pixels():
    rng = np.random.default_rng(3)
    d = (rng.normal(size=(40, 50)) + np.arange(50)[None, :] * 0.8).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.nan
    for window in (3, 5, 7):
        rms = plane_fit_residual_px(d, window)
        assert rms.shape == d.shape and rms.dtype == np.float32
        for y, x in [(0, 0), (0, 25), (20, 20), (39, 49), (13, 1), (30, 44)]:
            assert rms[y, x] == pytest.approx(_lstsq_rms(d, y, x, window // 2), abs=2e-4, nan_ok=True)


def test_plane_fit_residual_is_zero_on_any_plane_and_large_at_a_step():
    ys, xs = np.mgrid[0:30, 0:40].astype(np.float32)
    slanted = 40.0 + 0.9 * xs - 0.35 * ys  # steeply slanted: the spread in a window is over 1 px
    assert np.nanmax(plane_fit_residual_px(slanted)) < 1e-3
    step = np.where(xs < 20, 10.0, 30.0).astype(np.float32)
    rms = plane_fit_residual_px(step)
    assert rms[:, 18:22].min() > 3.0  # windows across the edge (columns 19 | 20)
    assert rms[:, :18].max() < 1e-4 and rms[:, 22:].max() < 1e-4


def test_plane_fit_residual_needs_six_finite_pixels():
    d = np.full((9, 9), np.nan, dtype=np.float32)
    d[4, 2:7] = 5.0  # five pixels, all on one row
    assert np.isnan(plane_fit_residual_px(d)).all()
    d[3, 3] = 5.0  # six, no longer collinear
    assert plane_fit_residual_px(d)[4, 4] == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError, match="odd"):
        plane_fit_residual_px(d, 4)
    with pytest.raises(ValueError, match="H x W"):
        plane_fit_residual_px(d[None])


def _result(disparity, occlusion=None, confidence=None, spread_px=None, downscale=1) -> MatchResult:
    d = np.asarray(disparity, dtype=np.float32)
    return MatchResult(d, np.zeros_like(d) if occlusion is None else np.asarray(occlusion, np.float32),
                       np.full_like(d, 0.7) if confidence is None else np.asarray(confidence, np.float32),
                       spread_px=spread_px, downscale=downscale)


class Given:
    """A matcher that answers every pair with one given result."""

    def __init__(self, result: MatchResult, name: str = "given") -> None:
        self.result, self.name = result, name

    def within(self, smallest_px: float, largest_px: float) -> "Given":
        return self  # the same answer whatever the window

    def describe(self) -> dict:
        return {"name": self.name}

    def match(self, left_rect, right_rect):
        return self.result


def test_consensus_rules_pixel_by_pixel():
    h, w = 16, 16
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    sttr_d = 20.0 + 0.5 * xs  # a slanted plane: smooth everywhere but where it is disturbed below
    sttr_d[2, 12] += 4.0  # an island of one pixel
    checker = np.where((xs + ys) % 2 == 0, 3.0, -3.0).astype(np.float32)
    sttr_d[13:, :] += checker[13:, :]  # rough rows: noise of +-3 px
    sgbm_d = 20.0 + 0.5 * xs + 1.5  # agrees with the plane (within 2 px) ...
    sgbm_d[:, 0:3] = np.nan  # ... has no answer here
    sgbm_d[5, 5] += 1.0  # disagrees (2.5 px) where STTR is smooth
    sgbm_occ = np.zeros((h, w), np.float32)
    sgbm_occ[8:10, 8:10] = 1.0  # left-right check failed: no answer either
    sgbm_d[2, 8:14] = np.nan  # no answer around the island
    sttr_occ = np.full((h, w), 0.1, np.float32)
    sttr_conf = np.full((h, w), 0.6, np.float32)
    out = ConsensusMatcher(None, None, agreed="mean", sttr_offset="none").combine(
        _result(sttr_d, sttr_occ, sttr_conf), _result(sgbm_d, sgbm_occ))
    d = out.disparity_px

    smooth_rows = slice(0, 11)  # windows of rows 11 and 12 reach the rough rows
    agree = np.isfinite(sgbm_d) & (sgbm_occ == 0)
    agree[5, 5] = False
    agree[11:, :] = False
    np.testing.assert_allclose(d[smooth_rows][agree[smooth_rows]], (sttr_d + 0.75)[smooth_rows][agree[smooth_rows]],
                               atol=1e-5)
    conf = out.confidence
    untrusted = np.zeros((h, w), bool)
    # Both answer, 2.5 px apart, STTR smooth: a conflict, SGBM's value but untrusted.
    assert d[5, 5] == sgbm_d[5, 5]
    untrusted[5, 5] = True
    np.testing.assert_allclose(d[0:11, 0:3], sttr_d[0:11, 0:3], atol=1e-5)  # STTR alone, smooth
    np.testing.assert_allclose(d[8:10, 8:10], sttr_d[8:10, 8:10], atol=1e-5)
    # Next to the island STTR's neighbourhood is no plane: without SGBM, STTR's value, untrusted.
    np.testing.assert_array_equal(d[2, 10:14], sttr_d[2, 10:14])
    untrusted[2, 10:14] = True
    # Rough rows: where STTR is 3 px above the plane it agrees with SGBM (1.5 px): the mean; where
    # it is 3 px below it disagrees: SGBM's answer; without SGBM (columns 0-2): below.
    rough = (slice(13, 16), slice(3, 16))
    up = checker[rough] > 0
    np.testing.assert_allclose(d[rough][up], (0.5 * (sttr_d + sgbm_d))[rough][up], atol=1e-5)
    np.testing.assert_allclose(d[rough][~up], sgbm_d[rough][~up], atol=1e-5)
    # Without SGBM where STTR's windows reach the rough rows: STTR's value, untrusted.
    np.testing.assert_array_equal(d[11:, 0:3], sttr_d[11:, 0:3])
    untrusted[11:, 0:3] = True
    assert np.isfinite(d).all()  # as dense as STTR's map
    np.testing.assert_array_equal(conf[untrusted], 0.0)
    np.testing.assert_array_equal(conf[~untrusted], sttr_conf[~untrusted])
    assert out.occlusion_prob is sttr_occ
    # Each pixel names the rule that decided it, as laid out above.
    rule = np.array(RULES, dtype=object)[out.rule]
    assert out.rule.dtype == np.uint8 and out.rule.shape == (h, w)
    assert (rule[smooth_rows][agree[smooth_rows]] == "agree").all()
    assert rule[5, 5] == "conflict"
    assert (rule[0:11, 0:3] == "sttr").all() and (rule[8:10, 8:10] == "sttr").all()
    assert (rule[2, 10:14] == "sttr_rough").all() and (rule[11:, 0:3] == "sttr_rough").all()
    assert (rule[rough][up] == "agree").all() and (rule[rough][~up] == "sgbm").all()
    assert "none" not in rule and "sttr_near_conflict" not in rule  # asked without the near-pixel rule
    np.testing.assert_array_equal(np.isin(rule, TRUSTED_RULES), ~untrusted)


def test_rule_shares_count_each_rules_pixels():
    rule = np.zeros((4, 5), np.uint8)
    rule[0, :] = RULES.index("agree")
    rule[1, :2] = RULES.index("sttr_rough")
    shares = rule_shares(rule)
    assert list(shares) == list(RULES)
    assert shares["agree"] == 0.25 and shares["sttr_rough"] == 0.1 and shares["none"] == 0.65
    assert sum(shares.values()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match=f"indices up to {len(RULES) - 1}"):
        rule_shares(np.full((2, 2), len(RULES), np.uint8))


def test_consensus_takes_sgbm_where_sttr_has_no_disparity():
    sttr_d = np.full((8, 8), 10.0, np.float32)
    sttr_d[4, 4] = np.nan
    sgbm_d = np.full((8, 8), 14.0, np.float32)  # disagrees everywhere
    out = ConsensusMatcher(None, None).combine(_result(sttr_d), _result(sgbm_d))
    # Trusted where STTR has nothing to say against it; elsewhere a conflict with a smooth STTR.
    assert (out.disparity_px == 14.0).all()
    assert out.confidence[4, 4] == np.float32(0.7) and (np.delete(out.confidence.ravel(), 4 * 8 + 4) == 0).all()
    # The rule map says so: SGBM's answer, trusted, where STTR has none; a conflict elsewhere.
    rule = np.array(RULES, dtype=object)[out.rule]
    assert rule[4, 4] == "sgbm" and (np.delete(rule.ravel(), 4 * 8 + 4) == "conflict").all()


def test_consensus_counts_sttr_as_rough_where_its_sizes_disagree():
    """A smooth STTR map whose sizes spread by more than max_spread_px is treated as rough: a
    conflict there goes to SGBM, trusted; alone there, STTR's value is untrusted."""
    sttr_d = np.full((8, 8), 10.0, np.float32)  # flat: smooth everywhere
    sgbm_d = np.full((8, 8), 13.0, np.float32)  # disagrees everywhere ...
    sgbm_d[:, :4] = np.nan  # ... where it answers (columns 4-7)
    spread = np.zeros((8, 8), np.float32)
    spread[:4, :] = 1.5  # rows 0-3: the sizes disagree
    # On a frame 8 px wide every disparity would be near (and there the sizes may spread 6 px).
    consensus = ConsensusMatcher(None, None, max_spread_px=1.0, near_disparity_share=0)
    out = consensus.combine(_result(sttr_d, spread_px=spread), _result(sgbm_d))
    conf = out.confidence
    np.testing.assert_array_equal(out.disparity_px[:, 4:], 13.0)
    np.testing.assert_array_equal(out.disparity_px[:, :4], 10.0)
    assert (conf[:4, 4:] == np.float32(0.7)).all()  # conflict, sizes apart: SGBM's, trusted
    assert (conf[4:, 4:] == 0).all()  # conflict, sizes agree: untrusted
    assert (conf[:4, :4] == 0).all()  # STTR alone, sizes apart: untrusted
    assert (conf[4:, :4] == np.float32(0.7)).all()  # STTR alone, sizes agree: trusted
    # STTR at half size (k = 2): the limit holds at its working size, 1.5 px of the pair is 0.75 there.
    half = consensus.combine(_result(sttr_d, spread_px=spread, downscale=2), _result(sgbm_d))
    assert (half.confidence[:, 4:] == 0).all()
    # Without a spread (one size) or with a wider limit the flat map is smooth everywhere.
    for out in (consensus.combine(_result(sttr_d), _result(sgbm_d)),
                ConsensusMatcher(None, None, max_spread_px=2.0).combine(_result(sttr_d, spread_px=spread),
                                                                        _result(sgbm_d))):
        assert (out.confidence[:, 4:] == 0).all() and (out.confidence[:, :4] == np.float32(0.7)).all()
    with pytest.raises(ValueError, match="max_spread_px"):
        ConsensusMatcher(None, None, max_spread_px=-1)


def test_the_spread_limit_of_a_downscaled_sttr_is_its_own():
    """Sizes 8 px of the pair apart on a flat map that SGBM leaves to STTR: at the pair's size (k = 1)
    that is beyond max_spread_px (2), so STTR is untrusted; at half size (k = 2) it is 4 px at STTR's
    working size, within max_spread_downscaled_px (6) but not within 3. (No pixel is near: on a
    frame 8 px wide every one would be.)"""
    flat = np.full((8, 8), 10.0, np.float32)
    silent = _result(np.full((8, 8), np.nan, np.float32))
    spread = np.full((8, 8), 8.0, np.float32)
    consensus = ConsensusMatcher(None, None, max_spread_px=2.0, max_spread_downscaled_px=6.0, near_disparity_share=0)
    full = consensus.combine(_result(flat, spread_px=spread), silent)
    half = consensus.combine(_result(flat, spread_px=spread, downscale=2), silent)
    tighter = ConsensusMatcher(None, None, max_spread_px=2.0, max_spread_downscaled_px=3.0,
                               near_disparity_share=0).combine(
        _result(flat, spread_px=spread, downscale=2), silent)
    rule = np.array(RULES, dtype=object)
    assert (rule[full.rule] == "sttr_rough").all() and (full.confidence == 0).all()
    assert (rule[half.rule] == "sttr").all() and (half.confidence == np.float32(0.7)).all()
    assert (rule[tighter.rule] == "sttr_rough").all()
    with pytest.raises(ValueError, match="max_spread_downscaled_px"):
        ConsensusMatcher(None, None, max_spread_downscaled_px=-1)


def test_near_pixels_have_a_spread_limit_of_their_own_at_every_size():
    """A plane from 2 to 11.9 px across a frame 100 px wide, SGBM silent, the sizes 4 px apart: at
    the pair's size the pixels from 6.5 px (6.5 % of the width: near) on are within the near limit
    (6 px), the others beyond max_spread_px (2); a near limit of 3 px, or no near pixels (share 0),
    leaves every pixel rough; at half size 4 px of the pair are 2 px at STTR's working size, within
    every limit."""
    xs = np.mgrid[0:16, 0:100][1].astype(np.float32)
    plane = (2.0 + 0.1 * xs).astype(np.float32)
    silent = _result(np.full(plane.shape, np.nan, np.float32))
    spread = np.full(plane.shape, 4.0, np.float32)
    near = plane >= near_tissue_disparity_px(100)
    assert near[:, 45:].all() and not near[:, :45].any()

    def trusted(k: int = 1, **settings) -> np.ndarray:
        consensus = ConsensusMatcher(None, None, sttr_offset="none", **settings)
        return consensus.combine(_result(plane, spread_px=spread, downscale=k), silent).confidence > 0

    np.testing.assert_array_equal(trusted(), near)
    assert not trusted(max_spread_near_px=3.0).any() and not trusted(near_disparity_share=0).any()
    assert trusted(k=2, max_spread_near_px=3.0).all()
    # The near limit is a least limit: below the size's own (6 px downscaled, 5 px given at full
    # size) it leaves every pixel trusted; above it, it trusts the near pixels alone.
    assert trusted(k=2, max_spread_near_px=0.5).all() and trusted(max_spread_px=5.0, max_spread_near_px=3.0).all()
    np.testing.assert_array_equal(trusted(k=2, max_spread_downscaled_px=1.0), near)
    with pytest.raises(ValueError, match="max_spread_near_px"):
        ConsensusMatcher(None, None, max_spread_near_px=-1)


def test_consensus_reads_the_working_size_and_the_spread_from_sttrs_result():
    """What STTR's result says of itself decides: its downscale weighs the agreement, its spread
    marks it rough, with nothing passed beside the two results."""
    sttr_d = np.full((8, 8), 10.0, np.float32)
    sgbm_d = np.full((8, 8), 11.0, np.float32)
    sgbm_d[:, :4] = np.nan
    spread = np.zeros((8, 8), np.float32)
    spread[:4, :] = 3.0  # rows 0-3: the sizes disagree at k = 1, agree (1.5 px) at k = 2
    left = right = np.zeros((8, 8, 3), np.uint8)
    for k in (1, 2):
        sttr = _result(sttr_d, spread_px=spread, downscale=k)
        out = ConsensusMatcher(Given(sttr), Given(_result(sgbm_d)), sttr_offset="none",
                               near_disparity_share=0).match(left, right)  # 8 px wide: every pixel near
        w = 1.0 / (1.0 + k * k)
        np.testing.assert_allclose(out.disparity_px[:, 4:], w * 10.0 + (1 - w) * 11.0, atol=1e-6)
        np.testing.assert_array_equal(out.disparity_px[:, :4], 10.0)
        rough = out.confidence[:4, :4] == 0  # STTR alone where its sizes spread
        assert rough.all() if k == 1 else not rough.any()
        assert (out.confidence[4:, :4] == np.float32(0.7)).all()
    plain = ConsensusMatcher(Given(_result(sttr_d)), Given(_result(sgbm_d)), sttr_offset="none").match(left, right)
    assert (plain.confidence == np.float32(0.7)).all()


def test_consensus_of_the_refined_multi_scale_sttr_uses_its_spread():
    from endostereo.matching.consensus import DEFAULT_MAX_SPREAD_PX

    left, right, _, _ = square_scene()
    left, right = cv2.resize(left, (256, 192)), cv2.resize(right, (256, 192))
    sizes = MultiScaleMatcher(SttrMatcher(sttr_tiny()))
    stm = EdgeRefinedMatcher(sizes, RefineConfig())
    sgbm = SgbmMatcher(num_disparities=32, block_size=5)
    median, refined = sizes.match(left, right), stm.match(left, right)
    # STTR's side is its refined median, which here differs from the plain median.
    assert np.count_nonzero(refined.disparity_px != median.disparity_px) > 0
    np.testing.assert_allclose(refined.spread_px, np.abs(median.candidates_px[0] - median.candidates_px[1]), atol=1e-5)
    out = ConsensusMatcher(stm, sgbm).match(left, right)
    expected = ConsensusMatcher(None, None).combine(refined, sgbm.match(left, right))
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        np.testing.assert_array_equal(getattr(out, name), getattr(expected, name))
    # The random network's sizes disagree somewhere; there, without SGBM, nothing is trusted.
    apart = (refined.spread_px > DEFAULT_MAX_SPREAD_PX) & ~np.isfinite(sgbm.match(left, right).disparity_px)
    assert apart.any() and (out.confidence[apart] == 0).all()
    without = ConsensusMatcher(None, None).combine(dataclasses.replace(refined, spread_px=None), sgbm.match(left, right))
    assert (without.confidence[apart] > 0).any()  # so the spread, not the roughness alone, drops them


def test_consensus_thresholds_are_what_decides():
    sttr_d = np.full((8, 8), 10.0, np.float32)
    sgbm_d = np.full((8, 8), 12.9, np.float32)
    sgbm_d[:, :4] = np.nan
    ys, xs = np.mgrid[0:8, 0:8]
    sttr_noisy = sttr_d + np.where((xs + ys) % 2 == 0, 0.5, -0.5).astype(np.float32)  # no plane fits a checkerboard
    strict = ConsensusMatcher(None, None, sttr_offset="none").combine(_result(sttr_noisy), _result(sgbm_d))
    loose = ConsensusMatcher(None, None, agreement_px=3.5, max_roughness_px=2.0, agreed="mean", sttr_offset="none").combine(
        _result(sttr_noisy), _result(sgbm_d))
    # 2.4 - 3.4 px apart and STTR too rough for 0.2 px: SGBM's answer, trusted; where SGBM has
    # none, STTR's rough one, untrusted.
    assert (strict.disparity_px[:, 4:] == np.float32(12.9)).all() and (strict.confidence[:, 4:] == np.float32(0.7)).all()
    np.testing.assert_array_equal(strict.disparity_px[:, :4], sttr_noisy[:, :4])
    assert (strict.confidence[:, :4] == 0).all()
    np.testing.assert_allclose(loose.disparity_px[:, 4:], 0.5 * (sttr_noisy + sgbm_d)[:, 4:], atol=1e-5)  # they agree
    np.testing.assert_allclose(loose.disparity_px[:, :4], sttr_noisy[:, :4], atol=1e-5)  # smooth enough for 2 px
    assert (loose.confidence == np.float32(0.7)).all()
    with pytest.raises(ValueError, match="agreement"):
        ConsensusMatcher(None, None, agreement_px=0)
    with pytest.raises(ValueError, match="roughness_window"):
        ConsensusMatcher(None, None, roughness_window=4)
    with pytest.raises(ValueError, match="differ in shape"):
        ConsensusMatcher(None, None, sttr_offset="none").combine(_result(sttr_d), _result(sgbm_d[:4]))


def test_consensus_of_sgbm_and_a_second_matcher_on_a_real_pair():
    """Real SGBM on the square scene, against a second matcher that is right on the wall and wrong
    on the square (smooth, 5 px off): the consensus keeps the wall, trusts nothing inside the square
    (a conflict of two smooth answers, where it gives SGBM's) and at the square's outline, where the
    second matcher's disparity is rough, takes SGBM's answer."""
    left, right, truth, occluded = square_scene()
    sgbm = SgbmMatcher(num_disparities=32, block_size=5)

    d = np.where(truth > 10, truth + 5.0, truth).astype(np.float32)
    # No near-disparity rule: at this width the square's 21 px (the second matcher's) would be near tissue.
    consensus = ConsensusMatcher(Given(MatchResult(d, occluded.astype(np.float32), np.ones_like(d)), "other"), sgbm,
                                 near_disparity_share=0)
    assert isinstance(consensus, Matcher)
    out = consensus.match(left, right)
    alone = sgbm.match(left, right)
    answered = np.isfinite(alone.disparity_px) & (alone.occlusion_prob < 0.5)
    square = truth > 10
    inside = np.zeros_like(square)
    inside[23:73, 73:117] = True  # the square (rows 20-75, columns 70-119) less 3 px
    wall = ~square & ~occluded & answered
    assert np.isfinite(out.disparity_px[wall]).mean() > 0.97
    assert np.median(np.abs(out.disparity_px - truth)[wall]) < 0.2
    assert (out.confidence[inside] == 0).all()
    np.testing.assert_array_equal(out.disparity_px[inside], alone.disparity_px[inside])
    assert np.median(np.abs(out.disparity_px - truth)[inside]) < 0.5  # SGBM's answer is the right one
    outline = square & ~inside & answered & (out.confidence > 0)
    assert outline.sum() > 100
    np.testing.assert_array_equal(out.disparity_px[outline], alone.disparity_px[outline])
    assert np.array_equal(out.occlusion_prob, occluded.astype(np.float32))
    assert consensus.describe()["sgbm"]["name"] == "sgbm" and consensus.describe()["sttr"] == {"name": "other"}


def test_reconstructs_filter_drops_what_the_consensus_does_not_trust():
    """The consensus's map is dense; reconstruct's depth filter, at the matcher's default confidence
    threshold, keeps only the trusted pixels (and all of them at --min-confidence 0)."""
    from endostereo.calibration.rectify import Rectification
    from endostereo.depth import DepthFilter
    from tests.test_depth import rig

    left, right, truth, occluded = square_scene()
    sttr = MatchResult(np.where(truth > 10, truth + 5.0, truth).astype(np.float32), occluded.astype(np.float32),
                       np.full(truth.shape, 0.9, np.float32))
    out = ConsensusMatcher(None, None).combine(sttr, SgbmMatcher(num_disparities=32, block_size=5).match(left, right))
    untrusted = out.confidence == 0
    assert untrusted.sum() > 1000 and np.isfinite(out.disparity_px[untrusted]).all()
    rect = Rectification.from_calibration(rig())
    wide = dict(depth_range_mm=(1e-3, 1e9), speckle_px_per_mpx=0)
    threshold = ReconstructSettings().confidence_threshold
    keep, depth = DepthFilter(min_confidence=threshold, **wide).apply(out, rect)
    assert keep.sum() > 5000 and not (keep & untrusted).any()
    everything, _ = DepthFilter(min_confidence=0.0, **wide).apply(out, rect)
    assert everything[untrusted & ~occluded].all()
    # At any positive threshold, with speckle removal too, the kept pixels and depths are those of
    # the map with the untrusted pixels left empty.
    emptied = MatchResult(np.where(untrusted, np.float32(np.nan), out.disparity_px), out.occlusion_prob, out.confidence)
    for filt in (DepthFilter(min_confidence=threshold, **wide), DepthFilter(min_confidence=1e-6, depth_range_mm=(1e-3, 1e9),
                                                                              speckle_px_per_mpx=20000)):
        keep_dense, depth_dense = filt.apply(out, rect)
        keep_empty, depth_empty = filt.apply(emptied, rect)
        assert np.array_equal(keep_dense, keep_empty) and np.array_equal(depth_dense, depth_empty, equal_nan=True)


def test_reconstruct_defaults_to_the_consensus_with_sttrs_confidence_threshold():
    settings = MatchingSettings()
    assert MATCHERS[0] == settings.matcher == ReconstructSettings().matching.matcher == "sttr+sgbm"
    assert settings.uses_sttr and MatchingSettings(matcher="sttr").uses_sttr
    assert not MatchingSettings(matcher="sgbm").uses_sttr
    assert ReconstructSettings().confidence_threshold == \
        ReconstructSettings.from_values(matcher="sttr").confidence_threshold == 0.2


def test_only_consensus_runs_fingerprint_its_settings():
    """Runs of STTR or SGBM alone stay resumable whatever the consensus's settings: what decides
    their results leaves those out."""
    for matcher in ("sttr", "sgbm"):
        relevant = MatchingSettings(matcher=matcher, agreement_px=5.0).relevant()
        assert "agreement_px" not in relevant and "max_roughness_px" not in relevant
    assert "sttr_max_width" not in MatchingSettings(matcher="sgbm").relevant()
    assert MatchingSettings(matcher="sttr").relevant()["sttr_max_width"] == 1024
    assert "sttr_scales" not in MatchingSettings(matcher="sgbm").relevant()
    assert MatchingSettings().relevant()["sttr_scales"] == [1.0, 0.75, 0.5]
    relevant = MatchingSettings(agreement_px=5.0).relevant()
    assert relevant["agreement_px"] == 5.0 and relevant["max_roughness_px"] == 0.2
    with pytest.raises(InputError, match="--agreement"):
        MatchingSettings(agreement_px=0).validate()
    with pytest.raises(InputError, match="--max-roughness"):
        MatchingSettings(max_roughness_px=-1).validate()
    with pytest.raises(InputError, match="--max-spread"):
        MatchingSettings(max_spread_px=-0.5).validate()
    assert MatchingSettings().relevant()["max_spread_px"] == 2.0
    assert MatchingSettings().relevant()["max_spread_downscaled_px"] == 6.0
    with pytest.raises(InputError, match="--max-spread-downscaled"):
        MatchingSettings(max_spread_downscaled_px=-1).validate()
    assert "near_disparity_share" not in MatchingSettings(matcher="sttr").relevant()
    assert MatchingSettings().relevant()["near_disparity_share"] == 0.065
    assert MatchingSettings().relevant()["near_disparity_roughness_px"] == 0.05
    never = MatchingSettings(near_disparity_share=0, near_disparity_roughness_px=0.1)
    assert "near_disparity_roughness_px" not in never.relevant() and never.unused() == []  # its own warning
    for bad in (-0.1, 1.0):
        with pytest.raises(InputError, match="--near-disparity-share"):
            MatchingSettings(near_disparity_share=bad).validate()
    with pytest.raises(InputError, match="--near-disparity-roughness"):
        MatchingSettings(near_disparity_roughness_px=-0.01).validate()
    assert "max_spread_px" not in MatchingSettings(matcher="sttr").relevant()


def test_sttr_scales_setting_reads_a_list_or_text_and_refuses_what_no_run_can_use():
    settings = MatchingSettings(sttr_scales="0.5, 1")  # as endostereo.yaml may write it
    settings.validate()
    assert settings.sttr_scales == (1.0, 0.5) and settings.relevant()["sttr_scales"] == [1.0, 0.5]
    settings = MatchingSettings(sttr_scales=1)
    settings.validate()
    assert settings.sttr_scales == (1.0,)
    for bad in ("1,2", "0", "", "1,x", True, [1.5]):
        with pytest.raises(InputError, match="--sttr-scales"):
            MatchingSettings(sttr_scales=bad).validate()
    # Equal sets are alike, however they are written.
    assert MatchingSettings(sttr_scales="0.5,1,1").relevant() == MatchingSettings(sttr_scales=[1, 0.5]).relevant()
    # With one size the spread limit has nothing to compare: it leaves what decides the results.
    assert "max_spread_px" not in MatchingSettings(sttr_scales=1).relevant()


def test_agreeing_disparities_are_weighted_by_how_coarse_sttr_ran():
    sttr_d = np.full((8, 8), 10.0, np.float32)
    sgbm_d = np.full((8, 8), 11.0, np.float32)
    mean = ConsensusMatcher(None, None, agreed="mean", sttr_offset="none")
    full = mean.combine(_result(sttr_d), _result(sgbm_d)).disparity_px
    half = mean.combine(_result(sttr_d, downscale=2), _result(sgbm_d)).disparity_px
    np.testing.assert_allclose(full, 10.5, atol=1e-6)  # equal weights
    np.testing.assert_allclose(half, 10.0 * 0.2 + 11.0 * 0.8, atol=1e-6)  # inverse variances 1 : 4


def test_sgbm_at_a_working_size_weighs_as_much_as_sttr_at_the_same_size():
    sttr_d = np.full((8, 8), 10.0, np.float32)
    sgbm_d = np.full((8, 8), 11.0, np.float32)
    for agreed in ("mean", "local"):
        both_half = ConsensusMatcher(None, None, agreed=agreed, sttr_offset="none").combine(
            _result(sttr_d, downscale=2), _result(sgbm_d, downscale=2)).disparity_px
        np.testing.assert_allclose(both_half, 10.5, atol=1e-6)  # equal noise floors: the plain mean
    quarter = ConsensusMatcher(None, None, agreed="mean", sttr_offset="none").combine(
        _result(sttr_d, downscale=4), _result(sgbm_d, downscale=2)).disparity_px
    np.testing.assert_allclose(quarter, 10.0 * 0.2 + 11.0 * 0.8, atol=1e-6)  # 4 : 16 = 1 : 4
    flat = np.zeros((8, 8), np.float32)
    np.testing.assert_allclose(local_sttr_weight(flat, flat, 3, 3), 0.5, atol=1e-6)
    np.testing.assert_allclose(local_sttr_weight(flat, flat + np.float32(np.nan), 2, 1), 0.2, atol=1e-6)


def test_the_agreement_limit_grows_with_the_noise_sgbms_working_size_adds():
    # sqrt((k^2 + j^2) / (k^2 + 1)): unchanged wherever SGBM matches at the pair's size.
    for k in (1, 2, 3, 4):
        assert agreement_limit_px(2.0, k) == pytest.approx(2.0)
    assert agreement_limit_px(2.0, 2, 2) == pytest.approx(2.0 * np.sqrt(8 / 5))
    assert agreement_limit_px(2.0, 1, 2) == pytest.approx(2.0 * np.sqrt(5 / 2))
    assert agreement_limit_px(3.0, 4, 2) == pytest.approx(3.0 * np.sqrt(20 / 17))
    # 2.4 px apart: a conflict where SGBM matched at the pair's size, an agreement where both
    # matched at half of it (limit 2.53 px); the same shift in the offset's measure.
    sttr_d = np.full((10, 10), 40.0, np.float32)
    sgbm_d = sttr_d + np.float32(2.4)
    consensus = ConsensusMatcher(None, None, sttr_offset="none")
    full = consensus.combine(_result(sttr_d, downscale=2), _result(sgbm_d))
    half = consensus.combine(_result(sttr_d, downscale=2), _result(sgbm_d, downscale=2))
    assert (full.rule == RULES.index("conflict")).all() and (half.rule == RULES.index("agree")).all()
    shifted = ConsensusMatcher(None, None).combine(_result(sttr_d, downscale=2), _result(sgbm_d, downscale=2))
    assert shifted.sttr_offset_px == pytest.approx(2.4, abs=1e-5)
    assert ConsensusMatcher(None, None).combine(_result(sttr_d, downscale=2), _result(sgbm_d)).sttr_offset_px == 0.0


def test_sgbm_matches_at_sttrs_working_size_in_the_consensus_and_at_full_size_alone(tmp_path):
    assert MatchingSettings().sgbm_width_px == 1024 == MatchingSettings().sttr_max_width
    assert MatchingSettings(matcher="sgbm").sgbm_width_px == 0
    assert MatchingSettings(matcher="sgbm", sgbm_max_width=640).sgbm_width_px == 640
    # Beside STTR it follows STTR's width: at its working size, or at full size with it.
    assert MatchingSettings(sttr_max_width=640).sgbm_width_px == 640
    assert MatchingSettings(sttr_max_width=0).sgbm_width_px == 0
    assert MatchingSettings(sttr_max_width=640, sgbm_max_width=0).sgbm_width_px == 0
    assert ReconstructSettings().to_dict()["matching"]["sgbm_width_px"] == 1024  # what report.json records
    assert ReconstructSettings.from_values(matcher="sgbm").to_dict()["matching"]["sgbm_width_px"] == 0
    assert MatchingSettings().relevant()["sgbm_max_width"] == 1024
    assert MatchingSettings(sgbm_max_width=1024).relevant() == MatchingSettings().relevant()
    assert "sgbm_max_width" not in MatchingSettings(matcher="sgbm").relevant()  # full size, as runs before it
    assert "sgbm_max_width" not in MatchingSettings(sgbm_max_width=0).relevant()
    from endostereo.pipeline.settings import changed_settings
    # A fingerprint without the width held 0: full size, whichever side leaves it out.
    assert changed_settings({"matching": {}}, {"matching": {"sgbm_max_width": 0}}) == []
    assert changed_settings({"matching": {}}, {"matching": {"sgbm_max_width": 1024}}) == ["--sgbm-max-width: 0 -> 1024"]
    assert "sgbm_max_width" not in MatchingSettings(matcher="sttr").relevant()
    assert MatchingSettings(matcher="sttr", sgbm_max_width=640).unused() == ["--sgbm-max-width"]
    assert MatchingSettings(sgbm_max_width=0).unused() == MatchingSettings(matcher="sgbm", sgbm_max_width=0).unused() == []
    for bad in (-1, 1.5, True):
        with pytest.raises(InputError, match="--sgbm-max-width"):
            MatchingSettings(sgbm_max_width=bad).validate()
    from endostereo.matching import build_matcher
    alone = build_matcher(MatchingSettings(matcher="sgbm"), (0, 255), image_width=1280)
    assert alone.max_width_px == 0
    consensus = build_matcher(MatchingSettings(), (0, 255), image_width=1280, network=sttr_tiny()).inner
    assert consensus.sgbm.max_width_px == 1024 and consensus.sgbm.scale_factor(1280) == 2
    assert consensus.sgbm.within(40, 90).max_width_px == 1024


def test_local_weight_is_the_inverse_variance_share_from_each_matchers_plane_fit():
    rng = np.random.default_rng(8)
    ys, xs = np.mgrid[0:30, 0:36].astype(np.float32)
    surface = 25.0 + 0.4 * xs - 0.2 * ys
    sttr_d = (surface + rng.normal(0, 0.05, surface.shape)).astype(np.float32)
    sgbm_d = (surface + rng.normal(0, 0.4, surface.shape)).astype(np.float32)
    sgbm_d[rng.random(surface.shape) < 0.15] = np.nan  # SGBM's holes: left out of its fits
    sgbm_d[:, :4] = np.nan  # and too few answers for a fit: the prior weight
    for k in (1, 2):
        w = local_sttr_weight(plane_fit_residual_px(sttr_d), plane_fit_residual_px(sgbm_d), k)
        assert w.shape == sttr_d.shape and w.dtype == np.float32
        for y, x in [(5, 10), (15, 20), (29, 35), (0, 12), (22, 7)]:
            var_sttr = _lstsq_rms(sttr_d, y, x, 2) ** 2 + (0.1 * k) ** 2
            var_sgbm = _lstsq_rms(sgbm_d, y, x, 2) ** 2 + 0.1 ** 2
            assert w[y, x] == pytest.approx(var_sgbm / (var_sttr + var_sgbm), abs=1e-4)
        np.testing.assert_allclose(w[:, :2], 1.0 / (1 + k * k), atol=1e-6)
    # STTR's noise is an eighth of SGBM's: away from the holes it carries most of the weight.
    w = local_sttr_weight(plane_fit_residual_px(sttr_d), plane_fit_residual_px(sgbm_d), 1)
    assert np.median(w[:, 8:]) > 0.85


def test_local_mean_is_the_plain_mean_where_both_are_planar_and_leans_on_the_smoother():
    ys, xs = np.mgrid[0:20, 0:24].astype(np.float32)
    truth = 30.0 + 0.25 * xs
    sttr_d = truth + 1.0  # planar, 1 px off
    sgbm_d = truth.copy()
    both_planar = {agreed: ConsensusMatcher(None, None, agreed=agreed, sttr_offset="none").combine(
        _result(sttr_d, downscale=2), _result(sgbm_d)).disparity_px for agreed in ("local", "mean")}
    np.testing.assert_allclose(both_planar["local"], both_planar["mean"], atol=1e-5)
    np.testing.assert_allclose(both_planar["local"], truth + 0.2, atol=1e-5)  # 1 : 4 at half size
    # SGBM 0.5 px off a plane in a checkerboard: STTR, planar, is the smoother and counts more.
    noisy = sgbm_d + np.where((xs + ys) % 2 == 0, 0.5, -0.5).astype(np.float32)
    local = ConsensusMatcher(None, None, agreed="local", sttr_offset="none").combine(
        _result(sttr_d), _result(noisy)).disparity_px
    inner = (slice(3, -3), slice(3, -3))
    w = local_sttr_weight(plane_fit_residual_px(sttr_d), plane_fit_residual_px(noisy), 1)
    np.testing.assert_allclose(local[inner], (w * sttr_d + (1 - w) * noisy)[inner], atol=1e-5)
    assert (w[inner] > 0.9).all()
    assert np.abs(local - sttr_d)[inner].max() < 0.15  # (1 - w) of SGBM's 0.5 - 1.5 px away


def test_sttr_matches_wide_pairs_at_a_whole_fraction_of_their_size():
    from endostereo import sttr

    # A textured wall 24 px away in a 512 px wide pair: at half size STTR sees 12 px, and the
    # disparity it reports at full size is 24 again.
    rng = np.random.default_rng(1)
    noise = rng.integers(0, 255, (128, 300, 3)).astype(np.uint8)
    wall = cv2.resize(noise, (600, 256), interpolation=cv2.INTER_LINEAR)
    left, right = wall[:, 40:552].copy(), wall[:, 64:576].copy()
    sizes = MultiScaleMatcher(SttrMatcher(sttr.load("default")), max_width_px=256)
    out = EdgeRefinedMatcher(sizes, RefineConfig()).match(left, right)
    assert out.disparity_px.shape == out.occlusion_prob.shape == out.confidence.shape == (256, 512)
    assert out.downscale == 2
    inner = (slice(None), slice(48, -8))
    visible = out.occlusion_prob[inner] < 0.5
    assert visible.mean() > 0.8
    assert abs(np.median(out.disparity_px[inner][visible]) - 24.0) < 1.5


def test_agreed_sgbm_keeps_sgbms_sub_pixel_value_where_the_two_agree():
    h, w = 12, 12
    xs = np.mgrid[0:h, 0:w][1].astype(np.float32)
    truth = 30.0 + 0.25 * xs
    sttr_d = truth + 1.5  # roughly right: within the 2 px agreement, off by 1.5 px
    sgbm_d = truth + 0.125
    sgbm_d[:, :3] = np.nan  # SGBM silent: STTR's value there, whatever the rule
    mean = ConsensusMatcher(None, None, agreed="mean", sttr_offset="none").combine(_result(sttr_d), _result(sgbm_d)).disparity_px
    kept = ConsensusMatcher(None, None, agreed="sgbm", sttr_offset="none").combine(_result(sttr_d), _result(sgbm_d)).disparity_px
    np.testing.assert_array_equal(kept[:, 3:], sgbm_d[:, 3:])
    np.testing.assert_allclose(mean[:, 3:], truth[:, 3:] + (1.5 + 0.125) / 2, atol=1e-5)
    np.testing.assert_array_equal(kept[:, :3], sttr_d[:, :3])
    np.testing.assert_array_equal(mean[:, :3], sttr_d[:, :3])
    with pytest.raises(ValueError, match="agreed must be one of local, mean, sgbm"):
        ConsensusMatcher(None, None, agreed="median")


def test_sgbm_searches_the_disparities_sttr_finds_widened():
    d = np.linspace(40.0, 80.0, 400, dtype=np.float32).reshape(20, 20)
    low, high = sttr_window_px(_result(d))
    p_low, p_high = np.percentile(d, (0.5, 99.5))
    assert low == pytest.approx(p_low - (0.25 * p_high + 8.0)) and high == pytest.approx(p_high * 1.25 + 8.0)
    assert sttr_window_px(_result(np.full((4, 4), np.nan))) is None
    near = _result(np.full((8, 8), 3.0, np.float32))
    assert sttr_window_px(near)[0] == 0.0  # never below zero
    # SGBM within STTR's window: the same matcher, narrowed, within its own window.
    sgbm = SgbmMatcher(min_disparity_px=0, num_disparities=320, block_size=5)
    narrowed = sgbm.within(30.2, 107.9)
    assert (narrowed.min_disparity_px, narrowed.describe()["block_size"]) == (30, 5)
    assert narrowed.min_disparity_px + narrowed.num_disparities - 1 >= 108
    assert narrowed.num_disparities < sgbm.num_disparities
    assert sgbm.within(-50, 1000) is sgbm
    with pytest.raises(ValueError, match="outside SGBM's window"):
        sgbm.within(400, 500)


def test_the_consensus_finds_near_tissue_beyond_a_fixed_window():
    """A textured plane at 150 px: SGBM over a fixed 0..63 window cannot match it; guided by an
    STTR that says about 150 px, it can, and the consensus keeps SGBM's sub-pixel answers (STTR,
    0.8 px off everywhere, is shifted onto SGBM first, so the kept mean is SGBM's value)."""
    rng = np.random.default_rng(3)
    h, w, shift = 96, 400, 150
    texture = cv2.GaussianBlur(rng.integers(0, 255, (h, w + shift, 3)).astype(np.uint8), (3, 3), 0)
    left, right = texture[:, :w], texture[:, shift:]  # left(x) = right(x - shift)
    sttr = _result(np.full((h, w), shift + 0.8, np.float32))  # roughly right, as the network would be
    wide = SgbmMatcher(min_disparity_px=0, num_disparities=w // 2, block_size=5)
    guided = ConsensusMatcher(Given(sttr), wide).match(left, right)
    fixed = ConsensusMatcher(Given(sttr), wide.within(0, 63), sgbm_window="range").match(left, right)
    inside = np.s_[:, shift + 20:-20]  # pixels whose match lies in the right view
    np.testing.assert_allclose(np.nanmedian(guided.disparity_px[inside]), shift, atol=0.25)
    assert np.mean(guided.confidence[inside] > 0) > 0.9
    # Over a fixed window that misses the plane SGBM contributes nothing: STTR's rough value stays.
    assert np.mean(fixed.disparity_px[inside] == np.float32(shift + 0.8)) > 0.9
    assert np.mean(guided.disparity_px[inside] == np.float32(shift + 0.8)) < 0.1
    with pytest.raises(ValueError, match="sgbm_window"):
        ConsensusMatcher(None, None, sgbm_window="fixed")


def test_sttr_offset_is_the_median_difference_where_the_two_agree():
    # 100 pixels: 70 where STTR is 0.6 px too large, 10 at 1.9 px too large (still agreeing),
    # 15 wrong matches 25 px off and 5 where SGBM is silent; the median of the 80 agreeing is -0.6.
    sgbm = np.full(100, 40.0, np.float32)
    sttr = sgbm + np.float32(0.6)
    sttr[70:80] = 41.9
    sttr[80:95] = 15.0
    sgbm[95:] = np.nan
    assert sttr_offset_px(sttr.reshape(10, 10), sgbm.reshape(10, 10)) == pytest.approx(-0.6, abs=1e-5)


def test_sttr_offset_near_the_agreement_limit_is_measured_whole():
    # STTR 1.9 px too large, +-0.1 and +-0.3 px around it: a single pass within 2 px drops the
    # -2.2 px quarter and reads -1.8; the second pass, centred there, takes all four: -1.9.
    sgbm = np.full((4, 25), 50.0, np.float32)
    sttr = sgbm + np.array([2.2, 2.0, 1.8, 1.6], np.float32)[:, None]
    assert sttr_offset_px(sttr, sgbm) == pytest.approx(-1.9, abs=1e-5)


def test_sttr_offset_is_zero_where_too_few_pixels_agree():
    sgbm = np.full((20, 20), np.nan, np.float32)
    sgbm[0, :3] = 30.0  # 3 of 400 agreeing pixels: under 1 %
    assert sttr_offset_px(np.full((20, 20), 30.5, np.float32), sgbm) == 0.0
    assert sttr_offset_px(np.full((20, 20), np.nan, np.float32), np.full((20, 20), 30.0, np.float32)) == 0.0


def test_consensus_shifts_a_biased_sttr_onto_sgbm_where_sgbm_is_silent():
    """STTR 0.75 px too large on a slanted plane; SGBM exact on its right half, silent on the left:
    shifted, STTR fills the left half with the true disparity; unshifted, it is 0.75 px off there."""
    xs = np.mgrid[0:16, 0:32][1].astype(np.float32)
    truth = 60.0 + 0.5 * xs
    sgbm_d = truth.copy()
    sgbm_d[:, :16] = np.nan
    sttr = _result(truth + np.float32(0.75))
    shifted = ConsensusMatcher(None, None).combine(sttr, _result(sgbm_d))
    plain = ConsensusMatcher(None, None, sttr_offset="none").combine(sttr, _result(sgbm_d))
    np.testing.assert_allclose(shifted.disparity_px, truth, atol=1e-5)
    assert shifted.sttr_offset_px == pytest.approx(-0.75, abs=1e-5) and plain.sttr_offset_px is None
    np.testing.assert_allclose(plain.disparity_px[:, :16], truth[:, :16] + 0.75, atol=1e-5)
    np.testing.assert_allclose(plain.disparity_px[:, 16:], truth[:, 16:] + 0.375, atol=1e-5)  # the mean of the two
    assert (shifted.confidence == np.float32(0.7)).all()
    with pytest.raises(ValueError, match="sttr_offset must be one of sgbm, none"):
        ConsensusMatcher(None, None, sttr_offset="mean")


class Counted(Given):
    """A given answer, counting the pairs it was asked for."""

    def __init__(self, result: MatchResult) -> None:
        super().__init__(result)
        self.calls = 0

    def match(self, left_rect, right_rect):
        self.calls += 1
        return super().match(left_rect, right_rect)


def _choice(base_spread: float, base_downscale: int = 2, **settings):
    """A consensus whose SGBM is silent everywhere, with STTR at 1/base_downscale (its sizes
    ``base_spread`` px apart) and at one size smaller (sizes in agreement), on a slanted plane;
    ``settings``: the consensus's."""
    xs = np.mgrid[0:16, 0:24][1].astype(np.float32)
    plane = 30.0 + 0.5 * xs
    base = Counted(_result(plane, spread_px=np.full(plane.shape, base_spread, np.float32), downscale=base_downscale))
    coarser = Counted(_result(plane + np.float32(0.25), spread_px=np.zeros(plane.shape, np.float32),
                              downscale=base_downscale + 1))
    silent = Given(_result(np.full(plane.shape, np.nan, np.float32)))
    return ConsensusMatcher(base, silent, sttr_coarser=coarser, **settings), base, coarser, plane


def test_the_consensus_keeps_the_smaller_working_size_where_it_trusts_more_of_the_frame():
    # At 1/2 the sizes spread 20 px (beyond the downscaled limit, 6 px x 2): nothing SGBM leaves is
    # trusted. At 1/3 they agree and the plane is smooth: the whole frame is trusted, so 1/3 is kept
    # for every frame.
    matcher, base, coarser, plane = _choice(base_spread=20.0)
    pair = np.zeros((16, 24, 3), np.uint8)
    first = matcher.match(pair, pair)
    assert matcher.chose_coarser is True and (first.confidence > 0).all()
    np.testing.assert_allclose(first.disparity_px, plane + 0.25, atol=1e-6)
    second = matcher.match(pair, pair)
    np.testing.assert_allclose(second.disparity_px, plane + 0.25, atol=1e-6)
    assert (base.calls, coarser.calls) == (1, 2)
    assert matcher.describe()["chose_coarser"] is True


def test_the_consensus_keeps_its_working_size_unless_the_smaller_one_gains_the_margin():
    # Both sizes trusted everywhere: no gain, so the first size stays and the smaller one is tried once.
    matcher, base, coarser, plane = _choice(base_spread=0.0)
    pair = np.zeros((16, 24, 3), np.uint8)
    for _ in range(3):
        out = matcher.match(pair, pair)
    np.testing.assert_allclose(out.disparity_px, plane, atol=1e-6)
    assert matcher.chose_coarser is False and (base.calls, coarser.calls) == (3, 1)


def test_the_consensus_steps_down_while_each_smaller_size_gains_the_margin():
    # 1/2: nothing trusted (sizes 40 px apart); 1/3: the left half trusted; 1/4: all of it. Each
    # step gains more than 5 % of the frame, so 1/4 is kept; with 1/3 already trusted everywhere,
    # 1/4 gains nothing and 1/3 stays.
    xs = np.mgrid[0:16, 0:24][1].astype(np.float32)
    plane = 30.0 + 0.5 * xs
    half = np.where(xs < 12, 0.0, 40.0).astype(np.float32)
    silent = Given(_result(np.full(plane.shape, np.nan, np.float32)))
    pair = np.zeros((16, 24, 3), np.uint8)
    for step1_spread, kept_steps in ((half, 2), (np.zeros_like(plane), 1)):
        base = Counted(_result(plane, spread_px=np.full(plane.shape, 40.0, np.float32), downscale=2))
        step1 = Counted(_result(plane + np.float32(0.25), spread_px=step1_spread, downscale=3))
        step2 = Counted(_result(plane + np.float32(0.5), spread_px=np.zeros_like(plane), downscale=4))
        matcher = ConsensusMatcher(base, silent, sttr_coarser=(step1, step2))
        first = matcher.match(pair, pair)
        second = matcher.match(pair, pair)
        assert matcher.coarser_steps == kept_steps and matcher.chose_coarser is True
        assert matcher.describe()["coarser_steps"] == kept_steps
        shift = np.float32(0.25 * kept_steps)
        np.testing.assert_allclose(first.disparity_px, plane + shift, atol=1e-6)
        np.testing.assert_allclose(second.disparity_px, plane + shift, atol=1e-6)
        assert (base.calls, step1.calls, step2.calls) == ((1, 1, 2) if kept_steps == 2 else (1, 2, 1))


@pytest.mark.parametrize("width, share", [(24, 0.0), (1000, DEFAULT_NEAR_DISPARITY_SHARE)],
                         ids=["no-pixel-near", "far-at-the-default-share"])
def test_a_stepped_working_size_leaves_conflicts_at_far_pixels_untrusted(width, share):
    # SGBM is silent on three quarters of the frame and 5 px off the plane on the last quarter. At
    # 1/2 STTR's sizes spread 40 px (rough): only SGBM's quarter is trusted; at 1/3 they agree, the
    # silent part is trusted and the size steps down. Where no pixel is near (no near rule, or
    # 30 - 40 px on a frame 1000 px wide, below the default 6.5 %), the planar STTR's conflicts
    # stay SGBM's, untrusted, whether the size stepped down or not.
    xs = np.mgrid[0:16, 0:width][1].astype(np.float32)
    plane = (30.0 + 10.0 * xs / width).astype(np.float32)
    assert (plane + 0.25 < near_tissue_disparity_px(width, share)).all()
    quarter = xs >= 0.75 * width
    sgbm_d = np.where(quarter, plane + np.float32(0.25 + 5.0), np.nan).astype(np.float32)
    pair = np.zeros((16, width, 3), np.uint8)
    for steps_down in (True, False):
        base = Counted(_result(plane, spread_px=np.full(plane.shape, 40.0 if steps_down else 0.0, np.float32),
                               downscale=2))
        coarser = Counted(_result(plane + np.float32(0.25), spread_px=np.zeros(plane.shape, np.float32), downscale=3))
        matcher = ConsensusMatcher(base, Given(_result(sgbm_d)), sttr_offset="none", sttr_coarser=coarser,
                                   near_disparity_share=share)
        for _ in range(2):
            frame = matcher.match(pair, pair)
            assert matcher.chose_coarser is steps_down
            trusted = frame.confidence > 0
            # The parts the frame was combined from: the first frame's too, after its size was chosen.
            assert matcher.last_parts[0] is (coarser.result if steps_down else base.result)
            assert matcher.last_parts[1].disparity_px is sgbm_d
            rule = np.array(RULES, dtype=object)[frame.rule]
            assert (rule[~quarter] == "sttr").all()
            assert not trusted[quarter].any() and trusted[~quarter].all()
            np.testing.assert_array_equal(frame.disparity_px[quarter], sgbm_d[quarter])
            assert (rule[quarter] == "conflict").all()


def test_the_working_size_choice_counts_the_near_conflicts_each_size_trusts():
    # Every pixel is near (30 - 41.5 px of a frame 24 px wide). SGBM is silent on the left half and
    # 5 px off on the right half. At 1/2 STTR's sizes spread 40 px: rough, so SGBM's half is
    # trusted ("sgbm") and STTR's half is not. At 1/3 the sizes agree and STTR is rippled by
    # +-0.03 px: smooth, so the right half is a conflict, and planar within the near-pixel
    # rule's 0.05 px, which alone trusts it: with it the smaller size gains half the
    # frame and is kept, and its conflicts stay trusted; without it (share 0) the sizes tie.
    ys, xs = np.mgrid[0:16, 0:24].astype(np.float32)
    plane = 30.0 + 0.5 * xs
    ripple = np.where((xs + ys) % 2 == 0, 0.03, -0.03).astype(np.float32)
    residual = plane_fit_residual_px(plane + ripple)
    assert (residual <= 0.05).all()  # planar for the near-pixel rule
    right = xs >= 12
    sgbm_d = np.where(right, plane + np.float32(5.0), np.nan).astype(np.float32)
    pair = np.zeros((16, 24, 3), np.uint8)
    for share, steps_down in ((0.065, True), (0.0, False)):
        base = Counted(_result(plane, spread_px=np.full(plane.shape, 40.0, np.float32), downscale=2))
        coarser = Counted(_result(plane + ripple, spread_px=np.zeros(plane.shape, np.float32), downscale=3))
        matcher = ConsensusMatcher(base, Given(_result(sgbm_d)), sttr_offset="none", sttr_coarser=coarser,
                                   near_disparity_share=share)
        for _ in range(2):
            frame = matcher.match(pair, pair)
            assert matcher.chose_coarser is steps_down
            rule = np.array(RULES, dtype=object)[frame.rule]
            trusted = frame.confidence > 0
            if steps_down:
                assert (rule[right] == "sttr_near_conflict").all() and (rule[~right] == "sttr").all()
                assert trusted.all()
                np.testing.assert_allclose(frame.disparity_px, plane + ripple, atol=1e-6)
            else:
                assert (rule[right] == "sgbm").all() and (rule[~right] == "sttr_rough").all()
                assert trusted[right].all() and not trusted[~right].any()
                np.testing.assert_array_equal(frame.disparity_px[right], sgbm_d[right])


def test_the_near_tissue_disparity_is_a_share_of_the_width():
    assert near_tissue_disparity_px(1280) == pytest.approx(83.2)
    assert near_tissue_disparity_px(640) == pytest.approx(41.6)
    assert near_tissue_disparity_px(640, 0.1) == pytest.approx(64.0)
    assert near_tissue_disparity_px(640, 0.0) == float("inf")
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="share"):
            near_tissue_disparity_px(640, bad)
    with pytest.raises(ValueError, match="near_disparity_share"):
        ConsensusMatcher(None, None, near_disparity_share=1.0)
    with pytest.raises(ValueError, match="near_disparity_roughness_px"):
        ConsensusMatcher(None, None, near_disparity_roughness_px=-0.01)


def _near_conflict_scene(width: int = 100):
    """STTR a plane rising from 2 to 11.9 px across a frame ``width`` px wide, rippled by +-0.1 px
    (residual about 0.1 px: smooth for 0.2, not planar for 0.05) on rows 8 and below; SGBM 5 px
    off everywhere, so every pixel is a conflict."""
    ys, xs = np.mgrid[0:16, 0:width].astype(np.float32)
    sttr_d = (2.0 + 0.1 * xs).astype(np.float32)
    ripple = np.where((xs + ys) % 2 == 0, 0.1, -0.1).astype(np.float32)
    sttr_d[8:] += ripple[8:]
    return xs, ys, sttr_d, (sttr_d + 5.0).astype(np.float32)


def test_conflicts_at_near_pixels_are_trusted_where_sttr_is_planar():
    xs, ys, sttr_d, sgbm_d = _near_conflict_scene()
    residual = plane_fit_residual_px(sttr_d)
    planar = residual <= 0.05
    assert planar[:6].all() and not planar[10:].any()  # what each part is (rows 6 - 9 see both)
    sttr_conf = np.full(sttr_d.shape, 0.6, np.float32)
    spread = np.zeros(sttr_d.shape, np.float32)
    spread[:2] = 10.0  # rows 0 - 1: STTR's sizes disagree there, so it is rough
    consensus = ConsensusMatcher(None, None, sttr_offset="none", near_disparity_share=0.065)
    near = consensus.combine(_result(sttr_d, confidence=sttr_conf, spread_px=spread), _result(sgbm_d),
                             near_disparity=True)
    rough = ys < 2
    wins = planar & (sttr_d >= 6.5) & ~rough  # 6.5 % of 100 px
    assert wins[2:6, 45:].all() and not wins[:, :45].any()
    rule = np.array(RULES, dtype=object)[near.rule]
    assert (rule[rough] == "sgbm").all()  # rough STTR gives way to SGBM, near or not
    assert (rule[wins] == "sttr_near_conflict").all() and (rule[~wins & ~rough] == "conflict").all()
    np.testing.assert_array_equal(near.disparity_px[wins], sttr_d[wins])
    np.testing.assert_array_equal(near.confidence[wins], sttr_conf[wins])
    np.testing.assert_array_equal(near.disparity_px[~wins], sgbm_d[~wins])
    assert (near.confidence[~wins & ~rough] == 0).all() and (near.confidence[rough] == 0.6).all()
    assert "sttr_near_conflict" in TRUSTED_RULES
    # Asked without the rule (combine's diagnostic default), or with a share of 0: untrusted.
    for out in (consensus.combine(_result(sttr_d), _result(sgbm_d)),
                ConsensusMatcher(None, None, sttr_offset="none", near_disparity_share=0).combine(
                    _result(sttr_d), _result(sgbm_d), near_disparity=True)):
        assert (out.rule == RULES.index("conflict")).all() and (out.confidence == 0).all()
    # The share is of the frame's width: on a frame twice as wide, 13 px and beyond are near.
    xs2, _, sttr2, sgbm2 = _near_conflict_scene(200)
    wide = consensus.combine(_result(sttr2), _result(sgbm2), near_disparity=True)
    won = wide.rule == RULES.index("sttr_near_conflict")
    assert won[:6, 110:].all() and not won[:, :110].any()


def _planar_rippled(width: int = 100, amplitude: float = 0.03):
    """STTR a plane from 2 to 11.9 px across ``width`` px, rippled by +-``amplitude`` px."""
    ys, xs = np.mgrid[0:16, 0:width].astype(np.float32)
    return xs, (2.0 + 0.1 * xs + np.where((xs + ys) % 2 == 0, amplitude, -amplitude)).astype(np.float32)


def test_near_conflicts_are_trusted_by_match_at_every_working_size():
    # STTR rippled by +-0.03 px (planar within 0.05 px); SGBM silent left of column 75,
    # 5 px off right of it, where STTR's disparity is beyond 6.5 % of the width: near.
    xs, sttr_d = _planar_rippled()
    residual = plane_fit_residual_px(sttr_d)
    assert residual.max() <= 0.05  # planar for the near-pixel rule
    sgbm_d = np.where(xs >= 75, sttr_d + np.float32(5.0), np.nan).astype(np.float32)
    quarter = xs >= 75
    assert (sttr_d[quarter] >= near_tissue_disparity_px(100)).all()
    pair = np.zeros((16, 100, 3), np.uint8)
    agreeing = np.zeros(sttr_d.shape, np.float32)
    # No smaller size, or one that gains nothing (the size stays): every pair's near conflicts
    # are STTR's, trusted, the first pair's too.
    for coarser in (None, Counted(_result(sttr_d, spread_px=agreeing, downscale=3))):
        still = ConsensusMatcher(Given(_result(sttr_d, spread_px=agreeing, downscale=2)), Given(_result(sgbm_d)),
                                 sttr_offset="none", sttr_coarser=coarser)
        for _ in range(2):
            frame = still.match(pair, pair)
            rule = np.array(RULES, dtype=object)[frame.rule]
            assert (rule[quarter] == "sttr_near_conflict").all() and (rule[~quarter] == "sttr").all()
            assert (frame.confidence > 0).all()
            np.testing.assert_array_equal(frame.disparity_px, sttr_d)
        assert still.chose_coarser is (None if coarser is None else False)
    # Sizes that disagree at the first size (a spread of 40 px: rough) and agree one step smaller:
    # the size steps down. The near-pixel rule still holds there: STTR's value, trusted. With a
    # share of 0 no pixel is near and the conflicts stay SGBM's, untrusted.
    for share, near_wins in ((0.065, True), (0.0, False)):
        stepped = ConsensusMatcher(Given(_result(sttr_d, spread_px=np.full(sttr_d.shape, 40.0, np.float32), downscale=2)),
                                   Given(_result(sgbm_d)), sttr_offset="none", near_disparity_share=share,
                                   sttr_coarser=Given(_result(sttr_d, spread_px=agreeing, downscale=3)))
        for _ in range(2):
            frame = stepped.match(pair, pair)
            assert stepped.chose_coarser is True
            rule = np.array(RULES, dtype=object)[frame.rule]
            assert (rule[quarter] == ("sttr_near_conflict" if near_wins else "conflict")).all()
            assert (rule[~quarter] == "sttr").all()
            np.testing.assert_array_equal(frame.disparity_px[quarter], (sttr_d if near_wins else sgbm_d)[quarter])
            assert ((frame.confidence[quarter] > 0) == near_wins).all()


def test_working_sizes_are_compared_with_the_near_conflict_rule():
    # SGBM silent on columns 0 - 59, 5 px off on 60 - 99 (near, as is every column from 45 on:
    # 6.5 % of 100 px; SGBM's silence decides 45 - 59). The first size is planar there
    # and rough on 40 - 59; the smaller one is smooth on 40 - 59 and rippled by +-0.1 px on the
    # near part (smooth, not planar for 0.05). Counting the near rule, which every size gets, the
    # first size trusts 80 % against the smaller one's 60 % and stays; without it the smaller size
    # would seem to gain (60 % against 40 %).
    xs, plane = _planar_rippled(amplitude=0.0)
    _, rippled = _planar_rippled(amplitude=0.1)
    near = xs >= 60
    sgbm_d = np.where(near, plane + np.float32(5.0), np.nan).astype(np.float32)
    first_spread = np.where((xs >= 40) & ~near, 40.0, 0.0).astype(np.float32)
    first = Given(_result(plane, spread_px=first_spread, downscale=2))
    smaller = Given(_result(np.where(near, rippled, plane).astype(np.float32), spread_px=np.zeros_like(plane),
                            downscale=3))
    matcher = ConsensusMatcher(first, Given(_result(sgbm_d)), sttr_offset="none", sttr_coarser=smaller)
    pair = np.zeros((16, 100, 3), np.uint8)
    frame = matcher.match(pair, pair)
    assert matcher.chose_coarser is False
    rule = np.array(RULES, dtype=object)[frame.rule]
    assert (rule[:, 64:] == "sttr_near_conflict").all() and (rule[:, :36] == "sttr").all()
    assert (rule[:, 44:56] == "sttr_rough").all()
    np.testing.assert_array_equal(frame.confidence[:, 64:] > 0, True)


def test_the_downscaled_spread_limit_decides_whether_the_working_size_steps_down():
    # At 1/2 the sizes spread 8 px of the pair, 4 px at STTR's working size: within the downscaled
    # limit (6 px) the first size is trusted everywhere and stays; with a 2 px limit it is rough
    # everywhere and 1/3, whose sizes agree, is kept.
    pair = np.zeros((16, 24, 3), np.uint8)
    stays, _, _, _ = _choice(base_spread=8.0)
    stays.match(pair, pair)
    # (No pixel near: on a frame 24 px wide each would be, and there the sizes may spread 6 px.)
    steps, _, _, _ = _choice(base_spread=8.0, max_spread_downscaled_px=2.0, near_disparity_share=0)
    steps.match(pair, pair)
    assert stays.chose_coarser is False and steps.chose_coarser is True


def test_a_pair_matched_at_its_own_size_never_tries_a_smaller_one():
    matcher, base, coarser, plane = _choice(base_spread=10.0, base_downscale=1)
    pair = np.zeros((16, 24, 3), np.uint8)
    matcher.match(pair, pair)
    matcher.match(pair, pair)
    assert matcher.chose_coarser is None and coarser.calls == 0 and base.calls == 2


def test_the_coarser_multi_scale_matcher_is_one_working_size_smaller_where_pairs_are_downscaled():
    sizes = MultiScaleMatcher(Given(_result(np.zeros((2, 2)))), scales=(1.0, 0.5), max_width_px=1024)
    assert (sizes.scale_factor(1280, 1024), sizes.coarser().scale_factor(1280, 1024)) == (2, 3)
    assert sizes.coarser().sizes(1280, 1024) == [(427, 341), (213, 171)]
    assert (sizes.scale_factor(800, 600), sizes.coarser().scale_factor(800, 600)) == (1, 1)
    assert sizes.coarser().describe()["coarser_by"] == 1 and "coarser_by" not in sizes.describe()
