"""What the context adjustment layer (CAL) does to STTR's disparity, on the shared samples.

    python3 benchmarks/cal_effect.py [--model default|FILE ...] [--stride 3] [--mode fast|exact] [--breakdown]

For every model and every sample with disparity ground truth (Middlebury 2014, Scene Flow), prints
3 px error (%) and EPE (px) by the paper's rules (docs/model-card.md) for three disparities that
share the network's final occlusion flags, so only the disparity differs:

* final: the network's output (raw disparity refined by the CAL with the left image);
* raw: the raw disparity, up-sampled by nearest neighbour as the CAL receives it (CAL bypassed);
* CAL, flat image: the CAL applied to the same raw disparity with a constant (mean-grey) image,
  which shows how much of the CAL's effect comes from what it reads in the image.

With ``--breakdown``, also the 3 px error of final and raw disparity by how textured the left image
is (standard deviation of the grey image over 7 x 7 px, grey levels), by the distance to the
nearest depth edge of the ground truth (|gradient| of the disparity > 8 px per Sobel unit, or an
occluded pixel), px, and by the true disparity, px; and, where the raw disparity is already within
1 px of the truth, how far the layer moves it (percentiles of |final - raw|, px) and its median
signed error (final - truth, px): what the layer costs on pixels it cannot improve.

Not a speed benchmark; it measures where the error comes from, which is why it lives here.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

import endostereo.sttr as sttr
from endostereo.sttr.predict import normalise, precision_context
from endostereo.matching import MatchResult
from endostereo.train.datasets import FolderStereoDataset
from endostereo.train.evaluate import OCCLUDED_ABOVE, THRESHOLD_PX, score, scored_pixels

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = (("middlebury2014_motorcycle_quarter", "middlebury"), ("sceneflow_flyingthings3d_A0032_0006", "sceneflow"))


def _scores(disparity_px: np.ndarray, occlusion_prob: np.ndarray, sample) -> tuple[float, float]:
    """(3 px error %, EPE px) by endostereo evaluate's rules."""
    m = score(MatchResult(disparity_px, occlusion_prob, np.ones_like(occlusion_prob)), sample).metrics()
    return m["px3_error"], m["epe"]


@torch.no_grad()
def cal_effect(model: sttr.STTR, sample, stride: int, mode: str) -> tuple[dict[str, tuple[float, float]], tuple]:
    """({row name: (3 px error %, EPE px)}, (final, raw, flagged)) of one model on one sample; the
    last three are H x W arrays: final and raw disparity (px) and the final occlusion flags."""
    device = next(model.parameters()).device
    left, right = normalise(sample.left, device), normalise(sample.right, device)
    with precision_context(mode, device):
        out = model(left, right, stride=stride)
        low_res = out["disparity_low_res"]
        # The layer's disparity branch never sees the occlusion, so zeros stand in for it; the
        # all-zero normalised image is the ImageNet mean grey.
        flat, _ = model.regression_head.refine(low_res, torch.zeros_like(low_res), torch.zeros_like(left))
    occlusion = out["occlusion"][0].float().cpu().numpy()
    raw = F.interpolate(low_res[:, None].float(), size=sample.disp.shape, mode="nearest")[0, 0].cpu().numpy()
    final = out["disparity"][0].float().cpu().numpy()
    return {
        "final": _scores(final, occlusion, sample),
        "raw (CAL bypassed)": _scores(raw, occlusion, sample),
        "CAL, flat image": _scores(flat[0].float().cpu().numpy(), occlusion, sample),
    }, (final, raw, occlusion > OCCLUDED_ABOVE)


TEXTURE_BINS = ((0, 3), (3, 6), (6, 12), (12, 25), (25, 256))
EDGE_BINS_PX = ((0, 2), (2, 5), (5, 10), (10, 20), (20, 10_000))
DISPARITY_BINS_PX = ((0, 16), (16, 32), (32, 64), (64, 96), (96, 128), (128, 10_000))


def breakdown(final_px: np.ndarray, raw_px: np.ndarray, flagged: np.ndarray, sample) -> list[tuple[str, int, float, float]]:
    """(bin, scored pixels, final 3 px error %, raw 3 px error %) by texture, by edge distance and
    by true disparity."""
    scored = scored_pixels(sample)
    bad = {name: (np.abs(np.where(flagged, 0.0, d) - sample.disp) > THRESHOLD_PX) for name, d in
           (("final", final_px), ("raw", raw_px))}
    grey = cv2.cvtColor(sample.left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(grey, (7, 7))
    texture = np.sqrt(np.maximum(cv2.blur(grey * grey, (7, 7)) - mean * mean, 0.0))
    gt = sample.disp.astype(np.float32)
    gradient = np.abs(cv2.Sobel(gt, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(gt, cv2.CV_32F, 0, 1))
    edges = ((gradient > 8) & (gt > 0)) | (sample.occ_mask & sample.valid)
    edge_px = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3)
    rows = []
    for label, values, bins in (("texture sd", texture, TEXTURE_BINS), ("edge distance px", edge_px, EDGE_BINS_PX),
                                ("true disparity px", gt, DISPARITY_BINS_PX)):
        for lo, hi in bins:
            m = scored & (values >= lo) & (values < hi)
            if m.any():
                rows.append((f"{label} {lo} - {hi}", int(m.sum()), 100.0 * bad["final"][m].mean(), 100.0 * bad["raw"][m].mean()))
    return rows


def residual_on_good(final_px: np.ndarray, raw_px: np.ndarray, sample) -> tuple[int, np.ndarray, float]:
    """(pixels, |final - raw| at the 50/75/90/95th percentiles (px), median final - truth (px)) over
    the scored pixels whose raw disparity is within 1 px of the truth."""
    good = scored_pixels(sample) & (np.abs(raw_px - sample.disp) < 1.0)
    moved = np.abs(final_px - raw_px)[good]
    return int(good.sum()), np.percentile(moved, [50, 75, 90, 95]), float(np.median((final_px - sample.disp)[good]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", default=["default"], help="default and/or checkpoint files")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--mode", choices=("fast", "exact"), default="fast")
    parser.add_argument("--data", type=Path, default=SHARED, help=f"the shared samples (default {SHARED})")
    parser.add_argument("--breakdown", action="store_true", help="also 3 px error by texture, by distance to depth edges and by true disparity")
    args = parser.parse_args()
    samples = [(kind, FolderStereoDataset(args.data / name, kind)[0]) for name, kind in SAMPLES]
    print(f"| model | sample | disparity | 3 px error % | EPE px |  (stride {args.stride}, {args.mode} mode)")
    print("|---|---|---|---|---|")
    for source in args.model:
        model = sttr.load(source)
        for kind, sample in samples:
            scores, maps = cal_effect(model, sample, args.stride, args.mode)
            for row, (px3, epe) in scores.items():
                print(f"| {source} | {kind} | {row} | {px3:.2f} | {epe:.2f} |", flush=True)
            if args.breakdown:
                for name, n, final_err, raw_err in breakdown(*maps, sample):
                    print(f"|   | {kind} | {name} ({n} px) | final {final_err:.1f} / raw {raw_err:.1f} | |", flush=True)
                final, raw, _ = maps
                n, moved, bias = residual_on_good(final, raw, sample)
                print(f"|   | {kind} | raw within 1 px ({n} px): layer moves it 50/75/90/95 % "
                      f"{' / '.join(f'{v:.2f}' for v in moved)} px, median final - truth {bias:+.2f} px | | |", flush=True)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "cal_effect")
