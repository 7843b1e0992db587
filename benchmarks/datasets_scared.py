"""A SCARED keyframe as downloaded, with a moving endoscope: the recording's own poses against none.

    python3 benchmarks/datasets_scared.py [--seeds 20,21] [--size 640x512] [--frames 8]
                                          [--matcher sttr+sgbm] [--motion handheld] [--out DIR]

For every seed, ``endostereo synth --layout scared`` writes a keyframe folder as SCARED ships it
(``data/rgb.mp4``, ``data/frame_data.tar.gz`` with the camera poses, ``left_depth_map.tiff``)
with a moving camera (``--motion``), and the same seed again with a still camera. Rows:

* ``moving, --poses dataset``: the poses from ``frame_data.tar.gz``, which ``--poses auto`` (the
  default) also takes;
* ``moving, --poses static``: the same frames fused as if the camera had not moved;
* ``still camera``: the still recording (the accuracy a moving camera should match).

Figures: mesh accuracy (median and p90 distance of its vertices to the true tissue surface, mm),
completeness (share of the visible tissue within --threshold mm of the mesh) and the SCARED
challenge's depth error of the keyframe pair (``evaluate --dataset scared``, same matcher).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from endostereo.benchmarking import write_result
from endostereo.cli._args import size_wxh
from endostereo.datasets.evaluate import evaluate_datasets
from endostereo.io.ply import read_mesh_ply
from endostereo.matching.settings import MatchingSettings
from endostereo.mesh_eval import surface_metrics, synthetic_reference_points
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording



def _mesh_scores(case: Path, out: Path, poses: str, matcher: str, threshold_mm: float) -> dict:
    settings = ReconstructSettings.from_values(matcher=matcher, poses=poses, rerun="off", progress=False,
                                               overwrite=True)
    summary = reconstruct(case, out, settings)
    metrics = surface_metrics(read_mesh_ply(out / "mesh.ply"), read_mesh_ply(case / "ground_truth" / "mesh.ply"),
                              synthetic_reference_points(case, summary.frames_done, tissue_only=True), threshold_mm)
    return {"poses_used": summary.report["fusion"]["poses"], "acc_median_mm": metrics.accuracy_median_mm,
            "acc_p90_mm": metrics.accuracy_p90_mm, "completeness": metrics.completeness}


def _mean_row(rows: list[dict]) -> dict:
    """One recording kind over its seeds: the means, and the worst seed's median / p90 / completeness."""
    mean = {key: float(np.mean([r[key] for r in rows])) for key in ("acc_median_mm", "acc_p90_mm", "completeness")}
    worst = (f"{max(r['acc_median_mm'] for r in rows):.2f} / {max(r['acc_p90_mm'] for r in rows):.2f} / "
             f"{min(r['completeness'] for r in rows):.3f}")
    return {"recording": rows[0]["recording"], "poses used": rows[0]["poses_used"], **mean, "worst seed": worst}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="20,21", metavar="S,S,...", help="seeds (default 20,21: none a default was tuned on)")
    parser.add_argument("--size", type=size_wxh, default=(640, 512), help="WxH of each view")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--motion", default="handheld", help="camera motion of the moving recordings")
    parser.add_argument("--matcher", default="sttr+sgbm")
    parser.add_argument("--threshold", type=float, default=2.0, help="completeness distance, mm")
    parser.add_argument("--out", default=None, help="keep the recordings and runs here (default: a temporary folder)")
    args = parser.parse_args()

    rows, keyframe_mae = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        for seed in (int(s) for s in args.seeds.split(",")):
            cases = {}
            for motion in (args.motion, "static"):
                case = root / f"seed{seed}_{motion}" / "dataset_1" / "keyframe_1"
                if not (case / "ground_truth").is_dir():
                    write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, motion=motion,
                                                      layout="scared"), progress=False)
                cases[motion] = case
            runs = [("moving, --poses dataset", cases[args.motion], "dataset"),
                    ("moving, --poses static", cases[args.motion], "static"),
                    ("still camera", cases["static"], "auto")]
            for label, case, poses in runs:
                scores = _mesh_scores(case, case.parent.parent / f"run_{poses}", poses, args.matcher, args.threshold)
                rows.append({"seed": seed, "recording": label, **scores})
            scared = evaluate_datasets([cases[args.motion]], "scared", MatchingSettings(matcher=args.matcher),
                                       progress=False)["total"]
            keyframe_mae.append(scared["depth_mae_mm"])
    print(*rows, sep="\n")
    means = [_mean_row([r for r in rows if r["recording"] == label])
             for label in dict.fromkeys(r["recording"] for r in rows)]
    write_result("datasets_scared", {"means over seeds": means,
                                     "SCARED depth error of the moving keyframe's pair, mm, per seed": keyframe_mae},
                 about=f"SCARED keyframes as downloaded (synth --layout scared, {args.size[0]}x{args.size[1]}, "
                       f"{args.frames} frames, {args.motion} camera), {args.matcher}: mesh accuracy (mm) and "
                       f"completeness within {args.threshold:g} mm with the recording's own poses, with none, and "
                       "with a still camera: the mean over seeds, and the worst seed's median / p90 / completeness.",
                 title="SCARED keyframes as downloaded, moving endoscope",
                 split="report: synthetic default family, seeds no default was tuned on")


if __name__ == "__main__":
    main()
