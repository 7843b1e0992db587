"""Static against dynamic fusion (``reconstruct --scene``) on synthetic recordings of moving scenes.

    python3 benchmarks/dynamic_scenes.py [--seeds 0 1] [--size 640x512] [--frames 40]
                                         [--matcher sttr|sgbm] [--memory 0.25 0.5 1 2]
                                         [--keyframe-every 5] [--motion handheld] [--out DIR]

For every seed, ``endostereo synth`` makes two recordings: breathing tissue with working
instruments (``--deform 3 --instrument-motion``) and the same seed with still tissue and the same
instruments (``--deform 0 --instrument-motion``; only grasps dent the tissue). Each is
reconstructed with the true camera poses (ground_truth/poses.txt, so only the fusion differs) by
``--scene static`` and by ``--scene dynamic`` at each ``--memory`` half-life. Printed:

* acc med / acc p90: distance of the mesh's vertices to the true surface of the frame it is
  judged at (the tissue ``ground_truth/mesh/NNNNNN.ply`` and the instruments
  ``ground_truth/instruments/NNNNNN.ply`` of that frame), mm: median and 90th percentile over
  frames of each mesh's median and p90;
* compl: share of that frame's visible tissue (ground-truth depth of the pixels both views see,
  instruments excluded) within --threshold mm of the mesh, mean over frames;
* phantom: share of the mesh's vertices more than 5 mm from that frame's true surface;
* dynamic rows judge each keyframe mesh (OUT/meshes/NNNNNN.ply) at its own frame; static rows judge
  the one mesh.ply at every frame (and, in brackets in the last columns, at the keyframes only);
* fuse ms, keyframe ms: fusion thread time per frame (integration + fading; keyframe meshes
  spread over all frames); blocks: voxel blocks in use at the end (16^3 voxels, 80 kB each).

Quick: ``--size 320x256 --frames 20 --matcher sgbm``.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import yaml

from endostereo.depth import backproject
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.io.poses import read_poses
from endostereo.mesh_eval import distances_to_surface
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.results import Mesh
from endostereo.synth.recording import SynthConfig, write_recording

PHANTOM_MM = 5.0


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def true_surface(case: Path, frame: int) -> Mesh:
    """The scene's true surface at ``frame``: the tissue and the instruments (world frame, mm)."""
    gt = case / "ground_truth"
    parts = [read_mesh_ply(gt / "mesh" / f"{frame:06d}.ply")]
    if (gt / "instruments" / f"{frame:06d}.ply").is_file():
        parts.append(read_mesh_ply(gt / "instruments" / f"{frame:06d}.ply"))
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return Mesh(np.concatenate([p.vertices for p in parts]),
                np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]).astype(np.int32))


