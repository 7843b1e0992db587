"""STTR's speed by the way it is called: a direct ``model(left, right)``, the same without the
allocator settings the library applies, and ``endostereo.sttr.predict``.

    python3 benchmarks/sttr_entry_points.py [--size 640x512] [--stride 3] [--rounds 3]

Each round runs every way in a fresh process, one after the other (shared machines drift by tens
of percent within minutes, so only interleaved figures compare): the published configuration with
random weights, one warm-up call, then two timed calls. Direct calls get normally distributed
inputs, ``predict`` a random image and its shifted copy. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys

WAYS = {
    "direct, without the allocator settings": "direct_bare",
    "direct (the settings applied by the first forward)": "direct",
    "predict": "predict",
}

CHILD = """
import sys, time, numpy as np, torch
import endostereo.sttr as sttr, endostereo.sttr.runtime as runtime
way, w, h, stride = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
if way == "direct_bare":
    runtime._applied_threshold = runtime.TRAINING_MMAP_THRESHOLD_BYTES  # as if applied: keep glibc's defaults
torch.manual_seed(0)
net = sttr.build({}).eval()
if way == "predict":
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    right = np.roll(left, -8, axis=1)
    call = lambda: sttr.predict(net, left, right, stride=stride)
else:
    l, r = torch.randn(1, 3, h, w), torch.randn(1, 3, h, w)
    def call():
        with torch.no_grad():
            net(l, r, stride=stride)
call()
times = []
for _ in range(2):
    t0 = time.perf_counter(); call(); times.append(time.perf_counter() - t0)
print(" ".join(f"{t:.2f}" for t in times))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="640x512", help="WxH")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    results: dict[str, list[float]] = {name: [] for name in WAYS}
    for _ in range(args.rounds):
        for name, way in WAYS.items():
            out = subprocess.run([sys.executable, "-c", CHILD, way, str(w), str(h), str(args.stride)],
                                 capture_output=True, text=True, check=True).stdout.split()
            results[name] += [float(t) for t in out]
    print(f"| way in ({w}x{h}, stride {args.stride}) | timed calls, s | median s |")
    print("|---|---|---|")
    for name, times in results.items():
        print(f"| {name} | {', '.join(f'{t:.2f}' for t in times)} | {statistics.median(times):.2f} |")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "sttr_entry_points")
