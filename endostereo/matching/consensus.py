"""STTR cross-checked by SGBM: the default matcher of ``endostereo reconstruct``.

The shipped STTR weights keep almost every pixel but are less precise than SGBM, which is precise
where it answers and silent on much of the tissue (docs/benchmarks.md, "Matchers"). Two matchers
that work so differently rarely make the same mistake, and STTR's wrong matches gather where its
disparity is rough (depth edges, islands, noise), so per pixel:

* both answer and agree within ``agreement_px`` (more where SGBM too matched downscaled:
  :func:`agreement_limit_px`): their mean, each weighted by the inverse of its local variance
  (:func:`local_sttr_weight`: how far each one's disparity around the pixel lies off a plane, and
  each one's working size), so the smoother of the two counts more where it is the smoother
  (their sub-pixel errors are largely independent);
* both answer and disagree: SGBM's disparity where STTR's is rough around the pixel (or STTR has
  none); where STTR is smooth (two matchers, each confident, in conflict) SGBM's as well, but
  untrusted, except near tissue: once the working size stepped down (``sttr_coarser``), STTR's
  value, trusted, where its disparity lies within ``near_conflict_roughness_px`` of a plane;
* SGBM has no answer (no unique match, its left-right check fails, or the pixel lies in the band
  beside a depth edge where block matching fattens the foreground, see :class:`SgbmMatcher`):
  STTR's disparity, trusted where it is smooth, untrusted where it is rough.

Smooth means that the disparity in the ``roughness_window`` around the pixel lies within
``max_roughness_px`` (RMS) of a plane (:func:`plane_fit_residual_px`) and, where STTR's result is
the median of several sizes (:attr:`MatchResult.spread_px`, set by
:class:`~endostereo.matching.multiscale.MultiScaleMatcher`), that the sizes' answers there lie
within ``max_spread_px`` of each other: the sizes disagree where the network guesses (untextured
areas, depth edges), and there its median can be smooth and wrong. The disparity compared with
SGBM's is STTR's result as given (by default the median refined near its depth edges,
:class:`~endostereo.matching.refine.EdgeRefinedMatcher`, which keeps the spread and the working
size). The occlusion probability is STTR's (its occlusion output is the better one), and so is the
confidence of trusted pixels; untrusted pixels have confidence 0. The map is therefore as dense as
STTR's, for whoever wants a value at every visible pixel (``endostereo evaluate`` scores it so, as
it scores STTR's), while the depth filter of ``reconstruct`` drops the untrusted pixels at any
positive ``--min-confidence``, so its depth maps and mesh are those of the trusted pixels. Where
the two conflict and STTR is smooth, SGBM was wrong less often than STTR when this was measured,
hence SGBM's value there; with STTR shifted onto SGBM, STTR's is the closer one there, but
trusting it everywhere cost the meshes accuracy: it is trusted only near tissue, and only where
STTR is far flatter than ``max_roughness_px`` asks (docs/reconstruct.md, "Conflicts stay untrusted,
except near tissue where STTR is planar").

The offset: on scenes unlike its training data the network can be off by a fraction of a pixel
everywhere at once (a bias, not noise), which no per-pixel rule removes and which reaches every
pixel STTR fills. SGBM's sub-pixel disparity carries no such bias, so with ``sttr_offset="sgbm"``
STTR's disparity is first shifted, per pair, by the median of SGBM's minus STTR's over the pixels
where the two agree (:func:`sttr_offset_px`). The measurements behind these rules are in
docs/reconstruct.md, "Decisions". The result's :attr:`~MatchResult.rule` map says which rule
decided each pixel (:data:`RULES`), so the errors under each can be measured
(``benchmarks/consensus_rules.py``).
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from endostereo.matching.result import Matcher, MatchResult, WindowedMatcher
from endostereo.matching.roughness import DEFAULT_ROUGHNESS_WINDOW, plane_fit_residual_px

log = logging.getLogger(__name__)

#: Two disparities agree when they differ by at most this, px.
DEFAULT_AGREEMENT_PX = 2.0
#: STTR's disparity is smooth around a pixel when its neighbourhood lies within this RMS distance
#: of a plane, px: smooth pixels fill SGBM's holes, rough ones give way to SGBM where the two
#: disagree (chosen on synthetic recordings, docs/reconstruct.md).
DEFAULT_MAX_ROUGHNESS_PX = 0.2
#: STTR's answers at its several sizes agree at a pixel when they lie within this of each other,
#: px: where they spread further it counts as rough (docs/reconstruct.md, "Decisions"). With one
#: size the rule has nothing to compare.
DEFAULT_MAX_SPREAD_PX = 2.0
#: Near tissue (the working size stepped down, :attr:`ConsensusMatcher.coarser_steps` > 0), where the
#: two disagree and STTR's disparity lies within this of a plane around the pixel (RMS, px at the
#: pair's size), STTR's value is trusted (:class:`ConsensusMatcher` ``near_conflict_roughness_px``;
#: docs/reconstruct.md, "Decisions"); 0: conflicts are never trusted.
DEFAULT_NEAR_CONFLICT_ROUGHNESS_PX = 0.015
#: What the consensus keeps where STTR and SGBM agree (:class:`ConsensusMatcher` ``agreed``).
AGREED_VALUES = ("local", "mean", "sgbm")
DEFAULT_AGREED = "local"
#: Where SGBM searches in the consensus (:class:`ConsensusMatcher` ``sgbm_window``): "sttr", the
#: disparities STTR finds in the pair, widened (:func:`sttr_window_px`); "range", SGBM's whole window.
SGBM_WINDOWS = ("sttr", "range")
DEFAULT_SGBM_WINDOW = "sttr"
#: How STTR's disparity is shifted before the two are combined (:class:`ConsensusMatcher`
#: ``sttr_offset``): "sgbm", by its median offset to SGBM where they agree (:func:`sttr_offset_px`);
#: "none", not at all.
STTR_OFFSETS = ("sgbm", "none")
DEFAULT_STTR_OFFSET = "sgbm"
#: The offset is measured only when at least this share of the pixels agree (fewer say too little).
_MIN_OFFSET_SHARE = 0.01
#: How STTR's working size is chosen (:class:`ConsensusMatcher` ``sttr_coarser``): "auto", on the
#: first downscaled pair, sizes up to :data:`COARSER_STEPS` steps smaller are tried too
#: (:attr:`ConsensusMatcher.size_margin`); "fixed", the size ``--sttr-max-width`` gives.
STTR_WORKING_SIZES = ("auto", "fixed")
DEFAULT_STTR_WORKING_SIZE = "auto"
#: The smaller working size is kept when the consensus trusts at least this much more of the
#: frame with it (share of the pixels).
DEFAULT_SIZE_MARGIN = 0.05
#: Working sizes tried below the first ("auto"), one step (k + 1) at a time while each gains the
#: margin (docs/reconstruct.md, "Decisions").
COARSER_STEPS = 2
#: STTR's disparities that set SGBM's window: these percentiles of its finite ones, ...
_WINDOW_PERCENTILES = (0.5, 99.5)
#: ... widened by this share of the largest and this many px on each side.
_WINDOW_MARGIN = (0.25, 8.0)
#: What decided each pixel (:attr:`MatchResult.rule` of the consensus, an index into this):
#: "agree", both answer within ``agreement_px`` (the value ``agreed`` names, trusted); "sgbm",
#: SGBM's value where the two disagree and STTR is rough there or has no answer (trusted);
#: "conflict", SGBM's value where they disagree and STTR is smooth (untrusted);
#: "sttr_planar_conflict", STTR's value there, trusted by the near-tissue rule; "sttr", STTR's
#: where SGBM has no answer and STTR is smooth (trusted); "sttr_rough", STTR's there where it is
#: rough (untrusted); "none", neither answers (no disparity).
RULES = ("none", "agree", "sgbm", "conflict", "sttr_planar_conflict", "sttr", "sttr_rough")
#: The rules whose pixels the consensus does not trust: their confidence is 0.
UNTRUSTED_RULES = ("conflict", "sttr_rough")
#: The rules whose pixels it trusts ("none" has no disparity to trust).
TRUSTED_RULES = tuple(r for r in RULES if r not in UNTRUSTED_RULES and r != "none")
#: The smallest noise either matcher is credited with, px at its working size (a plane fit's
#: residual can be 0 on a perfectly flat patch). 0.03 - 0.4 px all lower the tuning set's median
#: mesh error; 0.1 the most (docs/reconstruct.md, "Decisions").
_NOISE_FLOOR_PX = 0.1


def local_sttr_weight(sttr_residual_px: np.ndarray, sgbm_residual_px: np.ndarray, downscale: int,
                      sgbm_downscale: int = 1) -> np.ndarray:
    """STTR's weight in the inverse-variance mean of the two disparities, per pixel.

    Each matcher's variance at a pixel is the square of its plane-fit residual there
    (:func:`plane_fit_residual_px` of its disparity: on a smooth surface both see the same shape,
    so what lies off the plane is mostly the matcher's own noise) plus the square of a floor,
    0.1 px times the factor its working size lies below the pair's (its errors are at that
    size). The weight is ``var_sgbm / (var_sttr + var_sgbm)``: on a patch where both are planar,
    j^2 / (j^2 + k^2) for STTR at 1/k and SGBM at 1/j (1 / (1 + k^2) with SGBM at the pair's
    size), as with ``agreed="mean"``. Where a residual is undefined (NaN: fewer than 6 answers
    around) the weight is that prior one too. What this cannot see is an error both share
    or one that is smooth (a bias over the patch): the offset rule (:func:`sttr_offset_px`) is
    there for STTR's.

    Args:
        sttr_residual_px, sgbm_residual_px: H x W plane-fit residuals of each one's disparity, px
            (NaN where undefined).
        downscale: k, the factor STTR's working size lies below the pair's.
        sgbm_downscale: the same factor for SGBM's (:class:`SgbmMatcher` ``max_width_px``).
    Returns:
        H x W float32 in (0, 1): STTR's weight (SGBM's is 1 minus it).
    """
    floor_sgbm, floor_sttr = (_NOISE_FLOOR_PX * sgbm_downscale) ** 2, (_NOISE_FLOOR_PX * downscale) ** 2
    var_sttr = np.square(sttr_residual_px, dtype=np.float64) + floor_sttr
    var_sgbm = np.square(sgbm_residual_px, dtype=np.float64) + floor_sgbm
    weight = var_sgbm / (var_sttr + var_sgbm)
    prior = sgbm_downscale ** 2 / (sgbm_downscale ** 2 + downscale ** 2)
    return np.where(np.isfinite(weight), weight, prior).astype(np.float32)


def agreement_limit_px(agreement_px: float, downscale: int, sgbm_downscale: int = 1) -> float:
    """The largest difference at which STTR's and SGBM's disparities agree, px of the pair:
    ``agreement_px`` times sqrt((k^2 + j^2) / (k^2 + 1)) for STTR at 1/k and SGBM at 1/j of the
    pair's size. Each one's errors grow with its working size's factor, so the limit grows with
    the noise of their difference that SGBM's working size adds; with SGBM at the pair's size
    (j = 1) it is ``agreement_px`` at every k (docs/reconstruct.md, "Decisions")."""
    k, j = float(downscale), float(sgbm_downscale)
    return float(agreement_px * np.sqrt((k * k + j * j) / (k * k + 1.0)))


def sttr_window_px(sttr: MatchResult) -> tuple[float, float] | None:
    """(smallest, largest) disparity, px, that SGBM searches for a pair STTR answered with
    ``sttr``: the 0.5 and 99.5 percentiles of its finite disparities, widened by a quarter of the
    largest and 8 px on each side (STTR has no fixed range; a wrong island of STTR's beyond them
    is left to SGBM's silence, which the consensus does not trust). None when STTR has no finite
    disparity."""
    finite = sttr.disparity_px[np.isfinite(sttr.disparity_px)]
    if finite.size == 0:
        return None
    low, high = np.percentile(finite, _WINDOW_PERCENTILES)
    share, px = _WINDOW_MARGIN
    margin = share * max(float(high), 0.0) + px
    return max(0.0, float(low) - margin), float(high) + margin


def sttr_offset_px(sttr_px: np.ndarray, sgbm_px: np.ndarray, agreement_px: float = DEFAULT_AGREEMENT_PX) -> float:
    """The shift that brings STTR's disparity onto SGBM's, px: the median of ``sgbm - sttr`` over
    the pixels where the two differ by at most ``agreement_px``, taken twice, the second time over
    the pixels within ``agreement_px`` of the first median (a bias near the agreement limit would
    otherwise be cut off on one side and underestimated). 0 when fewer than 1 % of the pixels agree.

    Args:
        sttr_px, sgbm_px: H x W float disparities of the same pair, px; NaN where a matcher has no
            (trustworthy) answer.
        agreement_px: the agreement limit, px.
    Returns:
        The offset, px, at most ``2 * agreement_px`` in magnitude.
    """
    with np.errstate(invalid="ignore"):
        difference = (sgbm_px - sttr_px).ravel()
        difference = difference[np.isfinite(difference)]
    offset, needed = 0.0, _MIN_OFFSET_SHARE * sttr_px.size
    for _ in range(2):
        near = difference[np.abs(difference - offset) <= agreement_px]
        if near.size < needed:
            break
        offset = float(np.median(near))
    return offset


class ConsensusMatcher:
    """STTR and SGBM on the same pair, combined as the module docstring says.

    Args:
        sttr: the STTR matcher (gives the occlusion probability, and the confidence of the pixels
            the consensus trusts); its result's :attr:`~MatchResult.downscale` and
            :attr:`~MatchResult.spread_px` weigh and check it (:meth:`combine`).
        sgbm: the SGBM matcher (where its occlusion probability exceeds 0.5 it has no trustworthy
            answer).
        agreement_px: largest difference of two disparities that agree, px, where SGBM matched at
            the pair's size (:func:`agreement_limit_px` widens it where SGBM matched downscaled).
        max_roughness_px: STTR's disparity is smooth around a pixel when its plane-fit residual
            is at most this, px.
        roughness_window: side of that plane fit's neighbourhood, px (odd).
        max_spread_px: where STTR matched at several sizes, the largest spread of their
            disparities at which it still counts as smooth, px at STTR's working size.
        agreed: the disparity kept where the two agree: "local" (their mean weighted by the
            inverse of each one's local variance, :func:`local_sttr_weight`), "mean" (weighted by
            the working sizes alone, j^2 : k^2 for STTR at 1/k and SGBM at 1/j) or "sgbm" (SGBM's sub-pixel value, STTR only
            vouching for it).
        sgbm_window: where SGBM searches: "sttr", the disparities STTR found in the same pair
            (:func:`sttr_window_px`, within SGBM's own window: ``sgbm.within``), so no range is
            fixed in advance and SGBM searches no more than it must; "range", its whole window.
        sttr_offset: "sgbm": STTR's disparity is first shifted by its offset to SGBM
            (:func:`sttr_offset_px`, the same shift at every pixel of the pair); "none": as given.
        sttr_coarser: ``sttr`` with its working size one step smaller (``k + 1``), or several,
            each one step smaller than the one before (k + 1, k + 2, ...); None or empty: the size
            stays. On the first pair that ``sttr`` matches downscaled (k > 1), each is combined
            with SGBM's answer in turn; while one leaves at least ``size_margin`` more of the frame
            trusted than the size before it, it is kept and the next is tried. The size kept
            matches that pair and every later one (:attr:`chose_coarser`, :attr:`coarser_steps`):
            near tissue puts disparities beyond what the network matches well at the larger size,
            where its sizes disagree and the consensus trusts little; smaller they agree again.
        size_margin: that margin, a share of the frame's pixels.
        near_conflict_roughness_px: once a smaller working size was kept, in a conflict (both
            answer, they disagree, STTR smooth) STTR's value is trusted where its plane-fit
            residual is at most this, px (:meth:`combine`'s ``conflict_roughness_px``; 0: never).
            Near tissue SGBM's answers at 100 - 400 px of disparity are mostly the wrong ones.
    """

    name = "sttr+sgbm"

    def __init__(self, sttr: Matcher, sgbm: WindowedMatcher, agreement_px: float = DEFAULT_AGREEMENT_PX,
                 max_roughness_px: float = DEFAULT_MAX_ROUGHNESS_PX,
                 roughness_window: int = DEFAULT_ROUGHNESS_WINDOW,
                 max_spread_px: float = DEFAULT_MAX_SPREAD_PX, agreed: str = DEFAULT_AGREED,
                 sgbm_window: str = DEFAULT_SGBM_WINDOW, sttr_offset: str = DEFAULT_STTR_OFFSET,
                 sttr_coarser: Matcher | Sequence[Matcher] | None = None,
                 size_margin: float = DEFAULT_SIZE_MARGIN,
                 near_conflict_roughness_px: float = DEFAULT_NEAR_CONFLICT_ROUGHNESS_PX) -> None:
        if sttr_offset not in STTR_OFFSETS:
            raise ValueError(f"sttr_offset must be one of {', '.join(STTR_OFFSETS)}, got {sttr_offset!r}")
        if sgbm_window not in SGBM_WINDOWS:
            raise ValueError(f"sgbm_window must be one of {', '.join(SGBM_WINDOWS)}, got {sgbm_window!r}")
        if agreed not in AGREED_VALUES:
            raise ValueError(f"agreed must be one of {', '.join(AGREED_VALUES)}, got {agreed!r}")
        if agreement_px <= 0:
            raise ValueError(f"agreement_px must be positive, got {agreement_px}")
        if max_roughness_px < 0:
            raise ValueError(f"max_roughness_px must be >= 0, got {max_roughness_px}")
        if roughness_window < 3 or roughness_window % 2 == 0:
            raise ValueError(f"roughness_window must be odd and at least 3, got {roughness_window}")
        if not max_spread_px >= 0:
            raise ValueError(f"max_spread_px must be >= 0, got {max_spread_px}")
        if not near_conflict_roughness_px >= 0:
            raise ValueError(f"near_conflict_roughness_px must be >= 0, got {near_conflict_roughness_px}")
        self.sttr, self.sgbm = sttr, sgbm
        self.agreement_px = float(agreement_px)
        self.max_roughness_px = float(max_roughness_px)
        self.roughness_window = int(roughness_window)
        self.max_spread_px = float(max_spread_px)
        self.near_conflict_roughness_px = float(near_conflict_roughness_px)
        self.agreed = agreed
        self.sgbm_window = sgbm_window
        self.sttr_offset = sttr_offset
        if sttr_coarser is None:
            sttr_coarser = ()
        self.sttr_coarser = tuple(sttr_coarser) if isinstance(sttr_coarser, (list, tuple)) else (sttr_coarser,)
        self.size_margin = float(size_margin)
        #: None until the working size is decided (or with no ``sttr_coarser``), then how many
        #: steps smaller the STTR kept works (0: the first size).
        self.coarser_steps: int | None = None
        #: (STTR's, SGBM's) results that the last :meth:`match` combined, STTR's as matched (before
        #: the offset), for diagnostics: ``benchmarks/consensus_rules.py`` compares each rule's
        #: choice with both. Only the last pair's are held.
        self.last_parts: tuple[MatchResult, MatchResult] | None = None
        self._working = sttr

    @property
    def chose_coarser(self) -> bool | None:
        """Whether a smaller working size was kept (None: not decided)."""
        return None if self.coarser_steps is None else self.coarser_steps > 0

    def describe(self) -> dict:
        return {"name": self.name, "agreement_px": self.agreement_px, "max_roughness_px": self.max_roughness_px,
                "roughness_window": self.roughness_window, "max_spread_px": self.max_spread_px,
                "near_conflict_roughness_px": self.near_conflict_roughness_px,
                "agreed": self.agreed, "sgbm_window": self.sgbm_window, "sttr_offset": self.sttr_offset,
                "sttr_working_size": "auto" if self.sttr_coarser else "fixed",
                **({"size_margin": self.size_margin, "chose_coarser": self.chose_coarser,
                    "coarser_steps": self.coarser_steps} if self.sttr_coarser else {}),
                "sttr": self.sttr.describe(), "sgbm": self.sgbm.describe()}

    def combine(self, sttr: MatchResult, sgbm: MatchResult, conflict_roughness_px: float = 0.0) -> MatchResult:
        """The consensus of two results for the same pair (what :meth:`match` returns), H x W
        maps at the pair's size (its spread, candidates and downscale are the defaults).

        ``sttr.downscale`` k and ``sgbm.downscale`` j: each worked at 1/k (1/j) of the pair's
        size, so its disparity errors are k (j) times as large; where the two agree they are
        weighted by their inverse variances (``agreed="mean"``: j^2 : k^2, the plain mean at
        k = j; ``"local"``: each one's local variance, with k and j in the floors), and the
        agreement limit is :func:`agreement_limit_px`. ``sttr.spread_px``: how far apart STTR's answers at
        its several sizes lie, px of the pair (None: one size, no spread rule);
        ``max_spread_px`` applies to it at STTR's working size (spread / k). With
        ``sttr_offset="sgbm"`` STTR's disparity is shifted by :func:`sttr_offset_px` first, and
        every rule (and the value kept) sees the shifted disparity; the result's
        ``sttr_offset_px`` is that shift (None with ``"none"``). ``conflict_roughness_px`` > 0:
        where the two disagree and STTR's plane-fit residual is at most this, px, STTR's value,
        trusted (what :meth:`match` asks near tissue, ``near_conflict_roughness_px``)."""
        if sttr.disparity_px.shape != sgbm.disparity_px.shape:
            raise ValueError(f"STTR's maps {sttr.disparity_px.shape} and SGBM's {sgbm.disparity_px.shape} differ in shape")
        d_sttr, d_sgbm, k = sttr.disparity_px, sgbm.disparity_px, sttr.downscale
        agreement = agreement_limit_px(self.agreement_px, k, sgbm.downscale)
        with np.errstate(invalid="ignore"):
            sgbm_answers = np.isfinite(d_sgbm) & ~(sgbm.occlusion_prob > 0.5)
            sgbm_kept = np.where(sgbm_answers, d_sgbm, np.nan)  # its answers alone, NaN elsewhere
            offset = None
            if self.sttr_offset == "sgbm":
                offset = sttr_offset_px(d_sttr, sgbm_kept, agreement)
                d_sttr = d_sttr + np.float32(offset)
            agree = sgbm_answers & (np.abs(d_sttr - d_sgbm) <= agreement)
            sttr_residual = plane_fit_residual_px(d_sttr, self.roughness_window)
            smooth = sttr_residual <= self.max_roughness_px
            if sttr.spread_px is not None:
                smooth &= sttr.spread_px <= self.max_spread_px * k
        sttr_answers = np.isfinite(d_sttr)
        # SGBM's value wherever it answers, else STTR's; then, with "mean", the mean where the two agree.
        disparity = np.where(sgbm_answers, d_sgbm, d_sttr).astype(np.float32)
        if self.agreed == "mean":
            w_sttr = np.float32(sgbm.downscale ** 2 / (sgbm.downscale ** 2 + k * k))
            disparity[agree] = w_sttr * d_sttr[agree] + (1 - w_sttr) * d_sgbm[agree]
        elif self.agreed == "local":
            w_sttr = local_sttr_weight(sttr_residual, plane_fit_residual_px(sgbm_kept, self.roughness_window), k,
                                       sgbm.downscale)
            disparity[agree] = w_sttr[agree] * d_sttr[agree] + (1 - w_sttr[agree]) * d_sgbm[agree]
        conflict = sgbm_answers & ~agree & smooth & sttr_answers
        if conflict_roughness_px > 0:
            with np.errstate(invalid="ignore"):
                sttr_wins = conflict & (sttr_residual <= conflict_roughness_px)
            disparity[sttr_wins] = d_sttr[sttr_wins]
            conflict &= ~sttr_wins
        else:
            sttr_wins = np.zeros_like(conflict)
        sttr_alone = ~sgbm_answers & sttr_answers
        rule = np.zeros(disparity.shape, np.uint8)  # "none"
        for name, where in (("sttr", sttr_alone & smooth), ("sttr_rough", sttr_alone & ~smooth),
                            ("sgbm", sgbm_answers & ~agree), ("conflict", conflict),
                            ("sttr_planar_conflict", sttr_wins), ("agree", agree)):
            rule[where] = RULES.index(name)  # later entries are subsets of "sgbm" or disjoint
        untrusted = np.isin(rule, [RULES.index(name) for name in UNTRUSTED_RULES])
        confidence = np.where(untrusted, np.float32(0.0), sttr.confidence).astype(np.float32)
        return MatchResult(disparity_px=disparity, occlusion_prob=sttr.occlusion_prob, confidence=confidence,
                           sttr_offset_px=offset, rule=rule)

    def match(self, left_rect: np.ndarray, right_rect: np.ndarray) -> MatchResult:
        sttr = self._working.match(left_rect, right_rect)
        sgbm = self.sgbm
        window = sttr_window_px(sttr) if self.sgbm_window == "sttr" else None
        if window is not None:
            try:
                sgbm = sgbm.within(*window)
            except ValueError:  # STTR's disparities lie outside SGBM's window: its whole window
                pass
        sgbm_result = sgbm.match(left_rect, right_rect)
        self.last_parts = (sttr, sgbm_result)
        if self.sttr_coarser and self.chose_coarser is None and sttr.downscale > 1:
            return self._choose_working_size(left_rect, right_rect, sttr, sgbm_result, self.combine(sttr, sgbm_result))
        return self.combine(sttr, sgbm_result, self._conflict_roughness_px())

    def _conflict_roughness_px(self) -> float:
        """The conflict rule :meth:`combine` applies: ``near_conflict_roughness_px`` once the
        working size stepped down for near tissue, else none (0)."""
        return self.near_conflict_roughness_px if self.chose_coarser else 0.0

    def _choose_working_size(self, left_rect: np.ndarray, right_rect: np.ndarray, sttr: MatchResult,
                             sgbm_result: MatchResult, result: MatchResult) -> MatchResult:
        """The first downscaled pair's consensus at the smallest size of :attr:`sttr_coarser`
        reached while each step gains ``size_margin`` of the frame trusted; that size matches
        every later pair."""
        first_share = share = trusted_share(result)
        downscale, steps, chosen = sttr.downscale, 0, sttr
        for step, candidate in enumerate(self.sttr_coarser, 1):
            coarse = candidate.match(left_rect, right_rect)
            if coarse.downscale <= downscale:  # no smaller size for this pair
                break
            other = self.combine(coarse, sgbm_result)  # sizes compared by the same rules, conflicts untrusted
            other_share = trusted_share(other)
            if other_share < share + self.size_margin:
                break
            result, share, downscale, steps, chosen = other, other_share, coarse.downscale, step, coarse
        self.coarser_steps = steps
        self.last_parts = (chosen, sgbm_result)
        if steps:
            self._working = self.sttr_coarser[steps - 1]
            result = self.combine(chosen, sgbm_result, self._conflict_roughness_px())
            log.info("STTR matches at 1/%d of the frame's size: at 1/%d it left %.0f %% of the first frame "
                     "trusted, at 1/%d %.0f %%", downscale, sttr.downscale, 100 * first_share, downscale, 100 * share)
        return result


def rule_shares(rule: np.ndarray) -> dict[str, float]:
    """Share of the pixels of an H x W :attr:`MatchResult.rule` map each rule of :data:`RULES`
    decided (the shares add up to 1)."""
    counts = np.bincount(np.asarray(rule, np.uint8).ravel(), minlength=len(RULES))
    if counts.size > len(RULES):
        raise ValueError(f"a rule map holds indices up to {len(RULES) - 1}, this one {counts.size - 1}")
    return {name: float(n) / max(rule.size, 1) for name, n in zip(RULES, counts)}


def trusted_share(result: MatchResult) -> float:
    """Share of the pixels the consensus trusts (positive confidence)."""
    return float(np.count_nonzero(result.confidence > 0)) / max(result.confidence.size, 1)
