"""The photometric sub-pixel correction (endostereo/matching/subpixel.py) on views with exact truth."""
from __future__ import annotations

import numpy as np
import pytest

from endostereo.errors import InputError
from endostereo.matching import MatchResult, MatchingSettings, build_matcher
from endostereo.matching.subpixel import SubpixelMatcher, correct_result, radii_px, subpixel_correction_px

from tests.test_matching_consensus import Given

H, W = 96, 320
D0, SLOPE = 12.0, 0.02  # a slanted wall: 12 - 18.4 px across the frame


def _texture(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A smooth texture defined at every real (u, v), so both views are sampled exactly: a sum of
    sinusoids below a third of the sampling rate, values 0 - 1."""
    rng = np.random.default_rng(4)
    out = np.zeros(np.broadcast(u, v).shape, np.float64)
    for _ in range(12):
        fu, fv = rng.uniform(0.05, 0.9, 2) * rng.choice([-1, 1], 2)
        out += np.sin(fu * u + fv * v + rng.uniform(0, 2 * np.pi))
    return 0.5 + out / (2 * np.abs(out).max())


def _wall(gain: float = 1.0, offset: float = 0.0):
    """(left, right) uint8 RGB views of the wall, the right one with ``gain`` and ``offset`` (0 - 255
    units), and the true H x W disparity."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = D0 + SLOPE * xs
    # Right pixel x' sees the wall point of left column x with x - d(x) = x': x = (x' + D0) / (1 - SLOPE).
    left = 255 * _texture(xs, ys)
    right = np.clip(gain * 255 * _texture((xs + D0) / (1 - SLOPE), ys) + offset, 0, 255)
    rgb = lambda grey: np.repeat(np.round(grey).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    return rgb(left), rgb(right), truth.astype(np.float32)


def _interior(margin: int) -> tuple[slice, slice]:
    return slice(margin, H - margin), slice(margin + int(D0 + SLOPE * W) + 1, W - margin)


def test_a_bias_of_the_disparity_is_removed():
    left, right, truth = _wall()
    fit_r, smooth_r = radii_px(W)
    inner = _interior(fit_r + smooth_r)
    valid = np.ones(truth.shape, bool)
    for bias in (0.4, -0.3):
        corrected = truth + bias + subpixel_correction_px(left, right, truth + bias, valid)
        error = np.abs(corrected - truth)[inner]
        # uint8 views, remap's 1/32 px interpolation grid and three rounds leave about 0.005 px
        # (median) and 0.012 px (p90); two rounds leave 0.02 px.
        assert np.median(error) < 0.012 and np.percentile(error, 90) < 0.025, (bias, np.median(error))


def test_the_views_may_differ_in_gain_and_offset():
    left, right, truth = _wall(gain=0.7, offset=25.0)
    inner = _interior(sum(radii_px(W)))
    corrected = truth + 0.4 + subpixel_correction_px(left, right, truth + 0.4, np.ones(truth.shape, bool))
    assert np.median(np.abs(corrected - truth)[inner]) < 0.05


def test_the_disparity_keeps_its_pixel_to_pixel_detail():
    # A bias of 0.4 px plus a +-0.2 px checkerboard: the correction is smooth, so the checkerboard
    # stays in the result, and the bias goes.
    left, right, truth = _wall()
    ys, xs = np.mgrid[0:H, 0:W]
    checker = np.where((xs + ys) % 2 == 0, 0.2, -0.2).astype(np.float32)
    given = truth + 0.4 + checker
    correction = subpixel_correction_px(left, right, given, np.ones(truth.shape, bool))
    inner = _interior(sum(radii_px(W)))
    assert np.abs(np.diff(correction, axis=1))[inner].max() < 0.01
    residual = (given + correction - truth)[inner]
    assert abs(float(np.median(residual - checker[inner]))) < 0.05


def test_only_valid_pixels_enter_the_fit_and_the_average():
    left, right, truth = _wall()
    valid = np.zeros(truth.shape, bool)
    valid[:, W // 2:] = True
    given = truth + 0.3
    garbage = np.where(valid, given, given + 5.0).astype(np.float32)  # invalid pixels 5 px off
    a = subpixel_correction_px(left, right, given, valid)
    b = subpixel_correction_px(left, right, garbage, valid)
    np.testing.assert_array_equal(a, b)
    # Where no valid pixel lies within the smoothing radius the correction is 0.
    fit_r, smooth_r = radii_px(W)
    assert (a[:, :W // 2 - smooth_r - 1] == 0).all()
    # Beside the boundary, where the windows hold invalid pixels too, the valid ones are corrected
    # as well as far from it: only valid pixels enter the fit and the average.
    rows = slice(fit_r + smooth_r, H - fit_r - smooth_r)
    band = (given + a - truth)[rows, W // 2:W // 2 + fit_r + smooth_r]
    assert np.abs(band).max() < 0.03
    # A NaN hole among the valid pixels stays out of the fit: the pixels around it are corrected.
    holed = given.copy()
    holed[40:50, 200:210] = np.nan
    c = subpixel_correction_px(left, right, holed, np.ones(truth.shape, bool))
    assert np.isfinite(c).all()
    assert np.abs((holed + c - truth)[30:60, 180:230][np.isfinite(holed[30:60, 180:230])]).max() < 0.03


def test_no_valid_pixel_or_no_round_changes_nothing_and_bad_inputs_are_named():
    left, right, truth = _wall()
    assert (subpixel_correction_px(left, right, truth + 0.3, np.zeros(truth.shape, bool)) == 0).all()
    assert (subpixel_correction_px(left, right, truth + 0.3, np.ones(truth.shape, bool), rounds=0) == 0).all()
    result = MatchResult(truth, np.zeros_like(truth), np.ones_like(truth))
    assert correct_result(left, right, result, rounds=0) is result
    with pytest.raises(ValueError, match="valid has shape"):
        subpixel_correction_px(left, right, truth, np.ones((H, W - 1), bool))
    with pytest.raises(ValueError, match="left image is"):
        subpixel_correction_px(left[:, 1:], right, truth, np.ones(truth.shape, bool))
    with pytest.raises(ValueError, match="rounds"):
        SubpixelMatcher(None, rounds=-1)


def test_the_matcher_corrects_the_trusted_pixels_fit_and_keeps_every_other_field():
    left, right, truth = _wall()
    confidence = np.ones_like(truth)
    confidence[:, : W // 2] = 0  # untrusted: out of the fit (their disparity is 5 px off)
    occlusion = np.zeros_like(truth)
    given = np.where(confidence > 0, truth + 0.4, truth + 5.0).astype(np.float32)
    rule = np.ones(truth.shape, np.uint8)
    spread, candidates = np.zeros_like(truth), (truth + 1.0,)
    result = MatchResult(given, occlusion, confidence, spread_px=spread, candidates_px=candidates, downscale=2,
                         sttr_offset_px=0.25, rule=rule)
    out = SubpixelMatcher(Given(result)).match(left, right)
    assert out.occlusion_prob is occlusion and out.confidence is confidence and out.rule is rule
    assert out.sttr_offset_px == 0.25 and out.spread_px is spread and out.candidates_px is candidates
    assert out.downscale == 2
    inner = _interior(sum(radii_px(W)))
    right_half = (inner[0], slice(W // 2 + sum(radii_px(W)), inner[1].stop))
    assert np.median(np.abs(out.disparity_px - truth)[right_half]) < 0.03
    matcher = SubpixelMatcher(Given(result), rounds=2)
    assert matcher.describe() == {"name": "given", "subpixel_rounds": 2} and matcher.name == "given"


def test_the_setting_wraps_the_matcher_build_matcher_makes():
    plain = build_matcher(MatchingSettings(matcher="sgbm"), (0, 64))
    corrected = build_matcher(MatchingSettings(matcher="sgbm", subpixel_rounds=2), (0, 64))
    assert not isinstance(plain, SubpixelMatcher)
    assert isinstance(corrected, SubpixelMatcher) and corrected.rounds == 2
    assert corrected.describe()["subpixel_rounds"] == 2
    assert "subpixel_rounds" not in MatchingSettings(matcher="sgbm").relevant()
    assert MatchingSettings(matcher="sgbm", subpixel_rounds=2).relevant()["subpixel_rounds"] == 2
    # Without the correction a run keeps the fingerprint it had before the setting existed.
    assert "subpixel_rounds" not in MatchingSettings(subpixel_rounds=0).relevant()
    assert MatchingSettings().relevant()["subpixel_rounds"] == 3
    assert MatchingSettings(matcher="sgbm", subpixel_rounds=2).unused() == []  # every matcher uses it
    for bad in (-1, 2.5, True, "3"):
        with pytest.raises(InputError, match="--subpixel-rounds"):
            MatchingSettings(subpixel_rounds=bad).validate()
