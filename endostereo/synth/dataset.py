"""Endless synthetic training pairs: rectified stereo with exact disparity and occlusion.

Every item is drawn from (seed, index) alone, so a dataset is reproducible and workers of a
``torch.utils.data.DataLoader`` need no coordination. Consecutive indices share a scene
(``pairs_per_scene`` of them, at different instants and camera poses), which amortises building
the scene; items are already in random order, so ``shuffle=False`` keeps that saving (with
shuffling every item builds its own scene, about 3x slower).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from torch.utils.data import Dataset

from endostereo.errors import InputError
from endostereo.synth.sensor import Effects
from endostereo.synth.world import World, build_world


@dataclass(frozen=True)
class Augmentation:
    """Per-scene random conditions on top of the base :class:`Effects`.

    Attributes:
        smoke_probability, smoke: chance of smoke and its density range.
        blur_probability, blur_px: chance of defocus blur and its sigma range, px.
        jpeg_quality: range of JPEG qualities each image is compressed with (None: no compression),
            standing in for the video codec of a real recording.
    """

    smoke_probability: float = 0.15
    smoke: tuple[float, float] = (0.1, 0.5)
    blur_probability: float = 0.2
    blur_px: tuple[float, float] = (0.4, 1.2)
    jpeg_quality: tuple[int, int] | None = (60, 95)


class SyntheticStereoDataset(Dataset):
    """Map-style dataset of synthetic rectified stereo pairs.

    Args:
        size: (width, height) px of the images.
        seed: dataset seed.
        length: number of items.
        pairs_per_scene: consecutive items sharing one scene (and one random rig).
        effects: base photometric effects (``Effects.ideal()`` for photometrically equal views).
        augmentation: per-scene random smoke, blur and compression; None for none.
        threads: CPU threads per item (1 suits DataLoader workers).
        family: only "default": the held-out family (``endostereo synth --family heldout``) is a
            report set and is refused here, so it can never become training data.

    Items are dicts of numpy arrays (``default_collate`` makes them tensors):
        ``left``, ``right``: H x W x 3 uint8 rectified RGB.
        ``disp``: H x W float32 disparity of the left view, px (left x - right x); 0 where a
        pixel sees nothing (never happens in practice: the tissue fills every view).
        ``occ_mask``: H x W bool, left pixels not visible in the right view (hidden or outside it).
        ``disp_right``, ``occ_mask_right``: the same for the right view.
        ``depth_mm``: H x W float32 depth of the left view, mm (0 where none).
        ``instrument``: H x W bool, left pixels showing an instrument.
        ``focal_px``, ``baseline_mm``: float32 scalars of the rectified pair (depth = f B / disp).
    """

    def __init__(self, size: tuple[int, int] = (320, 256), seed: int = 0, length: int = 10000,
                 pairs_per_scene: int = 8, effects: Effects = Effects(),
                 augmentation: Augmentation | None = Augmentation(), threads: int = 1,
                 family: str = "default") -> None:
        if family != "default":
            raise InputError(f"SyntheticStereoDataset trains on the default scene family only, got family={family!r}: "
                             "the held-out family is for reporting, never for training or tuning")
        self.size = (int(size[0]), int(size[1]))
        self.seed = int(seed)
        self.length = int(length)
        self.pairs_per_scene = max(1, int(pairs_per_scene))
        self.effects = effects
        self.augmentation = augmentation
        self.threads = threads
        self._world: World | None = None
        self._scene_index = -1

    def __len__(self) -> int:
        return self.length

    def _world_for(self, scene_index: int) -> World:
        if scene_index != self._scene_index:
            rng = np.random.default_rng([self.seed, scene_index, 1])
            effects = self.effects
            aug = self.augmentation
            if aug is not None:
                if rng.random() < aug.smoke_probability:
                    effects = effects.with_(smoke=float(rng.uniform(*aug.smoke)))
                if rng.random() < aug.blur_probability:
                    effects = effects.with_(blur_px=float(rng.uniform(*aug.blur_px)))
            self._world = build_world((self.seed, scene_index), self.size, "handheld", effects, threads=self.threads,
                                      family="default")
            self._scene_index = scene_index
        return self._world

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for a dataset of {self.length}")
        scene_index, k = divmod(int(index), self.pairs_per_scene)
        world = self._world_for(scene_index)
        rng = np.random.default_rng([self.seed, scene_index, 2, k])
        time_s = float(rng.uniform(0.0, 10.0))
        pose = world.poses(np.array([time_s]))[0]
        world.renderer.at(time_s)
        left_hits, right_hits, truth = world.rectified_truth(pose)
        images = [world.renderer.image(vh, pose, rng)[0] for vh in (left_hits, right_hits)]
        if self.augmentation is not None and self.augmentation.jpeg_quality is not None:
            quality = int(rng.integers(self.augmentation.jpeg_quality[0], self.augmentation.jpeg_quality[1] + 1))
            images = [_jpeg(im, quality) for im in images]
        nan0 = lambda a: np.nan_to_num(a, nan=0.0).astype(np.float32)  # noqa: E731
        return {
            "left": images[0], "right": images[1],
            "disp": nan0(truth.disparity_px), "occ_mask": truth.occlusion > 0,
            "disp_right": nan0(truth.disparity_right_px), "occ_mask_right": truth.occlusion_right > 0,
            "depth_mm": nan0(truth.depth_mm), "instrument": truth.instrument,
            "focal_px": np.float32(world.rig.rect.focal_px), "baseline_mm": np.float32(world.rig.rect.baseline_mm),
        }


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """Round trip through a real JPEG encoder (RGB in, RGB out)."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

