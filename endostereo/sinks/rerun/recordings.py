"""Recordings outside a run: what a run's recording says, and recordings the review apps write."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from endostereo.results import Mesh
from endostereo.sinks.rerun.encode import JPEG_QUALITY, colorize, depth_image, jpeg, mesh3d
from endostereo.sinks.rerun.layout import APPLICATION_ID, CAMERA, HINTS, prefix_root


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
        root = prefix_root(prefix)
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
        self._rec.log(entity, depth_image(depth_mm, range_mm))

    def log_colormap(self, entity: str, values: np.ndarray, max_value: float,
                     colormap: int = cv2.COLORMAP_VIRIDIS) -> None:
        """An H x W scalar map coloured over [0, max_value] (NaN: black)."""
        self._rec.log(entity, jpeg(colorize(values, max_value, colormap), self.jpeg_quality))

    def log_classes(self, entity: str, class_ids: np.ndarray,
                    classes: list[tuple[int, str, tuple[int, int, int, int]]], opacity: float = 0.6) -> None:
        """An H x W uint8 class map drawn over images; ``classes`` are (id, label, RGBA)."""
        if entity not in self._class_maps:
            self._rec.log(entity, rr.AnnotationContext(classes), static=True)
            self._class_maps.add(entity)
        self._rec.log(entity, rr.SegmentationImage(np.asarray(class_ids, dtype=np.uint8), opacity=opacity))

    def log_scalar(self, entity: str, value: float) -> None:
        self._rec.log(entity, rr.Scalars(float(value)))

    def log_mesh(self, entity: str, mesh: Mesh, color: tuple[int, int, int] | None = None,
                 static: bool = True) -> None:
        """A mesh (world frame, mm): static (visible at every time), or with ``static=False`` at
        the frame of the last :meth:`set_frame` (a surface that moves; never mix both on one entity:
        static data hides the timeline's)."""
        self._rec.log(entity, mesh3d(mesh, color), static=static)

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
