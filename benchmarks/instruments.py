"""Instrument masks on held-out synthetic recordings: segmenter IoU and speed, and how much of the
fused tissue mesh lies where an instrument was, with masking and without.

    python3 benchmarks/instruments.py [--seeds 900 901 902] [--size 640x512] [--frames 12]
                                      [--matcher sgbm|sttr|sttr+sgbm] [--instrument-motion] [--deform MM] [--fps F]
                                      [--out DIR]
                                      [--segmenter default|FILE] [--segmenter-prior PRIOR ...] [--family default|heldout]
                                      [--margins 4]

For every seed, ``endostereo synth`` writes a recording (2 instruments; the seeds are single
integers, which the segmenter's training worlds, (seed, scene) pairs, never are), then:

* IoU: the segmenter's mask of every rectified left frame, decoded from the recording's video as
  ``reconstruct`` decodes it, against the true instrument mask (ground_truth/instrument/);
  ``fps`` is the segmenter alone (resize in, network, resize out) on those frames;
* phantom: ``reconstruct`` with ``--instrument-masks off`` and ``auto`` (and each ``--margins``),
  true poses; the share of the mesh's area whose triangles lie within 1 mm of any instrument
  surface of any frame (ground_truth/instruments/NNNNNN.ply, the world frame of mesh.ply); the
  ``truth`` row is the same share for the true tissue surface (tissue an instrument touches),
  the floor any reconstruction has;
* acc med / p90 and compl: the mesh against the true tissue surface, as benchmarks/matchers.py
  (completeness over the tissue the cameras saw, instrument pixels left out).

Times depend on what else the machine runs.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d

from endostereo.cli._args import size_wxh
from endostereo.instruments.priors import DEFAULT_PRIOR, PRIORS
from endostereo.instruments.segmenter import InstrumentSegmenter
from endostereo.io.frames import StereoFrame
from endostereo.io.ply import read_mesh_ply
from endostereo.mesh_eval import surface_metrics, synthetic_reference_points
from endostereo.pipeline import MATCHERS, ReconstructSettings, reconstruct
from endostereo.pipeline.recording import open_recording
from endostereo.results import Mesh
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.train.instruments import iou

NEAR_INSTRUMENT_MM = 1.0



def segmenter_scores(case: Path, segmenter: InstrumentSegmenter) -> dict:
    """IoU pooled over the frames (summed intersections over summed unions), the mean and least
    per-frame IoU over frames that show an instrument, the share of pixels called instrument in
    frames that show none, the share of all frames' other pixels called instrument, and seconds
    per frame, on the recording's decoded frames."""
    recording = open_recording(case)
    scores, seconds, empty = [], [], []
    inter = union = wrong = tissue = 0
    for item in recording.source.frames():
        if not isinstance(item, StereoFrame):
            continue
        left = recording.rectification.rectify_left(item.left)
        t0 = time.perf_counter()
        mask = segmenter.segment(left)
        seconds.append(time.perf_counter() - t0)
        truth = cv2.imread(str(case / "ground_truth" / "instrument" / f"{item.index:06d}.png"), cv2.IMREAD_GRAYSCALE) > 0
        inter += int(np.count_nonzero(mask & truth))
        union += int(np.count_nonzero(mask | truth))
        wrong += int(np.count_nonzero(mask & ~truth))
        tissue += int(np.count_nonzero(~truth))
        if truth.any():
            scores.append(iou(mask, truth))
        else:
            empty.append(float(mask.mean()))
    return {"iou": inter / max(union, 1), "iou_mean": float(np.mean(scores)) if scores else float("nan"),
            "iou_min": float(np.min(scores)) if scores else float("nan"),
            "false_share": float(np.mean(empty)) if empty else float("nan"), "empty_frames": len(empty),
            "tissue_wrong": wrong / max(tissue, 1),
            "s_per_frame": float(np.median(seconds))}


