"""The Rerun sink: streams a reconstruction into a Rerun recording (``recording.rrd``).

This is the only module of endostereo that imports ``rerun``. It logs what the pipeline hands
it and nothing else; every presentation choice (image compression, map resolution, point
decimation, colours, the layout) is made here.

Scene tree (all lengths in mm; the world frame is the first frame's raw left camera, RDF)::

    world                          ViewCoordinates RDF (static)
    world/camera                   Transform3D world_from_rect, per frame
    world/camera/left              Pinhole (rectified K, RDF), per frame when K changes
    world/camera/left/image        rectified left image (JPEG)
    world/camera/left/dropped      SegmentationImage, 1 where a pixel was dropped (red overlay)
    world/camera/left/disparity    disparity coloured with magma over a fixed range per run (JPEG)
    world/camera/left/depth        DepthImage uint16, 0.1 mm per unit (0 = no depth)
    world/camera/left/occlusion    Image uint8, occlusion probability x 255
    world/camera/left/confidence   Image uint8, confidence x 255
    world/camera/right             Transform3D (baseline along x) + Pinhole, when baseline_mm is known
    world/camera/right/image       rectified right image (JPEG)
    world/points                   Points3D, kept pixels of the frame, coloured, decimated
    world/trajectory               LineStrips3D, camera centres up to the frame
    world/fusion/mesh              Mesh3D, partial meshes while fusing (hidden in the layout)
    world/mesh                     Mesh3D, the fused mesh (static: visible at every time)
    stats/seconds/<stage>          Scalars, seconds per pipeline stage
    stats/kept_fraction            Scalars, share of pixels kept
    run/settings, run/report       TextDocument (static)
    run/skipped                    TextLog, one warning per frame the pipeline skipped
    (property) review              the sink's presentation choices (:func:`review_hints`)

Timelines: ``frame`` (the frame index) and, when the frame rate is known, ``time`` (the
frame's ``time_s``). The layout (blueprint) is stored in the recording.

Review apps write recordings of their own with :class:`RecordingWriter` and lay them out with
:func:`compare_blueprint` / :func:`truth_blueprint`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from endostereo.depth import backproject
from endostereo.errors import InputError
from endostereo.results import FrameResult, Mesh, RunSummary
from endostereo.review import has_display

RerunMode = Literal["save", "spawn", "connect", "off"]
MODES: tuple[str, ...] = ("save", "spawn", "connect", "off")

APPLICATION_ID = "endostereo"
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_SPAWN_PORT = 9876

#: Presentation defaults: each frame costs at most about
#: ``6 B x min(W x H, MAX_IMAGE_PIXELS) + 16 B x MAX_POINTS`` in the recording (before LZ4).
MAX_POINTS = 20_000
MAX_IMAGE_PIXELS = 640 * 512
MAX_TRAJECTORY_VERTICES = 2_000
JPEG_QUALITY = 85
#: The depth image is stored as uint16 in tenths of a millimetre (0.1 mm .. 6.5 m).
DEPTH_UNITS_PER_METER = 10_000.0

WORLD = "world"
CAMERA = "world/camera"
LEFT = "world/camera/left"
RIGHT = "world/camera/right"
POINTS = "world/points"
TRAJECTORY = "world/trajectory"
MESH = "world/mesh"
PARTIAL_MESH = "world/fusion/mesh"
STATS = "stats"
RUN = "run"
#: Recording property with the presentation choices of a run (see :func:`review_hints`).
HINTS = "review"
#: Ground truth of synthetic cases (review apps): maps under ``LEFT/truth``, the true surface here.
TRUTH = "truth"
TRUTH_MESH = "world/truth/mesh"
#: Maps drawn in the left camera's image plane that only make sense in 2-D views.
LEFT_MAPS = ("dropped", "disparity", "depth", "occlusion", "confidence")

_DROPPED_COLOR = (255, 30, 30, 255)
_TRAJECTORY_COLOR = (255, 200, 0)
_PARTIAL_MESH_COLOR = (120, 170, 255)


# -- layout ------------------------------------------------------------------------------------
def _root(prefix: str) -> str:
    """``/prefix`` (or "" for none): where a run's entity tree starts."""
    return f"/{prefix.strip('/')}" if prefix.strip("/") else ""


