"""endostereo's STTR against the published implementation, interleaved on the same machine.

    python benchmarks/sttr_vs_published.py --published /path/to/stereo-transformer \
        [--torchvision-src DIR] [--size 640x512] [--stride 3] [--rounds 3]

Shared machines drift by tens of percent within minutes, so a speed-up quoted from two separate
runs, on different days or machines, means little. Each round here runs one fresh process of each
implementation back to back (`endostereo bench sttr --mode exact --runs 1` and
`benchmarks/published_driver.py --runs 1`, one warm-up and one timed forward pass each), and the
table gives every round's times, their ratio and peak resident memory. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run_json(cmd: list[str]) -> dict:
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--published", type=Path, required=True, help="checkout of mli0603/stereo-transformer")
    parser.add_argument("--torchvision-src", type=Path, default=None)
    parser.add_argument("--size", default="640x512")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    ours_cmd = [sys.executable, "-m", "endostereo", "bench", "sttr", "--size", args.size, "--stride", str(args.stride),
                "--mode", "exact", "--runs", "1", "--json"]
    theirs_cmd = [sys.executable, str(HERE / "published_driver.py"), "--published", str(args.published),
                  "--size", args.size, "--stride", str(args.stride), "--runs", "1"]
    if args.torchvision_src:
        theirs_cmd += ["--torchvision-src", str(args.torchvision_src)]

    print(f"{args.size}, stride {args.stride}, exact float32; {platform.machine()}, "
          f"{datetime.now():%Y-%m-%d %H:%M}")
    print("| round | endostereo s | published s | speed-up | endostereo peak RSS GB | published peak RSS GB |")
    print("|---|---|---|---|---|---|")
    ratios = []
    for round_index in range(1, args.rounds + 1):
        ours = _run_json(ours_cmd)
        theirs = _run_json(theirs_cmd)
        ratio = theirs["seconds_per_frame"] / ours["seconds_per_frame"]
        ratios.append(ratio)
        print(f"| {round_index} | {ours['seconds_per_frame']:.2f} | {theirs['seconds_per_frame']:.2f} | {ratio:.2f}x "
              f"| {ours['peak_rss_gb']:.2f} | {theirs['peak_rss_gb']:.2f} |", flush=True)
    print(f"\nspeed-up per round: min {min(ratios):.2f}x, median {statistics.median(ratios):.2f}x, "
          f"max {max(ratios):.2f}x; threads: endostereo {ours['threads']}, published {theirs['threads']}")


if __name__ == "__main__":
    main()
