"""What the pipeline hands to its sinks: one :class:`FrameResult` per frame, one :class:`RunSummary`."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class FrameResult:
    """Everything a sink may want for one processed frame.

    Images are in the rectified left view unless named otherwise.

    Attributes:
        index: frame number in the recording (0-based, before --start/--every).
        time_s: timestamp in seconds from the start of the recording.
        left_rect, right_rect: H x W x 3 uint8 RGB rectified images.
        disparity_px: H x W float32 disparity, px.
        occlusion_prob: H x W float32 occlusion probability.
        confidence: H x W float32 confidence in [0, 1].
        keep: H x W bool, pixels kept after the occlusion / confidence / depth-range filters.
        depth_mm: H x W float32 depth along the rectified left optical axis, mm, NaN where dropped.
        K_rect: 3 x 3 intrinsics of the rectified left camera, px.
        world_from_rect: 4 x 4 pose of the rectified left camera in the world frame (mm); the
            world frame is the first frame's raw left camera (calibration camera 1).
        timings_s: seconds spent per stage for this frame ("decode", "rectify", "match", ...).
        replayed: True when the frame was computed by an earlier, interrupted run and is only
            re-sent (from its saved files) by ``--resume``; disparity is then known only where
            depth was kept, and file sinks must not write it again.
        instrument: H x W bool, pixels showing an instrument (never fused), or None when the
            run does not mask instruments.
        sttr_offset_px: the shift the consensus gave STTR's disparity to bring it onto SGBM's, px
            (``--sttr-offset sgbm``), or None (another matcher, or a replayed frame).
        rule: H x W uint8, which rule of the consensus decided each pixel (an index into
            :data:`endostereo.matching.consensus.RULES`), or None (another matcher, or a replayed frame).
    """

    index: int
    time_s: float
    left_rect: np.ndarray
    right_rect: np.ndarray
    disparity_px: np.ndarray
    occlusion_prob: np.ndarray
    confidence: np.ndarray
    keep: np.ndarray
    depth_mm: np.ndarray
    K_rect: np.ndarray
    world_from_rect: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)
    replayed: bool = False
    instrument: np.ndarray | None = None
    sttr_offset_px: float | None = None
    rule: np.ndarray | None = None

    @property
    def kept_fraction(self) -> float:
        return float(np.count_nonzero(self.keep)) / float(self.keep.size)


@dataclass
class Mesh:
    """A triangle mesh in the world frame, mm.

    Attributes:
        vertices: V x 3 float32, mm.
        triangles: F x 3 int32 vertex indices.
        vertex_normals: V x 3 float32 unit normals (or None).
        vertex_colors: V x 3 uint8 RGB (or None).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None


@dataclass
class RunSummary:
    """End of a run: where the outputs went, the fused mesh and the camera path.

    Attributes:
        times_s: frame index -> timestamp in seconds, for the frames in ``world_from_rect``.
    """

    out_dir: Path
    frames_done: list[int]
    frames_skipped: dict[int, str]
    mesh: Mesh | None
    world_from_rect: dict[int, np.ndarray]
    report: dict
    times_s: dict[int, float] = field(default_factory=dict)
