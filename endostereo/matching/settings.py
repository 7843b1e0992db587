"""``MatchingSettings``: which matcher a run builds and how (flags of the "matching" group)."""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass

from endostereo.matching.consensus import (
    AGREED_VALUES, DEFAULT_AGREED, DEFAULT_AGREEMENT_PX, DEFAULT_MAX_ROUGHNESS_PX, DEFAULT_MAX_SPREAD_DOWNSCALED_PX,
    DEFAULT_MAX_SPREAD_NEAR_PX, DEFAULT_MAX_SPREAD_PX,
    DEFAULT_NEAR_DISPARITY_ROUGHNESS_PX, DEFAULT_NEAR_DISPARITY_SHARE,
    DEFAULT_SGBM_WINDOW, DEFAULT_STTR_OFFSET, DEFAULT_STTR_WORKING_SIZE,
    SGBM_WINDOWS, STTR_OFFSETS, STTR_WORKING_SIZES,
)
from endostereo.matching.multiscale import DEFAULT_SCALES, check_scales
from endostereo.matching.refine import DEFAULT_REFINE_ITERATIONS
from endostereo.matching.subpixel import DEFAULT_SUBPIXEL_ROUNDS
from endostereo.options import flag_of, option, require

#: The default first: STTR cross-checked by SGBM (:mod:`endostereo.matching.consensus`), then each alone.
MATCHERS = ("sttr+sgbm", "sttr", "sgbm")
#: STTR matches pairs wider than this at 1/k of their size: the shipped weights, trained on crops
#: up to 512 px wide, lose most of a 1280 x 1024 recording at full size (docs/reconstruct.md,
#: "Decisions").
DEFAULT_STTR_MAX_WIDTH_PX = 1024


