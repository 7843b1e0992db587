"""How frames become Rerun data: downsampling, colour maps, JPEG, depth images, meshes, points."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import rerun as rr

from endostereo.depth import backproject
from endostereo.results import FrameResult, Mesh

#: Presentation defaults: each frame costs at most about
#: ``6 B x min(W x H, MAX_IMAGE_PIXELS) + 16 B x MAX_POINTS`` in the recording (before LZ4).
MAX_POINTS = 20_000
MAX_IMAGE_PIXELS = 640 * 512
MAX_TRAJECTORY_VERTICES = 2_000
JPEG_QUALITY = 85
#: The depth image is stored as uint16 in tenths of a millimetre (0.1 mm .. 6.5 m).
DEPTH_UNITS_PER_METER = 10_000.0

def review_factor(image_size: tuple[int, int], max_pixels: int) -> int:
    """Integer downsampling factor that brings a W x H image to at most ``max_pixels``."""
    w, h = image_size
    return max(1, math.ceil(math.sqrt(w * h / max_pixels)))


def downsample(image: np.ndarray, factor: int, smooth: bool = False) -> np.ndarray:
    """Every ``factor``-th pixel (keeps exact values and NaNs) or, for photos, an area average."""
    if factor == 1:
        return image
    if smooth:
        h, w = image.shape[:2]
        return cv2.resize(image, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return image[::factor, ::factor][: image.shape[0] // factor, : image.shape[1] // factor]


def scaled_K(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics of an image sampled at every ``factor``-th pixel."""
    S = np.diag([1.0 / factor, 1.0 / factor, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


def disparity_scale_px(disparity_px: np.ndarray) -> float:
    """Top of a run's disparity colour scale: 1.25 x the 99.5th percentile, up to a multiple of 8 px."""
    finite = disparity_px[np.isfinite(disparity_px)]
    top = float(np.percentile(finite, 99.5)) * 1.25 if finite.size else 64.0
    return float(8 * max(1, math.ceil(top / 8)))


def depth_scale_mm(depth_mm: np.ndarray, bounds_mm: tuple[float, float] | None = None
                   ) -> tuple[float, float] | None:
    """A run's depth colour range: the 1st..99th percentile of the first frame widened by 20 %,
    within ``bounds_mm``; None (the viewer's own guess) when the frame has no depth."""
    finite = depth_mm[np.isfinite(depth_mm) & (depth_mm > 0)]
    if not finite.size:
        return bounds_mm
    near, far = (float(v) for v in np.percentile(finite, [1, 99]))
    near, far = 0.8 * near, 1.2 * far
    if bounds_mm is not None:
        near, far = max(near, bounds_mm[0]), min(far, bounds_mm[1])
    return (math.floor(near), math.ceil(far)) if far > near else bounds_mm


def colorize(values: np.ndarray, max_value: float, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """H x W x 3 uint8 RGB of a scalar map over [0, max_value] (an OpenCV colormap); NaN is black."""
    v = np.asarray(values, dtype=np.float32)
    level = np.clip(np.nan_to_num(v, nan=0.0) / max_value * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(level, colormap), cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(v)] = 0
    return rgb


def unit_image(values: np.ndarray) -> np.ndarray:
    """A [0, 1] float map as uint8 0..255 (NaN -> 0)."""
    return np.round(np.nan_to_num(np.clip(values, 0.0, 1.0), nan=0.0) * 255.0).astype(np.uint8)


def depth_units(depth_mm: np.ndarray) -> np.ndarray:
    """Depth in mm as uint16 tenths of a millimetre; NaN, <= 0 or beyond 6.5 m become 0 (no depth)."""
    units = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64) * (DEPTH_UNITS_PER_METER / 1000.0), nan=0.0)
    units[(units < 0.5) | (units > np.iinfo(np.uint16).max)] = 0.0
    return np.round(units).astype(np.uint16)


def decimate_kept(keep: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of at most ``max_points`` kept pixels, spread evenly over the image.

    A regular grid stride first (so the cloud stays uniform), then an even pick over what is left.
    """
    n_kept = int(np.count_nonzero(keep))
    stride = max(1, math.ceil(math.sqrt(n_kept / max_points))) if max_points > 0 else 1
    sub = np.zeros_like(keep, dtype=bool)
    sub[::stride, ::stride] = keep[::stride, ::stride]
    rows, cols = np.nonzero(sub)
    if rows.size > max_points:
        pick = np.linspace(0, rows.size - 1, max_points).round().astype(np.int64)
        rows, cols = rows[pick], cols[pick]
    return rows, cols


def kept_points_world(result: FrameResult, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimated kept pixels of a frame as world points (N x 3 float32, mm) and colours (N x 3 uint8)."""
    keep = np.asarray(result.keep, dtype=bool) & np.isfinite(result.depth_mm) & (result.depth_mm > 0)
    rows, cols = decimate_kept(keep, max_points)
    sparse = np.full(keep.shape, np.nan, dtype=np.float32)
    sparse[rows, cols] = result.depth_mm[rows, cols]
    # backproject walks finite pixels row by row: the same order as (rows, cols).
    cam = backproject(sparse, np.asarray(result.K_rect, dtype=np.float64)).astype(np.float64)
    T = np.asarray(result.world_from_rect, dtype=np.float64)
    world = cam @ T[:3, :3].T + T[:3, 3]
    return world.astype(np.float32), result.left_rect[rows, cols, :3]


def even_subsample(points: np.ndarray, max_count: int) -> np.ndarray:
    """At most ``max_count`` rows of ``points``, evenly spaced, always keeping the first and last."""
    if len(points) <= max_count:
        return points
    return points[np.linspace(0, len(points) - 1, max_count).round().astype(np.int64)]


def jpeg(rgb: np.ndarray, quality: int) -> rr.EncodedImage:
    return rr.Image(np.ascontiguousarray(rgb), color_model="RGB").compress(jpeg_quality=quality)


def depth_image(depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None) -> rr.DepthImage:
    # The colour range of a DepthImage is in its own units (tenths of a millimetre).
    scale = DEPTH_UNITS_PER_METER / 1000.0
    rng = None if range_mm is None else (range_mm[0] * scale, range_mm[1] * scale)
    return rr.DepthImage(depth_units(depth_mm), meter=DEPTH_UNITS_PER_METER, depth_range=rng)


def mesh3d(mesh: Mesh, fallback_color: tuple[int, int, int] | None = None) -> rr.Mesh3D:
    colors = mesh.vertex_colors
    if colors is None and fallback_color is not None:
        colors = np.tile(np.asarray(fallback_color, dtype=np.uint8), (len(mesh.vertices), 1))
    return rr.Mesh3D(
        vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
        triangle_indices=np.asarray(mesh.triangles, dtype=np.uint32),
        vertex_normals=None if mesh.vertex_normals is None else np.asarray(mesh.vertex_normals, dtype=np.float32),
        vertex_colors=colors,
    )


def json_text(data: dict) -> rr.TextDocument:
    return rr.TextDocument("```json\n" + json.dumps(data, indent=2, default=str) + "\n```", media_type="text/markdown")
