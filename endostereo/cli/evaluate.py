"""``endostereo evaluate``: the paper's metrics on a dataset with ground truth."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from endostereo.cli._args import add_group, given_settings
from endostereo.cli.adapt import add_adapt_arguments, config_from_args
from endostereo.matching.settings import MatchingSettings

#: Where evaluate's matching defaults differ from reconstruct's: STTR alone (``sttr+sgbm`` is
#: scored dense, its untrusted pixels too, as STTR's unconfident ones are), at full size.
EVALUATE_DEFAULTS = {"matcher": "sttr", "sttr_max_width": 0}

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
    # The matching group of reconstruct, with evaluate's defaults: STTR alone, always at full size.
    add_group(p, MatchingSettings, "matching", defaults=EVALUATE_DEFAULTS, suppress=False)
    p.add_argument("--max-disparity", type=int, default=128, help="SGBM search range, px, rounded up to 16 (default 128)")
    p.add_argument("--adapt", type=float, default=None, metavar="MINUTES",
                   help="adapt STTR to the dataset's image pairs for MINUTES first (no ground truth used)")
    add_adapt_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the report as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from endostereo.errors import InputError
    from endostereo.matching import build_matcher, torch_device
    from endostereo.train.datasets import FolderStereoDataset
    from endostereo.train.evaluate import evaluate

    if args.matcher == "sgbm" and args.adapt is not None:
        raise InputError("--adapt adapts STTR: it cannot go with --matcher sgbm")
    data = FolderStereoDataset(args.path, args.dataset)
    extra: dict = {}
    settings = MatchingSettings(**given_settings(args, MatchingSettings))
    # SGBM searches 0 .. --max-disparity rounded up to 16, over the whole width.
    window_px = (0, -(-args.max_disparity // 16) * 16 - 1)
    network = None
    if args.adapt is not None:  # adaptation needs the network itself
        from endostereo import sttr

        network = sttr.load(args.model, device=torch_device("auto"))
    matcher = build_matcher(settings, window_px, network=network)
    if args.adapt is not None:
        from endostereo.train.adapt import adapt

        samples = [data[i] for i in range(len(data))]
        extra["before"] = evaluate(matcher, samples).total
        cfg = config_from_args(args, args.adapt, stride=args.stride, max_disparity_px=float(args.max_disparity))
        result = adapt(network, [(s.left, s.right) for s in samples], cfg)
        matcher = build_matcher(settings, window_px, network=result.model)
        extra["adaptation"] = result.to_dict()
    report = evaluate(matcher, (data[i] for i in range(len(data))))
    text = json.dumps({"matcher": matcher.describe(),
                       "dataset": args.dataset, **report.to_dict(), **extra}, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0
