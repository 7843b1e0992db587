"""The jobs that join ingest with processing: ``endostereo reconstruct`` (the per-frame loop
decode -> rectify -> match -> filter -> depth -> pose -> TSDF fusion -> sinks, with resume),
``endostereo rectify`` and ``endostereo calibrate solve`` (:mod:`endostereo.pipeline.calibrate`).

Threads (so the pipeline runs at the matcher's speed), joined by bounded queues::

    reader thread     decode + rectify, up to ``prefetch`` frames ahead
    calling thread    the matcher (the network), then filtering and depth
    fusion thread     pose (static / file / frame-to-model tracking) + TSDF integration
    writer thread     the files, the journal, the progress bar
    one per sink      Rerun and any other sink, in frame order

Every finished frame is appended to ``OUT/frames.jsonl`` after its files are written, so a run
killed at any point resumes (``resume=True``) from the frames it finished, rebuilding the fusion
from their saved depth maps.

Resume is a source: the reader replays a frame an earlier run finished from its saved maps and
journaled pose, already matched, into the same stages as a new frame.

Modules: ``settings`` (ReconstructSettings: one settings group per package, the fingerprint),
``recording`` (opening VIDEO_DIR with its calibration), ``journal`` (frames.jsonl, report.json
status, resume checks), ``threads`` (queues and threads), ``stages`` (the threads' work),
``report`` (report.json from what each stage describes), ``runner`` (reconstruct,
rectify_recording), ``calibrate`` (a calibration run from a folder of pairs or a recording).

Use from Python::

    from endostereo.pipeline import ReconstructSettings, reconstruct
    settings = ReconstructSettings.load("case/", matcher="sgbm")   # manifest + overrides
    summary = reconstruct("case/", "case/endostereo", settings)
"""
from endostereo.pipeline.journal import JOURNAL_NAME, Journal, is_complete, read_report
from endostereo.pipeline.recording import Recording, open_recording
from endostereo.pipeline.runner import DEFAULT_OUT_NAME, build_matcher, reconstruct, rectify_recording
from endostereo.pipeline.settings import (
    GROUPS, MATCHERS, REPORT_FORMAT_VERSION, IngestSettings, ReconstructSettings, RunSettings,
)

__all__ = ["DEFAULT_OUT_NAME", "GROUPS", "JOURNAL_NAME", "MATCHERS", "REPORT_FORMAT_VERSION", "IngestSettings",
           "Journal", "Recording", "ReconstructSettings", "RunSettings", "build_matcher", "is_complete",
           "open_recording", "read_report", "reconstruct", "rectify_recording"]
