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
  untrusted, except near tissue: at every working size, STTR's value, trusted, where its disparity
  is at least ``near_disparity_share`` of the frame's width (near tissue, pixel by pixel:
  :func:`near_tissue_disparity_px`) and lies within ``near_disparity_roughness_px`` of a plane;
* SGBM has no answer (no unique match, its left-right check fails, or the pixel lies in the band
  beside a depth edge where block matching fattens the foreground, see :class:`SgbmMatcher`):
  STTR's disparity, trusted where it is smooth, untrusted where it is rough.

Smooth means that the disparity in the ``roughness_window`` around the pixel lies within
``max_roughness_px`` (RMS) of a plane (:func:`plane_fit_residual_px`) and, where STTR's result is
the median of several sizes (:attr:`MatchResult.spread_px`, set by
:class:`~endostereo.matching.multiscale.MultiScaleMatcher`), that the sizes' answers there lie
within ``max_spread_px`` of each other (``max_spread_downscaled_px`` where STTR matched the pair
downscaled, at least ``max_spread_near_px`` at near pixels, :func:`near_tissue_disparity_px`; all
at STTR's working size): the sizes disagree where the network guesses (untextured areas, depth
edges), and there its median can be smooth and wrong. The disparity compared with
SGBM's is STTR's result as given (by default the median refined near its depth edges,
:class:`~endostereo.matching.refine.EdgeRefinedMatcher`, which keeps the spread and the working
size). The occlusion probability is STTR's (its occlusion output is the better one), and so is the
confidence of trusted pixels; untrusted pixels have confidence 0. The map is therefore as dense as
STTR's, for whoever wants a value at every visible pixel (``endostereo evaluate`` scores it so, as
it scores STTR's), while the depth filter of ``reconstruct`` drops the untrusted pixels at any
positive ``--min-confidence``, so its depth maps and mesh are those of the trusted pixels. Where
the two conflict and STTR is smooth, SGBM was wrong less often than STTR when this was measured,
hence SGBM's value there; with STTR shifted onto SGBM, STTR's is the closer one there, but
trusting it everywhere cost the meshes accuracy: it is trusted only at near pixels, and only where
STTR is far flatter than ``max_roughness_px`` asks (docs/reconstruct.md, "Conflicts stay untrusted,
except at near pixels where STTR is planar" and "Conflicts at near pixels").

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

from endostereo.matching.agreement import (  # noqa: F401 (the consensus's terms, named here too)
    DEFAULT_AGREEMENT_PX, DEFAULT_NEAR_DISPARITY_SHARE, agreement_limit_px, local_sttr_weight,
    near_tissue_disparity_px, sttr_offset_px, sttr_window_px,
)
from endostereo.matching.result import Matcher, MatchResult, WindowedMatcher
from endostereo.matching.roughness import DEFAULT_ROUGHNESS_WINDOW, plane_fit_residual_px

log = logging.getLogger(__name__)

#: STTR's disparity is smooth around a pixel when its neighbourhood lies within this RMS distance
#: of a plane, px: smooth pixels fill SGBM's holes, rough ones give way to SGBM where the two
#: disagree (chosen on synthetic recordings, docs/reconstruct.md).
DEFAULT_MAX_ROUGHNESS_PX = 0.2
#: STTR's answers at its several sizes agree at a pixel when they lie within this of each other,
#: px: where they spread further it counts as rough (docs/reconstruct.md, "Decisions"). With one
#: size the rule has nothing to compare.
DEFAULT_MAX_SPREAD_PX = 2.0
#: The same limit where STTR matched the pair downscaled (k > 1: frames wider than
#: ``--sttr-max-width``), px at STTR's working size: there the sizes spread further on surfaces they
#: match well, which the tighter limit would leave untrusted (docs/reconstruct.md, "Decisions").
DEFAULT_MAX_SPREAD_DOWNSCALED_PX = 6.0
#: At near pixels (STTR's disparity at least ``near_disparity_share`` of the frame's width,
#: :func:`near_tissue_disparity_px`) the limit is at least this, px at STTR's working size, at
#: every working size: near tissue's large disparities spread the sizes' answers further on
#: surfaces they match well (docs/reconstruct.md, "Decisions").
DEFAULT_MAX_SPREAD_NEAR_PX = 6.0
#: At every working size, where the two disagree at a near pixel (STTR's disparity at least
#: ``near_disparity_share`` of the frame's width, :func:`near_tissue_disparity_px`), STTR's value is
#: trusted where it lies within this of a plane around the pixel (RMS, px at the pair's size;
#: :class:`ConsensusMatcher` ``near_disparity_roughness_px``; docs/reconstruct.md, "Decisions").
DEFAULT_NEAR_DISPARITY_ROUGHNESS_PX = 0.05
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
#: What decided each pixel (:attr:`MatchResult.rule` of the consensus, an index into this):
#: "agree", both answer within ``agreement_px`` (the value ``agreed`` names, trusted); "sgbm",
#: SGBM's value where the two disagree and STTR is rough there or has no answer (trusted);
#: "conflict", SGBM's value where they disagree and STTR is smooth (untrusted); "sttr", STTR's where
#: SGBM has no answer and STTR is smooth (trusted); "sttr_rough", STTR's there where it is rough
#: (untrusted); "none", neither answers (no disparity); "sttr_near_conflict", STTR's value in a
#: conflict at a near pixel (:func:`near_tissue_disparity_px`) where STTR is planar, trusted, at
#: every working size. The rule map holds indices; the Rerun recording names them, and
#: ``frames.jsonl`` gives each rule's share by name.
RULES = ("none", "agree", "sgbm", "conflict", "sttr", "sttr_rough", "sttr_near_conflict")
#: The rules whose pixels the consensus does not trust: their confidence is 0.
UNTRUSTED_RULES = ("conflict", "sttr_rough")
#: The rules whose pixels it trusts ("none" has no disparity to trust).
TRUSTED_RULES = tuple(r for r in RULES if r not in UNTRUSTED_RULES and r != "none")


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
        max_spread_downscaled_px: that limit where STTR matched the pair downscaled
            (``downscale`` k > 1), px at STTR's working size.
        max_spread_near_px: at near pixels (STTR's disparity at least
            :func:`near_tissue_disparity_px` of ``near_disparity_share``) the limit is at least
            this, px at STTR's working size, at every working size.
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
        near_disparity_share: at every working size, a conflict (both answer, they disagree, STTR
            smooth) whose STTR disparity is at least this share of the frame's width is near tissue
            (:func:`near_tissue_disparity_px`; 0: none is). Near tissue, SGBM's answers at 100 - 400 px
            of disparity are mostly the wrong ones.
        near_disparity_roughness_px: there STTR's value is trusted where its plane-fit residual is
            at most this, px.
    """

    name = "sttr+sgbm"

    def __init__(self, sttr: Matcher, sgbm: WindowedMatcher, agreement_px: float = DEFAULT_AGREEMENT_PX,
                 max_roughness_px: float = DEFAULT_MAX_ROUGHNESS_PX,
                 roughness_window: int = DEFAULT_ROUGHNESS_WINDOW,
                 max_spread_px: float = DEFAULT_MAX_SPREAD_PX,
                 max_spread_downscaled_px: float = DEFAULT_MAX_SPREAD_DOWNSCALED_PX,
                 max_spread_near_px: float = DEFAULT_MAX_SPREAD_NEAR_PX, agreed: str = DEFAULT_AGREED,
                 sgbm_window: str = DEFAULT_SGBM_WINDOW, sttr_offset: str = DEFAULT_STTR_OFFSET,
                 sttr_coarser: Matcher | Sequence[Matcher] | None = None,
                 size_margin: float = DEFAULT_SIZE_MARGIN,
                 near_disparity_share: float = DEFAULT_NEAR_DISPARITY_SHARE,
                 near_disparity_roughness_px: float = DEFAULT_NEAR_DISPARITY_ROUGHNESS_PX) -> None:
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
        if not max_spread_downscaled_px >= 0:
            raise ValueError(f"max_spread_downscaled_px must be >= 0, got {max_spread_downscaled_px}")
        if not max_spread_near_px >= 0:
            raise ValueError(f"max_spread_near_px must be >= 0, got {max_spread_near_px}")
        if not 0 <= near_disparity_share < 1:
            raise ValueError(f"near_disparity_share must be in [0, 1), a share of the frame's width, "
                             f"got {near_disparity_share}")
        if not near_disparity_roughness_px >= 0:
            raise ValueError(f"near_disparity_roughness_px must be >= 0, got {near_disparity_roughness_px}")
        self.sttr, self.sgbm = sttr, sgbm
        self.agreement_px = float(agreement_px)
        self.max_roughness_px = float(max_roughness_px)
        self.roughness_window = int(roughness_window)
        self.max_spread_px = float(max_spread_px)
        self.max_spread_downscaled_px = float(max_spread_downscaled_px)
        self.max_spread_near_px = float(max_spread_near_px)
        self.near_disparity_share = float(near_disparity_share)
        self.near_disparity_roughness_px = float(near_disparity_roughness_px)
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
                "max_spread_downscaled_px": self.max_spread_downscaled_px,
                "max_spread_near_px": self.max_spread_near_px,
                "near_disparity_share": self.near_disparity_share,
                "near_disparity_roughness_px": self.near_disparity_roughness_px,
                "agreed": self.agreed, "sgbm_window": self.sgbm_window, "sttr_offset": self.sttr_offset,
                "sttr_working_size": "auto" if self.sttr_coarser else "fixed",
                **({"size_margin": self.size_margin, "chose_coarser": self.chose_coarser,
                    "coarser_steps": self.coarser_steps} if self.sttr_coarser else {}),
                "sttr": self.sttr.describe(), "sgbm": self.sgbm.describe()}

    def combine(self, sttr: MatchResult, sgbm: MatchResult, near_disparity: bool = False) -> MatchResult:
        """The consensus of two results for the same pair (what :meth:`match` returns, with the
        near-pixel rule it asks for), H x W
        maps at the pair's size (its spread, candidates and downscale are the defaults).

        ``sttr.downscale`` k and ``sgbm.downscale`` j: each worked at 1/k (1/j) of the pair's
        size, so its disparity errors are k (j) times as large; where the two agree they are
        weighted by their inverse variances (``agreed="mean"``: j^2 : k^2, the plain mean at
        k = j; ``"local"``: each one's local variance, with k and j in the floors), and the
        agreement limit is :func:`agreement_limit_px`. ``sttr.spread_px``: how far apart STTR's answers at
        its several sizes lie, px of the pair (None: one size, no spread rule);
        ``max_spread_px`` applies to it at STTR's working size (spread / k; ``max_spread_downscaled_px``
        at k > 1; at least ``max_spread_near_px`` where STTR's disparity is at least
        :func:`near_tissue_disparity_px`, whatever ``near_disparity`` says). With
        ``sttr_offset="sgbm"`` STTR's disparity is shifted by :func:`sttr_offset_px` first, and
        every rule (and the value kept) sees the shifted disparity; the result's
        ``sttr_offset_px`` is that shift (None with ``"none"``). ``near_disparity``: where they
        disagree at a pixel whose STTR disparity is at least :func:`near_tissue_disparity_px` and
        STTR's residual is at most ``near_disparity_roughness_px``, STTR's value, trusted
        ("sttr_near_conflict"; :meth:`match` asks it at every working size, and the working sizes
        are compared with it). False leaves the rule out, for diagnostics: the consensus as
        :meth:`match` gives it asks it."""
        if sttr.disparity_px.shape != sgbm.disparity_px.shape:
            raise ValueError(f"STTR's maps {sttr.disparity_px.shape} and SGBM's {sgbm.disparity_px.shape} differ in shape")
        d_sttr, d_sgbm, k = sttr.disparity_px, sgbm.disparity_px, sttr.downscale
        agreement = agreement_limit_px(self.agreement_px, k, sgbm.downscale)
        near_px = near_tissue_disparity_px(d_sttr.shape[1], self.near_disparity_share)  # inf: no pixel is near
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
                max_spread_px = self.max_spread_px if k == 1 else self.max_spread_downscaled_px
                if self.max_spread_near_px > max_spread_px:
                    max_spread_px = np.where(d_sttr >= near_px, np.float32(self.max_spread_near_px),
                                             np.float32(max_spread_px))
                smooth &= sttr.spread_px <= max_spread_px * k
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
        near_wins = np.zeros_like(conflict)
        if near_disparity and self.near_disparity_share > 0:
            with np.errstate(invalid="ignore"):
                near_wins = conflict & (sttr_residual <= self.near_disparity_roughness_px) & (d_sttr >= near_px)
            disparity[near_wins] = d_sttr[near_wins]
            conflict &= ~near_wins
        sttr_alone = ~sgbm_answers & sttr_answers
        rule = np.zeros(disparity.shape, np.uint8)  # "none"
        for name, where in (("sttr", sttr_alone & smooth), ("sttr_rough", sttr_alone & ~smooth),
                            ("sgbm", sgbm_answers & ~agree), ("conflict", conflict),
                            ("sttr_near_conflict", near_wins), ("agree", agree)):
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
            return self._choose_working_size(left_rect, right_rect, sttr, sgbm_result)
        return self.combine(sttr, sgbm_result, near_disparity=True)

    def _choose_working_size(self, left_rect: np.ndarray, right_rect: np.ndarray, sttr: MatchResult,
                             sgbm_result: MatchResult) -> MatchResult:
        """The first downscaled pair's consensus at the smallest size of :attr:`sttr_coarser`
        reached while each step gains ``size_margin`` of the frame trusted; that size matches
        every later pair. The sizes are compared with the near-pixel rule, which every size gets."""
        first_share = share = trusted_share(self.combine(sttr, sgbm_result, near_disparity=True))
        downscale, steps, chosen = sttr.downscale, 0, sttr
        for step, candidate in enumerate(self.sttr_coarser, 1):
            coarse = candidate.match(left_rect, right_rect)
            if coarse.downscale <= downscale:  # no smaller size for this pair
                break
            other = self.combine(coarse, sgbm_result, near_disparity=True)  # sizes compared by the same rules
            other_share = trusted_share(other)
            if other_share < share + self.size_margin:
                break
            share, downscale, steps, chosen = other_share, coarse.downscale, step, coarse
        self.coarser_steps = steps
        self.last_parts = (chosen, sgbm_result)
        if steps:
            self._working = self.sttr_coarser[steps - 1]
            log.info("STTR matches at 1/%d of the frame's size: at 1/%d it left %.0f %% of the first frame "
                     "trusted, at 1/%d %.0f %%", downscale, sttr.downscale, 100 * first_share, downscale, 100 * share)
        return self.combine(chosen, sgbm_result, near_disparity=True)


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
