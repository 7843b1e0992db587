"""STTR at several sizes, refined near depth edges or not: which err least, and how far apart the sizes' answers are where they err.

    python3 benchmarks/sttr_scales.py [--model default|FILE] [--sets 1 0.75 1,0.75,0.5 ...] [--pairs 6] [--refine 3]

Matches every pair once at each size any set names (``build_matcher``'s STTR with that one scale
and no refinement: the pair resized by INTER_AREA, the answer resized back and its disparity
scaled), then scores each set's per-pixel median (``median_of_sizes``, what ``MultiScaleMatcher``
with ``scales=SET`` returns) by the paper's rules (docs/model-card.md):

* the shared samples with ground truth: Middlebury 2014 and Scene Flow (3 px error %, EPE px), SCARED
  (occlusion IoU);
* held out from everything chosen here: flying shapes at 960 x 540 (``endostereo.synth.shapes``, the
  current generator, seed 999) and synthetic laparoscopy at 640 x 512 (``SyntheticStereoDataset``,
  seed 999), ``--pairs`` each, 3 px error % over their non-occluded pixels;
* time: the set's network time per pair relative to one full size (the sum of its sizes' times).

Each set has a second row, "+ refined": the median refined near its depth edges for ``--refine``
rounds with the sizes' answers as candidates (``refine_result``, what ``build_matcher``'s STTR with
``sttr_scales=SET`` returns by default, :mod:`endostereo.matching.refine`); its time adds the
refinement's to the network's.

Then, for the default set, the 3 px error of the median by how far apart the sizes' disparities are
(largest - smallest, px at the pair's size) on the two samples: what the consensus's --max-spread
rests on. Not a speed benchmark (the time column is a ratio); it measures accuracy.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from endostereo import sttr
from endostereo.matching import MatchResult, MatchingSettings, build_matcher
from endostereo.matching.multiscale import DEFAULT_SCALES, check_scales, median_of_sizes
from endostereo.matching.refine import DEFAULT_REFINE_ITERATIONS, RefineConfig, refine_result
from endostereo.train.datasets import FolderStereoDataset
from endostereo.train.evaluate import OCCLUDED_ABOVE, THRESHOLD_PX, score, scored_pixels

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = (("middlebury2014_motorcycle_quarter", "middlebury"), ("sceneflow_flyingthings3d_A0032_0006", "sceneflow"),
           ("scared_d1_keyframe1_rectified", "scared"))
SPREAD_BINS_PX = ((0, 1), (1, 2), (2, 3), (3, 5), (5, 10), (10, np.inf))


def held_out(kind: str, pairs: int):
    """(left, right, disparity px, scored mask) of ``pairs`` synthetic pairs never chosen on."""
    if kind == "shapes":
        from endostereo.synth.shapes import ShapesStereoDataset
        data = ShapesStereoDataset(size=(960, 540), seed=999, length=pairs)
    else:
        from endostereo.synth.dataset import SyntheticStereoDataset
        data = SyntheticStereoDataset(size=(640, 512), seed=999, length=pairs)
    for i in range(pairs):
        item = data[i]
        gt = item["disp"]
        yield item["left"], item["right"], gt, ~item["occ_mask"] & np.isfinite(gt) & (gt > 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--sets", nargs="+", default=["1", "0.75", "1,0.75,0.5", "0.65,0.75,0.85,0.95",
                                                       "0.7,0.75,0.8,0.85,0.9,0.95,1"],
                        help="sets of sizes, each comma-separated fractions of the pair's size")
    parser.add_argument("--pairs", type=int, default=6, help="held-out synthetic pairs of each kind")
    parser.add_argument("--data", type=Path, default=SHARED)
    parser.add_argument("--refine", type=int, default=DEFAULT_REFINE_ITERATIONS,
                        help=f"rounds of refinement of the refined rows (default {DEFAULT_REFINE_ITERATIONS})")
    args = parser.parse_args()
    sets = [check_scales(float(v) for v in text.split(",")) for text in args.sets]
    sizes = sorted({f for s in sets for f in s}, reverse=True)
    model = sttr.load(args.model)
    # STTR alone searches no SGBM window; the pairs are matched at their own size (no max width).
    one = {f: build_matcher(MatchingSettings(matcher="sttr", model=args.model, sttr_max_width=0, sttr_scales=(f,),
                                             sttr_refine=0, subpixel_rounds=0), (0, 0), network=model)
           for f in sizes}
    seconds = {f: 0.0 for f in sizes}
    refinement = RefineConfig(iterations=args.refine)
    labels = [",".join(f"{f:g}" for f in s) for s in sets]
    refine_seconds = {label: 0.0 for label in labels}

    def results(left, right, by_size) -> dict[str, MatchResult]:
        """Each set's median, and it refined (key ``LABEL + refined``)."""
        out = {}
        for s, label in zip(sets, labels):
            chosen = [by_size[f] for f in s]
            median = out[label] = median_of_sizes(chosen)
            start = time.perf_counter()
            out[label + " + refined"] = refine_result(left, right, median, refinement)
            refine_seconds[label] += time.perf_counter() - start
        return out

    def answers(left, right) -> dict[float, MatchResult]:
        out = {}
        for f in sizes:
            start = time.perf_counter()
            out[f] = one[f].match(left, right)
            seconds[f] += time.perf_counter() - start
        return out

    rows: dict[str, list[str]] = {k: [] for label in labels for k in (label, label + " + refined")}
    spread_rows = []
    for name, kind in SAMPLES:
        sample = FolderStereoDataset(args.data / name, kind)[0]
        by_size = answers(sample.left, sample.right)
        for label, result in results(sample.left, sample.right, by_size).items():
            m = score(result, sample, with_disparity=kind != "scared").metrics()
            rows[label].append(f"{m['occ_iou']:.3f}" if kind == "scared" else f"{m['px3_error']:.2f} / {m['epe']:.2f}")
        if kind != "scared" and all(f in by_size for f in DEFAULT_SCALES):
            default = [by_size[f] for f in DEFAULT_SCALES]
            median = median_of_sizes(default)
            spread = median.spread_px
            d = np.where(median.occlusion_prob > OCCLUDED_ABOVE, 0.0, median.disparity_px)
            scored = scored_pixels(sample)
            bad = np.abs(d - sample.disp) > THRESHOLD_PX
            for lo, hi in SPREAD_BINS_PX:
                m = scored & (spread >= lo) & (spread < hi)
                spread_rows.append((kind, f"{lo:g} - {hi:g}", 100.0 * m.sum() / scored.sum(), 100.0 * bad[m].mean()))
    for kind in ("shapes", "laparoscopy"):
        bad = {label: [0, 0] for label in rows}
        for left, right, gt, scored in held_out(kind, args.pairs):
            by_size = answers(left, right)
            for label, m in results(left, right, by_size).items():
                d = np.where(m.occlusion_prob > OCCLUDED_ABOVE, 0.0, m.disparity_px)
                bad[label][0] += int((scored & (np.abs(d - gt) > THRESHOLD_PX)).sum())
                bad[label][1] += int(scored.sum())
        for label, (wrong, total) in bad.items():
            rows[label].append(f"{100.0 * wrong / total:.2f}")
    for s, label in zip(sets, labels):
        network = sum(seconds[f] for f in s)
        for key, spent in ((label, network), (label + " + refined", network + refine_seconds[label])):
            rows[key].append(f"{spent / seconds[1.0]:.2f}" if 1.0 in seconds else "")

    print(f"| sizes | Middlebury 3 px % / EPE | Scene Flow 3 px % / EPE | SCARED occ IoU | shapes 960x540 3 px % "
          f"({args.pairs} pairs) | laparoscopy 640x512 3 px % | time vs one size |")
    print("|---|---|---|---|---|---|---|")
    for label, values in rows.items():
        print(f"| {label} | " + " | ".join(values) + " |")
    pairs = len(SAMPLES) + 2 * args.pairs
    print(f"\nSeconds per pair (mean of {pairs}): the network at one size {seconds.get(1.0, float('nan')) / pairs:.2f}; "
          + "; ".join(f"refining {label} {refine_seconds[label] / pairs:.2f}" for label in labels))
    print(f"\n| sample | spread of sizes {','.join(f'{f:g}' for f in DEFAULT_SCALES)} px | share of scored pixels % "
          f"| 3 px error of the median % |")
    print("|---|---|---|---|")
    for kind, label, share, error in spread_rows:
        print(f"| {kind} | {label} | {share:.1f} | {error:.1f} |")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "sttr_scales")
