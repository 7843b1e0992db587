"""Triangle meshes the synthetic scene is made of, and the primitives that build them.

A :class:`Mesh` carries, besides vertices and triangles, smooth vertex normals, a material id
per triangle and whether a triangle is shaded smooth (interpolated normals: tissue, shafts) or
flat (its face normal: jaws, caps).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """Triangles in mm.

    Attributes:
        vertices: V x 3 float32.
        triangles: F x 3 int32 vertex indices, counter-clockwise seen from outside.
        normals: V x 3 float32 unit vertex normals.
        material: (F,) int16 material id (see :mod:`endostereo.synth.materials`).
        smooth: (F,) bool, True where shading interpolates the vertex normals.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    material: np.ndarray
    smooth: np.ndarray

    @classmethod
    def build(cls, vertices: np.ndarray, triangles: np.ndarray, material: int, smooth: bool,
              normals: np.ndarray | None = None) -> "Mesh":
        """A one-material mesh; vertex normals are computed from the faces when not given."""
        vertices = np.asarray(vertices, np.float32)
        triangles = np.asarray(triangles, np.int32)
        normals = vertex_normals(vertices, triangles) if normals is None else _unit(np.asarray(normals, np.float32))
        n = len(triangles)
        return cls(vertices, triangles, normals, np.full(n, material, np.int16), np.full(n, smooth, bool))

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        """The mesh moved rigidly: ``x -> rotation @ x + translation``."""
        rot = np.asarray(rotation, np.float32)
        return Mesh((self.vertices @ rot.T + np.asarray(translation, np.float32)).astype(np.float32),
                    self.triangles, (self.normals @ rot.T).astype(np.float32), self.material, self.smooth)

    @staticmethod
    def concatenate(meshes: list["Mesh"]) -> "Mesh":
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]).astype(np.int32),
            np.concatenate([m.normals for m in meshes]),
            np.concatenate([m.material for m in meshes]),
            np.concatenate([m.smooth for m in meshes]),
        )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V x 3 float32) of a triangle mesh."""
    v = vertices.astype(np.float64)
    face = np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        for axis in range(3):
            acc[:, axis] += np.bincount(triangles[:, k], weights=face[:, axis], minlength=len(v))
    return _unit(acc).astype(np.float32)


def grid_triangles(rows: int, cols: int) -> np.ndarray:
    """Triangles of a rows x cols vertex grid (row-major vertex order), 2 per cell."""
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    b, d, e = a + 1, a + cols, a + cols + 1
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int32)


def uv_sphere(rings: int, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere: (vertices V x 3, triangles F x 3), poles shared."""
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    body = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = np.concatenate([[[0, 0, 1]], body, [[0, 0, -1]]])
    tris = []
    ring = lambda i, j: 1 + i * segments + (j % segments)  # noqa: E731 - index helper
    for j in range(segments):
        tris.append([0, ring(0, j), ring(0, j + 1)])
        tris.append([len(vertices) - 1, ring(rings - 2, j + 1), ring(rings - 2, j)])
    for i in range(rings - 2):
        for j in range(segments):
            tris.append([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)])
            tris.append([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)])
    return vertices, np.asarray(tris, np.int32)


def cylinder(radius_mm: float, length_mm: float, material: int, segments: int = 24,
             cap_material: int | None = None) -> Mesh:
    """Cylinder along +z from z=0 to z=length, smooth sides; a flat cap closes z=0."""
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
    vertices = np.concatenate([ring * radius_mm, ring * radius_mm + [0, 0, length_mm]])
    normals = np.concatenate([ring, ring])
    j = np.arange(segments)
    k = (j + 1) % segments
    sides = np.concatenate([np.stack([j, k, k + segments], 1), np.stack([j, k + segments, j + segments], 1)])
    body = Mesh.build(vertices, sides, material, smooth=True, normals=normals)
    cap_v = np.concatenate([[[0.0, 0.0, 0.0]], ring * radius_mm])
    cap_t = np.stack([np.zeros(segments, int), k + 1, j + 1], 1)
    cap = Mesh.build(cap_v, cap_t, material if cap_material is None else cap_material, smooth=False,
                     normals=np.tile([[0.0, 0.0, -1.0]], (segments + 1, 1)))
    return Mesh.concatenate([body, cap])


def hexahedron(corners: np.ndarray, material: int) -> Mesh:
    """A flat-shaded solid from 8 corners ordered as the unit cube's (x fastest, then y, then z)."""
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tris = np.array([[a, b, c] for a, b, c, d in quads] + [[a, c, d] for a, b, c, d in quads], np.int32)
    return Mesh.build(corners, tris, material, smooth=False)
