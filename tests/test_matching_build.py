"""``build_matcher`` composes the matching parts, each settings' matcher exactly as if wired by hand,
and the package composes them without probing what a matcher has."""
from __future__ import annotations

import dataclasses
import re

import cv2
import numpy as np
import pytest

from endostereo.errors import InputError
from endostereo.matching import (
    ConsensusMatcher, EdgeRefinedMatcher, Matcher, MatchingSettings, MultiScaleMatcher, SgbmMatcher, SttrMatcher,
    build_matcher,
)
from endostereo.matching.refine import RefineConfig
from endostereo.matching.subpixel import SubpixelMatcher

from tests.conftest import REPO
from tests.test_matching import square_scene, sttr_tiny

WINDOW_PX = (2.0, 40.0)  # SGBM's disparity window in these tests


def _pair(w: int = 256, h: int = 192):
    left, right, _, _ = square_scene()
    return cv2.resize(left, (w, h)), cv2.resize(right, (w, h))


def _by_hand(network, settings: MatchingSettings, image_width: int):
    """The parts the docs name, put together here without build_matcher."""
    # The documented SGBM width: STTR's 1024 px beside STTR, full size alone.
    width = settings.sgbm_max_width if settings.sgbm_max_width is not None else {"sttr+sgbm": 1024}.get(settings.matcher, 0)
    sgbm = SgbmMatcher.for_disparity_range(*WINDOW_PX, image_width=image_width, block_size=settings.sgbm_block_size,
                                           max_width_px=width)
    # The documented defaults: one round beside SGBM, three for STTR alone.
    rounds = RefineConfig(iterations=settings.sttr_refine if settings.sttr_refine is not None
                          else {"sttr+sgbm": 1}.get(settings.matcher, 3))

    def sttr_at(coarser_by: int) -> EdgeRefinedMatcher:
        return EdgeRefinedMatcher(MultiScaleMatcher(SttrMatcher(network, stride=settings.stride, mode=settings.mode),
                                                    scales=settings.sttr_scales, max_width_px=settings.sttr_max_width,
                                                    coarser_by=coarser_by), rounds)

    coarser = (sttr_at(1), sttr_at(2)) if settings.sttr_working_size == "auto" else None
    matcher = {"sgbm": sgbm, "sttr": sttr_at(0), "sttr+sgbm": ConsensusMatcher(
        sttr_at(0), sgbm, agreement_px=settings.agreement_px, max_roughness_px=settings.max_roughness_px,
        max_spread_px=settings.max_spread_px, max_spread_downscaled_px=settings.max_spread_downscaled_px,
        max_spread_near_px=settings.max_spread_near_px, agreed=settings.agreed,
        sgbm_window=settings.sgbm_window, sttr_offset=settings.sttr_offset, sttr_coarser=coarser,
        near_disparity_share=settings.near_disparity_share,
        near_disparity_roughness_px=settings.near_disparity_roughness_px)}[settings.matcher]
    # The documented sub-pixel step: three rounds around STTR and the consensus, none for SGBM alone.
    steps = settings.subpixel_rounds if settings.subpixel_rounds is not None else \
        {"sgbm": 0}.get(settings.matcher, 3)
    return SubpixelMatcher(matcher, steps) if steps else matcher


