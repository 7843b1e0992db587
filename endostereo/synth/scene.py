"""The synthetic abdominal scene: a deformed tissue wall, organs lying in front of it and
instruments reaching in, all in the world frame (the first frame's raw left camera, mm; the
camera looks along +z).

By default the tissue is rigid and static, so ``mesh.ply`` is the exact surface for every frame;
only the instruments (and the camera) move. A scene with a :class:`TissueMotion` (breathing,
instruments pushing) has a tissue surface per instant, :meth:`Scene.tissue_at`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from endostereo.synth.deformation import TissueMotion
from endostereo.synth.endowrist import INSTRUMENT_STYLES, MIXED_ENDOWRIST, sample_endowrist
from endostereo.synth.instrument_motion import CycledInstrument
from endostereo.synth.instruments import Instrument, sample_instrument
from endostereo.synth.materials import ORGAN, PERITONEUM, MaterialTable, sample_materials, with_endowrist_materials
from endostereo.synth.meshes import Mesh, grid_triangles, uv_sphere
from endostereo.synth.noise import NoiseField, random_rotation

if TYPE_CHECKING:
    from endostereo.synth.heldout_shading import SolidAppearance

#: No tissue comes closer to the first camera position than this (mm).
MIN_TISSUE_DEPTH_MM = 22.0


@dataclass(frozen=True)
class TissueWall:
    """Height field ``z = depth_mm(x, y)``: a tilted plane with organ-like bulges and folds.

    Attributes:
        base_mm: depth of the plane at x = y = 0.
        tilt: (2,) depth gradient dz/dx, dz/dy.
        bumps: K x 6 rows (x, y, amplitude, sigma_u, sigma_v, angle); negative amplitude bulges
            towards the camera.
        folds: L x 5 rows (x, y, angle, depth, width): grooves along lines.
        ripple_mm: amplitude of the fine noise relief.
    """

    base_mm: float
    tilt: np.ndarray
    bumps: np.ndarray
    folds: np.ndarray
    ripple_mm: float
    noise: NoiseField

    def depth_mm(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.base_mm + self.tilt[0] * x + self.tilt[1] * y
        for bx, by, amp, su, sv, ang in self.bumps:
            c, s = np.cos(ang), np.sin(ang)
            u, v = c * (x - bx) + s * (y - by), -s * (x - bx) + c * (y - by)
            z = z + amp * np.exp(-0.5 * ((u / su) ** 2 + (v / sv) ** 2))
        for fx, fy, ang, depth, width in self.folds:
            dist = -np.sin(ang) * (x - fx) + np.cos(ang) * (y - fy)
            z = z + depth * np.exp(-((dist / width) ** 2))
        points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], -1)
        z = z + self.ripple_mm * self.noise.sample(points, 14.0, octave=7)[:, 0].reshape(x.shape)
        # Soft floor: nothing comes closer than MIN_TISSUE_DEPTH_MM, without a crease.
        return MIN_TISSUE_DEPTH_MM + np.logaddexp(0.0, (z - MIN_TISSUE_DEPTH_MM) / 4.0) * 4.0

    def depth_along(self, x_over_z: float, y_over_z: float, iterations: int = 12) -> float:
        """Depth where the ray (x/z, y/z, 1) from the origin meets the wall (fixed-point iteration)."""
        z = self.base_mm
        for _ in range(iterations):
            z = 0.5 * z + 0.5 * float(self.depth_mm(np.array([x_over_z * z]), np.array([y_over_z * z]))[0])
        return z

    def mesh(self, half_extent_mm: float, cells: int) -> Mesh:
        """The wall over [-e, e]^2 as a (cells+1)^2 vertex grid."""
        t = np.linspace(-half_extent_mm, half_extent_mm, cells + 1)
        y, x = np.meshgrid(t, t, indexing="ij")
        vertices = np.stack([x, y, self.depth_mm(x, y)], -1).reshape(-1, 3)
        return Mesh.build(vertices, grid_triangles(cells + 1, cells + 1), PERITONEUM, smooth=True)


def sample_wall(rng: np.random.Generator, noise: NoiseField, half_fov: np.ndarray) -> TissueWall:
    """A tissue wall 55-110 mm away, tilted up to ~27 deg, with 3-7 bulges and 0-3 folds."""
    base = rng.uniform(55.0, 110.0)
    tilt_dir = rng.uniform(0, 2 * np.pi)
    tilt = rng.uniform(0.0, 0.5) * np.array([np.cos(tilt_dir), np.sin(tilt_dir)])
    view = base * half_fov
    bumps = []
    for _ in range(rng.integers(3, 8)):
        sigma = rng.uniform(0.15, 0.5) * base
        bumps.append([rng.uniform(-1, 1) * view[0] * 0.9, rng.uniform(-1, 1) * view[1] * 0.9,
                      rng.uniform(-0.35, 0.15) * base, sigma, sigma * rng.uniform(0.5, 1.0), rng.uniform(0, np.pi)])
    folds = [[rng.uniform(-1, 1) * view[0] * 0.7, rng.uniform(-1, 1) * view[1] * 0.7, rng.uniform(0, np.pi),
              rng.uniform(2.0, 8.0), rng.uniform(1.5, 5.0)] for _ in range(rng.integers(0, 4))]
    return TissueWall(base, tilt, np.asarray(bumps, float).reshape(-1, 6), np.asarray(folds, float).reshape(-1, 5),
                      float(rng.uniform(0.5, 1.5)), noise)


def organ_mesh(rng: np.random.Generator, noise: NoiseField, centre_mm: np.ndarray, radius_mm: float) -> Mesh:
    """A lumpy ellipsoid (radii ``radius_mm`` x 0.6-1 x 0.4-0.8) at ``centre_mm``."""
    unit, tris = uv_sphere(40, 64)
    radii = radius_mm * np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.4, 0.8)])
    lumps = noise.sample(unit * radius_mm, 0.8 * radius_mm, octave=6)[:, 1]
    shape = unit * radii * (1.0 + 0.08 * lumps)[:, None]
    vertices = shape @ random_rotation(rng).T + centre_mm
    return Mesh.build(vertices, tris, ORGAN, smooth=True)


@dataclass(frozen=True)
class Scene:
    """Everything the renderer needs about the world.

    Attributes:
        tissue: the surface (wall + organs) at rest, world frame, mm.
        instruments: the instruments (their meshes depend on time).
        materials: material parameters.
        noise: the procedural texture source.
        typical_depth_mm: depth of the tissue at the centre of the first view (sets the exposure).
        tissue_motion: how the tissue moves; None: it is static (``tissue`` at every instant).
        appearance: the held-out family's texture and reflectance; None: the training family's
            (:func:`endostereo.synth.shading.shade` with ``materials`` and ``noise``).
    """

    tissue: Mesh
    instruments: tuple[Instrument | CycledInstrument, ...]
    materials: MaterialTable
    noise: NoiseField
    typical_depth_mm: float
    tissue_motion: TissueMotion | None = None
    appearance: SolidAppearance | None = None

    def tissue_at(self, time_s: float) -> Mesh:
        """The tissue surface at ``time_s`` (its vertices move; triangles and materials stay)."""
        if self.tissue_motion is None:
            return self.tissue
        contacts = [inst.contact_points(time_s) for inst in self.instruments]
        return self.tissue_motion.mesh_at(time_s, np.concatenate(contacts) if contacts else np.zeros((0, 3)))

    def instruments_mesh(self, time_s: float) -> Mesh | None:
        """All instruments at ``time_s`` as one mesh (None when the scene has none)."""
        if not self.instruments:
            return None
        return Mesh.concatenate([inst.mesh(time_s) for inst in self.instruments])


def sample_scene(rng: np.random.Generator, half_fov: np.ndarray, instruments: int | None = None,
                 organs: int | None = None, cells: int = 160, margin_mm: float = 30.0,
                 instrument_style: str = "grasper") -> Scene:
    """Draw a scene for a camera at the origin looking along +z.

    Args:
        rng: randomness source.
        half_fov: (2,) tangents of the half field of view (x, y) the wall must fill.
        instruments: number of instruments; None draws 1 or 2 (0 with probability 0.1). The first
            is in view from time 0, each other one is either in view or enters within 1 s.
        organs: number of organs in front of the wall; None draws 1 or 2.
        cells: grid cells per side of the wall (detail of its relief).
        margin_mm: extra wall around the first view, room for the camera to move.
        instrument_style: one of :data:`~endostereo.synth.endowrist.INSTRUMENT_STYLES`; "grasper"
            draws exactly what it drew before the other styles existed.
    """
    if instrument_style not in INSTRUMENT_STYLES:
        raise ValueError(f"unknown instrument style {instrument_style!r}; choose one of {', '.join(INSTRUMENT_STYLES)}")
    noise = NoiseField(rng)
    wall = sample_wall(rng, noise, half_fov)
    deepest = wall.base_mm * (1.0 + 0.5 * 1.5)  # the tilt may push the wall back this far at the edges
    half_extent = float(deepest * max(half_fov) + margin_mm)
    parts = [wall.mesh(half_extent, cells)]
    n_organs = int(rng.integers(1, 3)) if organs is None else organs
    for _ in range(n_organs):
        xz, yz = rng.uniform(-0.7, 0.7, 2) * half_fov
        behind = wall.depth_along(xz, yz)
        radius = rng.uniform(0.2, 0.4) * behind
        depth = behind - 0.25 * radius
        radius = min(radius, depth - MIN_TISSUE_DEPTH_MM - 3.0)
        if radius > 5.0:
            parts.append(organ_mesh(rng, noise, np.array([xz * depth, yz * depth, depth]), radius))
    tissue = Mesh.concatenate(parts)
    centre_depth = wall.depth_along(0.0, 0.0)
    if instruments is None:
        instruments = 0 if rng.random() < 0.1 else int(rng.integers(1, 3))
    tools = []
    for k in range(instruments):
        xz, yz = rng.uniform(-0.55, 0.55, 2) * half_fov
        depth = wall.depth_along(xz, yz) * rng.uniform(0.55, 0.85)
        depth = max(depth, MIN_TISSUE_DEPTH_MM + 4.0)
        # The first instrument is in view from the start, later ones may enter.
        inserted = k == 0 or rng.random() < 0.5
        endowrist = instrument_style == "endowrist" or (instrument_style == "mixed" and rng.random() < MIXED_ENDOWRIST)
        sample = sample_endowrist if endowrist else sample_instrument
        tools.append(sample(rng, np.array([xz * depth, yz * depth, depth]), centre_depth, inserted))
    materials = sample_materials(rng)
    if instrument_style != "grasper":
        materials = with_endowrist_materials(materials, rng)
    return Scene(tissue, tuple(tools), materials, noise, float(centre_depth))
