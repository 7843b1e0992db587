"""``endostereo bench``: measure STTR's seconds per frame (or per training step) and peak memory."""
from __future__ import annotations

import argparse
import json

from endostereo.cli._args import size_wxh

EPILOG = """\
examples:
  endostereo bench sttr --size 640x512 --stride 3 --mode exact
  endostereo bench sttr --size 960x540 --stride 3 --mode fast --runs 3
  endostereo bench sttr --model default --size 1280x1024 --stride 4
  endostereo bench sttr-train --size 512x128 --batch 2 --stride 3

Each run is a fresh process measurement: peak memory is the process's peak resident set size
(what the published implementation's 4.4 GB at 640x512 refers to). benchmarks/sttr_speed.py runs
the table in docs/benchmarks.md.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("bench", help="measure STTR speed and memory", description=__doc__, epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True)
    s = sub.add_parser("sttr", help="STTR inference on one frame", epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--size", type=size_wxh, default=(640, 512), metavar="WxH")
    s.add_argument("--stride", type=int, default=3)
    s.add_argument("--mode", choices=("exact", "fast"), default="exact")
    s.add_argument("--runs", type=int, default=1, help="timed runs after a warm-up (median reported)")
    s.add_argument("--model", default=None, help="published configuration with random weights (default), 'default' or FILE")
    s.add_argument("--device", default="cpu")
    s.add_argument("--row-budget-mb", type=float, default=None, help="attention memory per chunk of rows")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table row")
    s.set_defaults(func=run)

    t = sub.add_parser("sttr-train", help="one STTR training step (forward, losses, backward)", epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    t.add_argument("--size", type=size_wxh, default=(512, 128), metavar="WxH", help="crop size (default 512x128)")
    t.add_argument("--batch", type=int, default=2)
    t.add_argument("--stride", type=int, default=3)
    t.add_argument("--precision", choices=("exact", "fast"), default="exact",
                   help="exact: float32; fast: bfloat16 autocast")
    t.add_argument("--checkpointing", choices=("auto", "on", "off"), default="auto",
                   help="recompute the attention layers in backward: on, off, or auto (as endostereo train: only "
                        "where their activations would fill more than a quarter of the device memory)")
    t.add_argument("--runs", type=int, default=3, help="timed steps after a warm-up (median reported)")
    t.add_argument("--model", default=None, help="published configuration with random weights (default), 'default' or FILE")
    t.add_argument("--device", default="cpu")
    t.add_argument("--json", action="store_true", help="print JSON instead of a table row")
    t.set_defaults(func=run_train)


def run(args) -> int:
    from endostereo.benchmarking import bench_sttr
    from endostereo.sttr.model import DEFAULT_ROW_BUDGET_MB

    r = bench_sttr(args.size, args.stride, args.mode, args.runs, args.model, args.device,
                   args.row_budget_mb or DEFAULT_ROW_BUDGET_MB)
    if args.json:
        print(json.dumps(r.to_dict()))
    else:
        print("| size | stride | mode | device | threads | s/frame | peak RSS GB |")
        print("|---|---|---|---|---|---|---|")
        print(f"| {r.size[0]}x{r.size[1]} | {r.stride} | {r.mode} | {r.device} | {r.threads} | "
              f"{r.seconds_per_frame:.2f} | {r.peak_rss_gb:.2f} |")
    return 0


def run_train(args) -> int:
    from endostereo.benchmarking import bench_sttr_train_step
    from endostereo.errors import InputError

    if args.batch < 1 or args.runs < 1:
        raise InputError(f"--batch and --runs must be at least 1, got {args.batch} and {args.runs}")
    checkpointing = {"auto": "auto", "on": True, "off": False}[args.checkpointing]
    r = bench_sttr_train_step(args.size, args.batch, args.stride, args.runs, args.model, args.precision,
                              checkpointing, args.device)
    if args.json:
        print(json.dumps(r.to_dict()))
    else:
        print("| crop | batch | stride | precision | recomputed | device | threads | s/step | peak RSS GB |")
        print("|---|---|---|---|---|---|---|---|---|")
        memory = f"{r.peak_rss_gb:.2f}" + (f" (GPU {r.peak_gpu_gb:.2f})" if r.device.startswith("cuda") else "")
        print(f"| {r.size[0]}x{r.size[1]} | {r.batch} | {r.stride} | {r.precision} | {r.checkpointing} | {r.device} "
              f"| {r.threads} | {r.seconds_per_step:.2f} | {memory} |")
    return 0
