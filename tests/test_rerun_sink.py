"""The Rerun sink: a run's recording, read back with rerun's own reader, holds the whole review."""
from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from endostereo.errors import InputError
from endostereo.matching.consensus import RULES
from endostereo.results import FrameResult, Mesh, RunSummary
from endostereo.review import free_port, rerun_executable, wait_for_port
from endostereo.sinks.base import Sink
from endostereo.sinks.rerun import RerunSink, review_hints
from endostereo.sinks.rerun.encode import (
    MAX_POINTS, decimate_kept, depth_scale_mm, depth_units, disparity_scale_px, even_subsample, kept_points_world,
    review_factor,
)

BASELINE_MM = 5.0


def _rig(size: tuple[int, int]) -> np.ndarray:
    w, h = size
    f = 0.8 * w
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def synthetic_frame(index: int, size: tuple[int, int] = (320, 256), fps: float = 25.0) -> FrameResult:
    """A rectified pair of a curved, textured tissue-like surface at 50-80 mm, with its true
    disparity and depth, an 'instrument' band that is occluded and dropped, and a camera that
    slides sideways by 0.5 mm per frame."""
    w, h = size
    K = _rig(size)
    f = K[0, 0]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = (u - K[0, 2]) / f, (v - K[1, 2]) / f
    depth = 65.0 + 12.0 * np.sin(3.0 * x + 0.3 * index) * np.cos(2.0 * y)
    disparity = f * BASELINE_MM / depth
    phase = u / 9.0 + 0.5 * np.sin(v / 13.0) + 0.1 * index
    left = np.stack([150 + 70 * np.sin(phase), 70 + 40 * np.sin(v / 7.0 + phase), 60 + 30 * np.cos(u / 5.0)], -1)
    right = np.stack([np.array([np.interp(u[r] + disparity[r], u[r], left[r, :, c]) for r in range(h)])
                      for c in range(3)], -1)
    occlusion = np.clip(np.abs(u - 0.3 * w) < 0.04 * w, 0, 1).astype(np.float32) * 0.9
    confidence = np.clip(1.0 - occlusion - 0.3 * (v / h), 0.0, 1.0).astype(np.float32)
    keep = (occlusion < 0.5) & (confidence > 0.2)
    depth_mm = np.where(keep, depth, np.nan).astype(np.float32)
    pose = np.eye(4)
    pose[0, 3] = 0.5 * index
    rule = np.where(occlusion > 0.5, RULES.index("sttr_rough"), RULES.index("agree")).astype(np.uint8)
    rule[: h // 4] = RULES.index("sttr")
    return FrameResult(
        index=index, time_s=index / fps, left_rect=left.clip(0, 255).astype(np.uint8),
        right_rect=right.clip(0, 255).astype(np.uint8), disparity_px=disparity.astype(np.float32),
        occlusion_prob=occlusion, confidence=confidence, keep=keep, depth_mm=depth_mm, K_rect=K,
        world_from_rect=pose, timings_s={"rectify": 0.01, "match": 0.5 + 0.01 * index, "fuse": 0.05}, rule=rule,
    )


def synthetic_mesh(n: int = 20) -> Mesh:
    """A small curved grid mesh (mm) with normals and colours."""
    g = np.linspace(-20.0, 20.0, n)
    X, Y = np.meshgrid(g, g)
    Z = 65.0 + 0.01 * X**2
    vertices = np.stack([X, Y, Z], -1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
    normals = np.tile(np.array([0, 0, -1], np.float32), (len(vertices), 1))
    colors = np.tile(np.array([200, 90, 80], np.uint8), (len(vertices), 1))
    return Mesh(vertices, triangles, normals, colors)


def record_run(path: Path, frames: int, size: tuple[int, int] = (320, 256), partial_every: int = 0,
               **sink_kwargs) -> RunSummary:
    """Drive a RerunSink exactly as the pipeline does: start, frames, optional partial meshes, finish."""
    sink = RerunSink("save", path=path, **sink_kwargs)
    sink.on_start({"image_size": size, "K_rect": _rig(size), "fps": 25.0, "baseline_mm": BASELINE_MM,
                   "depth_range_mm": (40.0, 100.0), "settings": {"matcher": "synthetic", "frames": frames}})
    poses = {}
    for i in range(frames):
        result = synthetic_frame(i, size)
        sink.on_frame(result)
        poses[i] = result.world_from_rect
        if partial_every and (i + 1) % partial_every == 0:
            sink.on_partial_mesh(i, synthetic_mesh(8))
    summary = RunSummary(out_dir=path.parent, frames_done=list(range(frames)), frames_skipped={},
                         mesh=synthetic_mesh(), world_from_rect=poses, report={"frames_done": frames})
    sink.on_finish(summary)
    return summary


def cell(chunk, column: str, row: int = 0) -> np.ndarray:
    """The values of one component in one row of a chunk, flattened."""
    values = chunk.to_record_batch().column(column)[row].values
    while pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
        values = values.flatten()
    return values.to_numpy(zero_copy_only=False)


def at_frame(store, entity: str, column: str, frame: int) -> np.ndarray:
    """The values of one component of an entity logged at one frame."""
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == entity and "frame" in chunk.timeline_names:
            frames = chunk.to_record_batch().column("frame").to_pylist()
            if frame in frames:
                return cell(chunk, column, frames.index(frame))
    raise AssertionError(f"{entity} has no {column} at frame {frame}")


def frame_values(store, entity: str) -> list[int]:
    """The ``frame`` timeline values logged for one entity."""
    values: list[int] = []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == entity and "frame" in chunk.timeline_names:
            values += chunk.to_record_batch().column("frame").to_pylist()
    return sorted(values)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("run") / "recording.rrd"
    record_run(path, frames=4, partial_every=2)
    return path


def test_sink_follows_the_protocol():
    assert isinstance(RerunSink("off"), Sink)


def test_recording_holds_every_layer(recording):
    store = rr.chunk.RrdReader(recording).store()
    schema = store.schema()
    archetypes = {a.rsplit(".", 1)[-1] for a in schema.archetypes()}
    assert {"Image", "EncodedImage", "DepthImage", "Pinhole", "Transform3D", "Points3D", "Mesh3D",
            "LineStrips3D", "SegmentationImage", "Scalars", "ViewCoordinates", "TextDocument"} <= archetypes
    paths = set(schema.entity_paths())
    expected = {"/world", "/world/camera", "/world/camera/left", "/world/camera/left/image",
                "/world/camera/left/depth", "/world/camera/left/disparity", "/world/camera/left/occlusion",
                "/world/camera/left/confidence", "/world/camera/left/dropped", "/world/camera/left/rule",
                "/world/camera/right/image",
                "/world/points", "/world/trajectory", "/world/mesh", "/world/fusion/mesh",
                "/stats/kept_fraction", "/stats/seconds/match", "/run/settings", "/run/report"}
    assert expected <= paths
    assert {c.name for c in schema.index_columns()} >= {"frame", "time"}
    # One entry per processed frame on the frame timeline, for every per-frame layer.
    for entity in ("/world/camera/left/image", "/world/camera/left/depth", "/world/points", "/world/camera"):
        assert frame_values(store, entity) == [0, 1, 2, 3], entity
    assert frame_values(store, "/world/fusion/mesh") == [1, 3]
    # The layout travels with the recording.
    assert len(rr.chunk.RrdReader(recording).blueprints()) == 1


def test_recorded_values_are_what_the_sink_received(recording):
    store = rr.chunk.RrdReader(recording).store()
    chunks = {c.entity_path: c for c in store.stream().to_chunks()}
    truth = synthetic_frame(2)
    meter = float(at_frame(store, "/world/camera/left/depth", "DepthImage:meter", 2)[0])
    assert meter == pytest.approx(10_000.0)
    buffer = at_frame(store, "/world/camera/left/depth", "DepthImage:buffer", 2).astype(np.uint8).view(np.uint16)
    recorded_mm = buffer.reshape(256, 320).astype(np.float64) / meter * 1000.0
    kept = np.isfinite(truth.depth_mm)
    assert np.abs(recorded_mm[kept] - truth.depth_mm[kept]).max() <= 0.05 + 1e-6
    assert np.all(recorded_mm[~kept] == 0.0)
    # Rerun stores the 3 x 3 matrix column-major.
    K = at_frame(store, "/world/camera/left", "Pinhole:image_from_camera", 0).reshape(3, 3).T
    np.testing.assert_allclose(K, truth.K_rect, rtol=1e-6)
    # Which rule of the consensus decided each pixel, with the rules' names as its classes.
    rule = at_frame(store, "/world/camera/left/rule", "SegmentationImage:buffer", 2).astype(np.uint8)
    np.testing.assert_array_equal(rule.reshape(256, 320), truth.rule)
    context = [c for c in store.stream().to_chunks() if c.entity_path == "/world/camera/left/rule" and c.is_static]
    labels = str(context[0].to_record_batch().column("AnnotationContext:context").to_pylist())
    assert all(f"'{name}'" in labels for name in RULES)
    mesh = chunks["/world/mesh"]
    assert mesh.is_static
    assert {"Mesh3D:vertex_normals", "Mesh3D:vertex_colors"} <= set(mesh.to_record_batch().schema.names)


def test_file_size_is_bounded_per_frame(tmp_path):
    sizes = {}
    for frames in (3, 9):
        path = tmp_path / f"r{frames}.rrd"
        record_run(path, frames)
        sizes[frames] = path.stat().st_size
    per_frame = (sizes[9] - sizes[3]) / 6
    # Stated bound: at 320 x 256 a frame costs at most 1 MiB (maps ~8 B/px + 20k points x 16 B).
    assert per_frame < 2**20, per_frame
    assert sizes[9] < 9 * 2**20
    # The growth is per frame, not per frame squared (the trajectory is bounded too).
    assert sizes[9] < 3.2 * sizes[3]


def test_large_frames_are_downsampled_for_review(tmp_path):
    small, large = tmp_path / "small.rrd", tmp_path / "large.rrd"
    record_run(small, 2, size=(320, 256), max_image_pixels=320 * 256)
    record_run(large, 2, size=(640, 512), max_image_pixels=320 * 256)
    # Four times the pixels, but the review layers are capped: far less than four times the bytes.
    assert large.stat().st_size < 1.6 * small.stat().st_size
    store = rr.chunk.RrdReader(large).store()
    np.testing.assert_array_equal(at_frame(store, "/world/camera/left", "Pinhole:resolution", 0), [320, 256])


def test_points_are_decimated_and_land_on_the_surface():
    result = synthetic_frame(3, (640, 512))
    points, colors = kept_points_world(result, MAX_POINTS)
    assert 0.8 * MAX_POINTS < len(points) <= MAX_POINTS
    assert colors.shape == (len(points), 3) and colors.dtype == np.uint8
    # Back to the camera: every point projects onto a kept pixel with its recorded depth.
    cam = points - result.world_from_rect[:3, 3]
    uv = cam @ result.K_rect.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(int)
    assert result.keep[v, u].all()
    np.testing.assert_allclose(cam[:, 2], result.depth_mm[v, u], rtol=1e-5)


def test_decimation_spreads_over_the_image():
    keep = np.ones((400, 500), bool)
    rows, cols = decimate_kept(keep, 1000)
    assert len(rows) <= 1000
    assert rows.min() < 20 and rows.max() > 380 and cols.min() < 20 and cols.max() > 480
    assert len(decimate_kept(np.zeros((10, 10), bool), 1000)[0]) == 0


def test_presentation_helpers():
    assert review_factor((320, 256), 640 * 512) == 1
    assert review_factor((1280, 1024), 640 * 512) == 2
    assert review_factor((1920, 1080), 640 * 512) == math.ceil(math.sqrt(1920 * 1080 / (640 * 512)))
    np.testing.assert_array_equal(depth_units(np.array([np.nan, -1.0, 0.0, 12.34, 7000.0])), [0, 0, 0, 123, 0])
    track = np.arange(10_000, dtype=np.float32).reshape(-1, 1)
    sub = even_subsample(track, 100)
    assert len(sub) == 100 and sub[0, 0] == 0 and sub[-1, 0] == 9_999


def test_colour_scales_follow_the_first_frame_within_the_run_bounds():
    depth = np.linspace(50.0, 90.0, 1000).reshape(20, 50).astype(np.float32)
    near, far = depth_scale_mm(depth)
    assert 35 <= near <= 50 and 90 <= far <= 115
    assert depth_scale_mm(depth, (45.0, 100.0)) == (45, 100)
    assert depth_scale_mm(np.full((4, 4), np.nan), (10.0, 200.0)) == (10.0, 200.0)
    assert disparity_scale_px(np.full((4, 4), 30.0)) == 40.0  # 30 x 1.25 up to a multiple of 8
    assert disparity_scale_px(np.full((4, 4), np.nan)) == 64.0


def test_skipped_frames_are_marked_on_the_timeline(tmp_path):
    path = tmp_path / "skips.rrd"
    sink = RerunSink("save", path=path)
    sink.on_start({"image_size": (160, 128), "K_rect": _rig((160, 128)), "fps": 25.0, "settings": {}})
    sink.on_frame(synthetic_frame(0, (160, 128)))
    sink.on_skipped(1, "corrupt frame in left.mp4")
    sink.on_frame(synthetic_frame(2, (160, 128)))
    sink.on_finish(RunSummary(tmp_path, [0, 2], {1: "corrupt"}, None, {}, {}))
    store = rr.chunk.RrdReader(path).store()
    assert frame_values(store, "/run/skipped") == [1]
    assert frame_values(store, "/world/points") == [0, 2]
    hints = review_hints(path)
    assert hints["review_factor"] == 1 and hints["disparity_max_px"] > 0
    assert hints["depth_near_mm"] < hints["scene_depth_mm"] < hints["depth_far_mm"]


def test_bad_modes_are_refused():
    with pytest.raises(InputError, match="unknown Rerun mode"):
        RerunSink("stream")
    with pytest.raises(InputError, match="needs the path"):
        RerunSink("save")


def test_off_logs_nothing(tmp_path):
    sink = RerunSink("off", path=tmp_path / "none.rrd")
    sink.on_start({"image_size": (320, 256), "K_rect": _rig((320, 256)), "fps": None, "settings": {}})
    sink.on_frame(synthetic_frame(0))
    sink.on_finish(RunSummary(tmp_path, [0], {}, None, {}, {}))
    assert not (tmp_path / "none.rrd").exists()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_connect_streams_to_a_viewer_server(tmp_path):
    """``connect`` mode: a real rerun gRPC server receives the run and saves it."""
    port, out = free_port(), tmp_path / "received.rrd"
    # 'rerun --save' listens for SDK connections and writes what arrives to disk.
    server = subprocess.Popen([str(rerun_executable()), "--bind", "127.0.0.1", "--port", str(port), "--save", str(out)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert wait_for_port(port), "the rerun server did not start"
        sink = RerunSink("connect", url=f"rerun+http://127.0.0.1:{port}/proxy")
        sink.on_start({"image_size": (160, 128), "K_rect": _rig((160, 128)), "fps": None, "settings": {}})
        for i in range(2):
            sink.on_frame(synthetic_frame(i, (160, 128)))
        sink.on_finish(RunSummary(tmp_path, [0, 1], {}, synthetic_mesh(), {}, {}))
        # The server writes as data arrives; wait until the whole run is in the file.
        deadline, store = time.monotonic() + 30, None
        while time.monotonic() < deadline:
            time.sleep(0.3)
            try:
                # A file still being written has no footer: read it eagerly.
                store = rr.chunk.RrdReader(out).stream().collect()
            except (OSError, RuntimeError, ValueError):
                continue
            if "/world/mesh" in store.schema().entity_paths():
                break
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert store is not None
    assert frame_values(store, "/world/points") == [0, 1]
    assert "/world/mesh" in store.schema().entity_paths()


def test_a_frame_with_nothing_kept_is_still_recorded(tmp_path):
    path = tmp_path / "empty.rrd"
    sink = RerunSink("save", path=path)
    sink.on_start({"image_size": (160, 128), "K_rect": _rig((160, 128)), "fps": None, "settings": {}})
    frame = synthetic_frame(5, (160, 128))
    frame.keep[:] = False
    frame.depth_mm[:] = np.nan
    frame.disparity_px[:] = np.nan
    sink.on_frame(frame)
    sink.on_finish(RunSummary(tmp_path, [5], {}, None, {5: frame.world_from_rect}, {}))
    store = rr.chunk.RrdReader(path).store()
    assert frame_values(store, "/world/points") == [5]
    assert "time" not in {c.name for c in store.schema().index_columns()}  # no frame rate, no time axis
    assert "/world/mesh" not in store.schema().entity_paths()


def test_spawn_without_a_display_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(InputError, match="needs a display.*endostereo review"):
        RerunSink("spawn", path=tmp_path / "r.rrd")
