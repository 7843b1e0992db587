"""``reconstruct()``: one recording from VIDEO_DIR to OUT (see :mod:`endostereo.pipeline`), and
``rectify_recording()`` for ``endostereo rectify``."""
from __future__ import annotations

import dataclasses
import json
import logging
import platform
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from tqdm import tqdm

from endostereo import __version__
from endostereo.calibration.rectify import DEFAULT_ALPHA, Rectification
from endostereo.depth import disparity_range_px
from endostereo.errors import InputError
from endostereo.instruments import InstrumentMasks
from endostereo.io.frames import FrameRange, SkippedFrame
from endostereo.io.images import write_rgb
from endostereo.io.manifest import Manifest
from endostereo.io.ply import read_mesh_ply
from endostereo.matching import ConsensusMatcher, Matcher, SgbmMatcher, SttrMatcher, describe_matcher, torch_device
from endostereo.pipeline.journal import (
    JOURNAL_NAME, RECORDING_NAME, RECTIFICATION_NAME, Journal, is_complete, previous_run, read_report,
)
from endostereo.pipeline.recording import open_recording
from endostereo.pipeline.settings import ReconstructSettings
from endostereo.pipeline.stages import Run
from endostereo.results import RunSummary
from endostereo.fusion.fading import KEEP_FRACTION
from endostereo.sinks.files import MESH_NAME, MESHES_DIR, TRAJECTORY_NAME, frame_name
from endostereo.sinks.progress import ProgressSink

log = logging.getLogger("endostereo.pipeline")

DEFAULT_OUT_NAME = "endostereo"


def build_matcher(settings: ReconstructSettings, rect: Rectification,
                  wrap: Callable[[Matcher], Matcher] | None = None) -> Matcher:
    """The matcher the settings name; STTR weights are loaded here (fails early when missing).

    ``wrap``, when given, is applied to STTR and SGBM before they are combined (a benchmark
    caches their outputs through it)."""
    wrap = wrap or (lambda matcher: matcher)

    def sgbm() -> Matcher:
        return wrap(SgbmMatcher.for_disparity_range(*disparity_range_px(rect, settings.depth_range_mm),
                                                    image_width=rect.image_size[0]))

    if settings.matcher == "sgbm":
        return sgbm()
    sttr = wrap(SttrMatcher.load(settings.model, stride=settings.stride, mode=settings.mode, device=settings.device,
                                 max_width_px=settings.sttr_max_width, scales=settings.sttr_scales,
                                 refine_iterations=settings.sttr_refine))
    if settings.matcher == "sttr":
        return sttr
    return ConsensusMatcher(sttr, sgbm(), agreement_px=settings.agreement_px,
                            max_roughness_px=settings.max_roughness_px, max_spread_px=settings.max_spread_px)


def _versions() -> dict:
    import cv2
    import open3d

    versions = {"endostereo": __version__, "python": platform.python_version(), "numpy": np.__version__,
                "opencv": cv2.__version__, "open3d": open3d.__version__}
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:
        pass
    return versions


def _stage_report(run: Run) -> dict:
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


def _rerun_sink(settings: ReconstructSettings, out: Path):
    mode, _, url = settings.rerun.partition("=")
    if mode == "off":
        return None
    try:
        from endostereo.sinks.rerun import RerunSink
    except ImportError as exc:
        log.warning("the Rerun sink is not available (%s); continuing without recording.rrd", exc)
        return None
    return RerunSink(mode, out / RECORDING_NAME, url or None)


def _finished_summary(out: Path, report: dict) -> RunSummary:
    """The summary of a run that is already complete (resume of a finished run)."""
    journal = Journal(out / JOURNAL_NAME).read()
    done = sorted(i for i, r in journal.items() if r.get("status") == "done")
    skipped = {i: r.get("reason", "") for i, r in journal.items() if r.get("status") == "skipped"}
    mesh = read_mesh_ply(out / MESH_NAME) if (out / MESH_NAME).is_file() else None
    return RunSummary(out, done, skipped, mesh, {}, report, {i: journal[i]["time_s"] for i in done})


