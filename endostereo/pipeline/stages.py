"""The stages of one reconstruction on their threads (see :mod:`endostereo.pipeline`): reader
(decode + rectify), matcher (the calling thread), fusion (pose + TSDF), writer (files, journal,
progress) and one thread per further sink."""
from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endostereo.calibration.rectify import Rectification
from endostereo.depth import RawDepthResampler
from endostereo.errors import InputError
from endostereo.instruments import InstrumentMasks, grow
from endostereo.instruments.dropout import MaskDropouts, masked_share
from endostereo.fusion import FadingTsdfFusion, FilePoses, ModelTracker, StaticPoses, TsdfFusion, VolumeSettings
from endostereo.io.frames import SkippedFrame, StereoFrame
from endostereo.io.poses import read_poses
from endostereo.matching import Matcher, MatchResult
from endostereo.matching.consensus import rule_shares
from endostereo.pipeline.journal import JOURNAL_NAME, Journal
from endostereo.pipeline.recording import Recording
from endostereo.pipeline.settings import ReconstructSettings
from endostereo.pipeline.threads import END, Abort, Flags, SinkWorker, get, make_thread, put
from endostereo.results import FrameResult, Mesh
from endostereo.sinks.files import FilesSink
from endostereo.sinks.progress import ProgressSink

log = logging.getLogger("endostereo.pipeline")


def make_poses(settings: ReconstructSettings, recording: Recording, fusion: TsdfFusion,
               watch_motion: bool = False) -> StaticPoses | FilePoses | ModelTracker:
    """The pose source the settings name (``static``, ``estimate``, ``dataset`` or a poses file;
    ``auto`` is resolved before, by :func:`endostereo.pipeline.recording.resolve_poses`).
    ``watch_motion``: a static source warns when the camera is seen to move."""
    kind, rect, fps = settings.fusion.poses, recording.rectification, recording.source.fps
    if kind == "dataset":
        return FilePoses(recording.dataset.poses, rect.raw_from_rect, tolerance_s=0.5 / fps, kind="dataset")
    if kind == "static":
        return StaticPoses(rect.raw_from_rect, watch=watch_motion)
    if kind == "estimate":
        return ModelTracker(fusion, rect.K, rect.image_size, settings.filtering.depth_range_for(rect), rect.raw_from_rect)
    return FilePoses(read_poses(kind, settings.fusion.pose_unit), rect.raw_from_rect, tolerance_s=0.5 / fps)


@dataclass
class _Decoded:
    """Reader -> matcher: a rectified frame to match."""

    frame: StereoFrame
    left_rect: np.ndarray
    right_rect: np.ndarray
    timings_s: dict[str, float]
    instrument: np.ndarray | None = None  # H x W bool, rectified left view
    exclude: np.ndarray | None = None  # the instrument grown by the margin: what the filter drops


@dataclass
class _Matched:
    """Matcher -> fusion: the match, what the filter kept, depth in mm (NaN where dropped).

    A frame an earlier run finished comes from the reader already matched (its saved maps, the
    pose its journal line recorded: ``world_from_rect``), so every later stage treats both alike.
    """

    decoded: _Decoded
    match: MatchResult
    keep: np.ndarray
    depth_mm: np.ndarray
    world_from_rect: np.ndarray | None = None  # known pose (replayed), else located by fusion
    replayed: bool = False


@dataclass
class _PartialMesh:
    """Fusion -> live sinks: the mesh so far, after frame ``index``."""

    index: int
    mesh: Mesh


@dataclass
class _Keyframe:
    """Fusion -> writer (dynamic scenes): the surface at keyframe ``index``; mesh None when a
    replayed keyframe's file from the earlier run is kept and no live sink wants it."""

    index: int
    time_s: float
    mesh: Mesh | None
    replayed: bool


