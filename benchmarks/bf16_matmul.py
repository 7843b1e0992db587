"""Whether bfloat16 pays on this machine: matrix products in float32 against bfloat16.

    python3 benchmarks/bf16_matmul.py [--sizes 512,1024,2048] [--repeats 5]

Prints the CPU's bfloat16 capabilities (what ``endostereo.sttr.predict.bfloat16_is_fast`` reads,
and so what ``endostereo train --precision auto`` picks) and one table: seconds per N x N product
in each type and the ratio. With AMX the bfloat16 product is several times faster; without
AMX-BF16 or AVX512-BF16 it is emulated and several times slower.
"""
from __future__ import annotations

import argparse
import time

import torch

from endostereo.sttr.predict import bfloat16_is_fast


def _seconds_per_product(n: int, dtype: torch.dtype, repeats: int) -> float:
    gen = torch.Generator().manual_seed(n)
    a = torch.randn(n, n, generator=gen).to(dtype)
    b = torch.randn(n, n, generator=gen).to(dtype)
    a @ b  # the first call pays for kernel selection and page faults
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="512,1024,2048")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    caps = torch.cpu.get_capabilities()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {caps.get('cpu_name', '?')}: "
          f"amx_bf16={caps.get('amx_bf16')} avx512_bf16={caps.get('avx512_bf16')} "
          f"-> bfloat16_is_fast(cpu)={bfloat16_is_fast(torch.device('cpu'))}")
    print("| N | float32 s | bfloat16 s | bfloat16 / float32 |")
    print("|---|---|---|---|")
    for n in (int(v) for v in args.sizes.split(",")):
        f32 = _seconds_per_product(n, torch.float32, args.repeats)
        bf16 = _seconds_per_product(n, torch.bfloat16, args.repeats)
        print(f"| {n} | {f32:.4f} | {bf16:.4f} | {bf16 / f32:.2f} |")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "bf16_matmul")
