"""Stereo matchers behind one protocol, so the pipeline, evaluation and benchmarks never care which.

A matcher takes a rectified pair (H x W x 3 uint8 RGB) and returns, for the rectified left view,
disparity in px, an occlusion probability and a confidence, all H x W float32
(:class:`MatchResult`). Matchers compose; :func:`build_matcher` puts them together from
:class:`MatchingSettings`:

* :class:`SgbmMatcher`: OpenCV's semi-global block matching with a left-right check.
* :class:`SttrMatcher`: the STTR network at the pair's own size.
* :class:`MultiScaleMatcher`: a matcher at several sizes of the pair, the per-pixel median.
* :class:`EdgeRefinedMatcher`: a matcher's disparity refined near its depth edges.
* :class:`ConsensusMatcher`: STTR cross-checked by SGBM, the default of ``reconstruct``.
* :class:`SubpixelMatcher`: a matcher's disparity with its slowly varying error corrected from the
  images (around the consensus and STTR by default).
"""
from endostereo.matching.build import build_matcher
from endostereo.matching.consensus import ConsensusMatcher
from endostereo.matching.roughness import plane_fit_residual_px
from endostereo.matching.multiscale import DEFAULT_SCALES, MultiScaleMatcher, check_scales
from endostereo.matching.refine import DEFAULT_REFINE_ITERATIONS, EdgeRefinedMatcher, RefineConfig
from endostereo.matching.result import Matcher, MatchResult
from endostereo.matching.settings import DEFAULT_STTR_MAX_WIDTH_PX, MATCHERS, MatchingSettings
from endostereo.matching.sgbm import SgbmMatcher
from endostereo.matching.sttr import SttrMatcher, torch_device
from endostereo.matching.subpixel import SubpixelMatcher

__all__ = ["DEFAULT_REFINE_ITERATIONS", "DEFAULT_SCALES", "DEFAULT_STTR_MAX_WIDTH_PX", "MATCHERS", "ConsensusMatcher",
           "EdgeRefinedMatcher", "MatchResult", "Matcher", "MatchingSettings", "MultiScaleMatcher", "RefineConfig",
           "SgbmMatcher", "SttrMatcher", "SubpixelMatcher", "build_matcher", "check_scales", "plane_fit_residual_px", "torch_device"]
