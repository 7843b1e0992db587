"""The per-frame loop of ``endostereo reconstruct``: decode -> rectify -> match -> filter ->
depth -> pose -> TSDF fusion -> sinks, with resume.

Threads (so the pipeline runs at the matcher's speed)::

    reader thread     decode + rectify, up to ``prefetch`` frames ahead
    calling thread    the matcher (the network), then filtering and depth
    fusion thread     pose (static / file / frame-to-model tracking) + TSDF integration
    writer thread     sinks in order: files, then Rerun and any others, then the journal

Bounded queues connect them. Every finished frame is appended to ``OUT/frames.jsonl`` after its
files are written, so a run killed at any point resumes (``resume=True``) from the frames it
finished, rebuilding the fusion from their saved depth maps.

Use from Python::

    from endostereo.pipeline import ReconstructSettings, reconstruct
    settings = ReconstructSettings.load("case/", matcher="sgbm")   # manifest + overrides
    summary = reconstruct("case/", "case/endostereo", settings)
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import queue
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import yaml

from endostereo import __version__
from endostereo.calibration.model import StereoCalibration
from endostereo.depth import DEFAULT_DEPTH_RANGE_MM, DepthFilter, RawDepthResampler, disparity_range_px
from endostereo.errors import InputError
from endostereo.fusion import FilePoses, FusionSettings, ModelTracker, StaticPoses, TsdfFusion, read_mesh_ply
from endostereo.fusion import DEFAULT_TRUNCATION_MM, DEFAULT_VOXEL_SIZE_MM
from endostereo.io.poses import read_poses
from endostereo.io.video_dir import FrameRange, Manifest, SkippedFrame, StereoFrame, StereoSource
from endostereo.io.video_dir import load_calibration, open_video_dir
from endostereo.matching import Matcher, MatchResult, SgbmMatcher, SttrMatcher
from endostereo.rectify import DEFAULT_ALPHA, Rectification
from endostereo.results import FrameResult, Mesh, RunSummary
from endostereo.sinks.files import MESH_NAME, REPORT_NAME, TRAJECTORY_NAME, FilesSink, frame_name, write_json
from endostereo.sinks.progress import ProgressSink

log = logging.getLogger(__name__)

DEFAULT_OUT_NAME = "endostereo"
JOURNAL_NAME = "frames.jsonl"
RECTIFICATION_NAME = "rectification.yaml"
RECORDING_NAME = "recording.rrd"
#: Default --min-confidence per matcher. STTR's confidence is a matching probability and its
#: occlusion head already drops what cannot match; SGBM's is a patch correlation (see SgbmMatcher).
DEFAULT_MIN_CONFIDENCE = {"sttr": 0.0, "sgbm": 0.0}
MATCHERS = ("sttr", "sgbm")
RERUN_MODES = ("save", "spawn", "connect", "off")
#: Settings that do not change results: a run may be resumed with other values.
#: (The input's identity is checked through the rectification, so the layout and the
#: calibration's path may differ too.)
_RUN_CONTROL = ("resume", "overwrite", "strict", "end", "prefetch", "progress", "rerun",
                "partial_mesh_every", "device", "layout", "calibration")


# -- settings -----------------------------------------------------------------------------
@dataclass
class ReconstructSettings:
    """Every option of ``endostereo reconstruct`` (CLI flag ``--a-b`` is field ``a_b``).

    Ingest (None: from ``endostereo.yaml``, else detected / the default):
        layout, calibration (file), fps; start, end (exclusive), every; alpha (rectification).
    Matching:
        matcher ("sttr" | "sgbm"), model ("default" | checkpoint file), stride, mode
        ("exact" | "fast"; SGBM ignores stride and mode), device ("auto" | "cpu" | "cuda").
    Filtering and depth:
        occlusion_threshold (drop above), min_confidence (drop below; None: the matcher's
        default, :data:`DEFAULT_MIN_CONFIDENCE`), depth_range_mm (near, far).
    Fusion:
        voxel_size_mm, truncation_mm, mesh_min_weight (None: min(3, frames fused)),
        poses ("static" | "estimate" | a file; None: the manifest's file, else static),
        pose_unit (translation unit of a poses file: mm, cm or m).
    Outputs:
        depth_frame ("rectified" | "raw": also depth_raw/), rerun ("save" | "spawn" |
        "connect[=URL]" | "off"), partial_mesh_every (frames between meshes sent to live sinks).
    Run control:
        resume, overwrite, strict (a corrupt frame is fatal), prefetch (frames decoded ahead),
        progress (show a progress bar).
    """

    layout: str | None = None
    calibration: str | None = None
    fps: float | None = None
    start: int = 0
    end: int | None = None
    every: int = 1
    alpha: float = DEFAULT_ALPHA

    matcher: str = "sttr"
    model: str = "default"
    stride: int = 3
    mode: str = "exact"
    device: str = "auto"

    occlusion_threshold: float = 0.5
    min_confidence: float | None = None
    depth_range_mm: tuple[float, float] = DEFAULT_DEPTH_RANGE_MM

    voxel_size_mm: float = DEFAULT_VOXEL_SIZE_MM
    truncation_mm: float = DEFAULT_TRUNCATION_MM
    mesh_min_weight: float | None = None
    poses: str | None = None
    pose_unit: str = "mm"

    depth_frame: str = "rectified"
    rerun: str = "save"
    partial_mesh_every: int = 30

    resume: bool = False
    overwrite: bool = False
    strict: bool = False
    prefetch: int = 4
    progress: bool = True

    def __post_init__(self) -> None:
        self.depth_range_mm = tuple(float(v) for v in self.depth_range_mm)  # type: ignore[assignment]

    @classmethod
    def load(cls, video_dir: str | Path, **overrides: Any) -> "ReconstructSettings":
        """Defaults, then ``video_dir/endostereo.yaml`` (its ingest keys and ``reconstruct:``
        section), then ``overrides`` (what the user passed)."""
        manifest = Manifest.load(video_dir)
        values: dict[str, Any] = {}
        for key in ("layout", "calibration", "fps", "start", "end", "every", "poses"):
            if getattr(manifest, key) is not None:
                values[key] = getattr(manifest, key)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(manifest.reconstruct) - known)
        if unknown:
            raise InputError(f"{manifest.path}: unknown reconstruct settings {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        values.update(manifest.reconstruct)
        bad = sorted(set(overrides) - known)
        if bad:
            raise TypeError(f"unknown settings {', '.join(bad)}")
        values.update(overrides)
        settings = cls(**values)
        # Paths in the manifest are relative to its folder.
        for key in ("calibration", "poses"):
            value = getattr(settings, key)
            if key not in overrides and key in values and value not in (None, "static", "estimate"):
                setattr(settings, key, str(Path(video_dir) / value))
        return settings

    def validate(self) -> None:
        """Raise InputError for a value no run can use."""
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise InputError(message)

        need(self.matcher in MATCHERS, f"--matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        need(self.mode in ("exact", "fast"), f"--mode must be exact or fast, got {self.mode!r}")
        need(self.stride >= 1, f"--stride must be >= 1, got {self.stride}")
        need(0.0 <= self.occlusion_threshold <= 1.0, f"--occlusion-threshold must lie in [0, 1], got {self.occlusion_threshold}")
        need(self.min_confidence is None or 0.0 <= self.min_confidence <= 1.0,
             f"--min-confidence must lie in [0, 1], got {self.min_confidence}")
        near, far = self.depth_range_mm
        need(0 < near < far, f"--depth-range needs 0 < NEAR < FAR, got {near} {far}")
        need(self.voxel_size_mm > 0, f"--voxel-size must be positive, got {self.voxel_size_mm}")
        need(self.truncation_mm >= self.voxel_size_mm,
             f"--truncation ({self.truncation_mm} mm) must be at least the voxel size ({self.voxel_size_mm} mm)")
        need(self.depth_frame in ("rectified", "raw"), f"--depth-frame must be rectified or raw, got {self.depth_frame!r}")
        need(self.rerun.split("=", 1)[0] in RERUN_MODES, f"--rerun must be save, spawn, connect[=URL] or off, got {self.rerun!r}")
        need(self.prefetch >= 1, f"--prefetch must be >= 1, got {self.prefetch}")
        need(self.partial_mesh_every >= 0, f"--mesh-every must be >= 0, got {self.partial_mesh_every}")
        need(not (self.resume and self.overwrite), "--resume and --overwrite exclude each other")
        FrameRange(self.start, self.end, self.every)

    @property
    def effective_min_confidence(self) -> float:
        return DEFAULT_MIN_CONFIDENCE[self.matcher] if self.min_confidence is None else float(self.min_confidence)

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["depth_range_mm"] = list(self.depth_range_mm)
        return data

    def fingerprint(self) -> dict:
        """The settings that determine results (compared on resume)."""
        data = self.to_dict()
        data["min_confidence"] = self.effective_min_confidence
        return {k: v for k, v in data.items() if k not in _RUN_CONTROL}


# -- opening a recording ------------------------------------------------------------------
@dataclass
class Recording:
    """A VIDEO_DIR opened and checked: frames, calibration, rectification."""

    video_dir: Path
    source: StereoSource
    calibration: StereoCalibration
    rectification: Rectification
    manifest: Manifest


def open_recording(video_dir: str | Path, layout: str | None = None, calibration: str | Path | None = None,
                   fps: float | None = None, alpha: float = DEFAULT_ALPHA, keep_16bit: bool = False) -> Recording:
    """Open ``video_dir`` and its calibration and build the rectification; every check that can
    fail (layout, unreadable video, frame counts, calibration, image size) fails here."""
    video_dir = Path(video_dir)
    manifest = Manifest.load(video_dir)
    source = open_video_dir(video_dir, layout=layout, fps=fps, manifest=manifest, keep_16bit=keep_16bit)
    calib = load_calibration(video_dir, source.image_size, source_name=", ".join(p.name for p in source.files),
                             path=calibration, manifest=manifest)
    return Recording(video_dir, source, calib, Rectification.from_calibration(calib, alpha=alpha), manifest)


def build_matcher(settings: ReconstructSettings, rect: Rectification) -> Matcher:
    """The matcher the settings name; STTR weights are loaded here (fails early when missing)."""
    if settings.matcher == "sgbm":
        return SgbmMatcher.for_depth_range(rect.focal_px, rect.baseline_mm, settings.depth_range_mm,
                                           doffs_px=rect.doffs_px, image_width=rect.image_size[0])
    return SttrMatcher.load(settings.model, stride=settings.stride, mode=settings.mode, device=settings.device)


def make_poses(settings: ReconstructSettings, rect: Rectification, fusion: TsdfFusion, fps: float):
    kind = settings.poses or "static"
    if kind == "static":
        return StaticPoses(rect.raw_from_rect)
    if kind == "estimate":
        return ModelTracker(fusion, rect.K, rect.image_size, settings.depth_range_mm, rect.raw_from_rect)
    return FilePoses(read_poses(kind, settings.pose_unit), rect.raw_from_rect, tolerance_s=0.5 / fps)


# -- the journal --------------------------------------------------------------------------
class Journal:
    """``OUT/frames.jsonl``: one JSON line per finished frame, appended and flushed to disk."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = None

    def read(self) -> dict[int, dict]:
        """Frame index -> its last record; a line cut off by a crash is ignored."""
        records: dict[int, dict] = {}
        if not self.path.is_file():
            return records
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
                records[int(record["index"])] = record
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                continue
        return records

    def append(self, record: dict) -> None:
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("a", encoding="utf-8")
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read_report(out_dir: str | Path) -> dict | None:
    path = Path(out_dir) / REPORT_NAME
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None


def is_complete(out_dir: str | Path) -> bool:
    """Whether ``out_dir`` holds a finished run (report.json ``"status": "complete"``)."""
    report = read_report(out_dir)
    return bool(report) and report.get("status") == "complete"


_OUTPUT_FILES = (REPORT_NAME, JOURNAL_NAME, MESH_NAME, TRAJECTORY_NAME, RECTIFICATION_NAME, RECORDING_NAME)


def _clear_outputs(out: Path) -> None:
    """Remove what a previous run wrote (only endostereo's own names, never other files)."""
    for name in _OUTPUT_FILES:
        (out / name).unlink(missing_ok=True)
    for kind in ("depth", "depth_raw", "confidence", "occlusion"):
        folder = out / kind
        if folder.is_dir():
            for p in folder.iterdir():
                if p.is_file() and p.stem.isdigit() and p.suffix in (".exr", ".png"):
                    p.unlink()


def _previous_run(out: Path, settings: ReconstructSettings, rect: Rectification) -> dict[int, dict]:
    """Records of frames finished by a previous run in ``out`` (resume), after checking that it
    used the same settings; an empty dict for a fresh run."""
    journal = Journal(out / JOURNAL_NAME)
    has_run = (out / REPORT_NAME).is_file() or journal.path.is_file()
    if not has_run:
        return {}
    if settings.overwrite:
        _clear_outputs(out)
        return {}
    if not settings.resume:
        raise InputError(
            f"{out} holds a previous run; pass --resume to continue it or --overwrite to start over "
            "(or choose another --out)"
        )
    report = read_report(out) or {}
    before = report.get("settings_fingerprint")
    if before is not None:
        now = json.loads(json.dumps(settings.fingerprint()))
        changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        if changed:
            detail = ", ".join(f"{k}: {before.get(k)!r} -> {now.get(k)!r}" for k in changed)
            raise InputError(f"cannot resume {out}: settings differ from the previous run ({detail}); "
                             "use the same settings, or --overwrite")
    saved = out / RECTIFICATION_NAME
    if saved.is_file():
        old = yaml.safe_load(saved.read_text(encoding="utf-8")) or {}
        new = rect.to_dict()
        if any(not np.allclose(np.asarray(old.get(k, np.nan), dtype=float), np.asarray(new[k]), atol=1e-9)
               for k in ("P1", "P2", "R1", "R2")):
            raise InputError(f"cannot resume {out}: the calibration or rectification changed since the previous run")
    done = {}
    for index, record in journal.read().items():
        if record.get("status") == "done" and (out / "depth" / f"{frame_name(index)}.exr").is_file():
            done[index] = record
    return done


# -- messages between the threads ---------------------------------------------------------
@dataclass
class _Decoded:
    frame: StereoFrame
    left_rect: np.ndarray
    right_rect: np.ndarray
    timings_s: dict[str, float]
    saved: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # replay: depth, confidence, occlusion
    record: dict | None = None


@dataclass
class _Matched:
    decoded: _Decoded
    match: MatchResult
    keep: np.ndarray
    depth_mm: np.ndarray


@dataclass
class _PartialMesh:
    index: int
    mesh: Mesh


_END = object()


class _Abort(Exception):
    """Another thread failed; this one stops."""


@dataclass
class _Flags:
    halt: threading.Event = field(default_factory=threading.Event)   # stop producing (Ctrl-C, --strict)
    abort: threading.Event = field(default_factory=threading.Event)  # a thread failed: stop now
    errors: list[BaseException] = field(default_factory=list)


def _put(q: queue.Queue, item: Any, flags: _Flags, stop_on_halt: bool = False) -> bool:
    """Put with back-pressure; gives up (False) when the run aborts (or halts, for producers)."""
    while True:
        if flags.abort.is_set() or (stop_on_halt and flags.halt.is_set()):
            return False
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue


def _get(q: queue.Queue, flags: _Flags) -> Any:
    while True:
        if flags.abort.is_set():
            raise _Abort()
        try:
            return q.get(timeout=0.1)
        except queue.Empty:
            continue


def _thread(name: str, target, flags: _Flags) -> threading.Thread:
    def run() -> None:
        try:
            target()
        except _Abort:
            pass
        except BaseException as exc:  # noqa: BLE001 - handed to the calling thread
            flags.errors.append(exc)
            flags.abort.set()

    return threading.Thread(target=run, name=f"endostereo-{name}", daemon=True)


# -- the run ------------------------------------------------------------------------------
class _Run:
    """One reconstruction: holds the stages' state; :meth:`execute` runs the threads."""

    def __init__(self, recording: Recording, out: Path, settings: ReconstructSettings, matcher: Matcher,
                 sinks: list, done: dict[int, dict], wanted: list[int]) -> None:
        self.rec = recording
        self.rect = recording.rectification
        self.out = out
        self.settings = settings
        self.matcher = matcher
        self.done_before = done
        self.wanted = wanted
        self.filter = DepthFilter(settings.occlusion_threshold, settings.effective_min_confidence, settings.depth_range_mm)
        self.fusion = TsdfFusion(FusionSettings(settings.voxel_size_mm, settings.truncation_mm,
                                                settings.depth_range_mm[1], settings.mesh_min_weight), settings.device)
        self.poses = make_poses(settings, self.rect, self.fusion, recording.source.fps)
        resampler = RawDepthResampler(recording.calibration, self.rect) if settings.depth_frame == "raw" else None
        self.files = FilesSink(out, self.rect.raw_from_rect, resampler)
        self.sinks = [self.files, *sinks]
        self.live_sinks = [s for s in sinks if not isinstance(s, ProgressSink)]
        self.journal = Journal(out / JOURNAL_NAME)
        self.flags = _Flags()
        self.world_from_rect: dict[int, np.ndarray] = {}
        self.times_s: dict[int, float] = {}
        self.skipped: dict[int, str] = {}
        self.new_done: list[int] = []
        self.stage_s: dict[str, float] = {}
        self.wait_s = {"match_waiting_for_frames": 0.0, "match_waiting_for_fusion": 0.0}
        self.loop_s = 0.0
        self.error: BaseException | None = None

    # reader thread: decode + rectify ahead of the matcher
    def _read(self, q_in: queue.Queue) -> None:
        frames = self.rec.source.frames(FrameRange(self.settings.start, self.settings.end, self.settings.every))
        try:
            while not self.flags.halt.is_set():
                t0 = time.perf_counter()
                item = next(frames, _END)
                t_decode = time.perf_counter() - t0
                if item is _END:
                    break
                if isinstance(item, StereoFrame):
                    t1 = time.perf_counter()
                    left_rect, right_rect = self.rect.rectify(item.left, item.right)
                    timings = {"decode": t_decode, "rectify": time.perf_counter() - t1}
                    record = self.done_before.get(item.index)
                    saved = self.files.read_frame(item.index) if record is not None else None
                    item = _Decoded(item, left_rect, right_rect, timings, saved, record)
                if not _put(q_in, item, self.flags, stop_on_halt=True):
                    return
        finally:
            frames.close()
            _put(q_in, _END, self.flags)

    # fusion thread: pose + integration
    def _fuse(self, q_fuse: queue.Queue, q_write: queue.Queue) -> None:
        since_mesh = 0
        every = self.settings.partial_mesh_every if self.live_sinks else 0
        while True:
            item = _get(q_fuse, self.flags)
            if item is _END:
                break
            if isinstance(item, SkippedFrame):
                if not _put(q_write, item, self.flags):
                    return
                continue
            result = self._fuse_one(item)
            if not _put(q_write, result, self.flags):
                return
            since_mesh += 0 if result.replayed else 1
            if every and since_mesh >= every:
                since_mesh = 0
                mesh = self.fusion.extract_mesh()
                if mesh is not None and not _put(q_write, _PartialMesh(result.index, mesh), self.flags):
                    return
        _put(q_write, _END, self.flags)

    def _fuse_one(self, item: "_Decoded | _Matched") -> FrameResult:
        t0 = time.perf_counter()
        if isinstance(item, _Decoded):  # replayed from an earlier run
            decoded = item
            depth, confidence, occlusion = decoded.saved
            keep = np.isfinite(depth)
            disparity = np.full(depth.shape, np.nan, np.float32)
            disparity[keep] = self.rect.focal_px * self.rect.baseline_mm / depth[keep] + self.rect.doffs_px
            world_from_rect = np.asarray(decoded.record["world_from_raw"], dtype=np.float64).reshape(4, 4) @ self.rect.raw_from_rect
            self.poses.observe(decoded.frame.index, decoded.frame.time_s, world_from_rect)
            replayed = True
        else:
            decoded = item.decoded
            depth, confidence, occlusion = item.depth_mm, item.match.confidence, item.match.occlusion_prob
            keep, disparity = item.keep, item.match.disparity_px
            world_from_rect = self.poses.locate(decoded.frame.index, decoded.frame.time_s, depth, decoded.left_rect)
            replayed = False
        self.fusion.integrate(depth, decoded.left_rect, self.rect.K, world_from_rect)
        timings = dict(decoded.timings_s)
        timings["fuse"] = time.perf_counter() - t0
        return FrameResult(
            index=decoded.frame.index, time_s=decoded.frame.time_s, left_rect=decoded.left_rect,
            right_rect=decoded.right_rect, disparity_px=disparity, occlusion_prob=occlusion,
            confidence=confidence, keep=keep, depth_mm=depth, K_rect=self.rect.K,
            world_from_rect=world_from_rect, timings_s=timings, replayed=replayed,
        )

    # writer thread: sinks in order, then the journal
    def _write(self, q_write: queue.Queue) -> None:
        while True:
            item = _get(q_write, self.flags)
            if item is _END:
                return
            if isinstance(item, _PartialMesh):
                for sink in self.live_sinks:
                    sink.on_partial_mesh(item.index, item.mesh)
            elif isinstance(item, SkippedFrame):
                self._write_skipped(item)
            else:
                self._write_frame(item)

    def _write_skipped(self, item: SkippedFrame) -> None:
        log.warning("skipping frame %d: %s", item.index, item.reason)
        self.skipped[item.index] = item.reason
        for sink in self.sinks:
            hook = getattr(sink, "on_skipped", None)
            if hook is not None:
                hook(item.index, item.reason)
        self.journal.append({"index": item.index, "time_s": item.time_s, "status": "skipped", "reason": item.reason})

    def _write_frame(self, result: FrameResult) -> None:
        t0 = time.perf_counter()
        self.files.on_frame(result)
        t1 = time.perf_counter()
        for sink in self.sinks[1:]:
            sink.on_frame(result)
        t2 = time.perf_counter()
        self.world_from_rect[result.index] = result.world_from_rect
        self.times_s[result.index] = result.time_s
        if result.replayed:
            return
        result.timings_s["write"] = t1 - t0
        result.timings_s["sinks"] = t2 - t1
        for stage, seconds in result.timings_s.items():
            self.stage_s[stage] = self.stage_s.get(stage, 0.0) + seconds
        world_from_raw = result.world_from_rect @ np.linalg.inv(self.rect.raw_from_rect)
        record = {"index": result.index, "time_s": result.time_s, "status": "done",
                  "kept_fraction": round(result.kept_fraction, 6),
                  "world_from_raw": [float(v) for v in world_from_raw.ravel()],
                  "timings_s": {k: round(v, 6) for k, v in result.timings_s.items()}}
        fitness = getattr(self.poses, "fitness", {}).get(result.index)
        if fitness is not None:
            record["tracking_fitness"] = round(fitness, 4)
        self.journal.append(record)
        self.new_done.append(result.index)

    # calling thread: the matcher
    def _match(self, q_in: queue.Queue, q_fuse: queue.Queue) -> None:
        while True:
            t0 = time.perf_counter()
            item = _get(q_in, self.flags)
            self.wait_s["match_waiting_for_frames"] += time.perf_counter() - t0
            if item is _END:
                break
            if isinstance(item, SkippedFrame) and self.settings.strict:
                raise InputError(f"{item.reason} (--strict: a corrupt frame is fatal; frames before it are kept)")
            if isinstance(item, _Decoded) and item.record is None:
                t1 = time.perf_counter()
                match = self.matcher.match(item.left_rect, item.right_rect)
                t2 = time.perf_counter()
                keep, depth = self.filter.apply(match, self.rect, self.rect.valid_left)
                item.timings_s["match"] = t2 - t1
                item.timings_s["filter"] = time.perf_counter() - t2
                item = _Matched(item, match, keep, depth)
            t3 = time.perf_counter()
            if not _put(q_fuse, item, self.flags):
                raise _Abort()
            self.wait_s["match_waiting_for_fusion"] += time.perf_counter() - t3

    def execute(self) -> str:
        """Run the threads; returns the status ("complete" | "interrupted" | "failed") and
        re-raises what stopped the run after the stages have drained."""
        depth = self.settings.prefetch
        q_in, q_fuse, q_write = queue.Queue(depth), queue.Queue(depth), queue.Queue(depth)
        threads = [
            _thread("reader", lambda: self._read(q_in), self.flags),
            _thread("fusion", lambda: self._fuse(q_fuse, q_write), self.flags),
            _thread("writer", lambda: self._write(q_write), self.flags),
        ]
        for t in threads:
            t.start()
        start = time.perf_counter()
        raised: BaseException | None = None
        try:
            self._match(q_in, q_fuse)
        except _Abort:
            pass
        except BaseException as exc:  # noqa: BLE001 - KeyboardInterrupt included: drain, then re-raise
            raised = exc
            self.flags.halt.set()
        finally:
            # Frames already matched still get fused and written; the reader stops producing.
            self.flags.halt.set()
            _put(q_fuse, _END, self.flags)
            try:
                for t in threads:
                    while t.is_alive():
                        t.join(timeout=0.2)
            except KeyboardInterrupt:  # a second Ctrl-C: stop now, files are atomic
                self.flags.abort.set()
                raised = raised or KeyboardInterrupt()
            self.loop_s = time.perf_counter() - start
            self.journal.close()
        error = raised or (self.flags.errors[0] if self.flags.errors else None)
        self.error = error
        if error is None:
            return "complete"
        return "interrupted" if isinstance(error, KeyboardInterrupt) else "failed"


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


def _stage_report(run: _Run) -> dict:
    n = max(1, len(run.new_done))
    stages = {k: {"total_s": round(v, 4), "per_frame_ms": round(1000 * v / n, 2)} for k, v in sorted(run.stage_s.items())}
    match_s = run.stage_s.get("match", 0.0)
    per_thread = {
        "reader": run.stage_s.get("decode", 0.0) + run.stage_s.get("rectify", 0.0),
        "matcher": match_s + run.stage_s.get("filter", 0.0),
        "fusion": run.stage_s.get("fuse", 0.0),
        "writer": run.stage_s.get("write", 0.0) + run.stage_s.get("sinks", 0.0),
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
                settings: ReconstructSettings | None = None, sinks: Iterable | None = None) -> RunSummary:
    """Reconstruct one recording: per-frame depth maps, a fused mesh, report.json (see
    docs/reconstruct.md for every output).

    Args:
        video_dir: the VIDEO_DIR.
        out_dir: where outputs go (default ``video_dir/endostereo``).
        settings: the options (default: :meth:`ReconstructSettings.load` of ``video_dir``).
        sinks: extra sinks (beside files, the progress bar and Rerun, which the settings choose).
    Returns:
        The summary; ``summary.report["status"]`` is "complete" after a full run.
    Raises:
        InputError, CalibrationError: bad input (before any frame is processed); InputError for
        a corrupt frame with ``strict``; KeyboardInterrupt or any sink's error after the run has
        written all it could (report.json then says "interrupted" / "failed").
    """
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
    done = {i: r for i, r in _previous_run(out, settings, rect).items() if i in set(wanted)}
    matcher = build_matcher(settings, rect)

    out.mkdir(parents=True, exist_ok=True)
    rect.save(out / RECTIFICATION_NAME)
    extra = list(sinks or [])
    rerun = _rerun_sink(settings, out)
    progress = ProgressSink(disable=not settings.progress)
    run = _Run(recording, out, settings, matcher, [*extra, *([rerun] if rerun else []), progress], done, wanted)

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
        "matcher": matcher.describe() if hasattr(matcher, "describe") else {"name": matcher.name},
        "fusion": {"device": str(run.fusion.device), "voxel_size_mm": settings.voxel_size_mm,
                   "truncation_mm": settings.truncation_mm, "poses": run.poses.kind},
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
                 "min_weight": run.fusion.min_weight(), "frame": "first processed frame's raw left camera, mm"},
        "outputs": {"depth": "depth/NNNNNN.exr", "confidence": "confidence/NNNNNN.exr",
                    "occlusion": "occlusion/NNNNNN.png", "mesh": MESH_NAME, "trajectory": TRAJECTORY_NAME,
                    "rectification": RECTIFICATION_NAME, "journal": JOURNAL_NAME,
                    **({"depth_raw": "depth_raw/NNNNNN.exr"} if settings.depth_frame == "raw" else {}),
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
    from tqdm import tqdm

    from endostereo.io.images import write_rgb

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