def _image_view(name: str, origin: str, *layers: str) -> rrb.Spatial2DView:
    return rrb.Spatial2DView(name=name, origin=origin, contents=[f"$origin/{layer}" for layer in layers])


def _with_panels(layout: rrb.Container) -> rrb.Blueprint:
    """Views take the window; the time panel (scrubbing) stays open."""
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline="frame"),
    )


def _eye(scene_depth_mm: float | None) -> rrb.EyeControls3D | None:
    """Behind, right of and above the first camera (RDF: up is -y), looking at the scene."""
    if scene_depth_mm is None:
        return None
    d = float(scene_depth_mm)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(0.35 * d, -0.45 * d, -0.9 * d),
                             look_target=(0.0, 0.0, d), eye_up=(0.0, -1.0, 0.0))


def scene_view(prefix: str = "", name: str = "3-D scene (mm)", scene_depth_mm: float | None = None,
               hidden: tuple[str, ...] = (PARTIAL_MESH,)) -> rrb.Spatial3DView:
    """The 3-D scene of one run: cameras, points, trajectory, meshes; ``hidden`` start switched off."""
    p = _root(prefix)
    return rrb.Spatial3DView(
        name=name,
        origin=f"{p}/{WORLD}",
        contents=["+ $origin/**", f"- {p}/{LEFT}/{TRUTH}/**"] + [f"- {p}/{LEFT}/{m}" for m in LEFT_MAPS],
        overrides={f"{p}/{entity}": rrb.EntityBehavior(visible=False) for entity in hidden},
        eye_controls=_eye(scene_depth_mm),
    )


def _disparity_title(disparity_max_px: float | None) -> str:
    return "disparity" if disparity_max_px is None else f"disparity (px, 0-{disparity_max_px:g})"


def run_layout(prefix: str = "", scene_depth_mm: float | None = None, disparity_max_px: float | None = None,
               extra_images: tuple[rrb.View, ...] = (), extra_series: tuple[rrb.View, ...] = (),
               hidden: tuple[str, ...] = (PARTIAL_MESH,)) -> rrb.Container:
    """All views of one run (entity paths under ``prefix``), plus ``extra_*`` views of an app."""
    p = _root(prefix)
    left, right = f"{p}/{LEFT}", f"{p}/{RIGHT}"
    images = rrb.Grid(
        _image_view("left (red: dropped)", left, "image", "dropped"),
        _image_view("right", right, "image"),
        _image_view(_disparity_title(disparity_max_px), left, "disparity"),
        _image_view("depth (mm)", left, "depth"),
        _image_view("occlusion probability", left, "occlusion"),
        _image_view("confidence", left, "confidence"),
        *extra_images,
        grid_columns=2,
    )
    series = rrb.Horizontal(
        rrb.TimeSeriesView(name="seconds per stage", origin=f"{p}/{STATS}/seconds"),
        rrb.TimeSeriesView(name="share of pixels kept", origin=f"{p}/{STATS}/kept_fraction"),
        *extra_series,
        rrb.Tabs(
            rrb.TextDocumentView(name="settings", origin=f"{p}/{RUN}/settings"),
            rrb.TextDocumentView(name="report", origin=f"{p}/{RUN}/report"),
            rrb.TextLogView(name="skipped frames", origin=f"{p}/{RUN}/skipped"),
        ),
    )
    return rrb.Vertical(
        rrb.Horizontal(scene_view(prefix, scene_depth_mm=scene_depth_mm, hidden=hidden), images, column_shares=[3, 2]),
        series,
        row_shares=[3, 1],
    )


def blueprint(prefix: str = "", scene_depth_mm: float | None = None,
              disparity_max_px: float | None = None) -> rrb.Blueprint:
    """The review layout of a run: the 3-D scene, the image views side by side, the time series.

    ``prefix`` roots every view at ``prefix/``; ``scene_depth_mm`` places the 3-D eye behind the
    first camera; ``disparity_max_px`` is the top of the disparity colour scale (in its title).
    """
    return _with_panels(run_layout(prefix, scene_depth_mm, disparity_max_px))


