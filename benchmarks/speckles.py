"""Speckles and the confidence threshold: what each filter setting keeps, and how wrong it is.

    python3 benchmarks/speckles.py [--model default|FILE] [--sizes 0,100,200,400,800,1600]
                                   [--confidences 0,0.05,0.1,0.2,0.3] [--range 1] [--scales 1,0.75,0.5]
                                   [--picture PNG] [--cache DIR]

Runs STTR (stride 3, exact, at the sizes ``--scales`` names, as reconstruct does) once per sample, then applies ``DepthFilter`` with every speckle size
(px per megapixel, ``--sizes``) and minimum confidence (``--confidences``):

* on the samples with disparity ground truth (Middlebury 2014, Scene Flow): density (kept share of
  the non-occluded pixels with ground truth, %), the 3 px error of the kept pixels (%), and the
  3 px error of the pixels the speckle step removed (%): a speckle filter earns its place when what
  it removes is mostly wrong;
* on the SCARED keyframe as ``endostereo reconstruct`` sees it (the raw pair rectified with its
  calibration, the default depth range): the kept share and the number of regions of kept pixels
  by size (4-neighbours joined within 1 px of disparity) - the speckles a fused mesh would carry -
  beside endostereo's SGBM and the two combined (``sttr+sgbm``, reconstruct's default matcher)
  through the same filter.

``--picture`` writes the SCARED depth maps side by side: STTR before and after the speckle step
(default size), STTR checked by SGBM and SGBM, through the default filters; one colour scale,
white where dropped.
``--cache DIR`` keeps STTR's (before its refinement) and SGBM's outputs between runs (STTR's take minutes
on a CPU).
Not a speed benchmark; it measures what the filter does, which is why it lives here.
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from endostereo.depth import (
    DEFAULT_DEPTH_RANGE_MM, DEFAULT_MIN_CONFIDENCE, DEFAULT_SPECKLE_PX_PER_MPX, DEFAULT_SPECKLE_RANGE_PX, DepthFilter,
    disparity_range_px,
)
from endostereo.matching import DEFAULT_STTR_MAX_WIDTH_PX, MatchingSettings, build_matcher, torch_device
from endostereo.matching.multiscale import DEFAULT_SCALES
from endostereo.matching.refine import DEFAULT_REFINE_ITERATIONS
from endostereo.pipeline.recording import open_recording
from endostereo.sttr import load as load_network
from endostereo.train.datasets import FolderStereoDataset
from endostereo.train.evaluate import THRESHOLD_PX, scored_pixels
from matchers import SavedMatches  # the script beside this one

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TRUTH_SAMPLES = (("middlebury2014_motorcycle_quarter", "middlebury"), ("sceneflow_flyingthings3d_A0032_0006", "sceneflow"))
SCARED_RAW = "scared_d1_keyframe1_raw"
REGION_BINS = ((1, 50), (51, 200), (201, 1000))


class _Identity:
    """A rectification stand-in for samples that are already rectified: depth = disparity, so the
    depth range never drops a pixel and only the occlusion, confidence and speckle steps act."""

    @staticmethod
    def depth_from_disparity(disparity_px: np.ndarray) -> np.ndarray:
        return np.where(disparity_px > 0, 100.0, np.nan).astype(np.float32)


def region_sizes(disparity_px: np.ndarray, keep: np.ndarray, largest_px: int,
                 range_px: float = DEFAULT_SPECKLE_RANGE_PX) -> np.ndarray:
    """Sizes (px) of the connected regions of kept pixels of at most ``largest_px`` pixels, where
    4-neighbours join when their disparities differ by at most ``range_px``."""
    step = int(round(range_px * 16))
    fixed = np.where(keep, np.rint(np.clip(disparity_px, 0, 2047) * 16), -1).astype(np.int16)
    painted = fixed.copy()
    cv2.filterSpeckles(painted, -1, int(largest_px), step)  # paints exactly the small regions
    small = (painted == -1) & keep
    value = fixed.astype(np.int32)
    label = np.where(small, np.arange(small.size).reshape(small.shape), np.iinfo(np.int64).max)
    while True:  # each region ends up labelled with its smallest pixel index
        before = label.copy()
        for axis in (0, 1):
            for shift in (1, -1):
                other = np.roll(label, shift, axis)
                joined = small & np.roll(small, shift, axis) & (np.abs(value - np.roll(value, shift, axis)) <= step)
                edge = [slice(None)] * 2
                edge[axis] = slice(0, 1) if shift == 1 else slice(-1, None)
                joined[tuple(edge)] = False  # no wrap-around
                label = np.where(joined, np.minimum(label, other), label)
        if np.array_equal(label, before):
            break
    return np.unique(label[small], return_counts=True)[1]


def regions_by_size(disparity_px: np.ndarray, keep: np.ndarray) -> list[int]:
    """Number of regions of kept pixels in each :data:`REGION_BINS` size range."""
    sizes = region_sizes(disparity_px, keep, REGION_BINS[-1][1])
    return [int(((sizes >= low) & (sizes <= high)).sum()) for low, high in REGION_BINS]


def truth_rows(matcher, sizes, confidences, range_px: float = DEFAULT_SPECKLE_RANGE_PX):
    print("| sample | min confidence | speckle px/Mpx | density % | 3 px error of kept % | removed as speckles % | 3 px error of removed % |")
    print("|---|---|---|---|---|---|---|")
    for name, kind in TRUTH_SAMPLES:
        sample = FolderStereoDataset(SHARED / name, kind)[0]
        match = matcher.match(sample.left, sample.right)
        scored = scored_pixels(sample) & ~sample.occ_mask
        wrong = np.abs(match.disparity_px - sample.disp) > THRESHOLD_PX
        for conf in confidences:
            before, _ = DepthFilter(min_confidence=conf, speckle_px_per_mpx=0).apply(match, _Identity())
            for size in sizes:
                keep, _ = DepthFilter(min_confidence=conf, speckle_px_per_mpx=size,
                                      speckle_range_px=range_px).apply(match, _Identity())
                removed = before & ~keep & scored
                kept = keep & scored
                print(f"| {kind} | {conf:g} | {size:g} | {100 * kept.sum() / scored.sum():.1f} | "
                      f"{100 * (wrong & kept).sum() / max(kept.sum(), 1):.2f} | {100 * removed.sum() / scored.sum():.2f} | "
                      f"{100 * (wrong & removed).sum() / max(removed.sum(), 1):.1f} |")


def scared_rows(settings: MatchingSettings, network, wrap, sizes, confidences, picture: Path | None):
    recording = open_recording(SHARED / SCARED_RAW)
    frame = next(iter(recording.source.frames()))
    rect = recording.rectification
    left, right = rect.rectify(frame.left, frame.right)
    valid = rect.valid_left
    # The consensus as reconstruct built it with the fixed 20 - 250 mm range of the date these figures
    # were measured; its two sides are kept for rows of their own.
    matcher = build_matcher(settings, disparity_range_px(rect, DEFAULT_DEPTH_RANGE_MM), image_width=left.shape[1],
                            network=network, wrap=wrap)
    sttr, sgbm = matcher.sttr.match(left, right), matcher.sgbm.match(left, right)
    labels = " | ".join(f"regions {a}-{b} px" for a, b in REGION_BINS)
    # No ground truth here: SGBM's kept matches stand in for it (share off by more than 3 px).
    reference, _ = DepthFilter().apply(sgbm, rect, valid)
    print(f"\n| SCARED d1 kf1 ({left.shape[1]}x{left.shape[0]}) | min confidence | speckle px/Mpx | kept % | {labels} "
          "| kept off SGBM % | removed off SGBM % |")
    print("|---|---|---|---|" + "---|" * (len(REGION_BINS) + 2))
    consensus = matcher.combine(sttr, sgbm)
    rows = (("STTR", sttr, confidences), ("STTR+SGBM", consensus, [DEFAULT_MIN_CONFIDENCE["sttr+sgbm"]]),
            ("SGBM", sgbm, confidences[:1]))
    for label, match, row_confidences in rows:
        disagrees = np.abs(match.disparity_px - sgbm.disparity_px) > THRESHOLD_PX
        for conf in row_confidences:
            before, _ = DepthFilter(min_confidence=conf, speckle_px_per_mpx=0).apply(match, rect, valid)
            for size in sizes:
                keep, _ = DepthFilter(min_confidence=conf, speckle_px_per_mpx=size).apply(match, rect, valid)
                counts = " | ".join(str(c) for c in regions_by_size(match.disparity_px, keep))
                kept, removed = keep & reference, before & ~keep & reference
                if label == "SGBM":
                    agreement = "- | -"
                else:
                    agreement = (f"{100 * disagrees[kept].mean():.1f} | "
                                 + (f"{100 * disagrees[removed].mean():.1f}" if removed.any() else "-"))
                print(f"| {label} | {conf:g} | {size:g} | {100 * keep.mean():.1f} | {counts} | {agreement} |")
    if picture is not None:
        panels = []
        _, before = DepthFilter(speckle_px_per_mpx=0).apply(sttr, rect, valid)
        near, far = np.nanpercentile(before, [1, 99])  # one colour scale for both panels
        sttr_conf, sgbm_conf = DEFAULT_MIN_CONFIDENCE["sttr"], DEFAULT_MIN_CONFIDENCE["sgbm"]
        for label, match, size, conf in (
                ("STTR, occlusion filter only", sttr, 0, 0.0),
                ("STTR, default filters", sttr, DEFAULT_SPECKLE_PX_PER_MPX, sttr_conf),
                ("STTR + SGBM (default matcher)", consensus, DEFAULT_SPECKLE_PX_PER_MPX, sttr_conf),
                ("SGBM, default filters", sgbm, DEFAULT_SPECKLE_PX_PER_MPX, sgbm_conf)):
            keep, depth = DepthFilter(min_confidence=conf, speckle_px_per_mpx=size).apply(match, rect, valid)
            scaled = np.clip((depth - near) / max(far - near, 1e-6), 0, 1)
            colour = cv2.applyColorMap(np.nan_to_num(255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
            colour[~keep] = 255
            cv2.putText(colour, label, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.3, (0, 0, 0), 3, cv2.LINE_AA)
            panels.append(colour)
        gap = np.full((panels[0].shape[0], 16, 3), 255, np.uint8)
        top = np.concatenate([panels[0], gap, panels[1]], axis=1)
        bottom = np.concatenate([panels[2], gap, panels[3]], axis=1)
        both = np.concatenate([top, np.full((16, top.shape[1], 3), 255, np.uint8), bottom], axis=0)
        scale = 1600 / both.shape[1]
        cv2.imwrite(str(picture), cv2.resize(both, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
        print(f"\nwrote {picture}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--sizes", default="0,100,200,400,800,1600", help="speckle sizes, px per megapixel")
    parser.add_argument("--confidences", default="0,0.05,0.1,0.2,0.3", help="minimum confidences")
    parser.add_argument("--range", type=float, default=DEFAULT_SPECKLE_RANGE_PX,
                        help="disparity step within one region on the ground-truth samples, px (default 1)")
    parser.add_argument("--picture", type=Path, help="write the SCARED depth maps before / after as this PNG")
    parser.add_argument("--cache", type=Path, help="keep STTR's and SGBM's outputs in this folder")
    parser.add_argument("--scales", default=",".join(f"{f:g}" for f in DEFAULT_SCALES),
                        help="STTR's sizes, fractions of the working size (default: reconstruct's; 1: one size)")
    parser.add_argument("--refine", type=int, default=DEFAULT_REFINE_ITERATIONS,
                        help=f"rounds of refinement near STTR's depth edges (default: reconstruct's, "
                             f"{DEFAULT_REFINE_ITERATIONS}; 0: none)")
    args = parser.parse_args()
    sizes = [float(v) for v in args.sizes.split(",")]
    confidences = [float(v) for v in args.confidences.split(",")]
    # As reconstruct runs it: pairs wider than its default are matched at a whole fraction of their size.
    # Without the sub-pixel correction: these figures are measured without it (it would wrap the
    # matcher, whose two sides scared_rows reads).
    settings = MatchingSettings(model=args.model, stride=3, mode="exact", sttr_max_width=DEFAULT_STTR_MAX_WIDTH_PX,
                                sttr_scales=args.scales, sttr_refine=args.refine, subpixel_rounds=0)
    network = load_network(args.model, device=torch_device("auto"))
    wrap = None if args.cache is None else (lambda inner: SavedMatches(inner, args.cache, args.model))
    # STTR alone searches no SGBM window.
    alone = build_matcher(dataclasses.replace(settings, matcher="sttr"), (0, 0), network=network, wrap=wrap)
    truth_rows(alone, sizes, confidences, args.range)
    scared_rows(settings, network, wrap, sizes, confidences, args.picture)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "speckles")
