"""Stereo matchers behind one protocol, so the pipeline, evaluation and benchmarks never care which.

A matcher takes a rectified pair (H x W x 3 uint8 RGB) and returns, for the rectified left view,
disparity in px, an occlusion probability and a confidence, all H x W float32
(:class:`MatchResult`).

* :class:`SgbmMatcher`: OpenCV's semi-global block matching with a left-right check.
* :class:`SttrMatcher`: the STTR network.
* :class:`ConsensusMatcher`: STTR cross-checked by SGBM, the default of ``reconstruct``.
"""
from endostereo.matching.consensus import ConsensusMatcher, plane_fit_residual_px
from endostereo.matching.result import Matcher, MatchResult, describe_matcher
from endostereo.matching.sgbm import SgbmMatcher
from endostereo.matching.sttr import SttrMatcher, torch_device

__all__ = ["ConsensusMatcher", "MatchResult", "Matcher", "SgbmMatcher", "SttrMatcher", "describe_matcher",
           "plane_fit_residual_px", "torch_device"]