def compare_blueprint(prefixes: list[str], labels: list[str],
                      hints: list[dict[str, float]] | None = None) -> rrb.Blueprint:
    """Runs side by side on one timeline: a column per run, and time series that overlay them.

    ``hints`` are the runs' :func:`review_hints` (eye placement, disparity scale), when known.
    """
    columns = []
    for prefix, label, hint in zip(prefixes, labels, hints or [{}] * len(prefixes)):
        left = f"{_root(prefix)}/{LEFT}"
        columns.append(rrb.Vertical(
            scene_view(prefix, name=f"{label}: 3-D scene (mm)", scene_depth_mm=hint.get("scene_depth_mm")),
            rrb.Grid(
                _image_view(f"{label}: left (red: dropped)", left, "image", "dropped"),
                _image_view(f"{label}: depth (mm)", left, "depth"),
                _image_view(f"{label}: {_disparity_title(hint.get('disparity_max_px'))}", left, "disparity"),
                _image_view(f"{label}: confidence", left, "confidence"),
                grid_columns=2,
            ),
            row_shares=[1, 1],
            name=label,
        ))
    series = rrb.Horizontal(
        rrb.TimeSeriesView(name="share of pixels kept",
                           contents=[f"{_root(p)}/{STATS}/kept_fraction" for p in prefixes]),
        rrb.TimeSeriesView(name="seconds per stage", contents=[f"{_root(p)}/{STATS}/seconds/**" for p in prefixes]),
    )
    return _with_panels(rrb.Vertical(rrb.Horizontal(*columns), series, row_shares=[4, 1]))


def truth_blueprint(scene_depth_mm: float | None, disparity_max_px: float | None,
                    error_max_mm: float) -> rrb.Blueprint:
    """A run's layout plus its ground truth: true depth, the depth error, the drop outcome."""
    images = (
        _image_view("true depth (mm)", f"/{LEFT}", f"{TRUTH}/depth"),
        _image_view(f"|depth error| (mm, 0-{error_max_mm:g})", f"/{LEFT}", f"{TRUTH}/error"),
        _image_view("drop outcome (hover: class)", f"/{LEFT}", "image", f"{TRUTH}/outcome"),
    )
    series = (
        rrb.TimeSeriesView(name="depth error of kept pixels (mm)", origin=f"/{STATS}/{TRUTH}/error_mm"),
        rrb.TimeSeriesView(name="drop decisions (share)", origin=f"/{STATS}/{TRUTH}/drops"),
    )
    return _with_panels(run_layout("", scene_depth_mm, disparity_max_px, images, series,
                                   hidden=(PARTIAL_MESH, TRUTH_MESH)))


# -- presentation helpers -----------------------------------------------------------------------
def review_factor(image_size: tuple[int, int], max_pixels: int) -> int:
    """Integer downsampling factor that brings a W x H image to at most ``max_pixels``."""
    w, h = image_size
    return max(1, math.ceil(math.sqrt(w * h / max_pixels)))


