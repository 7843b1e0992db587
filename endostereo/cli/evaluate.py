"""``endostereo evaluate``: the paper's metrics on a dataset with ground truth."""
from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from endostereo.cli._args import add_group, given_settings
from endostereo.cli.adapt import add_adapt_arguments, config_from_args
from endostereo.matching.settings import MatchingSettings

#: Where evaluate's matching defaults differ from reconstruct's: every pair at full size. The
#: matcher is reconstruct's, STTR checked by SGBM, scored dense (its untrusted pixels too, as
#: STTR's unconfident ones are); ``--matcher sttr --sttr-scales 1 --sttr-refine 0
#: --subpixel-rounds 0`` scores the network alone (docs/model-card.md).
EVALUATE_DEFAULTS = {"sttr_max_width": 0}
#: SGBM's search range with ``--matcher sgbm`` when ``--max-disparity`` is not given, px.
SGBM_MAX_DISPARITY = 128

EPILOG = """\
examples:
  endostereo evaluate ../shared/data/middlebury2014_motorcycle_quarter --dataset middlebury
  endostereo evaluate ../shared/data/sceneflow_flyingthings3d_A0032_0006 --dataset sceneflow --matcher sgbm
  endostereo evaluate ../shared/data/scared_d1_keyframe1_rectified --dataset scared --json scared.json
  endostereo evaluate scared/dataset_8/keyframe_* scared/dataset_9/keyframe_* --dataset scared --json test.json
  endostereo evaluate SERV-CT/Experiment_1 SERV-CT/Experiment_2 --dataset servct
  endostereo evaluate my_data/ --dataset generic --model runs/ft/export.pt --stride 2
  endostereo evaluate ../shared/data/middlebury2014_motorcycle_quarter --dataset middlebury --adapt 5

The default matcher is reconstruct's, STTR checked by SGBM; '--matcher sttr' scores STTR with its
three sizes, refinement and sub-pixel correction, '--matcher sttr --sttr-scales 1 --sttr-refine 0
--subpixel-rounds 0' the network alone.

--adapt MINUTES first adapts STTR to the dataset's own image pairs (test-time adaptation; the
ground truth is not used, see 'endostereo adapt --help'), then scores: 'total' is after
adaptation, 'before' the same metrics with the starting weights, 'adaptation' what it did.

Metrics (over non-occluded pixels with ground truth; a pixel flagged occluded or without a
prediction counts as disparity 0, as the paper scores it): px3_error (percent of pixels off by
more than 3 px), epe (mean absolute error, px), occ_iou (occlusion IoU), density (percent of
scored pixels that kept a disparity). Datasets with an occlusion mask only report occ_iou.

Depth against the dataset's own ground truth (docs/datasets.md): a SCARED keyframe folder as
downloaded (left_depth_map.tiff beside Left_Image.png) and SERV-CT experiments are rectified,
matched and filtered as reconstruct does it, with reconstruct's matching defaults (the defaults
shown above are for the disparity datasets), and the depth is mapped back to the raw left camera
and scored there, as the SCARED challenge does: depth_mae_mm (mean |predicted - true| depth over
pixels known in both), coverage (share of the image with ground truth), assessed (known in both),
predicted (share of the ground truth with a prediction); SERV-CT adds px3_error and epe in its
rectified pair. Keyframes whose ground truth covers under 10 % of the image are not scored. The
total is the mean over keyframes; one line per keyframe and per dataset (the keyframe's parent
folder). --json writes {"total", "datasets", "keyframes"}.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="score STTR, SGBM or both on a dataset with ground truth",
                              description="Score a matcher with the paper's metrics.", epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="dataset folder; several SCARED keyframe folders or SERV-CT experiments are scored together")
    p.add_argument("--dataset", required=True, choices=("middlebury", "sceneflow", "kitti", "scared", "servct", "generic"),
                   help="scared: a keyframe folder as downloaded (depth error in mm), or STTR's rectified "
                        "SCARED sample (disparity and occlusion); servct: SERV-CT experiments")
    # The matching group of reconstruct, with evaluate's defaults for disparity datasets (every pair
    # at full size); depth datasets take reconstruct's, as their depth is reconstruct's.
    add_group(p, MatchingSettings, "matching", defaults=EVALUATE_DEFAULTS)
    p.add_argument("--max-disparity", type=int, default=None, metavar="PX",
                   help=f"SGBM searches 0 .. PX, rounded up to 16. Default: with --matcher sgbm {SGBM_MAX_DISPARITY}; "
                        "with sttr+sgbm the disparities STTR finds in each pair, up to half the first pair's width "
                        f"(no fixed range, as reconstruct). --adapt's SGBM labels search 0 .. PX (default "
                        f"{SGBM_MAX_DISPARITY}). SCARED keyframes and SERV-CT: the rig's plausible depth range")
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

    given = given_settings(args, MatchingSettings)
    if _scored_in_depth(args.paths, args.dataset):
        return _run_depth(args, MatchingSettings(**given))
    settings = MatchingSettings(**{**EVALUATE_DEFAULTS, **given})
    if settings.matcher == "sgbm" and args.adapt is not None:
        raise InputError("--adapt adapts STTR: it cannot go with --matcher sgbm")
    if len(args.paths) > 1:
        raise InputError(f"--dataset {args.dataset} scores one folder; got {len(args.paths)}")
    data = FolderStereoDataset(args.paths[0], args.dataset)
    # Each pair is read once: the first one, which sets the consensus's SGBM bound, is kept for scoring.
    samples = [data[0]]
    extra: dict = {}
    window_px, image_width = _sgbm_window(settings.matcher, args.max_disparity, samples[0].left.shape[1])
    network = None
    if args.adapt is not None:  # adaptation needs the network itself
        from endostereo import sttr

        network = sttr.load(settings.model, device=torch_device("auto"))
    matcher = build_matcher(settings, window_px, image_width=image_width, network=network)
    if args.adapt is not None:
        from endostereo.train.adapt import adapt

        samples += [data[i] for i in range(1, len(data))]  # adaptation needs them all in memory
        extra["before"] = evaluate(matcher, samples).total
        labels_px = SGBM_MAX_DISPARITY if args.max_disparity is None else args.max_disparity
        cfg = config_from_args(args, args.adapt, stride=settings.stride, max_disparity_px=float(labels_px))
        result = adapt(network, [(s.left, s.right) for s in samples], cfg)
        matcher = build_matcher(settings, window_px, image_width=image_width, network=result.model)
        extra["adaptation"] = result.to_dict()
    report = evaluate(matcher, itertools.chain(samples, (data[i] for i in range(len(samples), len(data)))))
    text = json.dumps({"matcher": matcher.describe(),
                       "dataset": args.dataset, **report.to_dict(), **extra}, indent=2)
    print(text)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


def _sgbm_window(matcher: str, max_disparity_px: int | None, first_width_px: int) -> tuple[tuple[int, int], int | None]:
    """(smallest, largest) disparity SGBM may search, px, and the width that caps it (None: no cap).

    Given ``--max-disparity``: 0 .. it, rounded up to 16. Otherwise SGBM alone searches 0 ..
    :data:`SGBM_MAX_DISPARITY`; in the consensus it searches what STTR finds in each pair
    (``--sgbm-window sttr``) within 0 .. half the first pair's width, the largest disparity at
    which the two views still share half the frame, as ``reconstruct`` bounds it."""
    if max_disparity_px is None and matcher == "sttr+sgbm":
        width = int(first_width_px)
        return (0, width // 2), width
    limit = SGBM_MAX_DISPARITY if max_disparity_px is None else max_disparity_px
    return (0, -(-limit // 16) * 16 - 1), None


def _scored_in_depth(paths: list[str], dataset: str) -> bool:
    """SERV-CT, and SCARED keyframes as downloaded, are scored in depth against their own truth."""
    from endostereo.datasets import detect
    from endostereo.errors import InputError

    if dataset != "scared":
        return dataset == "servct"
    keyframes = [detect(p) == "scared" for p in paths]
    if any(keyframes) and not all(keyframes) or len(paths) > 1 and not any(keyframes):
        other = paths[keyframes.index(False)]
        raise InputError(f"--dataset scared: {other} is no SCARED keyframe folder as downloaded "
                         "(endoscope_calibration.yaml with Left_Image.png + Right_Image.png or data/rgb.mp4); "
                         "point at dataset_N/keyframe_M/ folders")
    return all(keyframes)


def _run_depth(args, settings: MatchingSettings) -> int:
    from endostereo.datasets.evaluate import evaluate_datasets, format_table
    from endostereo.errors import InputError

    if args.adapt is not None:
        raise InputError(f"--adapt is not offered with --dataset {args.dataset} keyframes; adapt first "
                         "(endostereo adapt) and pass --model")
    report = evaluate_datasets(args.paths, args.dataset, settings)
    report = {"matcher": settings.matcher, "dataset": args.dataset, **report}
    print(format_table(report))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0
