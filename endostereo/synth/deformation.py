"""Tissue that moves: breathing and the local push of an instrument pressing on it.

All in the world frame (the first frame's raw left camera, mm), whose +z is the view direction.

- **Breathing** displaces every tissue vertex (wall and organs) by
  ``level(t) * a(p) * direction``: ``level`` is a breathing waveform in [0, 1], zero at t = 0
  (so frame 0 shows the tissue at rest), periodic with a period of 3-6 s and an inhale faster
  than the exhale; ``a(p)`` varies smoothly over the tissue between 0.5 and 1.0 x the amplitude
  (a few plane waves across the view); ``direction`` is a unit vector mostly along +z (the tissue
  recedes from the scope on inhale) with a 10-25 % lateral part. So no vertex moves more than
  the amplitude.
- **Push**: where an instrument comes within ``clearance_mm`` of the (breathing) surface, the
  tissue under it is pushed along +z by what it takes to keep that clearance, with a Gaussian
  fall-off (radius 6-12 mm) around each contact, so the instrument never enters the tissue.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from endostereo.synth.meshes import Mesh, vertex_normals

#: Breathing periods drawn per seed, s.
PERIOD_RANGE_S = (3.0, 6.0)


@dataclass(frozen=True)
class Breathing:
    """A periodic displacement field.

    Attributes:
        amplitude_mm: the largest displacement of any point.
        period_s: breathing period.
        inhale_fraction: part of the period spent moving out (the rest moving back).
        waves: K x 4 rows (kx, ky per mm, phase, weight) of the amplitude's spatial variation.
        direction: (3,) unit displacement direction, mostly +z.
    """

    amplitude_mm: float
    period_s: float
    inhale_fraction: float
    waves: np.ndarray
    direction: np.ndarray

    def level(self, time_s: float) -> float:
        """Breathing level in [0, 1]: 0 at rest (t = 0 and every period), 1 at full inhale.

        A raised cosine over a warped phase: the inhale takes ``inhale_fraction`` of the period,
        the exhale the rest; both ends have zero slope, so the motion is smooth.
        """
        phase = (time_s / self.period_s) % 1.0
        a = self.inhale_fraction
        s = 0.5 * phase / a if phase < a else 0.5 + 0.5 * (phase - a) / (1.0 - a)
        return float(0.5 * (1.0 - np.cos(2.0 * np.pi * s)))

    def amplitude_at(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,) local amplitude, mm, in [0.5, 1.0] x ``amplitude_mm``."""
        kx, ky, phase, weight = self.waves.T
        g = np.cos(points_mm[:, :1] * kx + points_mm[:, 1:2] * ky + phase) @ weight / np.abs(weight).sum()
        return self.amplitude_mm * (0.75 + 0.25 * g)

    def displacement(self, points_mm: np.ndarray, time_s: float) -> np.ndarray:
        """N x 3 displacement (mm) of the rest points ``points_mm`` at ``time_s``."""
        level = self.level(time_s)
        if level == 0.0:
            return np.zeros_like(points_mm)
        return (level * self.amplitude_at(points_mm))[:, None] * self.direction[None, :]


def sample_breathing(rng: np.random.Generator, amplitude_mm: float) -> Breathing:
    """Draw a breathing field: period 3-6 s, inhale 35-50 % of it, amplitude varying over
    60-200 mm wavelengths, 10-25 % lateral motion in a random direction."""
    n = 3
    wavelength = rng.uniform(60.0, 200.0, n)
    angle = rng.uniform(0, 2 * np.pi, n)
    k = 2 * np.pi / wavelength
    waves = np.stack([k * np.cos(angle), k * np.sin(angle), rng.uniform(0, 2 * np.pi, n), rng.uniform(0.5, 1.0, n)], 1)
    lateral = rng.uniform(0.10, 0.25)
    side = rng.uniform(0, 2 * np.pi)
    direction = np.array([lateral * np.cos(side), lateral * np.sin(side), 1.0])
    return Breathing(float(amplitude_mm), float(rng.uniform(*PERIOD_RANGE_S)), float(rng.uniform(0.35, 0.5)),
                     waves, direction / np.linalg.norm(direction))


@dataclass(frozen=True)
class Push:
    """How an instrument dents the tissue.

    Attributes:
        radius_mm: sigma of the Gaussian fall-off around a contact.
        clearance_mm: gap kept between instrument and tissue.
        max_mm: needs deeper than this (an instrument behind a fold or an organ, not on it) fade
            out between 1 and 1.5 x this value instead of pulling the tissue through.
    """

    radius_mm: float = 8.0
    clearance_mm: float = 0.8
    max_mm: float = 8.0


