"""What each CPU inference choice of STTR is worth: a frame's time with each one switched off.

    python benchmarks/sttr_choices.py [--size 640x512] [--stride 3] [--rounds 3] [--threads N]
        [--model default|FILE]

Each round runs every variant in a fresh process, one after the other (shared machines drift by
tens of percent within minutes, so only a round's own figures compare). A variant switches off
one choice and keeps the others:

* ``all``: every choice as shipped;
* ``8-lane kernel``: the fused attention's AVX2 build only (``ENDOSTEREO_FUSED_ATTENTION=avx2``;
  on a CPU without AVX-512 this is ``all``);
* ``MKL projections``: the attention's projections through ``F.linear`` instead of oneDNN;
* ``log-space Sinkhorn``: optimal transport in log space, not on the product form;
* ``direct convolutions``: the full-resolution convolutions on oneDNN's direct algorithm, not
  by Winograd's (``endostereo.sttr.winograd``), and the normalisations that path folds into them
  run on their own.

The published configuration with random weights by default (``--model default``: the shipped
weights, whose logits have another range). Prints a markdown table: median seconds per frame
over the rounds and the share of the time the choice saves.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from endostereo.cli._args import size_wxh

VARIANTS = ("all", "8-lane kernel", "MKL projections", "log-space Sinkhorn", "direct convolutions")

_DRIVER = r"""
import json, sys
import torch
from endostereo.benchmarking import bench_sttr
variant, w, h, stride, threads, model = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6]
if threads > 0:
    torch.set_num_threads(threads)
if variant == "MKL projections":
    import endostereo.sttr.runtime as runtime
    runtime.ONEDNN_MIN_ROWS = 1 << 62
elif variant == "log-space Sinkhorn":
    import endostereo.sttr.model as model_module
    import endostereo.sttr.regression as regression
    def log_space(attn, phi, iterations=regression.SINKHORN_ITERATIONS):
        w = attn.shape[-1]
        marginal = torch.cat([torch.ones(w), torch.tensor([float(w)])]) / (2 * w)
        return regression._sinkhorn_log(regression._with_dustbins(attn, phi), marginal.to(attn.dtype), iterations)
    model_module.optimal_transport = log_space
elif variant == "direct convolutions":
    import endostereo.sttr.winograd as winograd
    winograd.SWITCHED_ON = False
result = bench_sttr((w, h), stride, mode="exact", runs=2, model=model or None)
print(json.dumps({"seconds": result.seconds_per_frame, "threads": result.threads}))
"""


def run_variant(variant: str, size: tuple[int, int], stride: int, threads: int, model: str) -> dict:
    env = dict(os.environ)
    if variant == "8-lane kernel":
        env["ENDOSTEREO_FUSED_ATTENTION"] = "avx2"
    out = subprocess.run([sys.executable, "-c", _DRIVER, variant, str(size[0]), str(size[1]), str(stride),
                          str(threads), model], capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise SystemExit(f"variant {variant!r} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=size_wxh, default=(640, 512), metavar="WxH")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--model", default="", help="'default' or FILE (default: published configuration, random weights)")
    args = parser.parse_args()

    seconds: dict[str, list[float]] = {v: [] for v in VARIANTS}
    threads = 0
    for _ in range(args.rounds):
        for variant in VARIANTS:
            result = run_variant(variant, args.size, args.stride, args.threads, args.model)
            seconds[variant].append(result["seconds"])
            threads = result["threads"]
    w, h = args.size
    print(f"STTR at {w} x {h}, stride {args.stride}, exact, {threads} threads, "
          f"{'model ' + args.model if args.model else 'published configuration, random weights'}; "
          f"median of {args.rounds} rounds")
    print("| variant | s/frame | rounds s/frame | the choice saves |")
    print("|---|---|---|---|")
    base = statistics.median(seconds["all"])
    for variant in VARIANTS:
        med = statistics.median(seconds[variant])
        saves = "-" if variant == "all" else f"{(med - base) / med * 100:.0f} %"
        print(f"| {variant} | {med:.2f} | {' / '.join(f'{s:.2f}' for s in seconds[variant])} | {saves} |", flush=True)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "sttr_choices")
