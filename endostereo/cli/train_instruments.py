"""``endostereo train-instruments``: train the instrument segmenter on synthetic frames."""
from __future__ import annotations

import argparse
import json

from endostereo.cli._args import size_wxh

EPILOG = """\
examples:
  endostereo train-instruments --out runs/instruments.pt                 # the shipped recipe (about 40 min on one CPU core)
  endostereo train-instruments --out quick.pt --scenes 40 --steps 300     # a quick check
  endostereo reconstruct case/ --instrument-segmenter runs/instruments.pt

The frames are rendered by endostereo synth's scene generator (random rigs, tissue, 0-3 graspers,
smoke, blur, highlights) at the network's input size, then altered strongly per step (exposure,
white balance, hue, gamma, noise, blur, JPEG, scale, flips). The weights with the best IoU on
held-out scenes are kept. docs/instruments.md describes the network and its limits.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train-instruments", help="train the instrument segmenter (synthetic frames, CPU)",
        description="Train the network behind --instrument-masks auto on rendered laparoscopy frames.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="weights file to write (the best so far, updated while training)")
    p.add_argument("--seed", type=int, default=7000, help="training scenes are worlds (SEED, k), validation (SEED+1, k)")
    p.add_argument("--scenes", type=int, default=300, help="training scenes, 8 frames each (default 300)")
    p.add_argument("--moving-scenes", type=int, default=120,
                   help="further training scenes with working instruments over breathing tissue (default 120)")
    p.add_argument("--val-scenes", type=int, default=24, help="held-out scenes, 4 frames each (default 24)")
    p.add_argument("--val-moving-scenes", type=int, default=12, help="held-out moving scenes, 4 frames each (default 12)")
    p.add_argument("--size", type=size_wxh, default=(320, 256), metavar="WxH", help="render size (default 320x256)")
    p.add_argument("--crop", type=size_wxh, default=(256, 192), metavar="WxH", help="training crop (default 256x192)")
    p.add_argument("--steps", type=int, default=4000, help="optimisation steps (default 4000)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-3, help="AdamW learning rate, cosine decay (default 3e-3)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from endostereo.train.instruments import SegmenterTraining, train_segmenter

    config = SegmenterTraining(seed=args.seed, scenes=args.scenes, moving_scenes=args.moving_scenes,
                               val_scenes=args.val_scenes, val_moving_scenes=args.val_moving_scenes, size=args.size,
                               crop=args.crop, steps=args.steps, batch_size=args.batch_size, lr=args.lr)
    result = train_segmenter(args.out, config, progress=not args.quiet)
    print(json.dumps(result, indent=2))
    return 0
