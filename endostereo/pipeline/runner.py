"""``reconstruct()``: one recording from VIDEO_DIR to OUT (see :mod:`endostereo.pipeline`), and
``rectify_recording()`` for ``endostereo rectify``."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Iterable

from tqdm import tqdm

from endostereo.calibration.rectify import DEFAULT_ALPHA, Rectification
from endostereo.depth import disparity_range_px
from endostereo.errors import InputError
from endostereo.instruments import InstrumentMasks
from endostereo.io.frames import FrameRange, SkippedFrame
from endostereo.io.images import write_rgb
from endostereo.io.ply import read_mesh_ply
from endostereo.matching import Matcher, torch_device
from endostereo.matching import build_matcher as build_matching
from endostereo.pipeline.journal import (
    JOURNAL_NAME, RECORDING_NAME, RECTIFICATION_NAME, Journal, finished_report, previous_run,
)
from endostereo.pipeline.recording import open_recording, resolve_poses
from endostereo.pipeline.settings import ReconstructSettings
from endostereo.pipeline.report import finish_report, sink_meta, start_report
from endostereo.pipeline.stages import Run
from endostereo.results import RunSummary
from endostereo.sinks.files import MESH_NAME, frame_name
from endostereo.sinks.progress import ProgressSink

log = logging.getLogger("endostereo.pipeline")

DEFAULT_OUT_NAME = "endostereo"


def build_matcher(settings: ReconstructSettings, rect: Rectification,
                  wrap: Callable[[Matcher], Matcher] | None = None) -> Matcher:
    """The matcher the settings name for this recording: SGBM searches the disparities of the
    depth range (:func:`endostereo.depth.disparity_range_px`), STTR's weights are loaded here (a
    missing file fails before any frame). ``wrap``: see :func:`endostereo.matching.build_matcher`."""
    return build_matching(settings.matching, disparity_range_px(rect, settings.filtering.depth_range_for(rect)),
                          image_width=rect.image_size[0], device=settings.run.device, wrap=wrap)


def _rerun_sink(settings: ReconstructSettings, out: Path):
    mode, _, url = settings.outputs.rerun.partition("=")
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
        matcher: a matcher to run instead of the one the settings name (anything with ``name``,
            ``match`` and ``describe``, see :class:`endostereo.matching.Matcher`).
        wrap_matcher: applied to the matchers the settings name before they are combined (see
            :func:`endostereo.matching.build_matcher`), e.g. to cache their outputs; not with
            ``matcher`` (InputError).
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

    # Ingest: the recording, its rectification, the frames selected, the poses it is fused with.
    ingest = settings.ingest
    recording = open_recording(video_dir, ingest.layout, ingest.calibration, ingest.fps, ingest.alpha)
    rect = recording.rectification
    wanted = list(ingest.frames.indices(recording.source.frame_count))
    if not wanted:
        raise InputError(f"the frame range selects no frame: {video_dir} has {recording.source.frame_count} frames "
                         f"(--start {ingest.start}, --end {ingest.end})")
    requested_poses = settings.fusion.poses
    settings = settings.replace(poses=resolve_poses(requested_poses, recording, wanted))
    # Poses nobody asked for: say so if the camera turns out to move.
    # (A dynamic scene's tissue moves by the user's own account: its motion would be reported.)
    watch_motion = (requested_poses in (None, "auto") and settings.fusion.poses == "static" and len(wanted) > 1
                    and settings.fusion.scene == "static")
    finished = _finished(out, settings, len(wanted))
    if finished is not None:
        return finished
    # Everything that can refuse the input comes before previous_run, which --overwrite lets
    # delete the earlier run: a bad weights file or mask folder must not cost the user that run.
    matcher = matcher if matcher is not None else build_matcher(settings, rect, wrap=wrap_matcher)
    ins = settings.instruments
    instruments = InstrumentMasks.from_setting(
        ins.instrument_masks, rect, wanted, torch_device(settings.run.device) if ins.instrument_masks == "auto" else "cpu",
        ins.instrument_segmenter, prior=ins.instrument_prior)
    done = {i: r for i, r in previous_run(out, settings, rect).items() if i in set(wanted)}

    # The stages: decode + rectify (earlier frames replayed) -> match -> filter -> fuse -> sinks.
    out.mkdir(parents=True, exist_ok=True)
    rect.save(out / RECTIFICATION_NAME)
    rerun = _rerun_sink(settings, out)
    progress = ProgressSink(disable=not settings.run.progress)
    run = Run(recording, out, settings, matcher, [*(sinks or []), *([rerun] if rerun else []), progress], done, wanted,
              instruments, watch_motion)
    report = start_report(video_dir, out, settings, run)
    for sink in run.sinks:
        sink.on_start(sink_meta(report, video_dir, run))
    status = run.execute()
    mesh = run.fusion.extract_mesh()
    finish_report(report, run, status, mesh, with_recording=rerun is not None)

    summary = RunSummary(out, sorted(run.world_from_rect), dict(run.skipped), mesh, run.world_from_rect, report,
                         run.times_s)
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


def _finished(out: Path, settings: ReconstructSettings, selected: int) -> RunSummary | None:
    """The summary of the finished run in ``out`` when ``--resume`` asks for one made with these
    settings and frames, else None."""
    report = finished_report(out, settings, selected) if settings.run.resume else None
    if report is None:
        return None
    log.info("%s is already complete", out)
    return _finished_summary(out, report)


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
