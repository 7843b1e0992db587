"""``endostereo adapt VIDEO_DIR --out WEIGHTS.pt``: fine-tune STTR on a recording, without ground truth."""
from __future__ import annotations

import argparse

from endostereo.io.manifest import LAYOUTS

EPILOG = """\
How: every pair gets labels from SGBM where its left-right check passes (distilled through the
paper's losses), plus the photometric error of the right view warped into the left and an
edge-aware smoothness term. Some pairs are held out and scored with the same labels (share of
labelled pixels off by more than 3 px or called occluded); the best weights by that score are
written, and never weights that score worse than the starting ones: when nothing beat them, the
starting weights are written unchanged (WEIGHTS.json says "improved": false). Ctrl-C stops
early and keeps the best so far. docs/adapt.md has the measurements.

writes:
  WEIGHTS.pt     an endostereo checkpoint (--model WEIGHTS.pt in reconstruct / evaluate)
  WEIGHTS.json   what adaptation did: held-out score before / after, steps, frames used

examples:
  endostereo adapt case/ --out case/adapted.pt                   # 5 minutes, the shipped weights
  endostereo adapt case/ --out ft.pt --minutes 20 --start 100 --end 400 --every 10
  endostereo reconstruct case/ --model case/adapted.pt
  endostereo reconstruct case/ --adapt 5                          # the same in one command
"""


def add_adapt_arguments(p: argparse.ArgumentParser) -> None:
    """The flags shared by ``adapt`` and the ``--adapt`` of other commands."""
    p.add_argument("--adapt-steps", type=int, default=None, metavar="N", help="also stop after N steps")
    p.add_argument("--adapt-crop", default="384x192", metavar="WxH", help="training crop size (default 384x192)")
    p.add_argument("--adapt-lr", type=float, default=1e-5, metavar="LR", help="learning rate (default 1e-5)")
    p.add_argument("--adapt-train", choices=("all", "matching", "head"), default="all",
                   help="parts that learn: all (default), matching (transformer and regression head; the "
                        "feature extractor frozen) or head (the regression head alone)")


def config_from_args(args: argparse.Namespace, minutes: float, stride: int = 3, **extra):
    from endostereo.errors import InputError
    from endostereo.train.adapt import AdaptConfig

    try:
        crop = tuple(int(v) for v in args.adapt_crop.lower().split("x"))
    except ValueError:
        raise InputError(f"--adapt-crop must be WxH, e.g. 384x192, got {args.adapt_crop!r}") from None
    return AdaptConfig(minutes=minutes, max_steps=args.adapt_steps, crop=crop, lr=args.adapt_lr, stride=stride,
                       train=args.adapt_train, **extra)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "adapt", help="fine-tune STTR on a recording's own frames (self-supervised)",
        description="Adapt STTR to a recording without ground truth, within a time budget.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video_dir", metavar="VIDEO_DIR", help="folder with the recording and its calibration")
    p.add_argument("--out", required=True, metavar="WEIGHTS.pt", help="where to write the adapted weights")
    p.add_argument("--minutes", type=float, default=5.0, metavar="M", help="time budget (default 5)")
    p.add_argument("--model", default="default", help="starting weights: default (shipped) or a checkpoint file")
    p.add_argument("--start", type=int, default=0, metavar="N", help="first frame (default 0)")
    p.add_argument("--end", type=int, default=None, metavar="N", help="stop before frame N (exclusive)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="every K-th frame (default 1)")
    p.add_argument("--max-pairs", type=int, default=24, metavar="N",
                   help="pairs kept in memory, spread over the range (default 24)")
    p.add_argument("--layout", choices=LAYOUTS, default=None, help="VIDEO_DIR layout (default: detected)")
    p.add_argument("--calibration", default=None, metavar="FILE", help="calibration file (default: found in VIDEO_DIR)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="where to train (default auto)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_adapt_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from endostereo.io.frames import FrameRange
    from endostereo.train.adapt import adapt_recording

    result = adapt_recording(args.video_dir, args.out, model=args.model, cfg=config_from_args(args, args.minutes),
                             frames=FrameRange(args.start, args.end, args.every), max_pairs=args.max_pairs,
                             device=args.device, layout=args.layout, calibration=args.calibration,
                             progress=not args.quiet)
    verdict = (f"improved at step {result.best_step}" if result.improved
               else "no step beat the starting weights: they are written unchanged")
    print(f"{result.steps} steps in {result.seconds:.0f} s on {result.train_pairs} pairs "
          f"({result.held_out_pairs} held out): held-out score {result.score_before:.2f} % -> "
          f"{result.score_after:.2f} % ({verdict}) -> {args.out}")
    return 0