def reconstruct(video_dir: str | Path, out_dir: str | Path | None = None,
                settings: ReconstructSettings | None = None, sinks: Iterable | None = None,
                matcher: Matcher | None = None,
                wrap_matcher: Callable[[Matcher], Matcher] | None = None) -> RunSummary:
    """Reconstruct one recording: per-frame depth maps, a fused mesh, report.json (see
    docs/reconstruct.md for every output).

    Args:
        video_dir: the VIDEO_DIR.
        out_dir: where outputs go (default ``video_dir/endostereo``).
        settings: the options (default: :meth:`ReconstructSettings.load` of ``video_dir``).
        sinks: extra sinks (beside files, the progress bar and Rerun, which the settings choose).
        matcher: a matcher to run instead of the one the settings name (anything with ``name``
            and ``match``, see :class:`endostereo.matching.Matcher`); the report describes it.
        wrap_matcher: applied to each matcher the settings name (STTR and SGBM, before the
            consensus combines them), e.g. to cache their outputs; not with ``matcher`` (InputError).
    Returns:
        The summary; ``summary.report["status"]`` is "complete" after a full run.
    Raises:
        InputError, CalibrationError: bad input (before any frame is processed); InputError for
        a corrupt frame with ``strict``; KeyboardInterrupt or any sink's error after the run has
        written all it could (report.json then says "interrupted" / "failed").
    """
    if matcher is not None and wrap_matcher is not None:
        raise InputError("reconstruct takes a matcher or a wrap_matcher for the settings' matchers, not both")
    video_dir = Path(video_dir)
    settings = settings if settings is not None else ReconstructSettings.load(video_dir)
    settings.validate()
    out = Path(out_dir) if out_dir is not None else video_dir / DEFAULT_OUT_NAME
    manifest = Manifest.load(video_dir)
    if settings.poses is None and manifest.poses:
        settings = dataclasses.replace(settings, poses=str(video_dir / manifest.poses))
    recording = open_recording(video_dir, settings.layout, settings.calibration, settings.fps, settings.alpha)
    source, rect = recording.source, recording.rectification
    wanted = list(FrameRange(settings.start, settings.end, settings.every).indices(source.frame_count))
    if not wanted:
        raise InputError(f"the frame range selects no frame: {video_dir} has {source.frame_count} frames "
                         f"(--start {settings.start}, --end {settings.end})")
    if settings.resume and is_complete(out):
        report = read_report(out)
        if report.get("settings_fingerprint") == json.loads(json.dumps(settings.fingerprint())) \
                and report.get("frames", {}).get("selected") == len(wanted):
            log.info("%s is already complete", out)
            return _finished_summary(out, report)
    # Everything that can refuse the input comes before previous_run, which --overwrite lets
    # delete the earlier run: a bad weights file or mask folder must not cost the user that run.
    matcher = matcher if matcher is not None else build_matcher(settings, rect, wrap=wrap_matcher)
    instruments = InstrumentMasks.from_setting(
        settings.instrument_masks, rect, wanted,
        torch_device(settings.device) if settings.instrument_masks == "auto" else "cpu", settings.instrument_segmenter)
    done = {i: r for i, r in previous_run(out, settings, rect).items() if i in set(wanted)}

    out.mkdir(parents=True, exist_ok=True)
    rect.save(out / RECTIFICATION_NAME)
    extra = list(sinks or [])
    rerun = _rerun_sink(settings, out)
    progress = ProgressSink(disable=not settings.progress)
    run = Run(recording, out, settings, matcher, [*extra, *([rerun] if rerun else []), progress], done, wanted,
              instruments)
    dynamic = settings.scene == "dynamic"

    report: dict[str, Any] = {
        "format": "endostereo-report", "version": 1, "status": "running",
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "video_dir": str(video_dir), "out_dir": str(out),
        "settings": settings.to_dict(), "settings_fingerprint": settings.fingerprint(),
        "versions": _versions(), "input": source.describe(),
        "calibration": {"source": recording.calibration.metadata.get("source"),
                        "image_size": list(recording.calibration.image_size),
                        "distortion_model": recording.calibration.distortion_model},
        "rectification": {"file": RECTIFICATION_NAME, "alpha": rect.alpha, "focal_px": rect.focal_px,
                          "baseline_mm": rect.baseline_mm,
                          "disparity_range_px": list(disparity_range_px(rect, settings.depth_range_mm))},
        "matcher": describe_matcher(matcher),
        "instruments": ({"masks": "off"} if instruments is None else
                        {"masks": settings.instrument_masks, "margin_px": settings.instrument_margin_px,
                         **instruments.describe()}),
        "fusion": {"device": str(run.fusion.device), "voxel_size_mm": settings.voxel_size_mm,
                   "truncation_mm": settings.truncation_mm, "poses": run.poses.kind, "scene": settings.scene,
                   **({"memory_s": settings.memory_s, "keyframe_every": settings.keyframe_every,
                       "keep_fraction": KEEP_FRACTION} if dynamic else {})},
        "frames": {"selected": len(wanted), "first": wanted[0], "last": wanted[-1], "every": settings.every,
                   "done_before": len(done)},
    }
    meta = {
        "report": report, "settings": settings.to_dict(), "image_size": rect.image_size, "K_rect": rect.K,
        "fps": source.fps, "baseline_mm": rect.baseline_mm, "depth_range_mm": settings.depth_range_mm,
        "max_disparity_px": disparity_range_px(rect, settings.depth_range_mm)[1], "name": video_dir.name,
        "frames_total": len(wanted), "frames_already_done": len(done), "out_dir": str(out),
    }
    for sink in run.sinks:
        sink.on_start(meta)

    status = run.execute()
    mesh = run.fusion.extract_mesh()
    frames_done = sorted(run.world_from_rect)
    report.update({
        "status": status,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "frames": {**report["frames"], "done": len(frames_done), "done_this_run": len(run.new_done),
                   "skipped": {str(k): v for k, v in sorted(run.skipped.items())},
                   "missing": len(set(wanted) - set(frames_done) - set(run.skipped))},
        "timing": _stage_report(run),
        "mesh": {"file": MESH_NAME if mesh is not None else None,
                 "vertices": 0 if mesh is None else int(len(mesh.vertices)),
                 "triangles": 0 if mesh is None else int(len(mesh.triangles)),
                 "min_weight": run.fusion.min_weight(), "frame": "first processed frame's raw left camera, mm",
                 "voxel_blocks": int(run.fusion.grid.hashmap().size()),
                 **({"at": "the last frame's model", "blocks_freed": run.fusion.blocks_freed,
                     "keyframes": {"count": len(run.keyframes), "frames": sorted(run.keyframes),
                                   "files": f"{MESHES_DIR}/NNNNNN.ply"}} if dynamic else {})},
        "outputs": {"depth": "depth/NNNNNN.exr", "confidence": "confidence/NNNNNN.exr",
                    "occlusion": "occlusion/NNNNNN.png", "mesh": MESH_NAME,
                    **({"instrument": "instrument/NNNNNN.png"} if instruments is not None else {}), "trajectory": TRAJECTORY_NAME,
                    "rectification": RECTIFICATION_NAME, "journal": JOURNAL_NAME,
                    **({"depth_raw": "depth_raw/NNNNNN.exr"} if settings.depth_frame == "raw" else {}),
                    **({"meshes": f"{MESHES_DIR}/NNNNNN.ply"} if dynamic else {}),
                    **({"recording": RECORDING_NAME} if rerun is not None else {})},
    })
    if run.error is not None:
        report["error"] = f"{type(run.error).__name__}: {run.error}"
    summary = RunSummary(out, frames_done, dict(run.skipped), mesh, run.world_from_rect, report, run.times_s)
    for sink in run.sinks:  # the files sink first: report.json and mesh.ply survive a failing sink
        try:
            sink.on_finish(summary)
        except Exception as exc:  # noqa: BLE001
            if sink is run.files:
                raise
            log.warning("sink %s failed to finish: %s", type(sink).__name__, exc)
    if run.error is not None:
        raise run.error
    return summary