def visible_tissue(case: Path, frame: int, step: int = 4) -> np.ndarray:
    """World points (N x 3, mm) of the tissue both views see at ``frame`` (every ``step``-th)."""
    gt = case / "ground_truth"
    rect = yaml.safe_load((gt / "rectification.yaml").read_text(encoding="utf-8"))
    K = np.asarray(rect["P1"], dtype=np.float64)[:3, :3]
    raw_from_rect = np.eye(4)
    raw_from_rect[:3, :3] = np.asarray(rect["R1"], dtype=np.float64).T
    depth = read_exr(gt / "depth" / f"{frame:06d}.exr")
    occlusion = cv2.imread(str(gt / "occlusion" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
    tool = cv2.imread(str(gt / "instrument" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
    seen = (occlusion == 0) & ((tool == 0) if tool is not None else True)
    cam = backproject(np.where(seen, depth, np.nan), K).astype(np.float64)
    world_from_rect = read_poses(gt / "poses.txt").pose(frame, 0.0, 1e9) @ raw_from_rect
    return (cam @ world_from_rect[:3, :3].T + world_from_rect[:3, 3])[::step]


def judge(mesh: Mesh, case: Path, frame: int, threshold_mm: float) -> dict:
    """One mesh against the scene at one frame."""
    if len(mesh.vertices) == 0 or len(mesh.triangles) == 0:
        return {"med": np.inf, "p90": np.inf, "compl": 0.0, "phantom": 0.0}
    acc = distances_to_surface(mesh.vertices, true_surface(case, frame))
    comp = distances_to_surface(visible_tissue(case, frame), mesh)
    return {"med": float(np.median(acc)), "p90": float(np.percentile(acc, 90)),
            "compl": float(np.mean(comp <= threshold_mm)), "phantom": float(np.mean(acc > PHANTOM_MM))}


def run(case: Path, out: Path, matcher: str, threshold_mm: float, **overrides) -> dict:
    settings = ReconstructSettings.load(case, matcher=matcher, poses=str(case / "ground_truth" / "poses.txt"),
                                        rerun="off", progress=False, overwrite=True, **overrides)
    summary = reconstruct(case, out, settings)
    report = summary.report
    frames = summary.frames_done
    if settings.scene == "dynamic":
        keyframes = report["mesh"]["keyframes"]["frames"]
        scores = [judge(read_mesh_ply(out / "meshes" / f"{k:06d}.ply"), case, k, threshold_mm) for k in keyframes]
        at_keyframes = scores
    else:
        keyframes = [f for p, f in enumerate(frames) if (p + 1) % overrides.get("keyframe_every", 5) == 0]
        mesh = read_mesh_ply(out / "mesh.ply")
        scores = [judge(mesh, case, f, threshold_mm) for f in frames]
        at_keyframes = [s for f, s in zip(frames, scores) if f in keyframes]
    stages = report["timing"]["stages"]
    n = max(1, report["timing"]["frames_processed"])
    return {
        "scores": scores, "at_keyframes": at_keyframes,
        "fuse_ms": stages["fuse"]["per_frame_ms"],
        "keyframe_ms": 1000 * stages.get("keyframe", {}).get("total_s", 0.0) / n,
        "blocks": report["mesh"].get("voxel_blocks"),
    }


def aggregate(scores: list[dict]) -> dict:
    return {"med": float(np.median([s["med"] for s in scores])), "p90": float(np.median([s["p90"] for s in scores])),
            "compl": float(np.mean([s["compl"] for s in scores])),
            "phantom": float(np.mean([s["phantom"] for s in scores]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--size", type=_size, default=(640, 512), help="WxH of each view")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--motion", default="handheld", help="camera motion (poses come from ground truth)")
    parser.add_argument("--matcher", default=ReconstructSettings.matcher, help="sttr (default) or sgbm")
    parser.add_argument("--memory", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0],
                        help="dynamic half-lives to measure, s")
    parser.add_argument("--keyframe-every", type=int, default=5)
    parser.add_argument("--deform", type=float, default=3.0, help="breathing amplitude of the moving cases, mm")
    parser.add_argument("--threshold", type=float, default=2.0, help="completeness distance, mm")
    parser.add_argument("--out", default=None, help="keep the cases and runs here (default: a temporary folder)")
    args = parser.parse_args()

    variants = [("static", {"scene": "static"})] + [
        (f"dynamic {m:g} s", {"scene": "dynamic", "memory_s": m}) for m in args.memory]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out or tmp)
        rows: dict[tuple[str, str], list[dict]] = {}
        for seed in args.seeds:
            for deform in (args.deform, 0.0):
                kind = f"deform {deform:g}"
                case = root / f"seed{seed}_deform{deform:g}"
                if not (case / "ground_truth").is_dir():
                    write_recording(case, SynthConfig(size=args.size, frames=args.frames, seed=seed, motion=args.motion,
                                                      deform_mm=deform, instrument_motion=True), progress=False)
                for k, (label, overrides) in enumerate(variants):
                    result = run(case, root / f"{case.name}_run{k}", args.matcher, args.threshold,
                                 keyframe_every=args.keyframe_every, **overrides)
                    rows.setdefault((kind, label), []).append(result)
                    s = aggregate(result["scores"])
                    print(f"seed {seed} {kind:>9} {label:>16}: acc med {s['med']:.2f} p90 {s['p90']:.2f} mm, "
                          f"compl {s['compl']:.3f}, phantom {s['phantom']:.3f}", flush=True)

    w, h = args.size
    print(f"\nstatic vs dynamic fusion; seeds {' '.join(map(str, args.seeds))}, {w}x{h}, {args.frames} frames, "
          f"motion {args.motion}, --instrument-motion, matcher {args.matcher}, keyframes every "
          f"{args.keyframe_every}; completeness within {args.threshold:g} mm, phantom: > {PHANTOM_MM:g} mm")
    header = ("scene", "fusion", "acc med mm", "acc p90 mm", "compl", "phantom", "kf acc p90", "kf compl",
              "fuse ms", "keyframe ms", "blocks")
    print(" | ".join(f"{c:>12}" for c in header))
    for (kind, label), results in rows.items():
        s = aggregate([x for r in results for x in r["scores"]])
        kf = aggregate([x for r in results for x in r["at_keyframes"]])
        values = (kind, label, f"{s['med']:.2f}", f"{s['p90']:.2f}", f"{s['compl']:.3f}", f"{s['phantom']:.3f}",
                  f"{kf['p90']:.2f}", f"{kf['compl']:.3f}", f"{np.mean([r['fuse_ms'] for r in results]):.0f}",
                  f"{np.mean([r['keyframe_ms'] for r in results]):.0f}",
                  f"{np.mean([r['blocks'] for r in results]):.0f}")
        print(" | ".join(f"{v:>12}" for v in values))


if __name__ == "__main__":
    main()
