"""One attention of STTR's transformer in training: the fused CPU kernel against torch's operators.

    python benchmarks/fused_attention.py [--lines 172] [--width 171] [--channels 128] [--heads 8] [--runs 5]

Times the forward and the backward pass of one self-attention layer's attention
(``RelativeMultiheadAttention`` with its relative encodings, as the transformer calls it while
training) on ``--lines`` epipolar lines of ``--width`` positions: the defaults are one layer of the
published configuration at 512 x 128 crops, batch 2, stride 3 (both images' 86 sampled rows of
171 positions), in the chunks of rows the network runs them in (``STTR.rows_per_chunk`` of the
default 48 MB budget: a few rows on torch's operators, whose W x W maps must stay in cache, more on
the kernel). The two paths alternate in one process, a warm-up first. Also counts what autograd
keeps for the backward pass. Prints a markdown table with the machine's CPU model.
"""
from __future__ import annotations

import argparse
import statistics
import time
from datetime import datetime

import torch

import endostereo.sttr as sttr
from endostereo.sttr import fused_attention
from endostereo.sttr.attention import RelativeMultiheadAttention
from endostereo.sttr.model import DEFAULT_ROW_BUDGET_MB
from endostereo.sttr.position_encoding import relative_sine_table
from sttr_vs_published import cpu_model  # the script beside this one


def _one_pass(attn: RelativeMultiheadAttention, x: torch.Tensor, table: torch.Tensor, grad: torch.Tensor,
              chunk_lines: int) -> tuple[float, float, int]:
    """Forward and backward seconds over all chunks and the bytes autograd kept in between."""
    kept = []

    def keep(t: torch.Tensor) -> torch.Tensor:
        kept.append(t.untyped_storage().nbytes())
        return t

    t0 = time.perf_counter()
    with torch.autograd.graph.saved_tensors_hooks(keep, lambda t: t):
        rel = attn.project_positions(table)
        out = torch.cat([attn(x[i:i + chunk_lines], rel=rel) for i in range(0, len(x), chunk_lines)])
    t1 = time.perf_counter()
    out.backward(grad)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, sum(kept)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lines", type=int, default=172)
    parser.add_argument("--width", type=int, default=171)
    parser.add_argument("--channels", type=int, default=128)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if not fused_attention.available():
        raise SystemExit("the fused attention kernel is not available here (no compiler, no AVX2/FMA, or switched off)")

    torch.manual_seed(0)
    attn = RelativeMultiheadAttention(args.channels, args.heads).train()
    x = torch.randn(args.lines, args.width, args.channels, requires_grad=True)
    grad = torch.randn(args.lines, args.width, args.channels)
    table = relative_sine_table(args.width, args.channels, scale=3.0)
    paths = {"fused kernel": True, "torch operators": False}
    net = sttr.build({"channel_dim": args.channels, "nheads": args.heads})
    # Left and right lines of the same rows go through self-attention together.
    chunks = {name: 2 * net.rows_per_chunk(args.width, DEFAULT_ROW_BUDGET_MB, fused=on) for name, on in paths.items()}
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in paths}
    kept: dict[str, int] = {}
    for run in range(args.runs + 1):
        for name, on in paths.items():
            with fused_attention.enabled(on):
                fwd, bwd, kept[name] = _one_pass(attn, x, table, grad, chunks[name])
            x.grad = None
            if run:  # the first round is the warm-up
                times[name].append((fwd, bwd))

    print(f"one attention in training, {args.lines} lines x {args.width} positions, {args.channels} channels over "
          f"{args.heads} heads, float32, {torch.get_num_threads()} threads; {cpu_model()}, "
          f"{datetime.now():%Y-%m-%d %H:%M}")
    print("| path | lines per chunk | forward ms (median) | backward ms (median) | forward ms, all runs "
          "| backward ms, all runs | kept for backward MB |")
    print("|---|---|---|---|---|---|---|")
    for name, runs in times.items():
        fwd = [1e3 * f for f, _ in runs]
        bwd = [1e3 * b for _, b in runs]
        print(f"| {name} | {chunks[name]} | {statistics.median(fwd):.0f} | {statistics.median(bwd):.0f} | "
              f"{', '.join(f'{v:.0f}' for v in fwd)} | {', '.join(f'{v:.0f}' for v in bwd)} | {kept[name] / 1e6:.0f} |")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "fused_attention")
