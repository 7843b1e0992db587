"""report.json of a reconstruction, assembled from what each stage describes: written at the
start ("status": "running") and completed when the run ends."""
from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from endostereo import __version__
from endostereo.depth import disparity_range_px
from endostereo.fusion import StaticPoses
from endostereo.fusion.fading import KEEP_FRACTION
from endostereo.pipeline.journal import JOURNAL_NAME, RECORDING_NAME, RECTIFICATION_NAME
from endostereo.pipeline.settings import REPORT_FORMAT_VERSION, ReconstructSettings
from endostereo.pipeline.stages import Run
from endostereo.results import Mesh
from endostereo.sinks.files import MESH_NAME, MESHES_DIR, TRAJECTORY_NAME


def versions() -> dict:
    """The versions of endostereo and the libraries whose numbers decide its results."""
    import cv2
    import open3d

    found = {"endostereo": __version__, "python": platform.python_version(), "numpy": np.__version__,
             "opencv": cv2.__version__, "open3d": open3d.__version__}
    try:
        import torch

        found["torch"] = torch.__version__
    except ImportError:
        pass
    return found


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _poses_from(rec, poses: str) -> str:
    """The file the run's poses were read from."""
    if poses == "dataset":
        return str(rec.dataset.poses.path)
    return str(Path(poses).resolve())


def start_report(video_dir: Path, out: Path, settings: ReconstructSettings, run: Run) -> dict:
    """The report of a run about to start: settings, versions, and what each stage is."""
    rec, rect = run.rec, run.rect
    fusion = settings.fusion
    return {
        "format": "endostereo-report", "version": REPORT_FORMAT_VERSION, "status": "running", "started": _now(),
        "video_dir": str(video_dir), "out_dir": str(out),
        "settings": settings.to_dict(), "settings_fingerprint": settings.fingerprint(), "versions": versions(),
        "input": {**rec.source.describe(), **({"dataset": rec.dataset.describe()} if rec.dataset else {})},
        "calibration": {"source": rec.calibration.metadata.get("source"), "image_size": list(rec.calibration.image_size),
                        "distortion_model": rec.calibration.distortion_model},
        "rectification": {"file": RECTIFICATION_NAME, "alpha": rect.alpha, "focal_px": rect.focal_px,
                          "baseline_mm": rect.baseline_mm,
                          "depth_range_mm": list(run.filter.depth_range_mm),
                          "disparity_range_px": list(disparity_range_px(rect, run.filter.depth_range_mm))},
        "matcher": run.matcher.describe(),
        "instruments": ({"masks": "off"} if run.instruments is None else
                        {"masks": settings.instruments.instrument_masks,
                         "margin_px": settings.instruments.instrument_margin_px, **run.instruments.describe()}),
        "fusion": {"device": str(run.fusion.device), "voxel_size_mm": fusion.voxel_size_mm,
                   "truncation_mm": fusion.truncation_mm, "poses": run.poses.kind,
                   **({"poses_from": _poses_from(rec, fusion.poses)} if fusion.poses not in ("static", "estimate") else {}),
                   "scene": fusion.scene,
                   **({"memory_s": fusion.memory_s, "keyframe_every": fusion.keyframe_every,
                       "keep_fraction": KEEP_FRACTION} if fusion.scene == "dynamic" else {})},
        "frames": {"selected": len(run.wanted), "first": run.wanted[0], "last": run.wanted[-1],
                   "every": settings.ingest.every, "done_before": len(run.done_before)},
    }


def sink_meta(report: dict, video_dir: Path, run: Run) -> dict:
    """What every sink's ``on_start`` receives."""
    rect = run.rect
    near_far = run.filter.depth_range_mm
    return {
        "report": report, "settings": report["settings"], "image_size": rect.image_size, "K_rect": rect.K,
        "fps": run.rec.source.fps, "baseline_mm": rect.baseline_mm, "depth_range_mm": near_far,
        "max_disparity_px": disparity_range_px(rect, near_far)[1], "name": video_dir.name,
        "frames_total": len(run.wanted), "frames_already_done": len(run.done_before), "out_dir": report["out_dir"],
    }


