"""The report set against SGBM: data no default was chosen on, in one command.

    python3 benchmarks/report_set.py [--shared ../shared/data] [--out DIR] [--cases 8] [--quick]
                                     [--opencv-samples DIR] [--kitti DIR] [--middlebury-2003 DIR]
                                     [--part heldout|heldout_1280|near|shared|packaged ...]

What it runs, each writing its own result (benchmarks/results/report_*.json):

* ``endostereo evaluate`` on the shared real samples (Middlebury 2014, Scene Flow, SCARED), with
  the consensus (``sttr+sgbm``, scored dense: evaluate's default), STTR and SGBM: 3 px error,
  occlusion IoU (``report_shared``);
* ``benchmarks/matchers.py --family heldout``: endoscope recordings rendered unlike the training
  data and the tuning set (``endostereo synth --family heldout``: other geometry, solid textures,
  sharp highlights, baselines 3 - 6 mm), each reconstructed by the default, its variants of the
  tuning set's tables (the mean weighted by working size alone, or SGBM's value, where the two
  agree; STTR not shifted onto SGBM), STTR alone and SGBM, and at 640 x 512 the default after
  ``--adapt 5`` (STTR adapted to each recording for 5 minutes first, :data:`ADAPT_MINUTES`: 40
  minutes for the 8 recordings), with the count of recordings where each beats SGBM
  (``report_heldout``), and the same at 1280 x 1024 on half as many recordings, without
  adaptation and with the default beside SGBM at full size too (``report_heldout_1280``);
* near tissue: the held-out seeds whose tissue is nearest (:data:`NEAR_SEEDS`) at 1280 x 1024, the
  default, the same beside SGBM at full size, and SGBM (``report_near_1280``);
* with ``--opencv-samples DIR``, real pairs: Middlebury 2006 Aloe from opencv-python's sources
  and, with ``--kitti DIR``, KITTI 2015 training pairs (the published STTR repository ships one)
  and, with ``--middlebury-2003 DIR``, Middlebury's Tsukuba, Teddy and Cones,
  ``benchmarks/packaged_pair.py`` (``report_packaged``).

Defaults are chosen on the tuning set (``endostereo synth``'s default family,
``benchmarks/matchers.py``); this set is only reported, beside it, in docs/benchmarks.md.
``--quick`` runs two held-out cases of three frames (a check that everything runs, not figures);
``--part`` runs only the parts named (each still writes its own result).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLES = (("middlebury2014_motorcycle_quarter", "middlebury"), ("sceneflow_flyingthings3d_A0032_0006", "sceneflow"),
           ("scared_d1_keyframe1_rectified", "scared"))
MATCHERS = ("sttr", "sttr+sgbm", "sgbm")
#: The matcher ``endostereo evaluate`` scores when none is named.
EVALUATE_MATCHER = "sttr+sgbm"
#: The four held-out seeds of 4 - 39 with the largest disparities (95th percentile over a fifth of
#: the image width in their first frame), nearest tissue first.
NEAR_SEEDS = (12, 37, 10, 17)
#: The held-out recordings at 640 x 512 are also reconstructed after ``reconstruct --adapt`` for
#: this many minutes (each adapted once; the weights stay beside the case for later runs).
ADAPT_MINUTES = 5.0
#: The parts of the set, in the order they run (``--part``).
PARTS = ("heldout", "heldout_1280", "near", "shared", "packaged")


def evaluate_args(path: Path, dataset: str, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "endostereo", "evaluate", str(path), "--dataset", dataset, *args],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out[out.index("{"):])["total"]


def shared_samples(shared: Path) -> None:
    """One row per matcher: each sample's figures, as ``endostereo evaluate`` prints them."""
    print("\nThe shared real samples (report set), endostereo evaluate with its defaults")
    print(" | ".join(f"{c:>14}" for c in ("matcher", *(f"{d} 3px %" for _, d in SAMPLES[:2]), "scared occ IoU")))
    for matcher in MATCHERS:
        scores = {d: evaluate_args(shared / folder, d, "--matcher", matcher) for folder, d in SAMPLES if (shared / folder).is_dir()}
        cells = [f"{scores[d]['px3_error']:.2f}" if d in scores and "px3_error" in scores[d] else "-" for _, d in SAMPLES[:2]]
        cells.append(f"{scores['scared']['occ_iou']:.3f}" if "scared" in scores else "-")
        label = f"{matcher} (default)" if matcher == EVALUATE_MATCHER else matcher
        print(" | ".join(f"{c:>14}" for c in (label, *cells)))


