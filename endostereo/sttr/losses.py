"""The paper's training losses (Sec. 3.5) and the published evaluation metrics.

Pixels with ground-truth disparity <= 0 carry no disparity supervision (datasets set occluded
pixels to 0); occluded pixels supervise the dustbin and the occlusion head instead.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

EPS = 1e-6
PX_THRESHOLD = 3.0


@dataclass(frozen=True)
class LossWeights:
    rr: float = 1.0
    l1_raw: float = 1.0
    l1: float = 1.0
    occ_be: float = 1.0


def _sample(t: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    return t.index_select(1, rows).index_select(2, cols)


def sttr_losses(outputs: dict, disp: Tensor, occ_mask: Tensor, weights: LossWeights = LossWeights(),
                max_disp: float | None = None) -> dict[str, Tensor] | None:
    """Relative response loss, smooth L1 on raw and final disparity, binary entropy on occlusion.

    Args:
        outputs: the network's training-mode outputs (``disparity``, ``disparity_low_res``,
            ``occlusion``, ``gt_response``, ``gt_response_occ_left/right``, ``sampled_rows/cols``).
        disp: N x H x W ground truth disparity, px (<= 0: no ground truth).
        occ_mask: N x H x W bool, left pixels occluded in the right image.
        max_disp: ground truth at or above this counts as invalid (None: no limit).

    Returns:
        ``rr``, ``l1_raw``, ``l1``, ``occ_be`` and their weighted sum ``aggregated`` (scalars),
        or None when no pixel (or no pixel the attention samples) has ground truth.
    """
    invalid = disp <= 0.0
    if max_disp is not None:
        invalid = invalid | (disp >= max_disp)
    if bool(invalid.all()):
        return None
    rows, cols = outputs["sampled_rows"], outputs["sampled_cols"]
    invalid_s = _sample(invalid, rows, cols)
    if bool(invalid_s.all()):  # no label at the attention's rows and columns: nothing to learn here
        return None

    rr_terms = [-torch.log(outputs["gt_response"] + EPS)[~invalid_s]]
    for key in ("gt_response_occ_left", "gt_response_occ_right"):
        if key in outputs:
            rr_terms.append(-torch.log(outputs[key] + EPS))
    losses = {
        "rr": torch.cat(rr_terms).mean(),
        "l1_raw": F.smooth_l1_loss(outputs["disparity_low_res"][~invalid_s], _sample(disp, rows, cols)[~invalid_s]),
        "l1": F.smooth_l1_loss(outputs["disparity"][~invalid], disp[~invalid]),
    }
    occ = outputs["occlusion"]
    losses["occ_be"] = torch.cat([-torch.log(occ[occ_mask] + EPS), -torch.log(1.0 - occ[~invalid] + EPS)]).mean()
    losses["aggregated"] = sum(losses[k] * getattr(weights, k) for k in ("rr", "l1_raw", "l1", "occ_be"))
    return losses


@torch.no_grad()
def sttr_metrics(disparity: Tensor, occlusion: Tensor, disp: Tensor, occ_mask: Tensor,
                 threshold_px: float = PX_THRESHOLD) -> dict[str, float]:
    """The published criterion's metrics on pixels with ground truth (disp > 0).

    Returns ``error_px`` (count with |error| > threshold), ``total_px``, ``epe`` (px) and
    ``iou`` (occlusion IoU over occluded and non-occluded classes, occlusion > 0.5).
    """
    invalid = disp <= 0.0
    err = (disparity[~invalid] - disp[~invalid]).abs()
    pred = occlusion > 0.5
    inter_occ = (pred & occ_mask).sum()
    union_occ = ((pred & ~invalid) | occ_mask).sum()
    inter_noc = (~pred & ~invalid).sum()
    union_noc = ((~pred & occ_mask) | ~invalid).sum()
    return {
        "error_px": int((err > threshold_px).sum()),
        "total_px": int((~invalid).sum()),
        "epe": float(err.mean()),
        "iou": float((inter_occ + inter_noc).float() / (union_occ + union_noc)),
    }