def _fade(need_mm: np.ndarray, max_mm: float) -> np.ndarray:
    t = np.clip((need_mm - max_mm) / (0.5 * max_mm), 0.0, 1.0)
    return np.where(need_mm > 0, need_mm * (1.0 - t * t * (3.0 - 2.0 * t)), 0.0)


class TissueMotion:
    """The tissue surface at any instant: the rest mesh, breathing and pushed by instruments.

    Args:
        rest: the tissue at rest (world frame, mm).
        breathing: the breathing field; None: no breathing (the tissue moves only where pushed).
        push: the push model.
    """

    def __init__(self, rest: Mesh, breathing: Breathing | None, push: Push) -> None:
        self.rest = rest
        self.breathing = breathing
        self.push = push
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3c.Tensor(rest.vertices), o3c.Tensor(rest.triangles.astype(np.uint32)))

    def _breathe(self, points_mm: np.ndarray, time_s: float) -> np.ndarray:
        if self.breathing is None:
            return np.zeros_like(points_mm)
        return self.breathing.displacement(points_mm, time_s)

    def surface_below(self, points_mm: np.ndarray, time_s: float) -> np.ndarray:
        """N x 3: the breathing (not pushed) surface point on the line through each point along
        +z, the first one at most 30 mm in front of it (NaN where there is none)."""
        query = np.asarray(points_mm, np.float64)
        xy = query[:, :2].copy()
        for _ in range(3):  # undo the lateral part of breathing: find the rest point that lands there
            rays = np.zeros((len(query), 6), np.float32)
            rays[:, :2], rays[:, 2], rays[:, 5] = xy, query[:, 2] - 30.0, 1.0
            t = self._scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy()
            rest = np.c_[xy, query[:, 2] - 30.0 + t]
            moved = rest + self._breathe(np.nan_to_num(rest, posinf=0.0), time_s)
            xy = xy + (query[:, :2] - moved[:, :2])
        moved[~np.isfinite(t)] = np.nan
        return moved

    def push_depth(self, vertices_mm: np.ndarray, contacts_mm: np.ndarray, time_s: float) -> np.ndarray:
        """(V,) push along +z (mm) of the breathing vertices ``vertices_mm`` by instruments whose
        surface points are ``contacts_mm`` (K x 3)."""
        out = np.zeros(len(vertices_mm))
        if len(contacts_mm) == 0:
            return out
        below = self.surface_below(contacts_mm, time_s)
        need = contacts_mm[:, 2] + self.push.clearance_mm - below[:, 2]
        need = _fade(np.nan_to_num(need, nan=-1.0), self.push.max_mm)
        keep = need > 0
        if not keep.any():
            return out
        centres, need = below[keep], need[keep]
        r = self.push.radius_mm
        lo, hi = centres.min(0) - 3 * r, centres.max(0) + 3 * r
        near = np.flatnonzero(np.all((vertices_mm >= lo) & (vertices_mm <= hi), axis=1))
        for chunk in np.array_split(near, max(1, len(near) // 4096)):
            d2 = ((vertices_mm[chunk, None, :] - centres[None, :, :]) ** 2).sum(-1)
            # The deepest contact wins: each contact keeps its own clearance, none adds up.
            out[chunk] = (need[None, :] * np.exp(-0.5 * d2 / r ** 2)).max(1)
        return out

    def mesh_at(self, time_s: float, contacts_mm: np.ndarray) -> Mesh:
        """The tissue at ``time_s``, pushed away by instrument points ``contacts_mm`` (K x 3)."""
        rest = self.rest.vertices.astype(np.float64)
        moved = rest + self._breathe(rest, time_s)
        moved[:, 2] += self.push_depth(moved, np.asarray(contacts_mm, np.float64).reshape(-1, 3), time_s)
        if np.array_equal(moved, rest):
            return self.rest
        vertices = moved.astype(np.float32)
        return Mesh(vertices, self.rest.triangles, vertex_normals(vertices, self.rest.triangles),
                    self.rest.material, self.rest.smooth)


def sample_tissue_motion(rng: np.random.Generator, rest: Mesh, amplitude_mm: float) -> TissueMotion:
    """Breathing of ``amplitude_mm`` (none when 0) and a push of radius 6-12 mm."""
    breathing = sample_breathing(rng, amplitude_mm) if amplitude_mm > 0 else None
    return TissueMotion(rest, breathing, Push(radius_mm=float(rng.uniform(6.0, 12.0))))
