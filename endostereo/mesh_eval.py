"""Mesh accuracy and completeness against a ground-truth surface (the usual multi-view stereo
measures, as in the Middlebury and DTU benchmarks), in mm.

* accuracy: distance from each reconstructed vertex to the true surface (how right what was
  built is); reported as mean, median and 90th percentile.
* completeness: share of reference points of the true surface (points the cameras could see)
  that lie within ``threshold_mm`` of the reconstruction (how much of it was built).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import yaml

from endostereo.depth import backproject
from endostereo.io.exr import read_exr
from endostereo.io.poses import read_poses
from endostereo.results import Mesh


@dataclass(frozen=True)
class SurfaceMetrics:
    """Attributes are in mm except ``completeness`` (a fraction in [0, 1]) and the counts."""

    accuracy_mean_mm: float
    accuracy_median_mm: float
    accuracy_p90_mm: float
    completeness: float
    completeness_mean_mm: float
    threshold_mm: float
    vertices: int
    reference_points: int

    def to_dict(self) -> dict:
        return asdict(self)


def _scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)))
    return scene


def distances_to_surface(points_mm: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Unsigned distance (mm) of each of N x 3 points to the nearest point of ``mesh``'s triangles."""
    if len(points_mm) == 0:
        return np.zeros(0, np.float32)
    query = o3d.core.Tensor(np.ascontiguousarray(points_mm, dtype=np.float32))
    return _scene(mesh).compute_distance(query).numpy()


def surface_metrics(reconstruction: Mesh, truth: Mesh, reference_points_mm: np.ndarray,
                    threshold_mm: float = 2.0) -> SurfaceMetrics:
    """Accuracy of ``reconstruction`` against ``truth`` and its completeness over
    ``reference_points_mm`` (N x 3 points on the true surface that were observable, e.g. the
    back-projected ground-truth depth of the visible pixels), all in the same frame, mm."""
    if len(reconstruction.vertices) == 0 or len(reconstruction.triangles) == 0:
        return SurfaceMetrics(float("inf"), float("inf"), float("inf"), 0.0, float("inf"), threshold_mm, 0,
                              int(len(reference_points_mm)))
    acc = distances_to_surface(reconstruction.vertices, truth)
    comp = distances_to_surface(reference_points_mm, reconstruction)
    return SurfaceMetrics(
        accuracy_mean_mm=float(acc.mean()), accuracy_median_mm=float(np.median(acc)),
        accuracy_p90_mm=float(np.percentile(acc, 90)),
        completeness=float(np.mean(comp <= threshold_mm)) if comp.size else 0.0,
        completeness_mean_mm=float(comp.mean()) if comp.size else float("inf"),
        threshold_mm=float(threshold_mm), vertices=int(len(reconstruction.vertices)),
        reference_points=int(len(reference_points_mm)),
    )


def synthetic_reference_points(case_dir: str | Path, frames: list[int], step: int = 5,
                               tissue_only: bool = False) -> np.ndarray:
    """Reference points of a synthetic recording (``endostereo synth``): its ground-truth depth
    at the pixels both views see, back-projected into the world (frame 0's raw left camera) with
    the true poses; every ``step``-th point. N x 3, mm. ``tissue_only`` leaves out the pixels
    that show an instrument (``ground_truth/instrument``): the reference of a tissue mesh."""
    gt = Path(case_dir) / "ground_truth"
    rect = yaml.safe_load((gt / "rectification.yaml").read_text(encoding="utf-8"))
    K = np.asarray(rect["P1"], dtype=np.float64)[:3, :3]
    raw_from_rect = np.eye(4)
    raw_from_rect[:3, :3] = np.asarray(rect["R1"], dtype=np.float64).T
    poses = read_poses(gt / "poses.txt")
    points = []
    for i in frames:
        depth = read_exr(gt / "depth" / f"{i:06d}.exr")
        occlusion = cv2.imread(str(gt / "occlusion" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        seen = occlusion == 0  # 0 = visible in both views
        if tissue_only:
            seen &= cv2.imread(str(gt / "instrument" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE) == 0
        cam = backproject(np.where(seen, depth, np.nan), K).astype(np.float64)
        world_from_rect = poses.pose(i, 0.0, 1e9) @ raw_from_rect
        points.append(cam @ world_from_rect[:3, :3].T + world_from_rect[:3, 3])
    return np.concatenate(points)[::step].astype(np.float32) if points else np.zeros((0, 3), np.float32)
