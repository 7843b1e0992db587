"""``RerunSink``: streams a reconstruction into a recording, a spawned viewer or a running one."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np
import rerun as rr

from endostereo.errors import InputError
from endostereo.matching.consensus import RULES
from endostereo.results import FrameResult, Mesh, RunSummary
from endostereo.review import has_display
from endostereo.sinks.rerun.encode import (
    JPEG_QUALITY, MAX_IMAGE_PIXELS, MAX_POINTS, MAX_TRAJECTORY_VERTICES, colorize, depth_image,
    depth_scale_mm, disparity_scale_px, downsample, even_subsample, jpeg, json_text,
    kept_points_world, mesh3d, review_factor, scaled_K, unit_image,
)
from endostereo.sinks.rerun.layout import (
    APPLICATION_ID, CAMERA, HINTS, LEFT, MESH, PARTIAL_MESH, POINTS, RIGHT, RUN, STATS, TRAJECTORY,
    WORLD, blueprint,
)

RerunMode = Literal["save", "spawn", "connect", "off"]
MODES: tuple[str, ...] = ("save", "spawn", "connect", "off")

DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_SPAWN_PORT = 9876

_DROPPED_COLOR = (255, 30, 30, 255)
_INSTRUMENT_COLOR = (40, 120, 255, 255)
#: Colours of the consensus's rules (``world/camera/left/rule``): trusted ones in cool and green
#: hues, the untrusted ones red and magenta, "none" not drawn.
_RULE_COLORS = {"none": (0, 0, 0, 0), "agree": (60, 200, 90, 255), "sgbm": (240, 200, 40, 255),
                "conflict": (230, 40, 40, 255), "sttr": (40, 180, 230, 255), "sttr_rough": (200, 60, 200, 255),
                "sttr_near_conflict": (150, 110, 240, 255)}
_TRAJECTORY_COLOR = (255, 200, 0)
_PARTIAL_MESH_COLOR = (120, 170, 255)


class RerunSink:
    """Streams a run to Rerun: ``save`` to a file, ``spawn`` a native viewer, ``connect`` to one, or ``off``.

    Args:
        mode: "save" (write ``path``), "spawn" (start a viewer and stream to it; also writes
            ``path`` when given), "connect" (stream to the viewer or server at ``url``, default
            ``rerun+http://127.0.0.1:9876/proxy``; also writes ``path`` when given) or "off".
        path: the ``.rrd`` file; required for "save".
        url: gRPC URL for "connect".
        max_points: points of each frame's cloud at most.
        max_image_pixels: 2-D layers (images and maps) larger than this are downsampled by an
            integer factor for the recording; the point cloud always uses the full-resolution depth.
        jpeg_quality: JPEG quality of the left and right images.

    ``on_start(meta)`` reads:
        image_size: (w, h) of the rectified images, px (required).
        K_rect: 3 x 3 rectified left intrinsics, px (required).
        fps: frame rate, or None; the ``time`` timeline is only logged when it is known.
        settings: dict of the run's settings, shown in the review.
        baseline_mm (optional): rectified baseline; places the right camera in the 3-D scene.
        depth_range_mm (optional): (near, far) the run accepts; bounds the depth colours.
        max_disparity_px (optional): the largest disparity searched; bounds the disparity colours.
        name (optional): the recording's name (default: the parent folder of ``path``).

    Colour scales are fixed for the whole run (colours compare across frames) and taken from the
    first frame's values (see :func:`disparity_scale_px`, :func:`depth_scale_mm`), within those bounds.

    Raises:
        InputError: an unknown mode, "save" without a path, or "spawn" without a display.
    """

    def __init__(self, mode: RerunMode, path: str | Path | None = None, url: str | None = None, *,
                 max_points: int = MAX_POINTS, max_image_pixels: int = MAX_IMAGE_PIXELS,
                 jpeg_quality: int = JPEG_QUALITY) -> None:
        if mode not in MODES:
            raise InputError(f"unknown Rerun mode {mode!r}; choose one of {', '.join(MODES)}")
        if mode == "save" and path is None:
            raise InputError("Rerun mode 'save' needs the path of the .rrd file to write")
        if mode == "spawn" and not has_display():
            raise InputError(
                "--rerun spawn needs a display to open the viewer; none was found (DISPLAY and "
                "WAYLAND_DISPLAY are unset). Use --rerun save (the default) and view the recording "
                "with 'endostereo review OUT --web'."
            )
        self.mode = mode
        self.path = None if path is None else Path(path)
        self.url = url
        self.max_points = int(max_points)
        self.max_image_pixels = int(max_image_pixels)
        self.jpeg_quality = int(jpeg_quality)
        self._rec: rr.RecordingStream | None = None
        self._factor = 1
        self._fps: float | None = None
        self._baseline_mm: float | None = None
        self._depth_bounds_mm: tuple[float, float] | None = None
        self._disparity_bound_px: float | None = None
        self._depth_range_mm: tuple[float, float] | None = None
        self._disparity_max_px = 64.0
        self._logged_K: np.ndarray | None = None
        self._centres: list[np.ndarray] = []
        self._last_index: int | None = None
        self._last_time_s = 0.0
        self._dynamic = False

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    # -- Sink protocol ----------------------------------------------------------------------
    def on_start(self, meta: dict) -> None:
        if not self.enabled:
            return
        self._factor = review_factor(tuple(meta["image_size"]), self.max_image_pixels)
        self._fps = None if meta.get("fps") is None else float(meta["fps"])
        self._baseline_mm = None if meta.get("baseline_mm") is None else float(meta["baseline_mm"])
        rng = meta.get("depth_range_mm")
        self._depth_bounds_mm = None if rng is None else (float(rng[0]), float(rng[1]))
        self._disparity_bound_px = None if meta.get("max_disparity_px") is None else float(meta["max_disparity_px"])
        # A dynamic scene's mesh changes with time: keyframe meshes on the timeline, not one static mesh.
        self._dynamic = (meta.get("settings") or {}).get("fusion", {}).get("scene") == "dynamic"
        self._rec = self._open_stream()
        name = meta.get("name") or (self.path.parent.name if self.path is not None else None)
        if name:
            self._rec.send_recording_name(str(name))
        self._log_static(meta)

    def on_frame(self, result: FrameResult) -> None:
        if self._rec is None:
            return
        rec = self._rec
        if self._last_index is None:
            self._send_layout(result)
        self._set_time(result.index, result.time_s)
        self._log_cameras(result)
        self._log_images(result)
        points, colors = kept_points_world(result, self.max_points)
        rec.log(POINTS, rr.Points3D(points, colors=colors, radii=rr.Radius.ui_points(1.5)))
        self._centres.append(np.asarray(result.world_from_rect, dtype=np.float64)[:3, 3])
        strip = even_subsample(np.asarray(self._centres, dtype=np.float32), MAX_TRAJECTORY_VERTICES)
        rec.log(TRAJECTORY, rr.LineStrips3D([strip], colors=[_TRAJECTORY_COLOR], radii=rr.Radius.ui_points(2.0)))
        for stage, seconds in result.timings_s.items():
            rec.log(f"{STATS}/seconds/{rr.escape_entity_path_part(stage)}", rr.Scalars(float(seconds)))
        rec.log(f"{STATS}/kept_fraction", rr.Scalars(result.kept_fraction))
        self._last_index = result.index
        self._last_time_s = float(result.time_s)

    def on_partial_mesh(self, index: int, mesh: Mesh) -> None:
        if self._rec is None:
            return
        self._rec.set_time("frame", sequence=int(index))
        self._rec.log(PARTIAL_MESH, mesh3d(mesh, _PARTIAL_MESH_COLOR))

    def on_keyframe_mesh(self, index: int, time_s: float, mesh: Mesh) -> None:
        """A dynamic scene's surface at a keyframe: the fused mesh entity at that frame's time."""
        if self._rec is None:
            return
        self._set_time(index, time_s)
        self._rec.log(MESH, mesh3d(mesh))

    def on_skipped(self, index: int, reason: str) -> None:
        """A frame the pipeline could not process: a warning on the timeline at that frame."""
        if self._rec is None:
            return
        self._rec.set_time("frame", sequence=int(index))
        self._rec.log(f"{RUN}/skipped", rr.TextLog(f"frame {index} skipped: {reason}", level=rr.TextLogLevel.WARN))

    def on_finish(self, summary: RunSummary) -> None:
        if self._rec is None:
            return
        if summary.mesh is not None and len(summary.mesh.vertices):
            if self._dynamic and self._last_index is not None:
                # The model at the last frame, after the last keyframe's (static data would hide those).
                self._set_time(self._last_index, self._last_time_s)
                self._rec.log(MESH, mesh3d(summary.mesh))
            else:
                # Static: the fused surface is the reference every frame's points are judged against.
                self._rec.log(MESH, mesh3d(summary.mesh), static=True)
        self._rec.log(f"{RUN}/report", json_text(summary.report), static=True)
        self.close()

    def close(self) -> None:
        """Flush everything and close the file or connection (idempotent)."""
        if self._rec is None:
            return
        self._rec.flush()
        self._rec.disconnect()
        self._rec = None

    # -- internals ---------------------------------------------------------------------------
    def _open_stream(self) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID)
        # Wall-clock log times say nothing about the video and make the viewer report "latency".
        rec.set_log_time_enabled(False)
        sinks: list = []
        if self.mode == "spawn":
            rec.spawn(port=DEFAULT_SPAWN_PORT, connect=False)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{DEFAULT_SPAWN_PORT}/proxy"))
        elif self.mode == "connect":
            sinks.append(rr.GrpcSink(self.url or DEFAULT_GRPC_URL))
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        rec.set_sinks(*sinks)
        return rec

    def _send_layout(self, first: FrameResult) -> None:
        """The layout is sent with the first frame: its scene depth places the 3-D eye."""
        depth = first.depth_mm[np.isfinite(first.depth_mm)]
        self._disparity_max_px = disparity_scale_px(first.disparity_px)
        if self._disparity_bound_px is not None:
            self._disparity_max_px = min(self._disparity_max_px, float(math.ceil(self._disparity_bound_px)))
        self._depth_range_mm = depth_scale_mm(first.depth_mm, self._depth_bounds_mm)
        hints = {"review_factor": self._factor, "disparity_max_px": self._disparity_max_px}
        if self._depth_range_mm is not None:
            hints["depth_near_mm"], hints["depth_far_mm"] = self._depth_range_mm
        if depth.size:
            hints["scene_depth_mm"] = float(np.median(depth))
        # Stored with the recording so review apps can lay out the same views and scales.
        self._rec.send_property(HINTS, rr.AnyValues(**hints))
        self._rec.send_blueprint(blueprint(scene_depth_mm=hints.get("scene_depth_mm"),
                                           disparity_max_px=self._disparity_max_px))

    def _log_static(self, meta: dict) -> None:
        rec = self._rec
        rec.log(WORLD, rr.ViewCoordinates.RDF, static=True)
        rec.log(f"{LEFT}/dropped", rr.AnnotationContext([(0, "kept", (0, 0, 0, 0)), (1, "dropped", _DROPPED_COLOR)]),
                static=True)
        rec.log(f"{LEFT}/instrument", rr.AnnotationContext([(0, "tissue", (0, 0, 0, 0)),
                                                           (1, "instrument", _INSTRUMENT_COLOR)]), static=True)
        rec.log(f"{LEFT}/rule", rr.AnnotationContext([(k, name, _RULE_COLORS[name]) for k, name in enumerate(RULES)]),
                static=True)
        if self._baseline_mm is not None:
            # The rectified right camera sits at +baseline along the rectified left x axis.
            rec.log(RIGHT, rr.Transform3D(translation=[self._baseline_mm, 0.0, 0.0]), static=True)
        rec.log(f"{RUN}/settings", json_text(dict(meta.get("settings") or {})), static=True)

    def _set_time(self, index: int, time_s: float) -> None:
        self._rec.set_time("frame", sequence=int(index))
        if self._fps is not None:
            self._rec.set_time("time", duration=float(time_s))

    def _log_cameras(self, result: FrameResult) -> None:
        rec = self._rec
        T = np.asarray(result.world_from_rect, dtype=np.float64)
        rec.log(CAMERA, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        K = np.asarray(result.K_rect, dtype=np.float64)
        if self._logged_K is not None and np.array_equal(K, self._logged_K):
            return
        h, w = result.keep.shape
        resolution = [w // self._factor, h // self._factor]
        depth = result.depth_mm[np.isfinite(result.depth_mm)]
        # The frustum's image plane a quarter of the way to the scene keeps it out of the cloud.
        plane_mm = 0.25 * float(np.median(depth)) if depth.size else 10.0
        cameras = [LEFT] + ([RIGHT] if self._baseline_mm is not None else [])
        for cam in cameras:
            rec.log(cam, rr.Pinhole(image_from_camera=scaled_K(K, self._factor), resolution=resolution,
                                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=plane_mm))
        self._logged_K = K

    def _log_images(self, result: FrameResult) -> None:
        rec, f = self._rec, self._factor
        for cam, image in ((LEFT, result.left_rect), (RIGHT, result.right_rect)):
            rec.log(f"{cam}/image", jpeg(downsample(np.asarray(image)[..., :3], f, smooth=True), self.jpeg_quality))
        dropped = (~np.asarray(result.keep, dtype=bool)).astype(np.uint8)
        rec.log(f"{LEFT}/dropped", rr.SegmentationImage(downsample(dropped, f), opacity=0.45))
        if result.instrument is not None:
            # Drawn over "dropped": a masked instrument is dropped too, and its own colour says why.
            instrument = np.asarray(result.instrument, dtype=bool).astype(np.uint8)
            rec.log(f"{LEFT}/instrument", rr.SegmentationImage(downsample(instrument, f), opacity=0.5))
        if result.rule is not None:
            rec.log(f"{LEFT}/rule", rr.SegmentationImage(downsample(np.asarray(result.rule, np.uint8), f), opacity=0.6))
        disparity = colorize(downsample(result.disparity_px, f), self._disparity_max_px)
        rec.log(f"{LEFT}/disparity", jpeg(disparity, self.jpeg_quality))
        rec.log(f"{LEFT}/depth", depth_image(downsample(result.depth_mm, f), self._depth_range_mm))
        rec.log(f"{LEFT}/occlusion", rr.Image(unit_image(downsample(result.occlusion_prob, f)), color_model="L"))
        rec.log(f"{LEFT}/confidence", rr.Image(unit_image(downsample(result.confidence, f)), color_model="L"))
