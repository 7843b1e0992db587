"""The held-out scene family: analytic shapes seen by a rig drawn from ranges of its own.

A report set, rendered unlike the training family (:mod:`endostereo.synth.scene`): never used to
train or to choose defaults (the training dataset refuses it).

- **Back wall**: a tilted, curved, wavy height field in closed form,
  ``z = base + tilt . (x, y) + c (x^2 + y^2) / (2 base) + sum_k a_k sin(w_k . (x, y) + phase_k)``
  (no bulges, folds or noise relief; ``c`` in [-0.25, 0.06]: a dome or a shallow bowl).
- **Organs**: 1-4 superellipsoids (spheres, ellipsoids and rounded boxes, exponents 0.55-1),
  randomly turned; the nearest may come to 15 mm from the scope.
- Both are tessellated finely with their analytic normals at the vertices and cast through the
  shared :class:`endostereo.synth.raycast.Caster`, so the ground truth is exact for the rendered
  surface, which lies within a few um of the analytic one (tested against ray-sphere intersection).
- **Appearance**: :mod:`endostereo.synth.heldout_shading`; **rig**: :data:`HELDOUT_RIG`.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from endostereo.synth.heldout_shading import sample_appearance
from endostereo.synth.instruments import sample_instrument
from endostereo.synth.materials import ORGAN, PERITONEUM, sample_materials
from endostereo.synth.meshes import Mesh, grid_triangles, uv_sphere
from endostereo.synth.noise import NoiseField, random_rotation
from endostereo.synth.rig import RigRanges
from endostereo.synth.scene import Scene

#: The held-out rig: baseline 3-6 mm, focal length 0.58-1.04 x width, stronger barrel distortion
#: (k1 -0.32..-0.08, k2 0-0.12, kept invertible over the sensor), less toe-in, the light 0.6-1.5 mm
#: from the lenses' midpoint with a narrower beam, larger gain and vignetting spreads.
HELDOUT_RIG = RigRanges(
    focal_scale=0.8, focal_jitter=(0.72, 1.3), focal_match=(0.985, 1.015), aspect=(0.995, 1.005),
    principal_frac=0.03, k1=(-0.32, -0.08), k2=(0.0, 0.12), k_jitter=(0.85, 1.15), tangential=8e-4,
    baseline_mm=(3.0, 6.0), vergence_deg=(0.0, 1.5), assembly_deg=0.4, light_offset_mm=(0.6, 1.5),
    spot_exponent=(2.0, 5.0), gain=(0.88, 1.12), white_balance=(0.95, 1.05), vignetting=(0.5, 1.0),
    monotonic_distortion=True,
)
#: The nearest an organ's surface may come to the first camera position, mm.
MIN_HELDOUT_DEPTH_MM = 15.0
#: Tessellation of a superellipsoid: rings (pole to pole) x segments.
ORGAN_RINGS, ORGAN_SEGMENTS = 160, 320


@dataclass(frozen=True)
class WavyWall:
    """The back wall ``z = depth_mm(x, y)`` (world frame, mm), in closed form.

    Attributes:
        base_mm: depth at x = y = 0 (without waves).
        tilt: (2,) depth gradient dz/dx, dz/dy.
        curvature: c, the wall's curvature is ``c / base_mm`` per mm (c < 0: a dome towards the scope).
        waves: K x 4 rows (amplitude mm, kx, ky rad/mm, phase rad).
    """

    base_mm: float
    tilt: np.ndarray
    curvature: float
    waves: np.ndarray

    def _raw_depth_mm(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.base_mm + self.tilt[0] * x + self.tilt[1] * y + 0.5 * self.curvature / self.base_mm * (x * x + y * y)
        for amp, kx, ky, phase in self.waves:
            z = z + amp * np.sin(kx * x + ky * y + phase)
        return z

    def depth_mm(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The wall's depth at (x, y), mm; a soft floor (``15 + 4 softplus((z - 15) / 4)``, smooth)
        keeps it beyond :data:`MIN_HELDOUT_DEPTH_MM` where a tilt brings it close."""
        z = self._raw_depth_mm(x, y)
        return MIN_HELDOUT_DEPTH_MM + 4.0 * np.logaddexp(0.0, (z - MIN_HELDOUT_DEPTH_MM) / 4.0)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of :meth:`depth_mm` at (x, y)."""
        k = self.curvature / self.base_mm
        gx, gy = self.tilt[0] + k * x, self.tilt[1] + k * y
        for amp, kx, ky, phase in self.waves:
            c = amp * np.cos(kx * x + ky * y + phase)
            gx, gy = gx + kx * c, gy + ky * c
        floor = 1.0 / (1.0 + np.exp(-(self._raw_depth_mm(x, y) - MIN_HELDOUT_DEPTH_MM) / 4.0))  # softplus'
        return gx * floor, gy * floor

    def depth_along(self, x_over_z: float, y_over_z: float, iterations: int = 40) -> float:
        """Depth where the ray (x/z, y/z, 1) from the origin meets the wall (damped fixed point)."""
        z = self.base_mm
        for _ in range(iterations):
            z = 0.5 * z + 0.5 * float(self.depth_mm(np.array(x_over_z * z), np.array(y_over_z * z)))
        return z

    def mesh(self, half_extent_mm: float, cells: int) -> Mesh:
        """The wall over [-e, e]^2 as a (cells+1)^2 vertex grid with its analytic normals."""
        t = np.linspace(-half_extent_mm, half_extent_mm, cells + 1)
        y, x = np.meshgrid(t, t, indexing="ij")
        gx, gy = self.gradient(x, y)
        vertices = np.stack([x, y, self.depth_mm(x, y)], -1).reshape(-1, 3)
        normals = np.stack([-gx, -gy, np.ones_like(gx)], -1).reshape(-1, 3)
        return Mesh.build(vertices, grid_triangles(cells + 1, cells + 1), PERITONEUM, smooth=True, normals=normals)


def _signed_power(v: np.ndarray, e: float) -> np.ndarray:
    return np.sign(v) * np.abs(v) ** e


@dataclass(frozen=True)
class Superellipsoid:
    """``|x/a|^(2/e2) + |y/b|^(2/e2))^(e2/e1) + |z/c|^(2/e1) = 1`` in its own frame, placed by
    ``world = rotation @ local + centre_mm``. e1 = e2 = 1: an ellipsoid (a sphere when a = b = c).

    Attributes:
        centre_mm: (3,) world position; radii_mm: (3,) a, b, c; exponents: (e1, e2) (< 1: boxier);
        rotation: 3 x 3.
    """

    centre_mm: np.ndarray
    radii_mm: np.ndarray
    exponents: tuple[float, float]
    rotation: np.ndarray

    @property
    def reach_mm(self) -> float:
        """An upper bound of the distance from the centre to any surface point."""
        e1, e2 = self.exponents
        # |cos|^e <= 1 for e <= 1; a box corner (e -> 0) is sqrt(3) x the largest radius away.
        return float(np.max(self.radii_mm) * (1.0 if max(e1, e2) >= 1.0 and min(e1, e2) >= 1.0 else np.sqrt(3.0)))

    def mesh(self, rings: int = ORGAN_RINGS, segments: int = ORGAN_SEGMENTS) -> Mesh:
        """Tessellated at the vertices of a uv sphere (latitude eta, longitude omega), analytic normals."""
        unit, tris = uv_sphere(rings, segments)
        eta = np.arcsin(np.clip(unit[:, 2], -1.0, 1.0))
        omega = np.arctan2(unit[:, 1], unit[:, 0])
        (e1, e2), (a, b, c) = self.exponents, self.radii_mm
        ce, se, co, so = np.cos(eta), np.sin(eta), np.cos(omega), np.sin(omega)
        local = np.stack([a * _signed_power(ce, e1) * _signed_power(co, e2),
                          b * _signed_power(ce, e1) * _signed_power(so, e2),
                          c * _signed_power(se, e1)], -1)
        normals = np.stack([_signed_power(ce, 2 - e1) * _signed_power(co, 2 - e2) / a,
                            _signed_power(ce, 2 - e1) * _signed_power(so, 2 - e2) / b,
                            _signed_power(se, 2 - e1) / c], -1)
        normals[np.abs(unit[:, 2]) > 1.0 - 1e-9] = [0.0, 0.0, 1.0]
        normals[unit[:, 2] < -1.0 + 1e-9] = [0.0, 0.0, -1.0]
        return Mesh.build(local @ self.rotation.T + self.centre_mm, tris, ORGAN, smooth=True,
                          normals=normals @ self.rotation.T)


def tissue_mesh(wall: WavyWall, organs: list[Superellipsoid], half_extent_mm: float, cells: int) -> Mesh:
    """The tissue: the wall over [-e, e]^2 and the organs, one mesh (world frame, mm)."""
    return Mesh.concatenate([wall.mesh(half_extent_mm, cells)] + [o.mesh() for o in organs])


def sample_wavy_wall(rng: np.random.Generator) -> WavyWall:
    """A wall 35-95 mm away, tilted up to ~17 deg, curvature c in [-0.25, 0.06], 2-4 waves of
    12-45 mm wavelength and slopes below 0.4."""
    base = rng.uniform(35.0, 95.0)
    tilt_dir = rng.uniform(0, 2 * np.pi)
    tilt = rng.uniform(0.0, 0.3) * np.array([np.cos(tilt_dir), np.sin(tilt_dir)])
    waves = []
    for _ in range(rng.integers(2, 5)):
        wavelength = rng.uniform(12.0, 45.0)
        direction = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / wavelength
        waves.append([rng.uniform(0.2, 1.0) * wavelength / 16.0, k * np.cos(direction), k * np.sin(direction),
                      rng.uniform(0, 2 * np.pi)])
    return WavyWall(float(base), tilt, float(rng.uniform(-0.25, 0.06)), np.asarray(waves, float))


def sample_organ(rng: np.random.Generator, wall: WavyWall, half_fov: np.ndarray) -> Superellipsoid | None:
    """A sphere, ellipsoid or rounded box in view in front of the wall; its nearest point 15 mm
    to 0.8 x the wall's depth from the scope (None when there is no room)."""
    xz, yz = rng.uniform(-0.6, 0.6, 2) * half_fov
    behind = wall.depth_along(xz, yz)
    kind = rng.integers(3)
    radius = rng.uniform(0.12, 0.3) * behind
    if kind == 0:
        radii, exponents = np.full(3, radius), (1.0, 1.0)
    elif kind == 1:
        radii, exponents = radius * np.array([1.0, rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.8)]), (1.0, 1.0)
    else:
        radii = radius * np.array([1.0, rng.uniform(0.6, 1.0), rng.uniform(0.5, 0.9)])
        exponents = (float(rng.uniform(0.55, 0.9)), float(rng.uniform(0.55, 0.9)))
    near = rng.uniform(MIN_HELDOUT_DEPTH_MM, max(MIN_HELDOUT_DEPTH_MM + 1.0, 0.8 * behind))
    organ = Superellipsoid(np.zeros(3), radii, exponents, random_rotation(rng))
    reach = organ.reach_mm
    if near + reach > behind:  # the centre stays in front of the wall
        scale = max(0.0, (behind - near) / reach)
        radii, reach = radii * scale, reach * scale
    if np.max(radii) < 3.0:
        return None
    depth = near + reach
    return Superellipsoid(np.array([xz * depth, yz * depth, depth]), radii, exponents, organ.rotation)


