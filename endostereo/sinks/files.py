"""The files sink: per-frame depth, confidence and occlusion maps, the mesh, the trajectory and
report.json, all written atomically (a file appears under its name only when complete).

Layout of OUT (frame numbers are the recording's, 6 digits)::

    depth/NNNNNN.exr        float32 depth, mm, rectified left view, NaN where dropped
    depth_raw/NNNNNN.exr    (--depth-frame raw) the same resampled to the raw left image
    confidence/NNNNNN.exr   float32 confidence in [0, 1], rectified left view
    occlusion/NNNNNN.png    8-bit occlusion probability x 255, rectified left view
    instrument/NNNNNN.png   (instrument masks on) 255 where an instrument was masked out, rectified left view
    mesh.ply                fused mesh, mm, world = first frame's raw left camera
    meshes/NNNNNN.ply       (--scene dynamic) the surface at each keyframe, same frame and units
    trajectory.txt          TUM poses of the raw left camera, mm
    report.json             settings, versions, frames done and skipped, seconds per stage
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from endostereo.depth import RawDepthResampler
from endostereo.io.exr import read_exr, write_exr
from endostereo.io.images import read_rgb, write_rgb
from endostereo.io.ply import write_mesh_ply
from endostereo.io.poses import write_tum
from endostereo.plain import to_builtin
from endostereo.results import FrameResult, Mesh, RunSummary

FRAME_DIRS = ("depth", "depth_raw", "confidence", "occlusion")
REPORT_NAME = "report.json"
MESH_NAME = "mesh.ply"
TRAJECTORY_NAME = "trajectory.txt"
MESHES_DIR = "meshes"


def frame_name(index: int) -> str:
    return f"{index:06d}"


def write_json(path: Path, data: dict) -> Path:
    """Write JSON atomically (temporary file beside it, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(to_builtin(data), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _write_exr_atomic(path: Path, image: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write_exr(tmp, image)
    os.replace(tmp, path)


class FilesSink:
    """Writes everything a run leaves in OUT (see the module docstring).

    Args:
        out_dir: the output folder.
        raw_from_rect: 4 x 4 rectified-left -> raw-left transform (the trajectory is of the raw camera).
        raw_resampler: when given, also writes ``depth_raw/`` (depth in the raw left image).
    """

    def __init__(self, out_dir: str | Path, raw_from_rect: np.ndarray,
                 raw_resampler: RawDepthResampler | None = None) -> None:
        self.out_dir = Path(out_dir)
        self.rect_from_raw = np.linalg.inv(np.asarray(raw_from_rect, dtype=np.float64))
        self.raw_resampler = raw_resampler

    def path(self, kind: str, index: int) -> Path:
        suffix = ".png" if kind in ("occlusion", "instrument") else ".exr"
        return self.out_dir / kind / f"{frame_name(index)}{suffix}"

    def on_start(self, meta: dict) -> None:
        for kind in FRAME_DIRS:
            if kind != "depth_raw" or self.raw_resampler is not None:
                (self.out_dir / kind).mkdir(parents=True, exist_ok=True)
        if "report" in meta:
            write_json(self.out_dir / REPORT_NAME, meta["report"])

    def on_frame(self, result: FrameResult) -> None:
        if result.replayed:
            return
        i = result.index
        _write_exr_atomic(self.path("confidence", i), result.confidence)
        occlusion = np.clip(np.rint(np.nan_to_num(result.occlusion_prob, nan=1.0) * 255.0), 0, 255).astype(np.uint8)
        write_rgb(self.path("occlusion", i), occlusion)
        if result.instrument is not None:
            write_rgb(self.path("instrument", i), np.asarray(result.instrument, bool).astype(np.uint8) * 255)
        if self.raw_resampler is not None:
            _write_exr_atomic(self.path("depth_raw", i), self.raw_resampler(result.depth_mm))
        # Depth last: its presence marks the frame's maps as complete.
        _write_exr_atomic(self.path("depth", i), result.depth_mm)

    def on_partial_mesh(self, index: int, mesh: Mesh) -> None:
        """Partial meshes are for live viewers; the file is written once, at the end."""

    def keyframe_path(self, index: int) -> Path:
        return self.out_dir / MESHES_DIR / f"{frame_name(index)}.ply"

    def on_keyframe_mesh(self, index: int, time_s: float, mesh: Mesh) -> None:
        """A dynamic scene's surface at keyframe ``index`` (the world frame of mesh.ply), atomically."""
        write_mesh_ply(mesh, self.keyframe_path(index))

    def on_finish(self, summary: RunSummary) -> None:
        if summary.mesh is not None:
            write_mesh_ply(summary.mesh, self.out_dir / MESH_NAME)
        frames = sorted(summary.world_from_rect)
        write_tum(
            self.out_dir / TRAJECTORY_NAME,
            [summary.times_s.get(i, float("nan")) for i in frames],
            [summary.world_from_rect[i] @ self.rect_from_raw for i in frames],
            comment=("endostereo trajectory: world_from_cam of the raw left camera (calibration camera 1)\n"
                     "world = the first processed frame's raw left camera; translation in mm; time in s"),
        )
        write_json(self.out_dir / REPORT_NAME, summary.report)

    # -- reading back (resume) ----------------------------------------------------------------
    def read_frame(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depth_mm, confidence, occlusion_prob) of a frame written earlier."""
        depth = read_exr(self.path("depth", index))
        confidence = read_exr(self.path("confidence", index))
        occlusion = read_rgb(self.path("occlusion", index))[..., 0].astype(np.float32) / 255.0
        return depth, confidence, occlusion

    def read_instrument(self, index: int) -> np.ndarray | None:
        """The instrument mask of a frame written earlier (None when that run wrote none)."""
        path = self.path("instrument", index)
        return read_rgb(path)[..., 0] > 0 if path.is_file() else None
