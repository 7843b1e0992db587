"""STTR inference speed and peak memory (each case in a fresh process), and the fast mode's
disparity difference to exact mode on the shared real samples.

    python benchmarks/sttr_speed.py                 # the table of docs/benchmarks.md
    python benchmarks/sttr_speed.py --quick         # 640x512 only
    python benchmarks/sttr_speed.py --accuracy-only --model default
    python benchmarks/sttr_speed.py --modes exact --speed-only --runs 2   # the speed table alone

Prints markdown tables.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from datetime import date
from pathlib import Path

import numpy as np

CASES = [((640, 512), 3), ((960, 540), 3), ((1280, 1024), 4)]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def speed_rows(cases, modes, model, runs):
    print(f"Machine: {platform.processor() or platform.machine()}, {date.today()}")
    print("| size | stride | mode | threads | s/frame | peak RSS GB |")
    print("|---|---|---|---|---|---|")
    for (w, h), stride in cases:
        for mode in modes:
            cmd = [sys.executable, "-m", "endostereo", "bench", "sttr", "--size", f"{w}x{h}", "--stride", str(stride),
                   "--mode", mode, "--runs", str(runs), "--json"]
            if model:
                cmd += ["--model", model]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                print(f"| {w}x{h} | {stride} | {mode} | - | failed: {out.stderr.strip().splitlines()[-1]} | - |")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"| {w}x{h} | {stride} | {mode} | {r['threads']} | {r['seconds_per_frame']:.2f} | {r['peak_rss_gb']:.2f} |",
                  flush=True)


def accuracy_rows(model_source, stride):
    import endostereo.sttr as sttr
    from endostereo.train.datasets import FolderStereoDataset

    model = sttr.load(model_source) if model_source else sttr.build({}).eval()
    print(f"\nFast (bfloat16) vs exact (float32) disparity, stride {stride}, model {model_source or 'random published config'}")
    print("| sample | mean abs diff px | p95 px | max px | pixels > 1 px % | occlusion flips % |")
    print("|---|---|---|---|---|---|")
    for folder, kind in [("middlebury2014_motorcycle_quarter", "middlebury"),
                         ("sceneflow_flyingthings3d_A0032_0006", "sceneflow"),
                         ("scared_d1_keyframe1_rectified", "scared")]:
        path = SHARED / folder
        if not path.exists():
            print(f"| {folder} | missing | | | | |")
            continue
        s = FolderStereoDataset(path, kind)[0]
        exact = sttr.predict(model, s.left, s.right, stride=stride, mode="exact")
        fast = sttr.predict(model, s.left, s.right, stride=stride, mode="fast")
        d = np.abs(exact.disparity_px - fast.disparity_px)
        flips = np.mean((exact.occlusion_prob > 0.5) != (fast.occlusion_prob > 0.5)) * 100
        print(f"| {folder} | {d.mean():.3f} | {np.percentile(d, 95):.3f} | {d.max():.2f} | {100 * np.mean(d > 1):.2f} | {flips:.2f} |",
              flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--accuracy-only", action="store_true")
    ap.add_argument("--model", default=None, help="checkpoint or 'default' (default: published config, random weights)")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--modes", default="exact,fast", help="comma-separated precisions to time")
    ap.add_argument("--speed-only", action="store_true", help="no fast-mode accuracy rows")
    args = ap.parse_args()
    if not args.accuracy_only:
        speed_rows(CASES[:1] if args.quick else CASES, tuple(args.modes.split(",")), args.model, args.runs)
    if not args.speed_only:
        accuracy_rows(args.model, 3)


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "sttr_speed")