def sample_heldout_scene(rng: np.random.Generator, half_fov: np.ndarray, instruments: int | None = None,
                         organs: int | None = None, cells: int = 400, margin_mm: float = 30.0) -> Scene:
    """Draw a held-out scene for a camera at the origin looking along +z (see the module docstring).

    Args:
        rng: randomness source.
        half_fov: (2,) tangents of the half field of view (x, y) the wall must fill.
        instruments: number of instruments (the training family's graspers); None draws 0-2. The
            jaws stay in front of the organs on their line of sight (a shaft may still pass
            through an organ: the ground truth stays exact, the sight is unphysical).
        organs: number of organs; None draws 1-4.
        cells: grid cells per side of the wall.
        margin_mm: extra wall around the first view, room for the camera to move.
    """
    wall = sample_wavy_wall(rng)
    # The wall is at most base (1 + tilt x fov + waves) deep at the view's edge, plus margin.
    deepest = wall.base_mm * (1.0 + 0.3 * 2.0 * float(max(half_fov))) + 5.0
    half_extent = float(deepest * max(half_fov) * 1.15 + margin_mm)
    # A dome bends towards the scope away from the axis: at most half way at the wall's corners.
    wall = replace(wall, curvature=max(wall.curvature, -wall.base_mm ** 2 / (2.0 * half_extent ** 2)))
    n_organs = int(rng.integers(1, 5)) if organs is None else organs
    shapes = [o for o in (sample_organ(rng, wall, half_fov) for _ in range(n_organs)) if o is not None]
    tissue = tissue_mesh(wall, shapes, half_extent, cells)
    centre_depth = wall.depth_along(0.0, 0.0)
    for organ in shapes:  # an organ on the view's axis sets the exposure (its bounding sphere's hit)
        c, r = organ.centre_mm, float(np.max(organ.radii_mm))
        if np.hypot(c[0], c[1]) < r:
            centre_depth = min(centre_depth, float(c[2] - np.sqrt(r * r - c[0] ** 2 - c[1] ** 2)))
    if instruments is None:
        instruments = int(rng.integers(0, 3))
    tools = []
    for k in range(instruments):
        xz, yz = rng.uniform(-0.5, 0.5, 2) * half_fov
        depth = wall.depth_along(xz, yz) * rng.uniform(0.5, 0.8)
        for organ in shapes:  # the jaws stay in front of an organ on their line of sight
            ray = np.array([xz, yz, 1.0]) / np.linalg.norm([xz, yz, 1.0])
            c, r = organ.centre_mm, organ.reach_mm
            along = float(ray @ c)
            if np.linalg.norm(c - along * ray) < r:
                depth = min(depth, (along - np.sqrt(r * r - np.linalg.norm(c - along * ray) ** 2)) * ray[2] - 4.0)
        depth = max(depth, MIN_HELDOUT_DEPTH_MM + 6.0)
        tools.append(sample_instrument(rng, np.array([xz * depth, yz * depth, depth]), centre_depth, k == 0))
    # The training family's material table stays for the parts that read it (smoke, instrument
    # ids); the look comes from the appearance.
    return Scene(tissue, tuple(tools), sample_materials(rng), NoiseField(rng), float(centre_depth),
                 appearance=sample_appearance(rng))
