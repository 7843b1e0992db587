"""A synthetic world: rig, scene and renderer drawn from one seed.

Each part draws from its own random stream (``SeedSequence(seed).spawn``), so, for example, the
number of frames written never changes the scene, and the sensor noise of frame i depends only
on the seed and i.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from endostereo.synth.deformation import sample_tissue_motion
from endostereo.synth.heldout_scene import HELDOUT_RIG, sample_heldout_scene
from endostereo.synth.instrument_motion import cycle_instrument
from endostereo.synth.motion import camera_poses
from endostereo.synth.render import StereoRenderer, ViewHits
from endostereo.synth.rig import StereoRig, sample_rig
from endostereo.synth.scene import Scene, sample_scene
from endostereo.synth.sensor import Effects
from endostereo.synth.truth import StereoTruth, stereo_truth

#: Streams of SeedSequence(seed).spawn(...), by purpose. Spawned children depend only on their
#: index, so adding streams at the end leaves the scenes of the first four unchanged.
_RIG, _SCENE, _MOTION, _SENSOR, _DEFORM, _INSTRUMENT_MOTION = range(6)
#: Scene families: "default" (the training renderer) and "heldout" (a report set rendered unlike
#: it, :mod:`endostereo.synth.heldout_scene`; never for training or tuning).
FAMILIES: tuple[str, ...] = ("default", "heldout")


def half_fov(rig: StereoRig) -> np.ndarray:
    """(2,) largest |x/z|, |y/z| over the rays of all four views, in the raw left camera frame."""
    tangents = [np.abs(v.dirs[..., :2] / v.dirs[..., 2:]).reshape(-1, 2).max(0) for v in rig.views.values()]
    return np.max(tangents, axis=0)


@dataclass(frozen=True)
class World:
    """Everything drawn from one seed: the rig, the scene, a renderer and a camera trajectory."""

    seed: tuple[int, ...]
    rig: StereoRig
    scene: Scene
    renderer: StereoRenderer
    motion: str

    def poses(self, times_s: np.ndarray) -> np.ndarray:
        """N x 4 x 4 ``world_from_cam`` of the raw left camera at ``times_s`` (identity at t = 0)."""
        rng = np.random.default_rng(np.random.SeedSequence(list(self.seed)).spawn(4)[_MOTION])
        return camera_poses(self.motion, times_s, rng, self.scene.typical_depth_mm)

    def rectified_truth(self, world_from_cam: np.ndarray) -> tuple[ViewHits, ViewHits, StereoTruth]:
        """Hits of the rectified left and right views at the renderer's current time and the
        given pose, and their ground truth."""
        left = self.renderer.cast("rect_left", world_from_cam)
        right = self.renderer.cast("rect_right", world_from_cam)
        return left, right, stereo_truth(self.rig.rect, left, right, self.renderer.caster)

    def sensor_rng(self, frame: int) -> np.random.Generator:
        """Random stream of the sensor noise of ``frame``."""
        return np.random.default_rng([*self.seed, _SENSOR, frame])


def build_world(seed: int | tuple[int, ...], image_size: tuple[int, int], motion: str = "handheld",
                effects: Effects = Effects(), instruments: int | None = None, organs: int | None = None,
                threads: int = 1, deform_mm: float = 0.0, instrument_motion: bool = False,
                family: str = "default", instrument_style: str = "grasper") -> World:
    """Draw a rig and a scene for ``seed`` and set up their renderer.

    Args:
        seed: the seed (an int, or a tuple such as (seed, scene index)); the same seed gives the
            same world.
        image_size: (width, height) px.
        motion: camera motion (see :mod:`endostereo.synth.motion`).
        effects: photometric effects.
        instruments, organs: counts; None draws them (see :func:`sample_scene`).
        threads: CPU threads for rendering.
        deform_mm: breathing amplitude, mm (0: no breathing); see :mod:`endostereo.synth.deformation`.
        instrument_motion: instruments work through enter / sweep / grasp / retract cycles (see
            :mod:`endostereo.synth.instrument_motion`) instead of hovering. Either option makes
            the tissue deformable (instruments dent it where they touch).
        family: one of :data:`FAMILIES`; the same seed in another family is another world (the
            camera path and sensor noise streams are shared).
        instrument_style: how the instruments look, one of
            :data:`~endostereo.synth.endowrist.INSTRUMENT_STYLES` (default family only).
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r}; choose one of {', '.join(FAMILIES)}")
    seed = (int(seed),) if np.isscalar(seed) else tuple(int(s) for s in seed)
    streams = np.random.SeedSequence(list(seed)).spawn(6)
    if family == "heldout" and instrument_style != "grasper":
        raise ValueError("the heldout family has graspers only; instrument styles are the default family's")
    if family == "heldout":
        rig = sample_rig(np.random.default_rng(streams[_RIG]), image_size, HELDOUT_RIG)
        # Finer than the training wall: its waves stay within a few um of their closed form.
        cells = int(np.clip(image_size[0] * 0.6, 240, 640))
        scene = sample_heldout_scene(np.random.default_rng(streams[_SCENE]), half_fov(rig),
                                     instruments=instruments, organs=organs, cells=cells)
    else:
        rig = sample_rig(np.random.default_rng(streams[_RIG]), image_size)
        cells = int(np.clip(image_size[0] * 0.5, 120, 320))
        scene = sample_scene(np.random.default_rng(streams[_SCENE]), half_fov(rig), instruments=instruments,
                             organs=organs, cells=cells, instrument_style=instrument_style)
    if instrument_motion and scene.instruments:
        rng = np.random.default_rng(streams[_INSTRUMENT_MOTION])
        fov = half_fov(rig)
        tools = tuple(cycle_instrument(rng, tool, scene.tissue, fov, 0.0 if k == 0 else float(rng.uniform(0.2, 1.0)))
                      for k, tool in enumerate(scene.instruments))
        scene = replace(scene, instruments=tools)
    if deform_mm > 0 or instrument_motion:
        motion_rng = np.random.default_rng(streams[_DEFORM])
        scene = replace(scene, tissue_motion=sample_tissue_motion(motion_rng, scene.tissue, deform_mm))
    return World(seed, rig, scene, StereoRenderer(scene, rig, effects, threads), motion)
