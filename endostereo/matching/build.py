"""``build_matcher``: the one place a matcher is put together from its settings (reconstruct,
evaluate, adaptation and the benchmarks all call it).

The parts, each a matcher of its own:

* ``sgbm``: :class:`SgbmMatcher` over the disparity window it is given, pairs wider than
  ``sgbm_width_px`` matched at 1/k of their size (by default beside STTR only, at its working size);
* ``sttr``: ``EdgeRefinedMatcher(MultiScaleMatcher(SttrMatcher(network), sttr_scales,
  sttr_max_width), RefineConfig(iterations=sttr_refine))``: the network at each size, their
  per-pixel median, its depth edges refined;
* ``sttr+sgbm``: ``ConsensusMatcher(sttr, sgbm)`` of the two above, with ``sttr`` one and two
  (``COARSER_STEPS``) working sizes smaller beside it where ``sttr_working_size`` is "auto".

Around whichever of the three is built, ``SubpixelMatcher(matcher, subpixel_rounds)`` where the
rounds are more than 0 (by default 3 around ``sttr`` and ``sttr+sgbm``, none around ``sgbm``):
the disparity's slowly varying error corrected from the images.
"""
from __future__ import annotations

from typing import Callable

from endostereo.matching.consensus import COARSER_STEPS, ConsensusMatcher
from endostereo.matching.multiscale import MultiScaleMatcher
from endostereo.matching.refine import EdgeRefinedMatcher, RefineConfig
from endostereo.matching.result import Matcher
from endostereo.matching.settings import MatchingSettings
from endostereo.matching.sgbm import SgbmMatcher
from endostereo.matching.sttr import SttrMatcher, torch_device
from endostereo.matching.subpixel import SubpixelMatcher


def build_matcher(settings: MatchingSettings, sgbm_disparities_px: tuple[float, float],
                  image_width: int | None = None, device: str = "auto", network=None,
                  wrap: Callable[[Matcher], Matcher] | None = None) -> Matcher:
    """The matcher ``settings`` name.

    Args:
        settings: the matching group (checked first: :meth:`MatchingSettings.validate`).
        sgbm_disparities_px: (smallest, largest) disparity SGBM searches, px (reconstruct takes
            them from the calibration and the depth range, evaluate from ``--max-disparity`` or,
            for the consensus, half the pair's width).
        image_width: the pair's width, px: SGBM searches at most half of it (None: no cap).
        device: where STTR runs ("auto": CUDA when present).
        network: an STTR module to use instead of loading ``settings.model`` (e.g. adapted weights).
        wrap: applied to SGBM and to the multi-scale STTR before the refinement and before the
            consensus combines them, so a benchmark that caches their answers through it reuses
            them across refinement and consensus settings.
    Raises:
        InputError: a setting no run can use, or the STTR weights are missing or not a checkpoint
            (before any frame is matched).
    """
    settings.validate()
    wrap = wrap or (lambda matcher: matcher)

    def sgbm() -> Matcher:
        return wrap(SgbmMatcher.for_disparity_range(*sgbm_disparities_px, image_width=image_width,
                                                    block_size=settings.sgbm_block_size,
                                                    max_width_px=settings.sgbm_width_px))

    matcher = _build(settings, sgbm, wrap, device, network)
    rounds = settings.subpixel_steps
    return SubpixelMatcher(matcher, rounds) if rounds else matcher


def _build(settings: MatchingSettings, sgbm: Callable[[], Matcher], wrap: Callable[[Matcher], Matcher], device: str,
           network) -> Matcher:
    if settings.matcher == "sgbm":
        return sgbm()
    if network is None:
        from endostereo import sttr

        network = sttr.load(settings.model, device=torch_device(device))
    sizes = MultiScaleMatcher(SttrMatcher(network, stride=settings.stride, mode=settings.mode),
                              scales=settings.sttr_scales, max_width_px=settings.sttr_max_width)
    stm = EdgeRefinedMatcher(wrap(sizes), RefineConfig(iterations=settings.refine_rounds))
    if settings.matcher == "sttr":
        return stm
    coarser = []
    if settings.sttr_working_size == "auto":
        smaller = sizes
        for _ in range(COARSER_STEPS):
            smaller = smaller.coarser()
            coarser.append(EdgeRefinedMatcher(wrap(smaller), RefineConfig(iterations=settings.refine_rounds)))
    return ConsensusMatcher(stm, sgbm(), sttr_coarser=coarser, **settings.consensus_parameters())