def instrument_scene(case: Path) -> o3d.t.geometry.RaycastingScene:
    """Every frame's instrument surface in one distance query scene (world frame, mm)."""
    scene = o3d.t.geometry.RaycastingScene()
    for path in sorted((case / "ground_truth" / "instruments").glob("*.ply")):
        mesh = o3d.t.io.read_triangle_mesh(str(path))
        if mesh.triangle.indices.shape[0]:
            scene.add_triangles(mesh.vertex.positions.to(o3d.core.float32), mesh.triangle.indices.to(o3d.core.uint32))
    return scene


def near_instrument_share(mesh: Mesh, scene: o3d.t.geometry.RaycastingScene) -> float:
    """Share of ``mesh``'s area whose triangle centres lie within 1 mm of an instrument surface."""
    if len(mesh.triangles) == 0:
        return float("nan")
    v = mesh.vertices.astype(np.float64)[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    centres = o3d.core.Tensor(v.mean(axis=1).astype(np.float32))
    near = scene.compute_distance(centres).numpy() <= NEAR_INSTRUMENT_MM
    return float(area[near].sum() / max(area.sum(), 1e-12))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[900, 901, 902])
    ap.add_argument("--size", type=size_wxh, default=(640, 512))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--instruments", type=int, default=2)
    ap.add_argument("--instrument-motion", action="store_true", help="instruments enter, sweep, grasp and retract")
    ap.add_argument("--deform", type=float, default=0.0, help="breathing amplitude, mm")
    ap.add_argument("--fps", type=float, default=25.0,
                    help="frame rate; a lower one spreads the frames over more of the instruments' cycle")
    ap.add_argument("--matcher", default="sgbm", choices=MATCHERS)
    ap.add_argument("--segmenter", default="default")
    ap.add_argument("--segmenter-prior", default=None, choices=PRIORS, nargs="+",
                    help="the segmenter's prior for its unsure pixels (default: the segmenter's default); with "
                         "several, each is scored and the first one's masks are fused")
    ap.add_argument("--family", default="default", choices=("default", "heldout"),
                    help="the synthetic scene family (heldout: rendered unlike the training data)")
    ap.add_argument("--margins", type=int, nargs="+", default=[4], help="--instrument-margin values to run")
    ap.add_argument("--masks", nargs="+", default=["off", "auto"], choices=("off", "auto"), help="runs to make")
    ap.add_argument("--reuse", action="store_true", help="with --out: read finished runs instead of redoing them")
    ap.add_argument("--no-reconstruct", action="store_true", help="segmenter scores only")
    ap.add_argument("--out", type=Path, default=None, help="keep recordings and runs here")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="endostereo-instruments-"))
    segmenters = [InstrumentSegmenter.load(args.segmenter, prior=p) for p in args.segmenter_prior or [DEFAULT_PRIOR]]
    segmenter = segmenters[0]
    extra = {"instrument_motion": args.instrument_motion, "deform_mm": args.deform}
    rows, seg_rows = [], []
    for seed in args.seeds:
        case = root / f"seed{seed}"
        if not (case / "endostereo.yaml").is_file():
            write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, fps=args.fps,
                                              instruments=args.instruments, family=args.family, **extra),
                            progress=False)
        for other in segmenters:
            seg_rows.append((other.prior, seed, segmenter_scores(case, other)))
        scores = seg_rows[-len(segmenters)][2]
        print(f"seed {seed}: IoU {scores['iou']:.3f} (per frame mean {scores['iou_mean']:.3f}, min "
              f"{scores['iou_min']:.3f}), {1.0 / scores['s_per_frame']:.1f} frames/s", flush=True)
        if args.no_reconstruct:
            continue
        truth = read_mesh_ply(case / "ground_truth" / "mesh.ply")
        scene = instrument_scene(case)
        reference = synthetic_reference_points(case, list(range(args.frames)), tissue_only=True)
        rows.append((seed, "truth", near_instrument_share(truth, scene), None))
        variants = [("off", "off", 0)] * ("off" in args.masks) + \
            [(f"auto, margin {m}", "auto", m) for m in args.margins] * ("auto" in args.masks)
        for label, masks, margin in variants:
            out = case / f"run-{args.matcher}-{masks}-{margin}"
            control = {"resume": True} if args.reuse else {"overwrite": True}
            settings = ReconstructSettings.load(case, matcher=args.matcher, instrument_masks=masks,
                                                instrument_segmenter=args.segmenter, instrument_prior=segmenter.prior,
                                                instrument_margin_px=margin,
                                                poses=str(case / "ground_truth" / "poses.txt"),
                                                rerun="off", progress=False, **control)
            reconstruct(case, out, settings)
            mesh = read_mesh_ply(out / "mesh.ply")
            metrics = surface_metrics(mesh, truth, reference)
            rows.append((seed, label, near_instrument_share(mesh, scene), metrics))
            print(f"  {label}: near instrument {100 * rows[-1][2]:.2f} %, acc {metrics.accuracy_median_mm:.2f}/"
                  f"{metrics.accuracy_p90_mm:.2f} mm, compl {metrics.completeness:.3f}", flush=True)
    priors = ", ".join(o.prior for o in segmenters)
    print(f"\nsegmenter {args.segmenter} (prior {priors}), {args.family} family, {args.size[0]}x{args.size[1]}, "
          f"{args.frames} frames, instrument motion {'on' if args.instrument_motion else 'off'}, deform {args.deform:g} mm")
    lead = "| prior " if len(segmenters) > 1 else ""
    print(f"{lead}| seed | IoU (pooled) | per-frame mean | per-frame min | frames without instruments: share called "
          "instrument | tissue called instrument | frames/s |\n" + "|---" * (7 + bool(lead)) + "|")
    for other in segmenters:
        mine = [(seed, sc) for prior, seed, sc in seg_rows if prior == other.prior]
        cell = f"| {other.prior} " if lead else ""
        for seed, sc in mine:
            empty = f"{100 * sc['false_share']:.2f} % ({sc['empty_frames']})" if sc["empty_frames"] else "-"
            print(f"{cell}| {seed} | {sc['iou']:.3f} | {sc['iou_mean']:.3f} | {sc['iou_min']:.3f} | {empty} | "
                  f"{100 * sc['tissue_wrong']:.2f} % | {1.0 / sc['s_per_frame']:.1f} |")
        print(f"{cell}| mean | {np.mean([sc['iou'] for _, sc in mine]):.3f} | "
              f"{np.nanmean([sc['iou_mean'] for _, sc in mine]):.3f} | {np.nanmin([sc['iou_min'] for _, sc in mine]):.3f} | | "
              f"{100 * np.mean([sc['tissue_wrong'] for _, sc in mine]):.2f} % | "
              f"{1.0 / np.median([sc['s_per_frame'] for _, sc in mine]):.1f} |")
    if rows:
        print(f"\nmatcher {args.matcher}: share of mesh area within {NEAR_INSTRUMENT_MM:g} mm of an instrument")
        print("| seed | masks | near instrument | acc med (mm) | acc p90 (mm) | compl |\n|---|---|---|---|---|---|")
        for seed, label, share, m in rows:
            tail = "| - | - | - |" if m is None else \
                f"| {m.accuracy_median_mm:.2f} | {m.accuracy_p90_mm:.2f} | {m.completeness:.3f} |"
            print(f"| {seed} | {label} | {100 * share:.2f} % {tail}")
        for label in dict.fromkeys(r[1] for r in rows):
            sel = [r for r in rows if r[1] == label]
            accs = [r[3] for r in sel if r[3] is not None]
            tail = "| - | - | - |" if not accs else (f"| {np.mean([m.accuracy_median_mm for m in accs]):.2f} | "
                                                    f"{np.mean([m.accuracy_p90_mm for m in accs]):.2f} | "
                                                    f"{np.mean([m.completeness for m in accs]):.3f} |")
            print(f"| mean | {label} | {100 * np.mean([r[2] for r in sel]):.2f} % {tail}")


if __name__ == "__main__":
    from endostereo.benchmarking import record_results
    record_results(main, "instruments")
