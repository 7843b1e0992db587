"""Ray casting against the scene with Open3D's ``RaycastingScene``.

The static tissue is put in one ray-casting scene, built once; the instruments, which move, in a
small second one rebuilt per instant. A ray's hit is the nearer of the two. Deforming tissue
replaces the first scene per instant (:meth:`Caster.set_tissue`) and keeps its rest vertices, so
each hit also reports the undeformed point it came from (the texture sticks to the tissue).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from endostereo.synth.meshes import Mesh


@dataclass(frozen=True)
class Hits:
    """First hits of N rays (world frame, mm).

    Attributes:
        t: (N,) float32 ray parameter of the hit (inf: no hit). With the view's scaled
            directions (see :class:`endostereo.synth.rig.View`) this is the view's depth in mm.
        points: (N, 3) float32 hit points (meaningless where ``hit`` is False).
        normals: (N, 3) float32 unit shading normals (interpolated or face), facing the ray origin.
        material: (N,) int16 material id, -1 where nothing was hit.
        rest_points: (N, 3) float32 material coordinates of the hits: where the hit point was on
            the undeformed tissue (the hit point itself on instruments); None when nothing
            deforms (then they equal ``points``).
    """

    t: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    material: np.ndarray
    rest_points: np.ndarray | None = None

    @property
    def hit(self) -> np.ndarray:
        return self.material >= 0


class _MeshScene:
    """One mesh in a RaycastingScene, with what shading needs to interpolate its normals."""

    def __init__(self, mesh: Mesh, threads: int, rest_vertices: np.ndarray | None = None) -> None:
        self.mesh = mesh
        self.rest_vertices = rest_vertices
        self.threads = threads
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3c.Tensor(mesh.vertices), o3c.Tensor(mesh.triangles.astype(np.uint32)))

    def cast(self, rays: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v.numpy() for k, v in self.scene.cast_rays(o3c.Tensor(rays), nthreads=self.threads).items()}

    def occluded(self, rays: np.ndarray, tnear: float, tfar: float) -> np.ndarray:
        return self.scene.test_occlusions(o3c.Tensor(rays), tnear=tnear, tfar=tfar, nthreads=self.threads).numpy()

    def shading_normals(self, result: dict[str, np.ndarray], rays: np.ndarray) -> np.ndarray:
        """Normals at the hits ``rays`` (indices) of a cast ``result``: interpolated or face."""
        prim = result["primitive_ids"][rays].astype(np.int64)
        uv = result["primitive_uvs"][rays]
        tri = np.take(self.mesh.triangles, prim, axis=0)
        n = self.mesh.normals
        w1, w2 = uv[:, :1], uv[:, 1:]
        interp = (1.0 - w1 - w2) * np.take(n, tri[:, 0], axis=0) + w1 * np.take(n, tri[:, 1], axis=0) \
            + w2 * np.take(n, tri[:, 2], axis=0)
        return np.where(np.take(self.mesh.smooth, prim)[:, None], interp, result["primitive_normals"][rays])

    def rest_points(self, result: dict[str, np.ndarray], rays: np.ndarray) -> np.ndarray:
        """Rest positions of the hits ``rays``: the hit's barycentric blend of the rest vertices."""
        prim = result["primitive_ids"][rays].astype(np.int64)
        uv = result["primitive_uvs"][rays]
        tri = np.take(self.mesh.triangles, prim, axis=0)
        r = self.rest_vertices
        w1, w2 = uv[:, :1], uv[:, 1:]
        return ((1.0 - w1 - w2) * np.take(r, tri[:, 0], axis=0) + w1 * np.take(r, tri[:, 1], axis=0)
                + w2 * np.take(r, tri[:, 2], axis=0)).astype(np.float32)


def _rays(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    rays = np.empty((len(dirs), 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs
    return rays


class Caster:
    """Casts rays against the tissue and, after :meth:`set_instruments`, the instruments.

    Args:
        tissue: the static mesh.
        threads: Open3D threads per cast (0 = all cores); 1 suits data-loader workers and a
            shared machine.
    """

    def __init__(self, tissue: Mesh, threads: int = 1) -> None:
        self.threads = threads
        self._static = _MeshScene(tissue, threads)
        self._parts = [self._static]

    def set_tissue(self, mesh: Mesh | None, rest_vertices: np.ndarray | None = None) -> None:
        """Replace the tissue by its deformed ``mesh``; ``rest_vertices`` (V x 3): the same vertices
        undeformed (the texture's material coordinates). None: back to the tissue at rest (the
        scene built at construction, hits exactly as for static tissue)."""
        part = self._static if mesh is None else _MeshScene(mesh, self.threads, np.asarray(rest_vertices, np.float32))
        self._parts = [part] + self._parts[1:]

    def set_instruments(self, mesh: Mesh | None) -> None:
        """Replace the moving geometry (None: no instruments)."""
        self._parts = self._parts[:1] + ([_MeshScene(mesh, self.threads)] if mesh is not None else [])

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> Hits:
        """First hits of rays ``origin + t * dirs`` (origin (3,), dirs N x 3, world frame)."""
        dirs = np.ascontiguousarray(dirs, np.float32)
        rays = _rays(origin, dirs)
        n = len(dirs)
        results = [part.cast(rays) for part in self._parts]
        t = results[0]["t_hit"].copy()
        owner = np.zeros(n, np.int8)
        for k, result in enumerate(results[1:], start=1):
            closer = result["t_hit"] < t
            t[closer] = result["t_hit"][closer]
            owner[closer] = k
        normals = np.zeros((n, 3), np.float32)
        material = np.full(n, -1, np.int16)
        hit = np.isfinite(t)
        for k, (part, result) in enumerate(zip(self._parts, results)):
            won = np.flatnonzero(hit & (owner == k))
            normals[won] = part.shading_normals(result, won)
            material[won] = np.take(part.mesh.material, result["primitive_ids"][won].astype(np.int64))
        points = (origin + dirs * np.where(hit, t, 0.0)[:, None]).astype(np.float32)
        rest = None
        if self._parts[0].rest_vertices is not None:
            rest = points.copy()
            won = np.flatnonzero(hit & (owner == 0))
            rest[won] = self._parts[0].rest_points(results[0], won)
        # Two-sided shading: turn every normal towards the viewer.
        length = np.sqrt(np.einsum("ij,ij->i", normals, normals))
        facing = np.where(np.einsum("ij,ij->i", normals, dirs) > 0, -1.0, 1.0).astype(np.float32)
        normals *= (facing / np.maximum(length, 1e-12))[:, None]
        return Hits(t, points, normals, material, rest)

    def blocked(self, points: np.ndarray, target: np.ndarray) -> np.ndarray:
        """(N,) bool: the segment from each point to ``target`` (3,) crosses a surface.

        Cast from ``target`` (a camera centre, in free space, where rays traverse the BVH fastest)
        towards the points, stopping 1e-4 of the way short of them (8 um at 80 mm): past the float
        error of the surface the point lies on, far below any feature of the scene.
        """
        target = np.asarray(target, np.float32)
        dirs = np.ascontiguousarray(points - target, np.float32)
        rays = _rays(target, dirs)
        out = np.zeros(len(points), bool)
        for part in self._parts:
            out |= part.occluded(rays, 0.0, 1.0 - 1e-4)
        return out
