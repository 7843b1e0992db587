"""Evaluation with the paper's metrics.

Scored pixels are the non-occluded pixels with ground truth. A pixel the matcher flags as
occluded (occlusion probability > 0.5) or leaves without a disparity counts as disparity 0, as
the paper scores STTR (so dropping pixels is never free).

Metrics per sample and over a dataset (pixel-weighted):
    ``px3_error``: percent of scored pixels with |d - d_gt| > 3 px.
    ``epe``: mean |d - d_gt| over scored pixels, px.
    ``occ_iou``: IoU of the occluded and non-occluded classes together (the published formula),
        over pixels that are occluded or have ground truth.
    ``density``: percent of scored pixels with a kept (not occluded-flagged, finite) disparity.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from endostereo.matching import Matcher, MatchResult
from endostereo.train.datasets import StereoSample

THRESHOLD_PX = 3.0
OCCLUDED_ABOVE = 0.5


@dataclass
class Counts:
    """Sufficient statistics of the metrics, summable over samples."""

    scored: int = 0
    errors: int = 0
    abs_error_sum: float = 0.0
    kept: int = 0
    iou_num: int = 0
    iou_den: int = 0

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(*(a + b for a, b in zip(vars(self).values(), vars(other).values())))

    def metrics(self) -> dict[str, float | None]:
        has = self.scored > 0
        return {
            "px3_error": 100.0 * self.errors / self.scored if has else None,
            "epe": self.abs_error_sum / self.scored if has else None,
            "occ_iou": self.iou_num / self.iou_den if self.iou_den else None,
            "density": 100.0 * self.kept / self.scored if has else None,
            "scored_px": self.scored,
        }


def scored_pixels(sample: StereoSample, with_disparity: bool = True) -> np.ndarray:
    """H x W bool: the pixels the paper's rules score (labelled, not occluded, and with a ground-truth
    disparity when ``with_disparity``)."""
    mask = sample.valid & ~sample.occ_mask
    if with_disparity:
        mask &= sample.disp > 0
    return mask


def score(result: MatchResult, sample: StereoSample, threshold_px: float = THRESHOLD_PX,
          with_disparity: bool = True) -> Counts:
    """Counts for one prediction against one sample (``with_disparity=False`` when the sample
    has occlusion labels only, like the shared SCARED keyframe)."""
    disp = np.asarray(result.disparity_px, np.float64)
    flagged = np.asarray(result.occlusion_prob) > OCCLUDED_ABOVE
    kept = ~flagged & np.isfinite(disp)
    pred = np.where(kept, disp, 0.0)
    gt_ok = scored_pixels(sample, with_disparity)
    occ = sample.occ_mask & sample.valid
    invalid = ~gt_ok
    inter_occ = np.count_nonzero(flagged & occ)
    union_occ = np.count_nonzero((flagged & ~invalid) | occ)
    inter_noc = np.count_nonzero(~flagged & ~invalid)
    union_noc = np.count_nonzero((~flagged & occ) | ~invalid)
    counts = Counts(iou_num=inter_occ + inter_noc, iou_den=union_occ + union_noc)
    if with_disparity:
        err = np.abs(pred[gt_ok] - sample.disp[gt_ok])
        counts.scored = int(gt_ok.sum())
        counts.errors = int((err > threshold_px).sum())
        counts.abs_error_sum = float(err.sum())
        counts.kept = int(np.count_nonzero(kept & gt_ok))
    return counts


@dataclass
class EvaluationReport:
    per_sample: dict[str, dict] = field(default_factory=dict)
    total: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"total": self.total, "per_sample": self.per_sample}


def evaluate(matcher: Matcher, samples, threshold_px: float = THRESHOLD_PX, progress: bool = True) -> EvaluationReport:
    """Run ``matcher`` on every sample and score it. ``samples``: an iterable of StereoSample."""
    total = Counts()
    report = EvaluationReport()
    for sample in tqdm(samples, desc="evaluate", unit="pair", disable=not progress):
        result = matcher.match(sample.left, sample.right)
        counts = score(result, sample, threshold_px, with_disparity=bool((sample.disp > 0).any()))
        report.per_sample[sample.name] = counts.metrics()
        total = total + counts
    report.total = total.metrics()
    return report
