"""Fusion for moving scenes (breathing tissue, instruments): a TSDF whose old observations fade.

Open3D's ``integrate`` keeps, per voxel, a weighted average of the truncated signed distance and
adds 1 to the voxel's ``weight`` per observation. :class:`FadingTsdfFusion` scales every weight by
``2 ** (-dt / memory_s)`` before each frame (``dt`` = the time since the previous frame, s), so an
observation counts half after ``memory_s`` seconds whatever the frame rate or ``--every``: the
zero crossing follows where the surface is now, and a surface that is no longer seen (an
instrument that moved away, tissue that left the truncation band) loses weight until it is no
longer extracted and, later, its blocks are freed.

A voxel observed in every frame has, after frame n, the weight ``s_n = s_(n-1) * decay_n + 1``
(the steady state the decay allows, ``1 / (1 - decay)`` at a constant frame rate). Surfaces are
extracted where the weight is at least :data:`KEEP_FRACTION` of it: with 0.5, a surface seen all
along disappears ``memory_s`` after it was last seen, and a newly seen one appears once it has
been seen for ``memory_s`` (at the first frames, ``s`` is small, so the first frame already gives
a mesh).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from endostereo.errors import InputError
from endostereo.fusion.tsdf import VolumeSettings, TsdfFusion, to_torch

if TYPE_CHECKING:
    import torch

o3c = o3d.core

#: Half-life of an observation's weight, s (``--memory-s``): chosen from benchmarks/dynamic_scenes.py
#: (docs/reconstruct.md, "Moving scenes").
DEFAULT_MEMORY_S = 0.5
#: Keyframe meshes every this many processed frames (``--keyframe-every``).
DEFAULT_KEYFRAME_EVERY = 5
#: Surfaces are extracted where the weight is at least this share of the steady-state weight.
KEEP_FRACTION = 0.5
#: Blocks whose every voxel fell below this share of the extraction threshold are freed (four
#: more half-lives after the surface disappeared): memory follows the recent scene, not the run.
FREE_FRACTION = 1.0 / 16.0


class FadingTsdfFusion(TsdfFusion):
    """A :class:`TsdfFusion` whose voxel weights halve every ``memory_s`` seconds of frame time.

    Args:
        settings: the volume (``min_weight``, when given, replaces the relative threshold).
        memory_s: half-life of an observation's weight, s (> 0).
        device: as for :class:`TsdfFusion`.
    """

    def __init__(self, settings: VolumeSettings = VolumeSettings(), memory_s: float = DEFAULT_MEMORY_S,
                 device: str = "auto") -> None:
        if not memory_s > 0:
            raise InputError(f"--memory-s must be a positive number of seconds, got {memory_s}")
        super().__init__(settings, device)
        self.memory_s = float(memory_s)
        self.steady_weight = 0.0
        self.blocks_freed = 0
        self._last_time_s: float | None = None

    def decay_factor(self, dt_s: float) -> float:
        """The factor weights are scaled by over ``dt_s`` seconds."""
        return 0.5 ** (max(0.0, float(dt_s)) / self.memory_s)

    def integrate(self, depth_mm: np.ndarray, color_rgb: np.ndarray, K: np.ndarray,
                  world_from_cam: np.ndarray, time_s: float | None = None) -> bool:
        """Fade what is in the volume by the time since the previous frame, then integrate this
        one (see :meth:`TsdfFusion.integrate`; ``time_s``: the frame's time, s; None counts as
        one frame at 25 fps after the previous one). Returns whether the frame was integrated."""
        if time_s is None:
            time_s = 0.0 if self._last_time_s is None else self._last_time_s + 0.04
        if self._last_time_s is not None:
            factor = self.decay_factor(time_s - self._last_time_s)
            self.scale_weights(factor)
            self.steady_weight *= factor
        self._last_time_s = float(time_s)
        integrated = super().integrate(depth_mm, color_rgb, K, world_from_cam)
        # A frame without depth (all masked by instruments, or dropped) adds no observation: the
        # steady weight only fades with the voxels', so the threshold does not outgrow them.
        if integrated:
            self.steady_weight += 1.0
        return integrated

    def min_weight(self) -> float:
        """The extraction threshold: ``--mesh-min-weight`` when given, else
        :data:`KEEP_FRACTION` of the steady-state weight."""
        if self.settings.min_weight is not None:
            return float(self.settings.min_weight)
        return KEEP_FRACTION * max(self.steady_weight, 1.0)

    def _weights(self) -> tuple[torch.Tensor | None, o3d.core.Tensor, o3d.core.Tensor]:
        """(the weight buffer as a torch view sharing its memory, or None where DLPack cannot
        share it; the Open3D buffer, blocks x voxels; the active blocks' buffer indices)."""
        weight = self.grid.attribute("weight")  # fetched anew: the buffer moves when the hash map grows
        flat = weight.reshape((weight.shape[0], -1))
        active = self.grid.hashmap().active_buf_indices().to(o3c.int64)
        try:
            view = to_torch(flat, copy_ok=False)
        except BufferError:
            view = None
        return view, flat, active

    def scale_weights(self, factor: float) -> None:
        """Multiply the weight of every voxel of the active blocks by ``factor``, in place."""
        if self._last_blocks is None or factor == 1.0:
            return
        view, flat, active = self._weights()
        if active.shape[0] == 0:
            return
        # The hash map fills its slots from the front: scaling the slots up to the last active one
        # in one contiguous pass is ~6x faster than a gather and scatter of the active ones, and
        # the free slots among them hold zero weight (freed blocks are zeroed, see below).
        end = int(active.max().item()) + 1
        if view is not None:
            view[:end] *= float(factor)
        else:  # a CPU-only torch beside a CUDA Open3D: Open3D's own update
            flat[0:end] = flat[0:end] * float(factor)

    def free_faded_blocks(self) -> int:
        """Free the blocks whose every voxel's weight fell below :data:`FREE_FRACTION` of the
        extraction threshold (never those of the last frame, which tracking ray-casts); returns
        how many. Their weights are zeroed first: Open3D does not clear a freed slot, and a block
        allocated there later must start unobserved."""
        if self._last_blocks is None:
            return 0
        view, flat, active = self._weights()
        limit = FREE_FRACTION * self.min_weight()
        if view is not None:
            faded = (view[to_torch(active)].amax(dim=1) < limit).cpu().numpy()
        else:
            faded = flat[active].cpu().numpy().max(axis=1) < limit
        hashmap = self.grid.hashmap()
        keys = hashmap.key_tensor()[active]
        last_idx, last_found = hashmap.find(self._last_blocks)
        recent = set(last_idx.cpu().numpy().reshape(-1)[last_found.cpu().numpy().reshape(-1)].tolist())
        chosen = [k for k, i in enumerate(active.cpu().numpy().tolist()) if faded[k] and i not in recent]
        if not chosen:
            return 0
        pick = o3c.Tensor(np.asarray(chosen, dtype=np.int64)).to(self.device)
        gone = active[pick]
        if view is not None:
            view[to_torch(gone)] = 0.0
        else:
            flat[gone] = flat[gone] * 0.0
        hashmap.erase(keys[pick])
        self.blocks_freed += len(chosen)
        return len(chosen)

    @property
    def blocks(self) -> int:
        """Voxel blocks in use."""
        return int(self.grid.hashmap().size())