def _assert_same(a, b) -> None:
    for name in ("disparity_px", "occlusion_prob", "confidence"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    assert a.downscale == b.downscale
    assert (a.spread_px is None) == (b.spread_px is None)
    if a.spread_px is not None:
        assert np.array_equal(a.spread_px, b.spread_px, equal_nan=True)


@pytest.mark.parametrize("settings", [
    MatchingSettings(),  # the default: the consensus, three sizes, refined
    MatchingSettings(matcher="sttr"),
    MatchingSettings(matcher="sgbm"),
    MatchingSettings(sttr_max_width=200, sgbm_max_width=200, sttr_refine=1, agreement_px=1.0),  # both at half size
    MatchingSettings(matcher="sttr", sttr_scales=(1.0,), sttr_refine=0, subpixel_rounds=0),  # the network alone
    MatchingSettings(sgbm_block_size=9),
    MatchingSettings(subpixel_rounds=0),  # the consensus without the sub-pixel step
    MatchingSettings(matcher="sgbm", subpixel_rounds=2),
], ids=["default", "sttr", "sgbm", "half-size", "network-alone", "sgbm-block-9", "no-subpixel", "sgbm-subpixel"])
def test_built_matcher_is_the_parts_wired_by_hand_bit_for_bit(settings):
    left, right = _pair(320, 256) if settings.sttr_max_width == 200 else _pair()
    network = sttr_tiny()
    built = build_matcher(settings, WINDOW_PX, image_width=left.shape[1], network=network)
    hand = _by_hand(network, settings, left.shape[1])
    assert type(built) is type(hand) and isinstance(built, Matcher)
    assert built.name == settings.matcher
    assert built.describe() == hand.describe()
    got, expected = built.match(left, right), hand.match(left, right)
    _assert_same(got, expected)
    if settings.sttr_max_width == 200:
        consensus = built.inner
        assert consensus.sttr.match(left, right).downscale == 2 == consensus.sgbm.match(left, right).downscale


def test_the_default_matcher_describes_each_part():
    network = sttr_tiny()
    corrected = build_matcher(MatchingSettings(), WINDOW_PX, image_width=256, network=network)
    assert isinstance(corrected, SubpixelMatcher) and corrected.rounds == 3
    built = corrected.inner
    assert isinstance(built, ConsensusMatcher)
    assert isinstance(built.sttr, EdgeRefinedMatcher) and isinstance(built.sttr.inner, MultiScaleMatcher)
    assert isinstance(built.sttr.inner.inner, SttrMatcher) and built.sttr.inner.inner.model is network
    described = corrected.describe()
    assert described["name"] == "sttr+sgbm" and described["sgbm"]["name"] == "sgbm"
    assert described["subpixel_rounds"] == 3
    sttr = described["sttr"]
    assert (sttr["name"], sttr["stride"], sttr["mode"], sttr["max_width_px"], sttr["scales"], sttr["refine_iterations"]) \
        == ("sttr", 3, "exact", 1024, [1.0, 0.75, 0.5], 1)
    assert sttr["config"]["channel_dim"] == 16 and sttr["device"] == "cpu"


class Tagged:
    """A wrapper that marks what build_matcher wrapped."""

    def __init__(self, inner: Matcher) -> None:
        self.inner, self.name = inner, inner.name

    def describe(self) -> dict:
        return self.inner.describe()

    def within(self, smallest_px: float, largest_px: float) -> "Tagged":
        return Tagged(self.inner.within(smallest_px, largest_px))

    def match(self, left_rect, right_rect):
        return self.inner.match(left_rect, right_rect)


def test_wrap_applies_to_sgbm_and_to_the_multi_scale_sttr_before_its_refinement():
    network = sttr_tiny()
    built = build_matcher(MatchingSettings(), WINDOW_PX, network=network, wrap=Tagged).inner  # the consensus
    assert isinstance(built.sgbm, Tagged) and isinstance(built.sgbm.inner, SgbmMatcher)
    assert isinstance(built.sttr, EdgeRefinedMatcher)  # the refinement runs on the wrapped answers
    assert isinstance(built.sttr.inner, Tagged) and isinstance(built.sttr.inner.inner, MultiScaleMatcher)
    assert isinstance(build_matcher(MatchingSettings(matcher="sgbm"), WINDOW_PX, wrap=Tagged), Tagged)
    alone = build_matcher(MatchingSettings(matcher="sttr"), WINDOW_PX, network=network, wrap=Tagged).inner
    assert isinstance(alone, EdgeRefinedMatcher) and isinstance(alone.inner, Tagged)


def test_sgbm_searches_the_window_it_is_given_at_most_half_the_width():
    # evaluate's window for --max-disparity 128 and 100: SGBM over 0 .. 127 and 0 .. 111.
    for largest, count in ((127, 128), (111, 112)):
        built = build_matcher(MatchingSettings(matcher="sgbm"), (0, largest))
        assert built.describe() == SgbmMatcher(num_disparities=count, block_size=5).describe()
    capped = build_matcher(MatchingSettings(matcher="sgbm"), (0, 300), image_width=160)
    assert capped.min_disparity_px == 0 and capped.num_disparities == 80


def test_the_near_disparity_rule_reaches_the_consensus():
    built = build_matcher(MatchingSettings(near_disparity_share=0.1, near_disparity_roughness_px=0.02), WINDOW_PX,
                          network=sttr_tiny()).inner
    assert (built.near_disparity_share, built.near_disparity_roughness_px) == (0.1, 0.02)
    assert built.describe()["near_disparity_share"] == 0.1 and built.describe()["near_disparity_roughness_px"] == 0.02
    default = build_matcher(MatchingSettings(), WINDOW_PX, network=sttr_tiny()).inner
    assert (default.near_disparity_share, default.near_disparity_roughness_px) == (0.065, 0.05)


def test_the_downscaled_spread_limit_reaches_the_consensus():
    built = build_matcher(MatchingSettings(max_spread_downscaled_px=3.5), WINDOW_PX, network=sttr_tiny()).inner
    assert built.max_spread_downscaled_px == 3.5 and built.describe()["max_spread_downscaled_px"] == 3.5
    assert built.max_spread_px == 2.0
    assert build_matcher(MatchingSettings(), WINDOW_PX, network=sttr_tiny()).inner.max_spread_downscaled_px == 6.0


def test_the_near_spread_limit_reaches_the_consensus():
    built = build_matcher(MatchingSettings(max_spread_near_px=4.5), WINDOW_PX, network=sttr_tiny()).inner
    assert built.max_spread_near_px == 4.5 and built.describe()["max_spread_near_px"] == 4.5
    assert build_matcher(MatchingSettings(), WINDOW_PX, network=sttr_tiny()).inner.max_spread_near_px == 6.0


def test_settings_no_run_can_use_fail_before_any_weights_load():
    for bad, flag in ((MatchingSettings(matcher="sift"), "--matcher"), (MatchingSettings(stride=0), "--stride"),
                      (MatchingSettings(sttr_refine=-1), "--sttr-refine")):
        with pytest.raises(InputError, match=flag):
            build_matcher(bad, WINDOW_PX, network=sttr_tiny())
    with pytest.raises(InputError, match="does not exist"):
        build_matcher(dataclasses.replace(MatchingSettings(), model="/nonexistent/weights.pt"), WINDOW_PX, device="cpu")


def test_no_part_of_the_matching_package_probes_for_attributes():
    package = REPO / "endostereo" / "matching"
    probing = [f"{path.name}:{n}" for path in sorted(package.rglob("*.py"))
               for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
               if re.search(r"\bhasattr\(|\bgetattr\([^)]*,[^)]*,", line)]
    assert probing == [], "a matcher's parts call the Matcher protocol and read MatchResult fields, never probe"


def test_sgbm_block_size_reaches_sgbm_and_the_fingerprint_of_the_runs_that_use_it():
    left, right = _pair()
    small, large = (build_matcher(MatchingSettings(matcher="sgbm", sgbm_block_size=b), WINDOW_PX) for b in (3, 11))
    assert small.describe()["block_size"] == 3 and large.describe()["block_size"] == 11
    a, b = small.match(left, right).disparity_px, large.match(left, right).disparity_px
    assert np.count_nonzero(~np.isclose(a, b, equal_nan=True)) > 0.01 * a.size  # a different window matches otherwise
    assert MatchingSettings(matcher="sgbm", sgbm_block_size=7).relevant()["sgbm_block_size"] == 7
    assert MatchingSettings(sgbm_block_size=7).relevant()["sgbm_block_size"] == 7
    assert "sgbm_block_size" not in MatchingSettings(matcher="sttr").relevant()
    for bad in (4, 0, -3):
        with pytest.raises(InputError, match="--sgbm-block-size must be an odd number of px"):
            MatchingSettings(sgbm_block_size=bad).validate()


def test_the_default_parts_get_the_windows_and_sizes_the_settings_name():
    """Independent of the wiring above: the numbers each part must end up with."""
    built = build_matcher(MatchingSettings(), (10.2, 99.6), image_width=640, network=sttr_tiny()).inner
    sgbm = built.sgbm
    assert (sgbm.min_disparity_px, sgbm.num_disparities) == (10, 96)  # 10 .. 100 rounded up to 16s
    assert built.sttr.inner.scales == (1.0, 0.75, 0.5) and built.sttr.inner.max_width_px == 1024
    assert built.sttr.config.iterations == 1 and built.sttr.inner.inner.stride == 3  # one round beside SGBM
    alone = build_matcher(MatchingSettings(matcher="sttr"), (10.2, 99.6), image_width=640, network=sttr_tiny()).inner
    assert alone.config.iterations == 3
    assert (built.agreement_px, built.agreed, built.sgbm_window) == (2.0, "local", "sttr")
    capped = build_matcher(MatchingSettings(matcher="sgbm"), (0, 999), image_width=640)
    assert capped.num_disparities == 320  # at most half the width
