"""Mesh accuracy and completeness against a ground-truth surface (the usual multi-view stereo
measures, as in the Middlebury and DTU benchmarks), in mm.

* accuracy: distance from each reconstructed vertex to the true surface (how right what was
  built is); reported as mean, median and 90th percentile.
* completeness: share of reference points of the true surface (points the cameras could see)
  that lie within ``threshold_mm`` of the reconstruction (how much of it was built).

Per depth map, :func:`slow_depth_error_mm` measures the part of a matcher's error that fusion
cannot average away: the magnitude of its signed error averaged over a window around each pixel.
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


#: :func:`slow_depth_error_mm`'s window is this share of the frame's width (15 px at 640 px).
SLOW_WINDOW_SHARE = 15 / 640
#: ... and averages only where at least this share of the window's pixels have both depths (pixels
#: beyond the frame's edge count as missing).
_SLOW_MIN_SHARE = 0.5


def slow_window_px(width_px: int) -> int:
    """The side of :func:`slow_depth_error_mm`'s window for frames ``width_px`` wide: the share
    :data:`SLOW_WINDOW_SHARE` of it, rounded, then made odd by adding 1 where it is even; at least 3."""
    return max(3, int(round(width_px * SLOW_WINDOW_SHARE)) // 2 * 2 + 1)


def slow_depth_error_mm(depth_mm: np.ndarray, true_depth_mm: np.ndarray, window_px: int | None = None) -> np.ndarray:
    """|mean signed depth error| over the ``window_px`` square around each pixel, mm.

    Fusion averages each surface patch over its pixels (and frames), so error that changes sign
    from pixel to pixel (noise) mostly cancels in the mesh, while error shared by neighbours (a
    bias over the patch) survives: a matcher with the smaller per-pixel error can still fuse the
    less accurate mesh. This is that surviving part, per pixel: the signed errors ``depth -
    truth`` of the pixels with both a finite depth and a finite true depth, averaged over the
    window, then taken in magnitude. Error that changes from frame to frame is not seen here.

    Args:
        depth_mm, true_depth_mm: H x W depth maps, mm, NaN (or inf) where there is none.
        window_px: odd side of the window, px (None: :func:`slow_window_px` of the width, W).
    Returns:
        1-D float32 array, mm, in row-major order of the pixels it covers: those with both depths
        whose window (pixels beyond the frame's edge counting as missing) has both depths at half
        of its pixels or more, so fewer values than such pixels near holes and the frame's corners.
    Raises:
        ValueError: maps of different shapes or not H x W, or a window that is not an odd whole
            number of px.
    """
    if depth_mm.shape != true_depth_mm.shape or depth_mm.ndim != 2:
        raise ValueError(f"depth maps must be H x W of one shape, got {depth_mm.shape} and {true_depth_mm.shape}")
    window = slow_window_px(depth_mm.shape[1]) if window_px is None else window_px
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1 or window % 2 == 0:
        raise ValueError(f"window must be an odd whole number of px, got {window_px!r}")
    if depth_mm.size == 0:
        return np.zeros(0, np.float32)
    both = np.isfinite(depth_mm) & np.isfinite(true_depth_mm)
    error = np.zeros(depth_mm.shape, np.float64)
    error[both] = depth_mm[both].astype(np.float64) - true_depth_mm[both]
    box = dict(ksize=(int(window), int(window)), normalize=False, borderType=cv2.BORDER_CONSTANT)
    total = cv2.boxFilter(error, cv2.CV_64F, **box)
    count = cv2.boxFilter(both.astype(np.float64), cv2.CV_64F, **box)
    use = both & (count >= _SLOW_MIN_SHARE * window * window)
    return np.abs(total[use] / count[use]).astype(np.float32)