def _scales_arg(text: str) -> tuple[float, ...]:
    try:
        return check_scales(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _rounds_arg(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of rounds (0: none), got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"rounds must be >= 0 (0: none), got {value}")
    return value


#: Refinement rounds of ``sttr+sgbm`` by default: more rounds barely change its mesh, SGBM's answer
#: standing at most of the edges they would move (docs/reconstruct.md, "Decisions").
CONSENSUS_REFINE_ROUNDS = 1


#: The fields of each part (:func:`endostereo.matching.build_matcher`).
_STTR_FIELDS = ("model", "stride", "mode", "sttr_max_width", "sttr_scales", "sttr_refine")
_SGBM_FIELDS = ("sgbm_block_size", "sgbm_max_width")
_CONSENSUS_FIELDS = ("agreement_px", "agreed", "sttr_offset", "sttr_working_size", "max_roughness_px", "max_spread_px",
                     "max_spread_downscaled_px", "max_spread_near_px",
                     "near_disparity_share", "near_disparity_roughness_px",
                     "sgbm_window")


@dataclass(frozen=True)
class MatchingSettings:
    """Which matcher to build (:func:`endostereo.matching.build_matcher`) and its parameters.

    The STTR fields apply wherever the matcher runs STTR, the consensus fields to ``sttr+sgbm``
    alone; :meth:`relevant` names the ones a given matcher uses.
    """

    matcher: str = option(
        "sttr+sgbm", "--matcher", choices=MATCHERS,
        help="stereo matcher: sttr+sgbm (STTR cross-checked by SGBM, per pixel the more trustworthy answer), "
             "sttr (STTR alone, the densest) or sgbm (OpenCV's SGBM alone, the fastest, no weights)")
    model: str = option("default", "--model", metavar="default|FILE", show_default=False,
                        help="STTR weights: default (the shipped ones, the default) or a checkpoint file (ours or the "
                             "published STTR's)")
    stride: int = option(3, "--stride", type=int, metavar="N",
                         help="STTR attention stride; larger is faster and coarser")
    mode: str = option("exact", "--mode", choices=("exact", "fast"),
                       help="exact: float32; fast: bfloat16 matrix products (STTR only)")
    sttr_max_width: int = option(
        DEFAULT_STTR_MAX_WIDTH_PX, "--sttr-max-width", type=int, metavar="PX",
        help="match wider pairs with STTR at 1/k of their size (the smallest whole k that brings them within PX), "
             "its outputs resized back; 0: always at full size")
    sttr_scales: tuple[float, ...] = option(
        DEFAULT_SCALES, "--sttr-scales", type=_scales_arg, metavar="F,F,...",
        help="match with STTR at these fractions of that working size and keep the per-pixel median of the "
             "answers, which drops most errors one size makes alone; 1: the working size alone, as the paper "
             "scores the network (docs/sttr.md, \"Multi-scale matching\")")
    sttr_refine: int | None = option(
        None, "--sttr-refine", type=_rounds_arg, metavar="N", show_default=False,
        help="refine STTR's disparity near its depth edges for N rounds: a pixel there may take a neighbour's or "
             "another size's disparity where the images match better with it (guided-filter matching cost), "
             f"moving an edge by up to 3 px; 0: none (default {DEFAULT_REFINE_ITERATIONS} with --matcher sttr, "
             f"{CONSENSUS_REFINE_ROUNDS} with sttr+sgbm, whose SGBM answers where more rounds would help: "
             "docs/sttr.md, \"Refinement near depth edges\")")
    sgbm_block_size: int = option(
        5, "--sgbm-block-size", type=int, metavar="PX",
        help="SGBM's matching window, px (odd): larger is smoother and fattens depth edges more, smaller "
             "follows fine structure and is noisier")
    sgbm_max_width: int | None = option(
        None, "--sgbm-max-width", type=int, metavar="PX", show_default=False,
        help="match wider pairs with SGBM at 1/k of their size (the smallest whole k that brings them within PX), "
             "its outputs resized back; 0: always at full size (default: with sttr+sgbm --sttr-max-width's, so SGBM "
             "matches at STTR's working size and finds more of a 1280 x 1024 frame; with --matcher sgbm 0, "
             "OpenCV's plain full-size SGBM)")
    agreement_px: float = option(
        DEFAULT_AGREEMENT_PX, "--agreement", type=float, metavar="PX",
        help="sttr+sgbm: the two agree at a pixel when their disparities differ by at most PX, where SGBM matches "
             "at the pair's size; where it matches at 1/j and STTR at 1/k, PX times sqrt((k^2 + j^2) / (k^2 + 1)), "
             "the noise SGBM's working size adds (2.5 px at 1280 x 1024 with both at half size, the default)")
    agreed: str = option(
        DEFAULT_AGREED, "--agreed", choices=AGREED_VALUES,
        help="sttr+sgbm: the disparity kept where the two agree: local (their mean, each weighted by the inverse "
             "of its local noise: how far its disparity around the pixel lies off a plane), mean (weighted by the "
             "working sizes alone, j^2 : k^2 with STTR at 1/k and SGBM at 1/j of the size) or sgbm (SGBM's sub-pixel value)")
    sttr_offset: str = option(
        DEFAULT_STTR_OFFSET, "--sttr-offset", choices=STTR_OFFSETS,
        help="sttr+sgbm: sgbm shifts STTR's disparity, per frame, by its median offset to SGBM where the two "
             "agree, before they are combined (the network can be biased by a fraction of a pixel on scenes unlike "
             "its training data, SGBM is not); none: STTR's disparity as the network gives it")
    sttr_working_size: str = option(
        DEFAULT_STTR_WORKING_SIZE, "--sttr-working-size", choices=STTR_WORKING_SIZES,
        help="sttr+sgbm, pairs wider than --sttr-max-width: auto also matches the first such frame one working "
             "size smaller and keeps that size for the run when the consensus trusts at least 5 %% more of the "
             "frame with it (near tissue, whose large disparities the network matches better smaller); fixed: the "
             "size --sttr-max-width gives")
    max_roughness_px: float = option(
        DEFAULT_MAX_ROUGHNESS_PX, "--max-roughness", type=float, metavar="PX",
        help="sttr+sgbm: STTR's disparity is smooth around a pixel when the 5x5 around it lies within PX (RMS) "
             "of a plane; only smooth STTR pixels fill SGBM's holes")
    max_spread_px: float = option(
        DEFAULT_MAX_SPREAD_PX, "--max-spread", type=float, metavar="PX",
        help="sttr+sgbm: STTR counts as smooth only where its answers at its sizes (--sttr-scales) lie within PX "
             "of each other, px at STTR's working size, where it matches the pair at full size (see "
             "--max-spread-downscaled)")
    max_spread_downscaled_px: float = option(
        DEFAULT_MAX_SPREAD_DOWNSCALED_PX, "--max-spread-downscaled", type=float, metavar="PX",
        help="sttr+sgbm: that limit where STTR matches the pair downscaled (pairs wider than --sttr-max-width), "
             "px at STTR's working size; its sizes spread further there on surfaces they match well")
    max_spread_near_px: float = option(
        DEFAULT_MAX_SPREAD_NEAR_PX, "--max-spread-near", type=float, metavar="PX",
        help="sttr+sgbm: at near pixels (STTR's disparity at least --near-disparity-share of the frame's width) that "
             "limit is at least PX, px at STTR's working size, at every size: near tissue's large disparities spread "
             "the sizes further on surfaces they match well")
    near_disparity_share: float = option(
        DEFAULT_NEAR_DISPARITY_SHARE, "--near-disparity-share", type=float, metavar="SHARE",
        help="sttr+sgbm, at every working size: where the two disagree and STTR's disparity is at least SHARE of "
             "the frame's width (near tissue: the baseline is that share of what the view spans there), STTR's "
             "disparity is trusted where it lies within --near-disparity-roughness of a plane; 0: never")
    near_disparity_roughness_px: float = option(
        DEFAULT_NEAR_DISPARITY_ROUGHNESS_PX, "--near-disparity-roughness", type=float, metavar="PX",
        help="sttr+sgbm: how close to a plane (RMS over the 5x5 around it, px) STTR's disparity must lie where "
             "--near-disparity-share trusts it")
    subpixel_rounds: int | None = option(
        None, "--subpixel-rounds", type=_rounds_arg, metavar="N", show_default=False,
        help="correct the slowly varying part of the disparity's error from the images, which fusion does not "
             "average away: N rounds of a Lucas-Kanade fit along the epipolar line over the trusted pixels of "
             "windows 1/16 of the width wide, each view's patch normalised for gain, the steps averaged over 1/21 of "
             f"the width and added to the disparity; 0: none (default {DEFAULT_SUBPIXEL_ROUNDS} with sttr+sgbm and "
             "sttr, 0 with --matcher sgbm, OpenCV's plain SGBM that comparisons are made against; docs/reconstruct.md, "
             "\"Decisions\")")
    sgbm_window: str = option(
        DEFAULT_SGBM_WINDOW, "--sgbm-window", choices=SGBM_WINDOWS,
        help="sttr+sgbm: where SGBM searches: sttr (the disparities STTR finds in the same frame, widened by a "
             "quarter and 8 px, within the depth range's: no range fixed in advance) or range (the depth range's "
             "disparities, at most half the image width)")

    def __post_init__(self) -> None:
        # Text or numbers (endostereo.yaml) in one order, so equal sets fingerprint alike; what
        # check_scales refuses stays as given, for validate() to name.
        try:
            object.__setattr__(self, "sttr_scales", check_scales(self.sttr_scales))
        except ValueError:
            pass

    @property
    def refine_rounds(self) -> int:
        """Refinement rounds this matcher runs: ``sttr_refine``, or the matcher's default."""
        if self.sttr_refine is not None:
            return self.sttr_refine
        return CONSENSUS_REFINE_ROUNDS if self.matcher == "sttr+sgbm" else DEFAULT_REFINE_ITERATIONS

    @property
    def subpixel_steps(self) -> int:
        """Rounds of the photometric sub-pixel correction this matcher runs: ``subpixel_rounds``,
        or the matcher's default."""
        if self.subpixel_rounds is not None:
            return self.subpixel_rounds
        return 0 if self.matcher == "sgbm" else DEFAULT_SUBPIXEL_ROUNDS

    @property
    def sgbm_width_px(self) -> int:
        """The width above which SGBM matches at 1/k of the pair's size (0: always at full size):
        ``sgbm_max_width``, or by default ``sttr_max_width`` beside STTR (SGBM at STTR's working
        size: at 1280 x 1024 it finds more of the tissue at half size and checks STTR in more
        places) and 0 alone (OpenCV's full-size SGBM, the plain pipeline every comparison is made
        against; docs/reconstruct.md, "Decisions")."""
        if self.sgbm_max_width is not None:
            return self.sgbm_max_width
        return self.sttr_max_width if self.matcher == "sttr+sgbm" else 0

    @property
    def uses_sttr(self) -> bool:
        """Whether the matcher runs the STTR network (weights, stride, mode, adaptation)."""
        return "sttr" in self.matcher.split("+")

    @property
    def uses_sgbm(self) -> bool:
        """Whether the matcher runs SGBM."""
        return "sgbm" in self.matcher.split("+")

    def inert(self) -> dict[str, str]:
        """The consensus's fields that the other settings leave nothing to act on, each with why:
        the spread rule compares STTR's sizes (none to compare with one; its downscaled limit acts only
        where STTR matches downscaled, never with ``sttr_max_width`` 0; its near limit only at near
        pixels, none with a near-disparity share of 0), the near-disparity rule's roughness where
        its share is 0."""
        why = {}
        if len(self.sttr_scales) == 1:
            why["max_spread_px"] = (f"--max-spread compares STTR's sizes; with --sttr-scales {self.sttr_scales[0]:g} "
                                    "there is one, so it does nothing")
            why["max_spread_downscaled_px"] = (f"--max-spread-downscaled compares STTR's sizes; with --sttr-scales "
                                               f"{self.sttr_scales[0]:g} there is one, so it does nothing")
            why["max_spread_near_px"] = (f"--max-spread-near compares STTR's sizes; with --sttr-scales "
                                         f"{self.sttr_scales[0]:g} there is one, so it does nothing")
        elif self.sttr_max_width == 0:
            why["max_spread_downscaled_px"] = ("--max-spread-downscaled applies where STTR matches a pair downscaled; "
                                               "with --sttr-max-width 0 it never does, so it does nothing")
        if self.near_disparity_share == 0:
            why["near_disparity_roughness_px"] = ("--near-disparity-roughness applies where --near-disparity-share "
                                                  "marks a pixel near; with 0 none is, so it does nothing")
            if len(self.sttr_scales) > 1:
                why["max_spread_near_px"] = ("--max-spread-near applies where --near-disparity-share marks a pixel "
                                             "near; with 0 none is, so it does nothing")
        return why

    def consensus_parameters(self) -> dict:
        """:class:`~endostereo.matching.consensus.ConsensusMatcher`'s keyword arguments: every
        consensus field but the working size, which :func:`~endostereo.matching.build_matcher`
        turns into the smaller sizes the consensus may step down to."""
        return {k: getattr(self, k) for k in _CONSENSUS_FIELDS if k != "sttr_working_size"}

    def _used(self) -> list[str]:
        """The fields this matcher reads: each part's where that part runs, less the consensus's
        :meth:`inert` ones."""
        used = ["matcher", "subpixel_rounds", *(_STTR_FIELDS if self.uses_sttr else ()),
                *(_SGBM_FIELDS if self.uses_sgbm else ())]
        if self.matcher == "sttr+sgbm":
            inert = self.inert()
            used += [k for k in _CONSENSUS_FIELDS if k not in inert]
        return used

    def relevant(self) -> dict:
        """The fields that decide this matcher's results (what a run's fingerprint keeps): those
        it reads, with the defaults each resolves to; SGBM's width and the sub-pixel rounds only
        where they are not 0, so a run of SGBM at full size (``--matcher sgbm``, or
        ``--sgbm-max-width 0``) and a run without the correction keep the fingerprints they had
        before those settings existed."""
        values = dataclasses.asdict(self)
        values["sttr_scales"] = list(self.sttr_scales)
        values["sttr_refine"] = self.refine_rounds  # the default and the same rounds given are one run
        values["sgbm_max_width"] = self.sgbm_width_px  # likewise the default width and the same given
        values["subpixel_rounds"] = self.subpixel_steps  # and the correction's rounds
        return {k: values[k] for k in self._used() if k not in ("sgbm_max_width", "subpixel_rounds") or values[k]}

    def unused(self) -> list[str]:
        """The flags set away from their defaults that this matcher does not use (for a warning);
        the consensus's :meth:`inert` ones have warnings of their own."""
        used = set(self._used())
        inert = self.inert() if self.matcher == "sttr+sgbm" else {}
        return [flag_of(self, k) for k in (*_STTR_FIELDS, *_SGBM_FIELDS, *_CONSENSUS_FIELDS)
                if k not in used and k not in inert and getattr(self, k) != getattr(MatchingSettings, k)]

    def validate(self) -> None:
        """Raise InputError, naming the flag, for a value no run can use."""
        flag = lambda name: flag_of(self, name)  # noqa: E731
        require(self.matcher in MATCHERS, f"{flag('matcher')} must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        require(self.mode in ("exact", "fast"), f"{flag('mode')} must be exact or fast, got {self.mode!r}")
        require(isinstance(self.stride, int) and self.stride >= 1, f"{flag('stride')} must be >= 1, got {self.stride!r}")
        require(self.sttr_max_width >= 0, f"{flag('sttr_max_width')} must be >= 0 px, got {self.sttr_max_width}")
        try:
            check_scales(self.sttr_scales)
        except ValueError as e:
            require(False, f"{flag('sttr_scales')}: {e}")
        require(self.sttr_refine is None
                or isinstance(self.sttr_refine, int) and not isinstance(self.sttr_refine, bool) and self.sttr_refine >= 0,
                f"{flag('sttr_refine')} must be a whole number of rounds >= 0 (0: no refinement), got {self.sttr_refine!r}")
        require(self.subpixel_rounds is None
                or isinstance(self.subpixel_rounds, int) and not isinstance(self.subpixel_rounds, bool)
                and self.subpixel_rounds >= 0,
                f"{flag('subpixel_rounds')} must be a whole number of rounds >= 0 (0: no correction), "
                f"got {self.subpixel_rounds!r}")
        require(self.sgbm_block_size >= 1 and self.sgbm_block_size % 2 == 1,
                f"{flag('sgbm_block_size')} must be an odd number of px, got {self.sgbm_block_size}")
        require(self.sgbm_max_width is None
                or isinstance(self.sgbm_max_width, int) and not isinstance(self.sgbm_max_width, bool)
                and self.sgbm_max_width >= 0,
                f"{flag('sgbm_max_width')} must be a whole number of px >= 0 (0: always at full size), "
                f"got {self.sgbm_max_width!r}")
        require(self.sgbm_window in SGBM_WINDOWS,
                f"{flag('sgbm_window')} must be one of {', '.join(SGBM_WINDOWS)}, got {self.sgbm_window!r}")
        require(self.agreed in AGREED_VALUES, f"{flag('agreed')} must be one of {', '.join(AGREED_VALUES)}, got {self.agreed!r}")
        require(self.sttr_offset in STTR_OFFSETS,
                f"{flag('sttr_offset')} must be one of {', '.join(STTR_OFFSETS)}, got {self.sttr_offset!r}")
        require(self.sttr_working_size in STTR_WORKING_SIZES, f"{flag('sttr_working_size')} must be one of "
                f"{', '.join(STTR_WORKING_SIZES)}, got {self.sttr_working_size!r}")
        require(self.agreement_px > 0, f"{flag('agreement_px')} must be a positive number of px, got {self.agreement_px}")
        require(self.max_roughness_px >= 0, f"{flag('max_roughness_px')} must be >= 0 px, got {self.max_roughness_px}")
        require(self.max_spread_px >= 0, f"{flag('max_spread_px')} must be >= 0 px, got {self.max_spread_px}")
        require(self.max_spread_downscaled_px >= 0,
                f"{flag('max_spread_downscaled_px')} must be >= 0 px, got {self.max_spread_downscaled_px}")
        require(self.max_spread_near_px >= 0,
                f"{flag('max_spread_near_px')} must be >= 0 px, got {self.max_spread_near_px}")
        require(0 <= self.near_disparity_share < 1,
                f"{flag('near_disparity_share')} is a share of the frame's width, in [0, 1); got "
                f"{self.near_disparity_share}")
        require(self.near_disparity_roughness_px >= 0,
                f"{flag('near_disparity_roughness_px')} must be >= 0 px, got {self.near_disparity_roughness_px}")