def stage_timing(run: Run) -> dict:
    """Seconds per stage and thread of this run's new frames, the bottleneck and the rates."""
    n = max(1, len(run.new_done))
    stages = {k: {"total_s": round(v, 4), "per_frame_ms": round(1000 * v / n, 2)} for k, v in sorted(run.stage_s.items())}
    match_s = run.stage_s.get("match", 0.0)
    per_thread = {
        "reader": run.stage_s.get("decode", 0.0) + run.stage_s.get("rectify", 0.0) + run.stage_s.get("instruments", 0.0),
        "matcher": match_s + run.stage_s.get("filter", 0.0),
        "fusion": run.stage_s.get("fuse", 0.0) + run.stage_s.get("keyframe", 0.0),
        "writer": run.stage_s.get("write", 0.0),
        **{w.name: w.busy_s for w in run.sink_workers},
    }
    loop = run.loop_s
    return {
        "stages": stages,
        "thread_busy_s": {k: round(v, 4) for k, v in per_thread.items()},
        "bottleneck": max(per_thread, key=per_thread.get) if run.new_done else None,
        "wall_s": round(loop, 4),
        "frames_processed": len(run.new_done),
        "frames_per_s": round(len(run.new_done) / loop, 3) if loop > 0 else None,
        "matcher_frames_per_s": round(len(run.new_done) / match_s, 3) if match_s > 0 else None,
        # 1.0: the matcher never waited; the pipeline ran at the matcher's speed.
        "matcher_busy_fraction": round(match_s / loop, 3) if loop > 0 else None,
        **{k: round(v, 4) for k, v in run.wait_s.items()},
    }


def finish_report(report: dict, run: Run, status: str, mesh: Mesh | None, with_recording: bool) -> None:
    """Complete ``report`` (in place) with what the run did: status, frames, timing, mesh, outputs."""
    settings = run.settings
    dynamic = settings.fusion.scene == "dynamic"
    frames_done = sorted(run.world_from_rect)
    report.update({
        "status": status, "finished": _now(), "matcher": run.matcher.describe(),  # now with what it chose
        "frames": {**report["frames"], "done": len(frames_done), "done_this_run": len(run.new_done),
                   "skipped": {str(k): v for k, v in sorted(run.skipped.items())},
                   "missing": len(set(run.wanted) - set(frames_done) - set(run.skipped))},
        "timing": stage_timing(run),
        "mesh": {"file": MESH_NAME if mesh is not None else None,
                 "vertices": 0 if mesh is None else int(len(mesh.vertices)),
                 "triangles": 0 if mesh is None else int(len(mesh.triangles)),
                 "min_weight": run.fusion.min_weight(), "frame": "first processed frame's raw left camera, mm",
                 "voxel_blocks": int(run.fusion.grid.hashmap().size()),
                 **({"at": "the last frame's model", "blocks_freed": run.fusion.blocks_freed,
                     "keyframes": {"count": len(run.keyframes), "frames": sorted(run.keyframes),
                                   "files": f"{MESHES_DIR}/NNNNNN.ply"}} if dynamic else {})},
        "outputs": _outputs(settings, run.instruments is not None, with_recording),
    })
    if run.instruments is not None:
        report["instruments"].update(run.dropouts.describe())
    moved = run.poses.moved if isinstance(run.poses, StaticPoses) else None
    if moved is not None:  # fused as a still camera, but seen to move: what the user should know first
        report["fusion"]["camera_moved"] = {**moved.to_dict(), "advice": "if the camera moves: --poses estimate or "
                                            "--poses FILE; if the tissue moves: --scene dynamic"}
    if run.error is not None:
        report["error"] = f"{type(run.error).__name__}: {run.error}"


def _outputs(settings: ReconstructSettings, with_instruments: bool, with_recording: bool) -> dict[str, Any]:
    outputs = {"depth": "depth/NNNNNN.exr", "confidence": "confidence/NNNNNN.exr", "occlusion": "occlusion/NNNNNN.png",
               "mesh": MESH_NAME, "trajectory": TRAJECTORY_NAME, "rectification": RECTIFICATION_NAME,
               "journal": JOURNAL_NAME}
    if with_instruments:
        outputs["instrument"] = "instrument/NNNNNN.png"
    if settings.outputs.depth_frame == "raw":
        outputs["depth_raw"] = "depth_raw/NNNNNN.exr"
    if settings.fusion.scene == "dynamic":
        outputs["meshes"] = f"{MESHES_DIR}/NNNNNN.ply"
    if with_recording:
        outputs["recording"] = RECORDING_NAME
    return outputs
