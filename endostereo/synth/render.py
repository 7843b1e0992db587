"""Rendering the rig's views of a scene at one instant and camera pose."""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Iterator

import numpy as np
import torch

from endostereo.synth.raycast import Caster, Hits
from endostereo.synth.rig import StereoRig, View
from endostereo.synth.scene import Scene
from endostereo.synth.sensor import Effects, add_smoke, expose
from endostereo.synth.shading import Light, shade

#: Linear radiance of white tissue facing the light at the scene's typical depth.
_EXPOSURE = 0.85


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with ``n`` torch threads, restoring the caller's setting after. On a loaded 2-core
    machine one thread is several times faster for the small texture look-ups than two."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class ViewHits:
    """Hits of one view: the :class:`Hits` (flat, N = H*W) and the view's optical centre (world)."""

    view: View
    hits: Hits
    origin_mm: np.ndarray

    @property
    def depth_mm(self) -> np.ndarray:
        """H x W float32 depth along the view's optical axis, mm; NaN where nothing was hit."""
        h, w = self.view.dirs.shape[:2]
        d = self.hits.t.reshape(h, w).copy()
        d[~np.isfinite(d)] = np.nan
        return d


class StereoRenderer:
    """Renders the four views (see :meth:`StereoRig.views`) of ``scene`` seen by ``rig``.

    Call :meth:`at` with the time (instruments move, tissue may deform) before casting.

    Args:
        scene, rig: what is seen and what sees it.
        effects: photometric effects.
        threads: CPU threads for ray casting and texture look-ups.
    """

    def __init__(self, scene: Scene, rig: StereoRig, effects: Effects = Effects(), threads: int = 1) -> None:
        self.scene = scene
        self.rig = rig
        self.effects = effects
        self.threads = threads
        self.views = rig.views
        self.caster = Caster(scene.tissue, threads)
        self.power = _EXPOSURE * scene.typical_depth_mm ** 2
        self.time_s = 0.0
        self.tissue = scene.tissue  # the tissue surface at ``time_s``
        self._tissue_time_s: float | None = None

    def at(self, time_s: float) -> "StereoRenderer":
        """Move the instruments, and deform the tissue if it moves, to ``time_s``."""
        self.time_s = float(time_s)
        if self.scene.tissue_motion is not None and self._tissue_time_s != self.time_s:
            # Deforming tissue: its ray-casting scene is rebuilt per instant (static tissue keeps
            # the one built once).
            self.tissue = self.scene.tissue_at(self.time_s)
            at_rest = self.tissue is self.scene.tissue
            self.caster.set_tissue(None if at_rest else self.tissue, self.scene.tissue.vertices)
            self._tissue_time_s = self.time_s
        self.caster.set_instruments(self.scene.instruments_mesh(self.time_s))
        return self

    def cast(self, name: str, world_from_cam: np.ndarray) -> ViewHits:
        """First hits of view ``name`` with the raw left camera at pose ``world_from_cam`` (4 x 4)."""
        view = self.views[name]
        rot, shift = world_from_cam[:3, :3], world_from_cam[:3, 3]
        origin = rot @ view.origin_mm + shift
        # einsum, not matmul: BLAS threads stall on a busy machine.
        dirs = np.einsum("ij,kj->ik", view.dirs.reshape(-1, 3), rot.astype(np.float32))
        return ViewHits(view, self.caster.cast(origin, dirs), origin)

    def light(self, world_from_cam: np.ndarray) -> Light:
        """The scope's light (world frame) with the raw left camera at ``world_from_cam``."""
        rot, shift = world_from_cam[:3, :3], world_from_cam[:3, 3]
        return Light(rot @ self.rig.light_mm + shift, rot @ np.array([0.0, 0.0, 1.0]), self.power,
                     self.rig.spot_exponent)

    def image(self, vh: ViewHits, world_from_cam: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(H x W x 3 uint8 image, H x W float32 linear specular radiance) of cast view ``vh``."""
        view = vh.view
        h, w = view.dirs.shape[:2]
        materials = self.scene.materials
        if self.effects.specular != 1.0:
            materials = replace(materials, specular=materials.specular * self.effects.specular)
        with torch_threads(self.threads):
            if self.scene.appearance is not None:  # the held-out family's look
                shaded = self.scene.appearance.shade(vh.hits, vh.origin_mm, self.light(world_from_cam),
                                                     self.rig.rect.focal_px, self.effects.specular)
            else:
                shaded = shade(vh.hits, vh.origin_mm, self.light(world_from_cam), materials, self.scene.noise,
                               self.rig.rect.focal_px)
            radiance = shaded.radiance
            if self.effects.smoke > 0:
                hit = vh.hits.hit
                radiance = radiance.copy()
                distance = np.linalg.norm(vh.hits.points[hit] - vh.origin_mm, axis=1)
                radiance[hit] = add_smoke(radiance[hit], vh.hits.points[hit], distance, self.effects.smoke,
                                          self.scene.noise, self.time_s)
        image = expose(radiance.reshape(h, w, 3), view.vignetting, self.rig.gain_rgb[view.camera], self.effects, rng)
        return image, shaded.specular.reshape(h, w)
