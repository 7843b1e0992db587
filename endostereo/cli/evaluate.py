"""``endostereo evaluate``: the paper's metrics on a dataset with ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from endostereo.cli._args import REFINE_HELP, rounds, scales
from endostereo.cli.adapt import add_adapt_arguments, config_from_args
from endostereo.matching.sttr import DEFAULT_REFINE_ITERATIONS, DEFAULT_SCALES

EPILOG = """\
examples:
  endostereo evaluate ../shared/data/middlebury2014_motorcycle_quarter --dataset middlebury
  endostereo evaluate ../shared/data/sceneflow_flyingthings3d_A0032_0006 --dataset sceneflow --matcher sgbm
  endostereo evaluate ../shared/data/scared_d1_keyframe1_rectified --dataset scared --json scared.json
  endostereo evaluate my_data/ --dataset generic --model runs/ft/export.pt --stride 2
  endostereo evaluate ../shared/data/middlebury2014_motorcycle_quarter --dataset middlebury --adapt 5

--adapt MINUTES first adapts STTR to the dataset's own image pairs (test-time adaptation; the
ground truth is not used, see 'endostereo adapt --help'), then scores: 'total' is after
adaptation, 'before' the same metrics with the starting weights, 'adaptation' what it did.

Metrics (over non-occluded pixels with ground truth; a pixel flagged occluded or without a
prediction counts as disparity 0, as the paper scores it): px3_error (percent of pixels off by
more than 3 px), epe (mean absolute error, px), occ_iou (occlusion IoU), density (percent of
scored pixels that kept a disparity). Datasets with an occlusion mask only report occ_iou.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="score STTR, SGBM or both on a dataset with ground truth",
                              description="Score a matcher with the paper's metrics.", epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="PATH", help="dataset folder")
    p.add_argument("--dataset", required=True, choices=("middlebury", "sceneflow", "kitti", "scared", "generic"))
    p.add_argument("--matcher", choices=("sttr", "sgbm", "sttr+sgbm"), default="sttr",
                   help="sttr (default: STTR alone, at the sizes of --sttr-scales), sgbm, or sttr+sgbm (STTR "
                        "cross-checked by SGBM, reconstruct's default; scored dense, its untrusted pixels too, as STTR's "
                        "unconfident ones are: reconstruct drops them by their confidence 0)")
    p.add_argument("--model", default="default", help="STTR weights: default (shipped) or a checkpoint file")
    p.add_argument("--stride", type=int, default=3, help="STTR attention stride (default 3)")
    p.add_argument("--mode", choices=("exact", "fast"), default="exact")
    p.add_argument("--sttr-max-width", type=int, default=0, metavar="PX",
                   help="match pairs wider than PX with STTR at 1/k of their size, as reconstruct does "
                        "(default 0: always at full size)")
    p.add_argument("--sttr-scales", type=scales, default=DEFAULT_SCALES, metavar="F,F,...",
                   help="match with STTR at these fractions of that size and score the per-pixel median of "
                        "the answers (default " + ",".join(f"{f:g}" for f in DEFAULT_SCALES) + ", as reconstruct "
                        "runs it; 1: one size, as the paper scores the network; docs/sttr.md, "
                        "\"Multi-scale matching\")")
    p.add_argument("--sttr-refine", type=rounds, default=DEFAULT_REFINE_ITERATIONS, metavar="N",
                   help=REFINE_HELP)
    p.add_argument("--max-disparity", type=int, default=128, help="SGBM search range, px, rounded up to 16 (default 128)")
    p.add_argument("--adapt", type=float, default=None, metavar="MINUTES",
                   help="adapt STTR to the dataset's image pairs for MINUTES first (no ground truth used)")
    add_adapt_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from endostereo.errors import InputError
    from endostereo.matching import ConsensusMatcher, SgbmMatcher, SttrMatcher, describe_matcher
    from endostereo.train.datasets import FolderStereoDataset
    from endostereo.train.evaluate import evaluate

    data = FolderStereoDataset(args.path, args.dataset)
    extra: dict = {}
    sgbm = SgbmMatcher(num_disparities=-(-args.max_disparity // 16) * 16, block_size=5)
    with_sgbm = (lambda sttr: ConsensusMatcher(sttr, sgbm)) if args.matcher == "sttr+sgbm" else (lambda sttr: sttr)
    if args.matcher == "sgbm":
        if args.adapt is not None:
            raise InputError("--adapt adapts STTR: it cannot go with --matcher sgbm")
        matcher = sgbm
    else:
        sttr = SttrMatcher.load(args.model, stride=args.stride, mode=args.mode, max_width_px=args.sttr_max_width,
                                scales=args.sttr_scales, refine_iterations=args.sttr_refine)
        matcher = with_sgbm(sttr)
    if args.adapt is not None:
        from endostereo.train.adapt import adapt

        samples = [data[i] for i in range(len(data))]
        extra["before"] = evaluate(matcher, samples).total
        cfg = config_from_args(args, args.adapt, stride=args.stride, max_disparity_px=float(args.max_disparity))
        result = adapt(sttr.model, [(s.left, s.right) for s in samples], cfg)
        matcher = with_sgbm(SttrMatcher(result.model, stride=args.stride, mode=args.mode,
                                        max_width_px=args.sttr_max_width, scales=args.sttr_scales,
                                        refine_iterations=args.sttr_refine))
        extra["adaptation"] = result.to_dict()
    report = evaluate(matcher, (data[i] for i in range(len(data))))
    text = json.dumps({"matcher": describe_matcher(matcher),
                       "dataset": args.dataset, **report.to_dict(), **extra}, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0