class Run:
    """One reconstruction: holds the stages' state; :meth:`execute` runs the threads."""

    def __init__(self, recording: Recording, out: Path, settings: ReconstructSettings, matcher: Matcher,
                 sinks: list, done: dict[int, dict], wanted: list[int],
                 instruments: InstrumentMasks | None = None, watch_motion: bool = False) -> None:
        self.rec = recording
        self.instruments = instruments
        self.dropouts = MaskDropouts()
        self.rect = recording.rectification
        self.out = out
        self.settings = settings
        self.matcher = matcher
        self.done_before = done
        self.wanted = wanted
        self.filter = settings.filtering.depth_filter(settings.matching.matcher, self.rect)
        fu, device = settings.fusion, settings.run.device
        volume = VolumeSettings(fu.voxel_size_mm, fu.truncation_mm, self.filter.depth_range_mm[1], fu.mesh_min_weight)
        self.fusion = FadingTsdfFusion(volume, fu.memory_s, device) if fu.scene == "dynamic" else TsdfFusion(volume, device)
        self.position = {index: p for p, index in enumerate(wanted)}  # keyframes count selected frames
        self.keyframes: list[int] = []
        self.poses = make_poses(settings, recording, self.fusion, watch_motion)
        resampler = RawDepthResampler(recording.calibration, self.rect) if settings.outputs.depth_frame == "raw" else None
        self.files = FilesSink(out, self.rect.raw_from_rect, resampler)
        self.sinks = [self.files, *sinks]
        # The files sink and the progress bar run on the writer thread; every other sink (Rerun,
        # a caller's) gets a thread and queue of its own, so a slow one delays nothing else.
        self.inline_sinks = [s for s in sinks if isinstance(s, ProgressSink)]
        self.live_sinks = [s for s in sinks if not isinstance(s, ProgressSink)]
        self.sink_workers = [SinkWorker(s, i, settings.run.prefetch) for i, s in enumerate(self.live_sinks)]
        self.journal = Journal(out / JOURNAL_NAME)
        self.flags = Flags()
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
        frames = self._frames()
        try:
            while not self.flags.halt.is_set():
                item = next(frames, END)
                if item is END:
                    break
                if not put(q_in, item, self.flags, stop_on_halt=True):
                    return
        finally:
            frames.close()
            put(q_in, END, self.flags, stop_on_halt=True)  # halted: the matcher no longer reads

    def _frames(self):
        """The source of the run: each selected frame decoded and rectified, with its instrument
        mask, to be matched (:class:`_Decoded`); a frame an earlier run finished is replayed from
        its saved maps instead, already matched (:class:`_Matched`); a frame that cannot be
        decoded as :class:`SkippedFrame`."""
        frames = self.rec.source.frames(self.settings.ingest.frames)
        try:
            while True:
                t0 = time.perf_counter()
                item = next(frames, END)
                t_decode = time.perf_counter() - t0
                if item is END:
                    return
                if isinstance(item, SkippedFrame):
                    yield item
                    continue
                t1 = time.perf_counter()
                left_rect, right_rect = self.rect.rectify(item.left, item.right)
                timings = {"decode": t_decode, "rectify": time.perf_counter() - t1}
                record = self.done_before.get(item.index)
                if record is not None:
                    yield self._replayed(_Decoded(item, left_rect, right_rect, timings), record)
                    continue
                decoded = _Decoded(item, left_rect, right_rect, timings)
                if self.instruments is not None:
                    # On the reader thread, ahead of the matcher, as rectification is.
                    t2 = time.perf_counter()
                    decoded.instrument = self.instruments.rectified(item.index, left_rect)
                    decoded.exclude = grow(decoded.instrument, self.settings.instruments.instrument_margin_px)
                    timings["instruments"] = time.perf_counter() - t2
                yield decoded
        finally:
            frames.close()

    def _replayed(self, decoded: _Decoded, record: dict) -> _Matched:
        """A frame an earlier run finished, from its saved depth, confidence, occlusion and
        instrument mask and the pose its journal line recorded."""
        depth, confidence, occlusion = self.files.read_frame(decoded.frame.index)
        if self.instruments is not None:
            decoded.instrument = self.files.read_instrument(decoded.frame.index)
        match = MatchResult(self.rect.disparity_from_depth(depth), occlusion, confidence)
        world_from_raw = np.asarray(record["world_from_raw"], dtype=np.float64).reshape(4, 4)
        return _Matched(decoded, match, np.isfinite(depth), depth, world_from_raw @ self.rect.raw_from_rect,
                        replayed=True)

    # fusion thread: pose + integration
    def _fuse(self, q_fuse: queue.Queue, q_write: queue.Queue) -> None:
        since_mesh = 0
        # Dynamic scenes send their keyframe meshes instead of partial ones.
        every = self.settings.outputs.partial_mesh_every if self.live_sinks and self.settings.fusion.scene == "static" else 0
        while True:
            item = get(q_fuse, self.flags)
            if item is END:
                break
            if isinstance(item, SkippedFrame):
                if not put(q_write, item, self.flags):
                    return
                continue
            result = self._fuse_one(item)
            keyframe = self._keyframe(result)
            if not put(q_write, result, self.flags) or (keyframe is not None and not put(q_write, keyframe, self.flags)):
                return
            since_mesh += 0 if result.replayed else 1
            if every and since_mesh >= every:
                since_mesh = 0
                mesh = self.fusion.extract_mesh()
                if mesh is not None and not put(q_write, _PartialMesh(result.index, mesh), self.flags):
                    return
        put(q_write, END, self.flags)

    def _keyframe(self, result: FrameResult) -> _Keyframe | None:
        """Dynamic scenes, every ``keyframe_every``-th selected frame: the surface now, then the
        faded blocks freed. Replayed keyframes are extracted again for the live sinks (the model
        is rebuilt as it was, so the recording gets every keyframe); their files are kept."""
        if self.settings.fusion.scene != "dynamic" or \
                (self.position.get(result.index, 0) + 1) % self.settings.fusion.keyframe_every:
            return None
        t0 = time.perf_counter()
        mesh = None
        if not (result.replayed and not self.live_sinks and self.files.keyframe_path(result.index).is_file()):
            mesh = self.fusion.extract_mesh()
            if mesh is None:
                return None
        self.fusion.free_faded_blocks()
        result.timings_s["keyframe"] = time.perf_counter() - t0
        return _Keyframe(result.index, result.time_s, mesh, result.replayed)

    def _fuse_one(self, item: _Matched) -> FrameResult:
        t0 = time.perf_counter()
        decoded, match = item.decoded, item.match
        frame = decoded.frame
        if item.world_from_rect is not None:  # known (replayed): the tracker still sees it
            world_from_rect = item.world_from_rect
            self.poses.observe(frame.index, frame.time_s, world_from_rect)
        else:
            world_from_rect = self.poses.locate(frame.index, frame.time_s, item.depth_mm, decoded.left_rect)
        if isinstance(self.poses, StaticPoses):
            self.poses.see(frame.index, decoded.left_rect, item.depth_mm)
        self.fusion.integrate(item.depth_mm, decoded.left_rect, self.rect.K, world_from_rect, frame.time_s)
        timings = dict(decoded.timings_s)
        timings["fuse"] = time.perf_counter() - t0
        return FrameResult(
            index=frame.index, time_s=frame.time_s, left_rect=decoded.left_rect, right_rect=decoded.right_rect,
            disparity_px=match.disparity_px, occlusion_prob=match.occlusion_prob, confidence=match.confidence,
            keep=item.keep, depth_mm=item.depth_mm, K_rect=self.rect.K, world_from_rect=world_from_rect,
            timings_s=timings, replayed=item.replayed, instrument=decoded.instrument,
            sttr_offset_px=match.sttr_offset_px, rule=match.rule,
        )

    # writer thread: files, journal, progress; then hand the frame to the other sinks
    def _write(self, q_write: queue.Queue) -> None:
        try:
            while True:
                item = get(q_write, self.flags)
                if item is END:
                    return
                if isinstance(item, _PartialMesh):
                    self._forward("on_partial_mesh", item.index, item.mesh)
                elif isinstance(item, _Keyframe):
                    self._write_keyframe(item)
                elif isinstance(item, SkippedFrame):
                    self._write_skipped(item)
                else:
                    self._write_frame(item)
        finally:
            for worker in self.sink_workers:
                put(worker.queue, END, self.flags)

    def _forward(self, method: str, *args) -> None:
        for worker in self.sink_workers:
            if not put(worker.queue, (method, args), self.flags):
                raise Abort()

    def _write_keyframe(self, item: _Keyframe) -> None:
        if item.mesh is not None:
            if not (item.replayed and self.files.keyframe_path(item.index).is_file()):
                self.files.on_keyframe_mesh(item.index, item.time_s, item.mesh)
            for worker in self.sink_workers:
                if hasattr(worker.sink, "on_keyframe_mesh") and not put(
                        worker.queue, ("on_keyframe_mesh", (item.index, item.time_s, item.mesh)), self.flags):
                    raise Abort()
        self.keyframes.append(item.index)

    def _write_skipped(self, item: SkippedFrame) -> None:
        log.warning("skipping frame %d: %s", item.index, item.reason)
        self.skipped[item.index] = item.reason
        self.journal.append({"index": item.index, "time_s": item.time_s, "status": "skipped", "reason": item.reason})
        for sink in self.inline_sinks:
            sink.on_skipped(item.index, item.reason)
        if any(hasattr(w.sink, "on_skipped") for w in self.sink_workers):
            self._forward("on_skipped", item.index, item.reason)

    def _write_frame(self, result: FrameResult) -> None:
        t0 = time.perf_counter()
        if result.instrument is not None and self.dropouts.see(
                result.index, masked_share(result.instrument, self.rect.valid_left)):
            log.warning("frame %d: the instrument masks dropped to nothing after frames that showed instruments: the "
                        "segmenter may have lost them, and they are then fused as tissue; check the frame, or give "
                        "masks of your own with --instrument-masks DIR", result.index)
        self.files.on_frame(result)
        self.world_from_rect[result.index] = result.world_from_rect
        self.times_s[result.index] = result.time_s
        if not result.replayed:
            result.timings_s["write"] = time.perf_counter() - t0
            for stage, seconds in result.timings_s.items():
                self.stage_s[stage] = self.stage_s.get(stage, 0.0) + seconds
            self.journal.append(self._record(result))
            self.new_done.append(result.index)
        for sink in self.inline_sinks:
            sink.on_frame(result)
        self._forward("on_frame", result)

    def _record(self, result: FrameResult) -> dict:
        """The journal line of a finished frame (what --resume needs: its pose)."""
        world_from_raw = result.world_from_rect @ np.linalg.inv(self.rect.raw_from_rect)
        record = {"index": result.index, "time_s": result.time_s, "status": "done",
                  "kept_fraction": round(result.kept_fraction, 6),
                  "world_from_raw": [float(v) for v in world_from_raw.ravel()],
                  "timings_s": {k: round(v, 6) for k, v in result.timings_s.items()}}
        fitness = getattr(self.poses, "fitness", {}).get(result.index)
        if fitness is not None:
            record["tracking_fitness"] = round(fitness, 4)
        if result.index in self.dropouts.shares:
            record["instrument_share"] = round(self.dropouts.shares[result.index], 6)
        if result.sttr_offset_px is not None:
            record["sttr_offset_px"] = round(result.sttr_offset_px, 4)
        if result.rule is not None:
            shares = {k: round(v, 4) for k, v in rule_shares(result.rule).items()}
            record["consensus_rules"] = {k: v for k, v in shares.items() if v > 0}
        return record

    # calling thread: the matcher
    def _match(self, q_in: queue.Queue, q_fuse: queue.Queue) -> None:
        while True:
            t0 = time.perf_counter()
            item = get(q_in, self.flags)
            self.wait_s["match_waiting_for_frames"] += time.perf_counter() - t0
            if item is END:
                break
            if isinstance(item, SkippedFrame) and self.settings.run.strict:
                raise InputError(f"{item.reason} (--strict: a corrupt frame is fatal; frames before it are kept)")
            if isinstance(item, _Decoded):  # replayed frames arrive matched
                item = self._match_one(item)
            t3 = time.perf_counter()
            if not put(q_fuse, item, self.flags):
                raise Abort()
            self.wait_s["match_waiting_for_fusion"] += time.perf_counter() - t3

    def _match_one(self, item: _Decoded) -> _Matched:
        t1 = time.perf_counter()
        match = self.matcher.match(item.left_rect, item.right_rect)
        t2 = time.perf_counter()
        keep, depth = self.filter.apply(match, self.rect, self.rect.valid_left, item.exclude)
        item.timings_s["match"] = t2 - t1
        item.timings_s["filter"] = time.perf_counter() - t2
        return _Matched(item, match, keep, depth)

    def execute(self) -> str:
        """Run the threads; returns the status ("complete" | "interrupted" | "failed") and
        re-raises what stopped the run after the stages have drained."""
        depth = self.settings.run.prefetch
        q_in, q_fuse, q_write = queue.Queue(depth), queue.Queue(depth), queue.Queue(depth)
        threads = [
            make_thread("reader", lambda: self._read(q_in), self.flags),
            make_thread("fusion", lambda: self._fuse(q_fuse, q_write), self.flags),
            make_thread("writer", lambda: self._write(q_write), self.flags),
            *(make_thread(f"sink-{w.number}", lambda w=w: w.run(self.flags), self.flags) for w in self.sink_workers),
        ]
        for t in threads:
            t.start()
        start = time.perf_counter()
        raised: BaseException | None = None
        try:
            self._match(q_in, q_fuse)
        except Abort:
            pass
        except BaseException as exc:  # noqa: BLE001 - KeyboardInterrupt included: drain, then re-raise
            raised = exc
            self.flags.halt.set()
        finally:
            # Frames already matched still get fused and written; the reader stops producing.
            self.flags.halt.set()
            put(q_fuse, END, self.flags)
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
