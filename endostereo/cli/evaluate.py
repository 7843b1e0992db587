"""``endostereo evaluate``: the paper's metrics on a dataset with ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

EPILOG = """\
examples:
  endostereo evaluate ../shared/data/middlebury2014_motorcycle_quarter --dataset middlebury
  endostereo evaluate ../shared/data/sceneflow_flyingthings3d_A0032_0006 --dataset sceneflow --matcher sgbm
  endostereo evaluate ../shared/data/scared_d1_keyframe1_rectified --dataset scared --json scared.json
  endostereo evaluate my_data/ --dataset generic --model runs/ft/export.pt --stride 2

Metrics (over non-occluded pixels with ground truth; a pixel flagged occluded or without a
prediction counts as disparity 0, as the paper scores it): px3_error (percent of pixels off by
more than 3 px), epe (mean absolute error, px), occ_iou (occlusion IoU), density (percent of
scored pixels that kept a disparity). Datasets with an occlusion mask only report occ_iou.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="score STTR or SGBM on a dataset with ground truth",
                              description="Score a matcher with the paper's metrics.", epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="PATH", help="dataset folder")
    p.add_argument("--dataset", required=True, choices=("middlebury", "sceneflow", "kitti", "scared", "generic"))
    p.add_argument("--matcher", choices=("sttr", "sgbm"), default="sttr")
    p.add_argument("--model", default="default", help="STTR weights: default (shipped) or a checkpoint file")
    p.add_argument("--stride", type=int, default=3, help="STTR attention stride (default 3)")
    p.add_argument("--mode", choices=("exact", "fast"), default="exact")
    p.add_argument("--max-disparity", type=int, default=128, help="SGBM search range, px, rounded up to 16 (default 128)")
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from endostereo.matching import SgbmMatcher, SttrMatcher
    from endostereo.train.datasets import FolderStereoDataset
    from endostereo.train.evaluate import evaluate

    data = FolderStereoDataset(args.path, args.dataset)
    if args.matcher == "sgbm":
        matcher = SgbmMatcher(num_disparities=-(-args.max_disparity // 16) * 16, block_size=5)
    else:
        matcher = SttrMatcher.load(args.model, stride=args.stride, mode=args.mode)
    report = evaluate(matcher, (data[i] for i in range(len(data))))
    text = json.dumps({"matcher": matcher.describe() if hasattr(matcher, "describe") else args.matcher,
                       "dataset": args.dataset, **report.to_dict()}, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0
