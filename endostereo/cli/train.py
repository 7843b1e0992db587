"""``endostereo train``: train or fine-tune STTR with the paper's recipe."""
from __future__ import annotations

import argparse
import json

from endostereo.cli._args import size_wxh

EPILOG = """\
examples:
  endostereo train --out runs/synth --steps 20000                 # default model, synthetic data (mixed)
  endostereo train --out runs/synth                                # rerun: resumes where it stopped
  endostereo train --out runs/ft --init default --data scared:/data/scared_keyframes --steps 2000
  endostereo train --out runs/pub --init sceneflow_pretrained_model.pth.tar --data generic:/data/mine
  endostereo train --out runs/cal --init runs/synth/export.pt --train-only cal --steps 1000   # refine the CAL alone
  endostereo train --export runs/synth endostereo/weights/sttr_default.pt   # ship the weights

DATA is rendered on the fly and endless: 'mixed' (the default: three flying-shapes pairs to one
laparoscopy pair), 'shapes' (textured slanted planes, many textures and depth edges, disparities up
to 40 % of the crop width; their textures include photographs from scikit-image, installed with
pip install 'endostereo[train]') or 'synthetic' (laparoscopy scenes only); or KIND:PATH with KIND one of
sceneflow, middlebury, kitti, scared, generic (the layouts: docs/sttr.md, "Datasets"). The run folder holds
checkpoint_last.pt, log.csv (one line per step) and loss.png. Ctrl-C finishes the step in progress
and saves it (a second Ctrl-C stops at once); the same command resumes from there.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train or fine-tune STTR (resumable)",
        description=(
            "Train STTR: relative response + smooth L1 (raw and final disparity) + occlusion binary "
            "entropy, AdamW (lr 1e-4, 2e-4 for the regression head, weight decay 1e-4), gradient "
            "checkpointing, bfloat16 autocast where the hardware has it (--precision), gradient clipping, "
            "asymmetric augmentation, random crops."
        ),
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="runs/default", help="run folder: checkpoints, log.csv, loss.png (default runs/default)")
    p.add_argument("--data", default="mixed", help="mixed, shapes, synthetic or KIND:PATH (default mixed)")
    p.add_argument("--init", default="none", help="none (random), default (shipped weights) or a checkpoint file, published ones included")
    p.add_argument("--model-config", type=json.loads, default=None, metavar="JSON",
                   help='STTR configuration for --init none, published argument names, e.g. \'{"channel_dim": 128}\'')
    p.add_argument("--steps", type=int, default=1000, help="total optimisation steps of the run (default 1000)")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--crop", type=size_wxh, default=(256, 192), metavar="WxH", help="training crop (default 256x192)")
    p.add_argument("--render-size", type=size_wxh, default=(512, 384), metavar="WxH",
                   help="laparoscopy render size before cropping (default 512x384); shapes render at the crop size")
    p.add_argument("--stride", type=int, default=3, help="attention stride during training (default 3)")
    p.add_argument("--lr", type=float, default=1e-4,
                   help="learning rate of the feature extractor and transformer; the regression head (context adjustment "
                        "layer and dustbin) gets twice it, as in the paper. On a resume it replaces the saved rate, "
                        "so a run can be stepped down (default 1e-4)")
    p.add_argument("--precision", choices=("auto", "bf16", "fp16", "fp32"), default="auto",
                   help="autocast type; auto is fp32 on CPUs where endostereo's fused attention kernel is available (it "
                        "trains in float32 only, faster than bf16 on torch's operators even with AMX), bf16 where the device "
                        "otherwise has bfloat16 matrix units (AMX or AVX512-BF16 CPUs, CUDA GPUs) and fp32 elsewhere, "
                        "where emulated bf16 is slower; fp16 is for CUDA (default auto)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="data loader processes (default 1)")
    p.add_argument("--save-every", type=int, default=50, metavar="STEPS")
    p.add_argument("--max-minutes", type=float, default=None, help="stop with a checkpoint after this wall time (rerun to resume)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    p.add_argument("--train-only", choices=("all", "cal"), default="all",
                   help="all (the paper: the whole network) or cal: freeze everything but the context adjustment "
                        "layer, which then learns at twice --lr; a fine-tuning stage, a quarter of the step cost (default all)")
    p.add_argument("--ema", type=float, default=None, metavar="DECAY",
                   help="also keep a moving average of the weights (e.g. 0.998: about the last 500 steps), saved "
                        "with each checkpoint and written by --export; batch-2 steps are noisy and the average "
                        "smooths them. A resume goes on with the run's average; 0 drops it (default: none)")
    p.add_argument("--export", nargs=2, metavar=("RUN_DIR", "FILE"),
                   help="write RUN_DIR's weights as an endostereo checkpoint and exit: the moving average where "
                        "the run keeps one (--export-weights)")
    p.add_argument("--export-weights", choices=("auto", "average", "current"), default="auto",
                   help="with --export: auto (the average where kept, else the current weights), average or current")
    p.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import replace

    from endostereo.train.augment import AugmentConfig
    from endostereo.train.loop import DEFAULT_MODEL, TrainConfig, export, train

    if args.export:
        print(export(*args.export, weights=args.export_weights))
        return 0
    cfg = TrainConfig(out_dir=args.out, model=args.model_config or dict(DEFAULT_MODEL), init=args.init, data=args.data,
                      render_size=args.render_size, steps=args.steps, batch_size=args.batch_size, stride=args.stride,
                      lr=args.lr, lr_regression=2 * args.lr, precision=args.precision, seed=args.seed,
                      workers=args.workers, save_every=args.save_every, max_minutes=args.max_minutes,
                      device=args.device, train_only=args.train_only, ema=args.ema)
    cfg = replace(cfg, augment=AugmentConfig(crop=args.crop))
    last = train(cfg)
    print(json.dumps(last, indent=2))
    return 0
