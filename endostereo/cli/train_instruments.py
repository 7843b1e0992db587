"""``endostereo train-instruments``: train the instrument segmenter on synthetic frames."""
from __future__ import annotations

import argparse
import json

from endostereo.cli._args import size_wxh

EPILOG = """\
examples:
  endostereo train-instruments --out runs/instruments.pt                 # the shipped recipe (15-40 min on one CPU core)
  endostereo train-instruments --out quick.pt --scenes 40 --steps 300     # a quick check
  endostereo train-instruments --out runs/robotic.pt --init endostereo/weights/instruments.pt
      --instrument-style mixed --surgical 1 --lr 1.5e-3 --ema 0.995 --val-every 125
      --real-frames /tmp/dv_frames     # robotic tools, real-footage augmentation (not shipped)
  endostereo train-instruments --out runs/my_rig.pt --init endostereo/weights/instruments.pt --lr 1.5e-3
      --ema 0.995 --steps 6000 --val-every 6000 --real-train MY_FRAMES --real-train-labels my_labels.json
      --real-train-split all --real-share 0.5    # a few hand-labelled frames of your own rig as well
  endostereo reconstruct case/ --instrument-segmenter runs/instruments.pt

The frames are rendered by endostereo synth's scene generator (random rigs, tissue, 0-3 graspers,
smoke, blur, highlights) at the network's input size, then altered strongly per step (exposure,
white balance, hue, gamma, noise, blur, JPEG, scale, flips). The weights with the best IoU on
held-out scenes are kept. With --real-train, labelled real frames (outlines as in
benchmarks/instruments_real_labels.json) are drawn too. docs/instruments.md describes the network
and its limits.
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
    p.add_argument("--instrument-style", choices=("grasper", "endowrist", "mixed"), default="grasper",
                   help="how the rendered tools look: the original graspers (the shipped weights), EndoWrist-like "
                        "robotic tools, or each tool either (default grasper)")
    p.add_argument("--surgical", type=float, default=0.0, metavar="S",
                   help="strength of the real-footage augmentation (pale tissue patches, specular blobs, blood "
                        "stains, red cast, motion blur, dark exposure, desaturation), 0-2; 0 = none (default)")
    p.add_argument("--init", default=None, metavar="FILE", help="start from these weights (default: random)")
    p.add_argument("--real-frames", default=None, metavar="DIR",
                   help="the labelled real da Vinci frames (docs/instruments.md): keep the step with the best sum of "
                        "the IoU on their tuning half and the synthetic validation IoU")
    p.add_argument("--real-labels", default=None, metavar="FILE",
                   help="their labels (default benchmarks/instruments_real_labels.json of the checkout)")
    p.add_argument("--real-train", default=None, metavar="DIR",
                   help="labelled real frames to train on as well, e.g. a few frames of your own rig outlined by hand "
                        "(labels as benchmarks/instruments_real_labels.json; docs/instruments.md)")
    p.add_argument("--real-train-labels", default=None, metavar="FILE",
                   help="with --real-train: their labels; give it for frames of your own (the default, "
                        "benchmarks/instruments_real_labels.json of the checkout, labels the da Vinci frames)")
    p.add_argument("--real-train-split", choices=("tuning", "all"), default="tuning",
                   help="with --real-train: train on the tuning half of those frames, keeping the other half as a "
                        "test, or on all (default tuning)")
    p.add_argument("--real-share", type=float, default=0.25, metavar="P",
                   help="with --real-train: chance that a training sample is one of the real frames (default 0.25)")
    p.add_argument("--val-every", type=int, default=250, metavar="N", help="steps between validations (default 250)")
    p.add_argument("--ema", type=float, default=0.0, metavar="D",
                   help="validate and keep a moving average of the weights, decay D per step (default 0: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from endostereo.train.instruments import SegmenterTraining, train_segmenter

    config = SegmenterTraining(seed=args.seed, scenes=args.scenes, moving_scenes=args.moving_scenes,
                               val_scenes=args.val_scenes, val_moving_scenes=args.val_moving_scenes, size=args.size,
                               crop=args.crop, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                               instrument_style=args.instrument_style, surgical=args.surgical, init=args.init,
                               real_frames=args.real_frames, val_every=args.val_every, ema=args.ema,
                               real_train=args.real_train, real_train_split=args.real_train_split,
                               real_share=args.real_share,
                               **({"real_labels": args.real_labels} if args.real_labels else {}),
                               **({"real_train_labels": args.real_train_labels} if args.real_train_labels else {}))
    result = train_segmenter(args.out, config, progress=not args.quiet)
    print(json.dumps(result, indent=2))
    return 0
