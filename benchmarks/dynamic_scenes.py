"""Static against dynamic fusion (``reconstruct --scene``) on synthetic recordings of moving scenes.

    python3 benchmarks/dynamic_scenes.py [--seeds 0 1] [--size 640x512] [--frames 40]
                                         [--matcher sttr+sgbm|sttr|sgbm] [--memory 0.25 0.5 1 2]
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

Quick: ``--size 320x256 --frames 20 --matcher sgbm``. ``--instrument-masks off`` shows what
masking saves each mode. ``--picture PNG`` draws, for the first seed's breathing case, static
``mesh.ply`` beside the dynamic keyframe mesh of the last keyframe, both seen from that frame's
camera a little from the side and coloured by their distance to that frame's true surface.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import yaml

from endostereo.cli._args import size_wxh
from endostereo.depth import backproject
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.io.poses import read_poses
from endostereo.mesh_eval import distances_to_surface
from endostereo.pipeline import MATCHERS, ReconstructSettings, reconstruct
from endostereo.results import Mesh
from endostereo.synth.recording import SynthConfig, write_recording

PHANTOM_MM = 5.0
#: Colour scale of the picture: distance to the true surface, mm (green 0 .. red at this).
PICTURE_ERROR_MM = 2.5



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


def run(case: Path, out: Path, matcher: str, threshold_mm: float, reuse: bool = False, **overrides) -> dict:
    # reuse: a finished run with the same settings in ``out`` is read, not run again (--resume).
    control = {"resume": True} if reuse else {"overwrite": True}
    settings = ReconstructSettings.load(case, matcher=matcher, poses=str(case / "ground_truth" / "poses.txt"),
                                        rerun="off", progress=False, **control, **overrides)
    summary = reconstruct(case, out, settings)
    report = summary.report
    frames = summary.frames_done
    if settings.fusion.scene == "dynamic":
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


def mesh_view(mesh: Mesh, truth: Mesh, K: np.ndarray, world_from_cam: np.ndarray,
              size: tuple[int, int]) -> np.ndarray:
    """H x W x 3 uint8 RGB: ``mesh`` ray-cast from a camera (K, pose), shaded by its normals and
    coloured by each hit's distance to ``truth`` (green 0 mm .. red ``PICTURE_ERROR_MM``)."""
    w, h = size
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    v, u = np.mgrid[0:h, 0:w]
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs = dirs @ world_from_cam[:3, :3].T
    rays = np.concatenate([np.broadcast_to(world_from_cam[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    normals = hit["primitive_normals"].numpy()
    shade = np.abs(np.einsum("ij,ij->i", normals, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)))
    error = np.zeros(len(t))
    points = rays[ok, :3] + rays[ok, 3:] * t[ok, None]
    error[ok] = distances_to_surface(points, truth)
    s = np.clip(error / PICTURE_ERROR_MM, 0, 1)
    colour = np.stack([s, 1 - s, 0.15 * np.ones_like(s)], 1) * (0.35 + 0.65 * shade)[:, None]
    image = np.full((len(t), 3), 0.12)
    image[ok] = colour[ok]
    return (np.clip(image, 0, 1) * 255).astype(np.uint8).reshape(h, w, 3)


def picture(case: Path, static_out: Path, dynamic_out: Path, path: Path) -> None:
    """Static mesh.ply beside the last dynamic keyframe mesh, at that keyframe (see the docstring)."""
    report = json.loads((dynamic_out / "report.json").read_text())
    frame = report["mesh"]["keyframes"]["frames"][-1]
    rect = yaml.safe_load((case / "ground_truth" / "rectification.yaml").read_text())
    K = np.asarray(rect["P1"], float)[:3, :3]
    w, h = rect["image_size"]["width"], rect["image_size"]["height"]
    truth = read_mesh_ply(case / "ground_truth" / "mesh" / f"{frame:06d}.ply")
    pose = read_poses(case / "ground_truth" / "poses.txt").pose(frame, 0.0, 1e9)
    # From the side: turn 20 degrees about the camera's y axis around a point 70 mm ahead.
    turn = cv2.Rodrigues(np.array([0.0, np.deg2rad(20.0), 0.0]))[0]
    pivot = np.array([0.0, 0.0, 70.0])
    side = np.eye(4)
    side[:3, :3] = turn
    side[:3, 3] = pivot - turn @ pivot
    view = pose @ side
    panels = []
    for label, mesh_path in (("static", static_out / "mesh.ply"),
                             ("dynamic", dynamic_out / "meshes" / f"{frame:06d}.ply")):
        image = mesh_view(read_mesh_ply(mesh_path), truth, K, view, (int(w), int(h)))
        cv2.putText(image, f"{label}, frame {frame}", (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
        panels.append(image)
    legend = f"colour: distance to the true surface of frame {frame}, green 0 - red {PICTURE_ERROR_MM:g} mm"
    strip = np.full((36, 2 * int(w), 3), 20, np.uint8)
    cv2.putText(strip, legend, (12, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (230, 230, 230), 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(np.vstack([np.hstack(panels), strip]), cv2.COLOR_RGB2BGR))
    print(f"wrote {path}")


def aggregate(scores: list[dict]) -> dict:
    return {"med": float(np.median([s["med"] for s in scores])), "p90": float(np.median([s["p90"] for s in scores])),
            "compl": float(np.mean([s["compl"] for s in scores])),
            "phantom": float(np.mean([s["phantom"] for s in scores]))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--size", type=size_wxh, default=(640, 512), help="WxH of each view")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--motion", default="handheld", help="camera motion (poses come from ground truth)")
    parser.add_argument("--matcher", default=MATCHERS[0], choices=MATCHERS,
                        help="sttr+sgbm (default), sttr or sgbm")
    parser.add_argument("--memory", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0],
                        help="dynamic half-lives to measure, s")
    parser.add_argument("--keyframe-every", type=int, default=5)
    parser.add_argument("--deform", type=float, default=3.0, help="breathing amplitude of the moving cases, mm")
    parser.add_argument("--threshold", type=float, default=2.0, help="completeness distance, mm")
    parser.add_argument("--out", default=None, help="keep the cases and runs here (default: a temporary folder)")
    parser.add_argument("--instrument-masks", default="auto", help="auto (default) or off")
    parser.add_argument("--picture", type=Path, default=None, help="write the static / dynamic picture here (PNG)")
    parser.add_argument("--reuse", action="store_true", help="with --out: read finished runs instead of redoing them")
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
                    result = run(case, root / f"{case.name}_run{k}_{args.instrument_masks}", args.matcher, args.threshold, args.reuse,
                                 keyframe_every=args.keyframe_every, instrument_masks=args.instrument_masks, **overrides)
                    rows.setdefault((kind, label), []).append(result)
                    s = aggregate(result["scores"])
                    print(f"seed {seed} {kind:>9} {label:>16}: acc med {s['med']:.2f} p90 {s['p90']:.2f} mm, "
                          f"compl {s['compl']:.3f}, phantom {s['phantom']:.3f}", flush=True)
                if args.picture is not None and seed == args.seeds[0] and deform > 0:
                    dynamic = next(k for k, (_, o) in enumerate(variants) if o["scene"] == "dynamic")
                    runs = [root / f"{case.name}_run{k}_{args.instrument_masks}" for k in (0, dynamic)]
                    picture(case, *runs, args.picture)

    w, h = args.size
    print(f"\nstatic vs dynamic fusion; seeds {' '.join(map(str, args.seeds))}, {w}x{h}, {args.frames} frames, "
          f"motion {args.motion}, --instrument-motion, matcher {args.matcher}, instrument masks "
          f"{args.instrument_masks}, keyframes every "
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
    from endostereo.benchmarking import record_results
    record_results(main, "dynamic_scenes")