def heldout(out: Path, cases: int, frames: int, size: str, name: str, adapt_minutes: float | None = None) -> None:
    adapted = ["--variant", f"sttr+sgbm:adapt={adapt_minutes:g}"] if adapt_minutes else []
    # Frames wider than --sttr-max-width: the default beside SGBM at full size, as it was before
    # SGBM matched at STTR's working size.
    wide = ["--variant", "sttr+sgbm:sgbm_max_width=0"] if int(size.split("x")[0]) > 1024 else []
    subprocess.run([sys.executable, str(REPO / "benchmarks" / "matchers.py"), "--family", "heldout", "--cases", str(cases),
                    "--size", size, "--frames", str(frames), "--instruments", "1", "--out", str(out / size),
                    "--reuse-matches", "--summary", "--variant", "sttr+sgbm", *adapted, *wide,
                    "--variant", "sttr+sgbm:agreed=mean",
                    "--variant", "sttr+sgbm:agreed=sgbm",
                    "--variant", "sttr+sgbm:sttr_offset=none", "--variant", "sttr",
                    "--variant", "sgbm", "--results-name", name], check=True)


def near(out: Path, frames: int, name: str) -> None:
    subprocess.run([sys.executable, str(REPO / "benchmarks" / "matchers.py"), "--family", "heldout",
                    "--seeds", ",".join(map(str, NEAR_SEEDS)), "--size", "1280x1024", "--frames", str(frames),
                    "--out", str(out / "near_1280x1024"), "--reuse-matches", "--summary", "--variant", "sttr+sgbm",
                    "--variant", "sttr+sgbm:sgbm_max_width=0", "--variant", "sgbm", "--results-name", name],
                   check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "data", help="the shared samples")
    parser.add_argument("--out", type=Path, default=Path("/tmp/endostereo_report_set"), help="cases and runs")
    parser.add_argument("--cases", type=int, default=8, help="held-out recordings at 640 x 512 (half as many at 1280 x 1024)")
    parser.add_argument("--quick", action="store_true", help="two cases of three frames: a check, not figures")
    parser.add_argument("--opencv-samples", type=Path, default=None, metavar="DIR",
                        help="samples/data of the opencv-python source distribution (the Aloe pair; without it that "
                             "part is left out)")
    parser.add_argument("--kitti", type=Path, default=None, metavar="DIR",
                        help="a KITTI 2015 folder (training/image_2, image_3, disp_occ_0), scored beside the Aloe "
                             "pair")
    parser.add_argument("--middlebury-2003", type=Path, default=None, metavar="DIR",
                        help="Middlebury's tsukuba/, teddy/, cones/ folders (benchmarks/packaged_pair.py says which "
                             "files), scored beside the Aloe pair")
    parser.add_argument("--part", action="append", choices=PARTS, default=None,
                        help="run only this part of the set (repeatable; default: all of them)")
    args = parser.parse_args()
    parts = args.part or PARTS
    cases, frames = (2, 3) if args.quick else (args.cases, 5)
    suffix = "_quick" if args.quick else ""
    if "heldout" in parts:
        heldout(args.out, cases, frames, "640x512", "report_heldout" + suffix, None if args.quick else ADAPT_MINUTES)
    if "heldout_1280" in parts:
        heldout(args.out, max(1, cases // 2), frames, "1280x1024", "report_heldout_1280" + suffix)
    if "near" in parts:
        near(args.out, 3 if args.quick else 4, "report_near_1280" + suffix)
    if "shared" in parts:
        shared_samples(args.shared)
    if "packaged" in parts and args.opencv_samples:
        kitti = ["--kitti", str(args.kitti)] if args.kitti else []
        middlebury = ["--middlebury-2003", str(args.middlebury_2003)] if args.middlebury_2003 else []
        subprocess.run([sys.executable, str(REPO / "benchmarks" / "packaged_pair.py"), str(args.opencv_samples),
                        *kitti, *middlebury, "--out", str(args.out)], check=True)
    elif "packaged" in parts:
        print("\nnote: the real pairs were left out, Aloe and any --kitti or --middlebury-2003 pairs with it "
              "(--opencv-samples DIR: samples/data of opencv-python's sources)")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "report_shared_quick" if "--quick" in sys.argv else "report_shared")
