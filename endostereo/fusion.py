"""TSDF fusion of depth maps into a mesh (Open3D tensor ``VoxelBlockGrid``) and camera poses.

Everything is in mm: depth maps are handed to Open3D with ``depth_scale = 1`` and the voxel size
is in mm. Poses are 4 x 4 ``world_from_cam`` matrices; the world frame is the first processed
frame's raw left camera (the calibration's camera 1). Fusion works on the rectified left camera,
``world_from_rect = world_from_raw @ raw_from_rect``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from endostereo.errors import InputError
from endostereo.results import Mesh

o3c = o3d.core
log = logging.getLogger(__name__)

#: Voxel edge, mm: a third of the stereo depth noise at 100 mm of a 4 mm-baseline scope
#: (~1.5 mm for 0.5 px disparity noise at f = 1100 px) would be finer than the data supports;
#: 0.5 mm keeps vessels and folds of a few mm and costs ~4 MB of blocks per 10 cm^2 of tissue.
DEFAULT_VOXEL_SIZE_MM = 0.5
#: Truncation distance, mm: a few times the depth noise at the far end of the working range, so
#: noisy frames average instead of carving holes.
DEFAULT_TRUNCATION_MM = 3.0
BLOCK_RESOLUTION = 16


def select_device(name: str = "auto") -> o3d.core.Device:
    """Open3D device: "auto" (CUDA:0 when Open3D was built with CUDA and sees a GPU), "cpu" or
    "cuda"; "cuda" without a CUDA-enabled Open3D falls back to the CPU with a warning (the
    network may still run on the GPU)."""
    if name == "auto":
        name = "cuda" if o3c.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if o3c.cuda.is_available():
            return o3c.Device("CUDA:0" if name == "cuda" else name.upper())
        log.warning("this Open3D build has no CUDA or sees no GPU: the TSDF runs on the CPU")
        name = "cpu"
    if name == "cpu":
        return o3c.Device("CPU:0")
    raise InputError(f"unknown device {name!r}; choose auto, cpu or cuda")


@dataclass(frozen=True)
class FusionSettings:
    """TSDF volume parameters.

    Attributes:
        voxel_size_mm: voxel edge, mm.
        truncation_mm: TSDF truncation distance, mm (at least one voxel).
        depth_max_mm: depths beyond this are not integrated, mm.
        min_weight: a surface is extracted where at least this many observations agree
            (None: ``min(3, frames integrated)``, so short runs still give a mesh).
    """

    voxel_size_mm: float = DEFAULT_VOXEL_SIZE_MM
    truncation_mm: float = DEFAULT_TRUNCATION_MM
    depth_max_mm: float = 250.0
    min_weight: float | None = None

    def __post_init__(self) -> None:
        if not self.voxel_size_mm > 0:
            raise InputError(f"voxel size must be positive, got {self.voxel_size_mm} mm")
        if self.truncation_mm < self.voxel_size_mm:
            raise InputError(f"truncation ({self.truncation_mm} mm) must be at least one voxel ({self.voxel_size_mm} mm)")


def to_torch(tensor: o3d.core.Tensor):
    """An Open3D tensor as a torch tensor on the same device, sharing memory (DLPack); a copy on
    the CPU when this torch cannot take it (a CPU-only torch beside a CUDA Open3D)."""
    import torch
    import torch.utils.dlpack

    try:
        return torch.utils.dlpack.from_dlpack(tensor.to_dlpack())
    except (RuntimeError, TypeError, BufferError):
        return torch.from_numpy(tensor.cpu().numpy())


def _intrinsic(K: np.ndarray) -> o3d.core.Tensor:
    return o3c.Tensor(np.asarray(K, dtype=np.float64))


def _extrinsic(world_from_cam: np.ndarray) -> o3d.core.Tensor:
    return o3c.Tensor(np.linalg.inv(np.asarray(world_from_cam, dtype=np.float64)))


class TsdfFusion:
    """A TSDF volume in the world frame integrating (depth, colour) frames.

    Not thread-safe: one thread integrates (the pipeline's fusion thread).
    """

    def __init__(self, settings: FusionSettings = FusionSettings(), device: str = "auto") -> None:
        self.settings = settings
        self.device = select_device(device)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=float(settings.voxel_size_mm),
            block_resolution=BLOCK_RESOLUTION,
            block_count=20000,  # initial capacity; the hash map grows as needed
            device=self.device,
        )
        self.frames_integrated = 0
        self._last_blocks: o3d.core.Tensor | None = None
        self._last_valid_fraction = 0.0

    @property
    def _trunc_multiplier(self) -> float:
        return float(self.settings.truncation_mm / self.settings.voxel_size_mm)

    def integrate(self, depth_mm: np.ndarray, color_rgb: np.ndarray, K: np.ndarray,
                  world_from_cam: np.ndarray) -> None:
        """Integrate one frame.

        Args:
            depth_mm: H x W float32 depth along the camera's optical axis, mm (NaN = no data).
            color_rgb: H x W x 3 uint8 RGB of the same camera.
            K: 3 x 3 intrinsics of that camera, px.
            world_from_cam: 4 x 4 pose of that camera, mm.
        """
        depth = np.nan_to_num(np.asarray(depth_mm, dtype=np.float32), nan=0.0)  # 0 = no data for Open3D
        if not np.any(depth > 0):
            self.frames_integrated += 1
            return
        depth_img = o3d.t.geometry.Image(o3c.Tensor(depth)).to(self.device)
        color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color_rgb, dtype=np.float32) / 255.0)).to(self.device)
        intr, extr = _intrinsic(K), _extrinsic(world_from_cam)
        depth_max = float(self.settings.depth_max_mm)
        blocks = self.grid.compute_unique_block_coordinates(
            depth_img, intr, extr, depth_scale=1.0, depth_max=depth_max, trunc_voxel_multiplier=self._trunc_multiplier)
        self.grid.integrate(blocks, depth_img, color_img, intr, intr, extr, depth_scale=1.0, depth_max=depth_max,
                            trunc_voxel_multiplier=self._trunc_multiplier)
        self._last_blocks = blocks
        self._last_valid_fraction = float(np.mean(depth > 0))
        self.frames_integrated += 1

    def render(self, K: np.ndarray, world_from_cam: np.ndarray, size: tuple[int, int],
               depth_range_mm: tuple[float, float]) -> tuple[np.ndarray, np.ndarray] | None:
        """Ray-cast the model as seen from a camera (for frame-to-model tracking).

        Only the blocks of the last integrated frame are cast (they cover a nearby view);
        casting all blocks of a large volume is slow and, in Open3D 0.20, can hang. Open3D's
        cast places the surface up to ~0.8 voxel off (measured on planes), which would make
        tracking drift by as much per frame, so each hit is refined on the trilinearly
        interpolated TSDF (:meth:`sdf_mm`) along its ray.

        Returns:
            (depth_mm H x W float32 with NaN where the model is not hit, colour H x W x 3 float32
            in [0, 1]), or None before anything was integrated.
        """
        if self._last_blocks is None:
            return None
        w, h = size

        def cast():
            return self.grid.ray_cast(
                self._last_blocks, _intrinsic(K), _extrinsic(world_from_cam), int(w), int(h),
                render_attributes=["depth", "color"], depth_scale=1.0, depth_min=float(depth_range_mm[0]),
                depth_max=float(depth_range_mm[1]), weight_threshold=0.5,
                trunc_voxel_multiplier=self._trunc_multiplier, range_map_down_factor=8,
            )

        out = cast()
        depth = out["depth"].cpu().numpy()[..., 0]
        if np.mean(depth > 0) < 0.9 * self._last_valid_fraction:
            # Open3D sizes its range-map buffer on a cast that needs more than it has and renders
            # that cast only partly ("Could not generate full range map"); the next cast is whole.
            out = cast()
            depth = out["depth"].cpu().numpy()[..., 0]
        depth = self._refine_depth(depth.astype(np.float32), K, world_from_cam)
        return depth, out["color"].cpu().numpy().astype(np.float32)

    def _refine_depth(self, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
        """Move each ray-cast depth onto the TSDF's zero crossing along its ray; NaN where the
        TSDF around the point is not fully observed."""
        v, u = np.nonzero(depth > 0)
        out = np.full(depth.shape, np.nan, np.float32)
        if u.size == 0:
            return out
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        origin_dirs = rays @ R.T  # world direction per unit of depth

        def sdf_at(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self.sdf_mm(origin_dirs * z[:, None] + t)

        z0 = depth[v, u].astype(np.float64)
        # Within the truncation band the TSDF is close to linear along a ray with slope -1 mm
        # per mm: a Newton step with that slope, then a secant step through both samples,
        # lands on the zero crossing from anywhere in the band (< 0.05 mm on spheres).
        s0, ok0 = sdf_at(z0)
        z1 = z0 + np.where(ok0, s0, 0.0)
        s1, ok1 = sdf_at(z1)
        dz = z1 - z0
        moved = np.abs(dz) > 1e-6
        slope = np.where(moved, (s1 - s0) / np.where(moved, dz, 1.0), -1.0)
        ok = ok0 & ok1 & (slope < -0.2) & (slope > -5.0)
        z2 = z1 - s1 / np.where(ok, slope, -1.0)
        out[v[ok], u[ok]] = z2[ok].astype(np.float32)
        return out

    def sdf_mm(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinearly interpolated signed distance (mm, positive in front of the surface) at
        N x 3 world points, and whether all 8 surrounding voxels were observed."""
        import torch

        res = BLOCK_RESOLUTION
        tsdf = to_torch(self.grid.attribute("tsdf")).reshape(-1, res, res, res)  # [block, z, y, x]
        weight = to_torch(self.grid.attribute("weight")).reshape(-1, res, res, res)
        dev = tsdf.device
        g = torch.as_tensor(np.asarray(points_mm), dtype=torch.float64, device=dev) / self.settings.voxel_size_mm
        base = torch.floor(g)
        frac = (g - base).float()
        offsets = torch.tensor([[dx, dy, dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)],
                               dtype=torch.int32, device=dev)
        corners = base.int()[:, None, :] + offsets[None]  # N x 8 x (x, y, z) voxel coordinates
        blocks = torch.div(corners, res, rounding_mode="floor")
        local = (corners - blocks * res).reshape(-1, 3).long()
        keys = o3c.Tensor(blocks.reshape(-1, 3).cpu().numpy()).to(self.device)
        buf, found = self.grid.hashmap().find(keys)
        idx = to_torch(buf).reshape(-1).long().clamp_(min=0)
        values = tsdf[idx, local[:, 2], local[:, 1], local[:, 0]].reshape(-1, 8)
        observed = (weight[idx, local[:, 2], local[:, 1], local[:, 0]] > 0).reshape(-1, 8)
        observed &= to_torch(found).reshape(-1, 8).bool()
        off = offsets.float()[None]  # 1 x 8 x 3
        w = torch.where(off == 1, frac[:, None, :], 1 - frac[:, None, :]).prod(dim=2)
        sdf = (values * w).sum(dim=1) * float(self.settings.truncation_mm)
        return sdf.double().cpu().numpy(), observed.all(dim=1).cpu().numpy()

    def min_weight(self) -> float:
        if self.settings.min_weight is not None:
            return float(self.settings.min_weight)
        return float(min(3, max(1, self.frames_integrated)))

    def extract_mesh(self) -> Mesh | None:
        """The fused surface (world frame, mm), or None when nothing was integrated."""
        if self._last_blocks is None:
            return None
        # Open3D keeps voxels whose weight exceeds the threshold; a hair below the integer
        # count of observations keeps voxels seen exactly that many times.
        mesh = self.grid.extract_triangle_mesh(weight_threshold=self.min_weight() - 1e-3)
        positions = mesh.vertex.positions.cpu().numpy().astype(np.float32)
        if positions.shape[0] == 0:
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
        normals = mesh.vertex.normals.cpu().numpy().astype(np.float32) if "normals" in mesh.vertex else None
        colors = None
        if "colors" in mesh.vertex:
            colors = np.clip(np.rint(mesh.vertex.colors.cpu().numpy() * 255.0), 0, 255).astype(np.uint8)
        triangles = mesh.triangle.indices.cpu().numpy().astype(np.int32)
        return Mesh(vertices=positions, triangles=triangles, vertex_normals=normals, vertex_colors=colors)


def write_mesh_ply(mesh: Mesh, path: str | Path) -> Path:
    """Write a :class:`Mesh` as binary PLY (positions mm, normals, 8-bit colours), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
        o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32)),
    )
    if mesh.vertex_normals is not None:
        legacy.vertex_normals = o3d.utility.Vector3dVector(mesh.vertex_normals.astype(np.float64))
    if mesh.vertex_colors is not None:
        legacy.vertex_colors = o3d.utility.Vector3dVector(mesh.vertex_colors.astype(np.float64) / 255.0)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")  # Open3D picks the format by suffix
    if not o3d.io.write_triangle_mesh(str(tmp), legacy, write_ascii=False, compressed=False):
        raise OSError(f"cannot write {path}")
    tmp.replace(path)
    return path


def read_mesh_ply(path: str | Path) -> Mesh:
    """Read a triangle mesh file (PLY, OBJ, ...) as a :class:`Mesh`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such mesh file")
    legacy = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(legacy.vertices, dtype=np.float32)
    if vertices.size == 0 and path.stat().st_size > 0 and not legacy.has_triangles():
        raise InputError(f"{path}: cannot be read as a triangle mesh")
    colors = np.asarray(legacy.vertex_colors)
    normals = np.asarray(legacy.vertex_normals)
    return Mesh(
        vertices=vertices,
        triangles=np.asarray(legacy.triangles, dtype=np.int32),
        vertex_normals=normals.astype(np.float32) if normals.size else None,
        vertex_colors=np.clip(np.rint(colors * 255), 0, 255).astype(np.uint8) if colors.size else None,
    )


# -- poses --------------------------------------------------------------------------------
class StaticPoses:
    """A fixed camera: every frame at the world origin (the raw left camera of the first frame)."""

    kind = "static"

    def __init__(self, raw_from_rect: np.ndarray) -> None:
        self.raw_from_rect = np.asarray(raw_from_rect, dtype=np.float64)

    def locate(self, index: int, time_s: float, depth_mm: np.ndarray, color_rgb: np.ndarray) -> np.ndarray:
        """4 x 4 world_from_rect of the frame."""
        return self.raw_from_rect.copy()

    def observe(self, index: int, time_s: float, world_from_rect: np.ndarray) -> None:
        """A pose known from an earlier run (resume)."""


class FilePoses:
    """Poses from a file (see :mod:`endostereo.io.poses`), re-expressed relative to the first
    frame located or observed, so the world is that frame's raw left camera.

    Args:
        table: the file's poses of the raw left camera.
        raw_from_rect: 4 x 4 rectified-left -> raw-left transform.
        tolerance_s: how far a TUM timestamp may lie from a frame's time (half a frame period).
    """

    kind = "file"

    def __init__(self, table, raw_from_rect: np.ndarray, tolerance_s: float) -> None:
        self.table = table
        self.raw_from_rect = np.asarray(raw_from_rect, dtype=np.float64)
        self.tolerance_s = float(tolerance_s)
        self._origin_from_file: np.ndarray | None = None

    def _world_from_raw(self, index: int, time_s: float) -> np.ndarray:
        file_from_raw = self.table.pose(index, time_s, self.tolerance_s)
        if self._origin_from_file is None:
            self._origin_from_file = np.linalg.inv(file_from_raw)
        return self._origin_from_file @ file_from_raw

    def locate(self, index: int, time_s: float, depth_mm: np.ndarray, color_rgb: np.ndarray) -> np.ndarray:
        return self._world_from_raw(index, time_s) @ self.raw_from_rect

    def observe(self, index: int, time_s: float, world_from_rect: np.ndarray) -> None:
        if self._origin_from_file is None:
            self._world_from_raw(index, time_s)


class ModelTracker:
    """Frame-to-model camera tracking: each frame's RGB-D is aligned (Open3D tensor RGB-D
    odometry, hybrid photometric + geometric, coarse to fine) to the TSDF model ray-cast from the
    predicted pose (constant velocity). The first frame defines the world.

    Odometry runs in mm (``depth_scale = 1``); its outlier and Huber thresholds are set for
    endoscopic scenes rather than Open3D's room-scale defaults.

    Args:
        fusion: the volume frames are integrated into (after they are located).
        K: 3 x 3 rectified left intrinsics, px.
        size: (width, height) px.
        depth_range_mm: (near, far) used for ray casting and odometry.
        raw_from_rect: 4 x 4 rectified-left -> raw-left transform.
        min_fitness: below this share of matched pixels the alignment is not trusted and the
            predicted pose is kept (the frame is still integrated).
        max_width_px: frames wider than this are tracked on every f-th pixel.
    """

    kind = "estimate"

    def __init__(self, fusion: TsdfFusion, K: np.ndarray, size: tuple[int, int],
                 depth_range_mm: tuple[float, float], raw_from_rect: np.ndarray, min_fitness: float = 0.1,
                 max_width_px: int = 640) -> None:
        self.fusion = fusion
        self.K = np.asarray(K, dtype=np.float64)
        self.size = (int(size[0]), int(size[1]))
        self.depth_range_mm = (float(depth_range_mm[0]), float(depth_range_mm[1]))
        self.raw_from_rect = np.asarray(raw_from_rect, dtype=np.float64)
        self.min_fitness = float(min_fitness)
        self.max_width_px = int(max_width_px)
        self._history: list[np.ndarray] = []
        self.fitness: dict[int, float] = {}
        odo = o3d.t.pipelines.odometry
        self._criteria = [odo.OdometryConvergenceCriteria(n) for n in (20, 10, 5)]
        # mm: correspondences further apart than 5 mm are outliers; Huber knee at 1 mm depth.
        self._params = odo.OdometryLossParams(depth_outlier_trunc=5.0, depth_huber_delta=1.0, intensity_huber_delta=0.1)

    def _predicted(self) -> np.ndarray:
        if len(self._history) >= 2:
            prev, prevprev = self._history[-1], self._history[-2]
            return prev @ (np.linalg.inv(prevprev) @ prev)
        return self._history[-1]

    def _rgbd(self, depth_mm: np.ndarray, color01: np.ndarray) -> o3d.t.geometry.RGBDImage:
        dev = self.fusion.device
        depth = np.where(np.isfinite(depth_mm), depth_mm, np.nan).astype(np.float32)
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color01, dtype=np.float32))).to(dev),
            o3d.t.geometry.Image(o3c.Tensor(depth)).to(dev),
        )

    def locate(self, index: int, time_s: float, depth_mm: np.ndarray, color_rgb: np.ndarray) -> np.ndarray:
        if not self._history:
            pose = self.raw_from_rect.copy()
            self.fitness[index] = 1.0
        else:
            predicted = self._predicted()
            pose, self.fitness[index] = self._align(depth_mm, color_rgb, predicted)
        self._history = (self._history + [pose])[-2:]
        return pose

    def _align(self, depth_mm: np.ndarray, color_rgb: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, float]:
        """(pose, fitness): the frame aligned to the model seen from ``predicted``."""
        # Track on every f-th pixel of large frames: alignment needs far fewer pixels than fusion.
        f = max(1, int(np.ceil(self.size[0] / self.max_width_px)))
        w, h = self.size[0] // f, self.size[1] // f
        K = self.K.copy()
        K[:2] /= f
        depth = np.ascontiguousarray(depth_mm[::f, ::f][:h, :w])
        color = np.ascontiguousarray(color_rgb[::f, ::f][:h, :w]).astype(np.float32) / 255.0
        rendered = self.fusion.render(K, predicted, (w, h), self.depth_range_mm)
        if rendered is None or np.count_nonzero(np.isfinite(rendered[0])) < 100 \
                or np.count_nonzero(np.isfinite(depth)) < 100:
            return predicted, 0.0
        result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            self._rgbd(depth, color), self._rgbd(*rendered), o3c.Tensor(K), o3c.Tensor(np.eye(4)), 1.0,
            self.depth_range_mm[1], self._criteria, o3d.t.pipelines.odometry.Method.Hybrid, self._params,
        )
        fitness = float(result.fitness)
        if fitness < self.min_fitness:
            return predicted, fitness
        # The odometry maps points of this frame into the predicted camera's frame.
        return predicted @ result.transformation.cpu().numpy(), fitness

    def observe(self, index: int, time_s: float, world_from_rect: np.ndarray) -> None:
        self._history = (self._history + [np.asarray(world_from_rect, dtype=np.float64)])[-2:]