# -- rectify only -------------------------------------------------------------------------
def rectify_recording(video_dir: str | Path, out_dir: str | Path, alpha: float = DEFAULT_ALPHA,
                      layout: str | None = None, calibration: str | Path | None = None,
                      frame_range: FrameRange = FrameRange(), strict: bool = False,
                      progress: bool = True) -> dict:
    """Write rectified frames ``OUT/left/NNNNNN.png``, ``OUT/right/NNNNNN.png`` (16-bit input
    stays 16-bit) and ``OUT/rectification.yaml``; the maps are computed once.

    Returns:
        {"frames": [indices written], "skipped": {index: reason}, "rectification": path}.
    """
    recording = open_recording(video_dir, layout, calibration, alpha=alpha, keep_16bit=True)
    out = Path(out_dir)
    rect = recording.rectification
    rect_path = rect.save(out / RECTIFICATION_NAME)
    wanted = frame_range.indices(recording.source.frame_count)
    written, skipped = [], {}
    with tqdm(total=len(wanted), desc="rectify", unit="frame", disable=not progress, dynamic_ncols=True) as bar:
        for item in recording.source.frames(frame_range):
            if isinstance(item, SkippedFrame):
                if strict:
                    raise InputError(f"{item.reason} (--strict: a corrupt frame is fatal)")
                log.warning("skipping frame %d: %s", item.index, item.reason)
                skipped[item.index] = item.reason
            else:
                left, right = rect.rectify(item.left, item.right)
                write_rgb(out / "left" / f"{frame_name(item.index)}.png", left)
                write_rgb(out / "right" / f"{frame_name(item.index)}.png", right)
                written.append(item.index)
            bar.update(1)
    return {"frames": written, "skipped": skipped, "rectification": rect_path}