def downsample(image: np.ndarray, factor: int, smooth: bool = False) -> np.ndarray:
    """Every ``factor``-th pixel (keeps exact values and NaNs) or, for photos, an area average."""
    if factor == 1:
        return image
    if smooth:
        h, w = image.shape[:2]
        return cv2.resize(image, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return image[::factor, ::factor][: image.shape[0] // factor, : image.shape[1] // factor]


def _scaled_K(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics of an image sampled at every ``factor``-th pixel."""
    S = np.diag([1.0 / factor, 1.0 / factor, 1.0])
    return S @ np.asarray(K, dtype=np.float64)


def disparity_scale_px(disparity_px: np.ndarray) -> float:
    """Top of a run's disparity colour scale: 1.25 x the 99.5th percentile, up to a multiple of 8 px."""
    finite = disparity_px[np.isfinite(disparity_px)]
    top = float(np.percentile(finite, 99.5)) * 1.25 if finite.size else 64.0
    return float(8 * max(1, math.ceil(top / 8)))


def depth_scale_mm(depth_mm: np.ndarray, bounds_mm: tuple[float, float] | None = None
                   ) -> tuple[float, float] | None:
    """A run's depth colour range: the 1st..99th percentile of the first frame widened by 20 %,
    within ``bounds_mm``; None (the viewer's own guess) when the frame has no depth."""
    finite = depth_mm[np.isfinite(depth_mm) & (depth_mm > 0)]
    if not finite.size:
        return bounds_mm
    near, far = (float(v) for v in np.percentile(finite, [1, 99]))
    near, far = 0.8 * near, 1.2 * far
    if bounds_mm is not None:
        near, far = max(near, bounds_mm[0]), min(far, bounds_mm[1])
    return (math.floor(near), math.ceil(far)) if far > near else bounds_mm


def colorize(values: np.ndarray, max_value: float, colormap: int = cv2.COLORMAP_MAGMA) -> np.ndarray:
    """H x W x 3 uint8 RGB of a scalar map over [0, max_value] (an OpenCV colormap); NaN is black."""
    v = np.asarray(values, dtype=np.float32)
    level = np.clip(np.nan_to_num(v, nan=0.0) / max_value * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(level, colormap), cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(v)] = 0
    return rgb


def _unit_image(values: np.ndarray) -> np.ndarray:
    """A [0, 1] float map as uint8 0..255 (NaN -> 0)."""
    return np.round(np.nan_to_num(np.clip(values, 0.0, 1.0), nan=0.0) * 255.0).astype(np.uint8)


def depth_units(depth_mm: np.ndarray) -> np.ndarray:
    """Depth in mm as uint16 tenths of a millimetre; NaN, <= 0 or beyond 6.5 m become 0 (no depth)."""
    units = np.nan_to_num(np.asarray(depth_mm, dtype=np.float64) * (DEPTH_UNITS_PER_METER / 1000.0), nan=0.0)
    units[(units < 0.5) | (units > np.iinfo(np.uint16).max)] = 0.0
    return np.round(units).astype(np.uint16)


def decimate_kept(keep: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of at most ``max_points`` kept pixels, spread evenly over the image.

    A regular grid stride first (so the cloud stays uniform), then an even pick over what is left.
    """
    n_kept = int(np.count_nonzero(keep))
    stride = max(1, math.ceil(math.sqrt(n_kept / max_points))) if max_points > 0 else 1
    sub = np.zeros_like(keep, dtype=bool)
    sub[::stride, ::stride] = keep[::stride, ::stride]
    rows, cols = np.nonzero(sub)
    if rows.size > max_points:
        pick = np.linspace(0, rows.size - 1, max_points).round().astype(np.int64)
        rows, cols = rows[pick], cols[pick]
    return rows, cols


def kept_points_world(result: FrameResult, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimated kept pixels of a frame as world points (N x 3 float32, mm) and colours (N x 3 uint8)."""
    keep = np.asarray(result.keep, dtype=bool) & np.isfinite(result.depth_mm) & (result.depth_mm > 0)
    rows, cols = decimate_kept(keep, max_points)
    sparse = np.full(keep.shape, np.nan, dtype=np.float32)
    sparse[rows, cols] = result.depth_mm[rows, cols]
    # backproject walks finite pixels row by row: the same order as (rows, cols).
    cam = backproject(sparse, np.asarray(result.K_rect, dtype=np.float64)).astype(np.float64)
    T = np.asarray(result.world_from_rect, dtype=np.float64)
    world = cam @ T[:3, :3].T + T[:3, 3]
    return world.astype(np.float32), result.left_rect[rows, cols, :3]


def even_subsample(points: np.ndarray, max_count: int) -> np.ndarray:
    """At most ``max_count`` rows of ``points``, evenly spaced, always keeping the first and last."""
    if len(points) <= max_count:
        return points
    return points[np.linspace(0, len(points) - 1, max_count).round().astype(np.int64)]


def _jpeg(rgb: np.ndarray, quality: int) -> rr.EncodedImage:
    return rr.Image(np.ascontiguousarray(rgb), color_model="RGB").compress(jpeg_quality=quality)


def _depth_image(depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None) -> rr.DepthImage:
    # The colour range of a DepthImage is in its own units (tenths of a millimetre).
    scale = DEPTH_UNITS_PER_METER / 1000.0
    rng = None if range_mm is None else (range_mm[0] * scale, range_mm[1] * scale)
    return rr.DepthImage(depth_units(depth_mm), meter=DEPTH_UNITS_PER_METER, depth_range=rng)


def _mesh3d(mesh: Mesh, fallback_color: tuple[int, int, int] | None = None) -> rr.Mesh3D:
    colors = mesh.vertex_colors
    if colors is None and fallback_color is not None:
        colors = np.tile(np.asarray(fallback_color, dtype=np.uint8), (len(mesh.vertices), 1))
    return rr.Mesh3D(
        vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
        triangle_indices=np.asarray(mesh.triangles, dtype=np.uint32),
        vertex_normals=None if mesh.vertex_normals is None else np.asarray(mesh.vertex_normals, dtype=np.float32),
        vertex_colors=colors,
    )


def _json_text(data: dict) -> rr.TextDocument:
    return rr.TextDocument("```json\n" + json.dumps(data, indent=2, default=str) + "\n```", media_type="text/markdown")


# -- the sink -----------------------------------------------------------------------------------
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

    def on_partial_mesh(self, index: int, mesh: Mesh) -> None:
        if self._rec is None:
            return
        self._rec.set_time("frame", sequence=int(index))
        self._rec.log(PARTIAL_MESH, _mesh3d(mesh, _PARTIAL_MESH_COLOR))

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
            # Static: the fused surface is the reference every frame's points are judged against.
            self._rec.log(MESH, _mesh3d(summary.mesh), static=True)
        self._rec.log(f"{RUN}/report", _json_text(summary.report), static=True)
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
        if self._baseline_mm is not None:
            # The rectified right camera sits at +baseline along the rectified left x axis.
            rec.log(RIGHT, rr.Transform3D(translation=[self._baseline_mm, 0.0, 0.0]), static=True)
        rec.log(f"{RUN}/settings", _json_text(dict(meta.get("settings") or {})), static=True)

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
            rec.log(cam, rr.Pinhole(image_from_camera=_scaled_K(K, self._factor), resolution=resolution,
                                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=plane_mm))
        self._logged_K = K

    def _log_images(self, result: FrameResult) -> None:
        rec, f = self._rec, self._factor
        for cam, image in ((LEFT, result.left_rect), (RIGHT, result.right_rect)):
            rec.log(f"{cam}/image", _jpeg(downsample(np.asarray(image)[..., :3], f, smooth=True), self.jpeg_quality))
        dropped = (~np.asarray(result.keep, dtype=bool)).astype(np.uint8)
        rec.log(f"{LEFT}/dropped", rr.SegmentationImage(downsample(dropped, f), opacity=0.45))
        disparity = colorize(downsample(result.disparity_px, f), self._disparity_max_px)
        rec.log(f"{LEFT}/disparity", _jpeg(disparity, self.jpeg_quality))
        rec.log(f"{LEFT}/depth", _depth_image(downsample(result.depth_mm, f), self._depth_range_mm))
        rec.log(f"{LEFT}/occlusion", rr.Image(_unit_image(downsample(result.occlusion_prob, f)), color_model="L"))
        rec.log(f"{LEFT}/confidence", rr.Image(_unit_image(downsample(result.confidence, f)), color_model="L"))


# -- recordings outside a run (review apps) -----------------------------------------------------
def frame_times(rrd: str | Path) -> dict[int, float]:
    """``frame -> time_s`` of a run's recording (empty when it has no ``time`` timeline)."""
    times: dict[int, float] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream().filter(content=f"/{CAMERA}").to_chunks():
        if {"frame", "time"} <= set(chunk.timeline_names):
            batch = chunk.to_record_batch()
            frames = batch.column("frame").to_numpy()
            seconds = batch.column("time").cast("int64").to_numpy() / 1e9
            times.update(zip(frames.tolist(), seconds.tolist()))
    return times


def review_hints(rrd: str | Path) -> dict[str, float]:
    """What the sink chose for a run: ``review_factor`` (2-D layers are every n-th pixel),
    ``disparity_max_px`` (top of the disparity colours), ``depth_near_mm`` / ``depth_far_mm``
    (the depth colour range), ``scene_depth_mm`` (median depth of the first frame)."""
    hints: dict[str, float] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream().filter(content=f"/__properties/{HINTS}").to_chunks():
        for row in chunk.to_record_batch().to_pylist():
            hints.update({k: float(v[0]) for k, v in row.items() if k != "rerun.controls.RowId" and v})
    return hints


class RecordingWriter:
    """A recording written by a review app: runs' recordings copied under prefixes, plus layers
    of the app's own on the same ``frame`` / ``time`` timelines. Use as a context manager.

    Entity paths are absolute (e.g. ``f"{LEFT}/{TRUTH}/depth"``); lengths in mm.
    """

    def __init__(self, path: str | Path, name: str | None = None, jpeg_quality: int = JPEG_QUALITY) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = int(jpeg_quality)
        self._rec = rr.RecordingStream(APPLICATION_ID)
        self._rec.set_log_time_enabled(False)
        self._rec.set_sinks(rr.FileSink(str(self.path)))
        if name:
            self._rec.send_recording_name(name)
        self._class_maps: set[str] = set()

    def copy_run(self, rrd: str | Path, prefix: str = "") -> None:
        """Every chunk of a run's recording, its entity paths moved under ``prefix``."""
        root = _root(prefix)
        # The source's own properties (name, start time) would clash with this recording's.
        stream = rr.chunk.RrdReader(rrd).stream().drop(content="/__properties/**")
        self._rec.send_chunks(stream.map(lambda chunk: chunk.with_entity_path(root + chunk.entity_path))
                              if root else stream)

    def set_frame(self, index: int, time_s: float | None = None) -> None:
        self._rec.set_time("frame", sequence=int(index))
        if time_s is not None:
            self._rec.set_time("time", duration=float(time_s))

    def log_depth(self, entity: str, depth_mm: np.ndarray, range_mm: tuple[float, float] | None = None) -> None:
        """An H x W depth map, mm (NaN: none)."""
        self._rec.log(entity, _depth_image(depth_mm, range_mm))

    def log_colormap(self, entity: str, values: np.ndarray, max_value: float,
                     colormap: int = cv2.COLORMAP_VIRIDIS) -> None:
        """An H x W scalar map coloured over [0, max_value] (NaN: black)."""
        self._rec.log(entity, _jpeg(colorize(values, max_value, colormap), self.jpeg_quality))

    def log_classes(self, entity: str, class_ids: np.ndarray,
                    classes: list[tuple[int, str, tuple[int, int, int, int]]], opacity: float = 0.6) -> None:
        """An H x W uint8 class map drawn over images; ``classes`` are (id, label, RGBA)."""
        if entity not in self._class_maps:
            self._rec.log(entity, rr.AnnotationContext(classes), static=True)
            self._class_maps.add(entity)
        self._rec.log(entity, rr.SegmentationImage(np.asarray(class_ids, dtype=np.uint8), opacity=opacity))

    def log_scalar(self, entity: str, value: float) -> None:
        self._rec.log(entity, rr.Scalars(float(value)))

    def log_mesh(self, entity: str, mesh: Mesh, color: tuple[int, int, int] | None = None) -> None:
        """A mesh (world frame, mm), static: visible at every time."""
        self._rec.log(entity, _mesh3d(mesh, color), static=True)

    def send_layout(self, layout: rrb.Blueprint) -> None:
        self._rec.send_blueprint(layout)

    def close(self) -> None:
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
