"""TSDF fusion of depth maps into a mesh: Open3D's tensor ``VoxelBlockGrid``, in mm.

Depth maps are handed to Open3D with ``depth_scale = 1`` and the voxel size is in mm. Fusion works
on the rectified left camera, ``world_from_rect = world_from_raw @ raw_from_rect``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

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
class VolumeSettings:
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


def to_torch(tensor: o3d.core.Tensor, copy_ok: bool = True):
    """An Open3D tensor as a torch tensor on the same device, sharing memory (DLPack); a copy on
    the CPU when this torch cannot take it (a CPU-only torch beside a CUDA Open3D), or, with
    ``copy_ok=False``, BufferError then (for callers that write through the view)."""
    import torch
    import torch.utils.dlpack

    try:
        return torch.utils.dlpack.from_dlpack(tensor.to_dlpack())
    except (RuntimeError, TypeError, BufferError) as exc:
        if not copy_ok:
            raise BufferError(f"torch cannot share this Open3D tensor's memory ({exc})") from exc
        return torch.from_numpy(tensor.cpu().numpy())


def _intrinsic(K: np.ndarray) -> o3d.core.Tensor:
    return o3c.Tensor(np.asarray(K, dtype=np.float64))


def _extrinsic(world_from_cam: np.ndarray) -> o3d.core.Tensor:
    return o3c.Tensor(np.linalg.inv(np.asarray(world_from_cam, dtype=np.float64)))


class TsdfFusion:
    """A TSDF volume in the world frame integrating (depth, colour) frames.

    Not thread-safe: one thread integrates (the pipeline's fusion thread).
    """

    def __init__(self, settings: VolumeSettings = VolumeSettings(), device: str = "auto") -> None:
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
                  world_from_cam: np.ndarray, time_s: float | None = None) -> bool:
        """Integrate one frame.

        Args:
            depth_mm: H x W float32 depth along the camera's optical axis, mm (NaN = no data).
            color_rgb: H x W x 3 uint8 RGB of the same camera.
            K: 3 x 3 intrinsics of that camera, px.
            world_from_cam: 4 x 4 pose of that camera, mm.
            time_s: the frame's time, s (a rigid scene does not need it; fading fusion does).
        Returns:
            True when the frame was integrated; False when it had no finite depth (fully masked
            or dropped) and the volume is unchanged.
        """
        depth = np.nan_to_num(np.asarray(depth_mm, dtype=np.float32), nan=0.0)  # 0 = no data for Open3D
        if not np.any(depth > 0):
            self.frames_integrated += 1
            return False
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
        return True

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
            # Open3D reports a partial cast on the console ("Could not generate full range map");
            # it is handled below, so only its errors are shown.
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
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
