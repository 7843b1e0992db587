"""endostereo's STTR against the published implementation, interleaved on the same machine.

    python benchmarks/sttr_vs_published.py --published /path/to/stereo-transformer \
        [--torchvision-src DIR] [--size 640x512] [--stride 3] [--rounds 3]
    python benchmarks/sttr_vs_published.py --published ... --train [--size 512x128] [--batch 2]

Shared machines drift by tens of percent within minutes, so a speed-up quoted from two separate
runs, on different days or machines, means little. Each round here runs one fresh process of each
implementation back to back (`endostereo bench sttr --mode exact --runs 1` and
`benchmarks/published_driver.py --runs 1`, one warm-up and one timed forward pass each), and the
table gives every round's times, their ratio and peak resident memory. Prints a markdown table.

With ``--train`` each process times training steps instead (forward with ground truth, the
paper's losses, backward; `endostereo bench sttr-train` against the driver's ``--train``), both
with the published configuration and random weights; ``--ours-model default`` times endostereo's
default (smaller) model instead.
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


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (what docs/benchmarks.md names machines by)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--published", type=Path, required=True, help="checkout of mli0603/stereo-transformer")
    parser.add_argument("--torchvision-src", type=Path, default=None)
    parser.add_argument("--size", default="640x512")
    parser.add_argument("--stride", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--train", action="store_true", help="training steps instead of inference")
    parser.add_argument("--batch", type=int, default=2, help="training batch (with --train)")
    parser.add_argument("--runs", type=int, default=1, help="timed passes per process (median), after a warm-up")
    parser.add_argument("--ours-model", default=None, help="with --train: 'default' times endostereo's default model")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (both implementations)")
    parser.add_argument("--ours-mode", default="exact", choices=("exact", "fast"),
                        help="endostereo's precision (the published code runs float32 only)")
    args = parser.parse_args()
    if args.train and args.size == "640x512":
        args.size = "512x128"

    if args.train:
        ours_cmd = [sys.executable, "-m", "endostereo", "bench", "sttr-train", "--size", args.size, "--stride",
                    str(args.stride), "--batch", str(args.batch), "--runs", str(args.runs), "--json",
                    "--device", args.device, "--precision", args.ours_mode]
        if args.ours_model:
            ours_cmd += ["--model", args.ours_model]
        theirs_extra = ["--train", "--batch", str(args.batch)]
        key, what = "seconds_per_step", f"training step, batch {args.batch}"
    else:
        ours_cmd = [sys.executable, "-m", "endostereo", "bench", "sttr", "--size", args.size, "--stride",
                    str(args.stride), "--mode", args.ours_mode, "--runs", str(args.runs), "--json",
                    "--device", args.device]
        theirs_extra = []
        key, what = "seconds_per_frame", "inference"
    theirs_cmd = [sys.executable, str(HERE / "published_driver.py"), "--published", str(args.published),
                  "--size", args.size, "--stride", str(args.stride), "--runs", str(args.runs),
                  "--device", args.device] + theirs_extra
    if args.torchvision_src:
        theirs_cmd += ["--torchvision-src", str(args.torchvision_src)]

    device = cpu_model() if args.device == "cpu" else args.device
    print(f"{what}, {args.size}, stride {args.stride}, endostereo {args.ours_mode}, published float32; {device}, "
          f"{datetime.now():%Y-%m-%d %H:%M}")
    unit = "GPU GB" if args.device.startswith("cuda") else "RSS GB"
    print(f"| round | endostereo s | published s | speed-up | endostereo peak {unit} | published peak {unit} |")
    print("|---|---|---|---|---|---|")
    ratios = []
    for round_index in range(1, args.rounds + 1):
        ours = _run_json(ours_cmd)
        theirs = _run_json(theirs_cmd)
        ratio = theirs[key] / ours[key]
        ratios.append(ratio)
        memory = "peak_gpu_gb" if args.device.startswith("cuda") else "peak_rss_gb"
        print(f"| {round_index} | {ours[key]:.2f} | {theirs[key]:.2f} | {ratio:.2f}x "
              f"| {ours[memory]:.2f} | {theirs[memory]:.2f} |", flush=True)
    print(f"\nspeed-up per round: min {min(ratios):.2f}x, median {statistics.median(ratios):.2f}x, "
          f"max {max(ratios):.2f}x; threads: endostereo {ours['threads']}, published {theirs['threads']}")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "sttr_vs_published")
