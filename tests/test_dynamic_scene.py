"""Moving scenes: fading TSDF fusion (weights that decay with frame time, faded blocks freed) and
``endostereo reconstruct --scene dynamic`` (keyframe meshes in OUT/meshes/, report.json, the
Rerun recording, --resume)."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from endostereo.cli import main
from endostereo.errors import InputError
from endostereo.fusion import FadingTsdfFusion, VolumeSettings, TsdfFusion
from endostereo.io.ply import read_mesh_ply
from endostereo.pipeline import ReconstructSettings, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.sensor import Effects

W, H, F = 160, 128, 150.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
GREY = np.full((H, W, 3), 128, np.uint8)
FPS = 25.0


def plane(z_mm: float) -> np.ndarray:
    """Depth of a fronto-parallel plane ``z_mm`` in front of the camera."""
    return np.full((H, W), z_mm, np.float32)


def fuse_moving_plane(fusion: TsdfFusion, z_a: float, z_b: float, frames_each: int) -> None:
    """The plane at ``z_a`` for ``frames_each`` frames at 25 fps, then at ``z_b`` as long."""
    for i in range(2 * frames_each):
        fusion.integrate(plane(z_a if i < frames_each else z_b), GREY, K, np.eye(4), time_s=i / FPS)


def weights_of_active_blocks(fusion: TsdfFusion, near_mm: float = 0.0, far_mm: float = 1e9) -> np.ndarray:
    """The voxels' weights of the active blocks that start between ``near_mm`` and ``far_mm``
    in z, one row per block, read through Open3D (not through torch)."""
    weight = fusion.grid.attribute("weight").cpu().numpy().reshape(-1, 16 ** 3)
    hashmap = fusion.grid.hashmap()
    active = hashmap.active_buf_indices().cpu().numpy()
    z_mm = hashmap.key_tensor().cpu().numpy()[active, 2] * 16 * fusion.settings.voxel_size_mm
    return weight[active[(z_mm >= near_mm) & (z_mm < far_mm)]]


@pytest.mark.parametrize("z_b", [70.0, 62.0])  # beyond the truncation band, and within it
def test_fading_fusion_follows_a_plane_that_moved_static_fusion_does_not(z_b):
    z_a = 60.0
    # 15 frames (0.6 s) at each depth; the fading half-life is a third of that.
    fading = FadingTsdfFusion(VolumeSettings(voxel_size_mm=0.5, truncation_mm=3.0), memory_s=0.2, device="cpu")
    static = TsdfFusion(VolumeSettings(voxel_size_mm=0.5, truncation_mm=3.0), device="cpu")
    fuse_moving_plane(fading, z_a, z_b, 15)
    fuse_moving_plane(static, z_a, z_b, 15)
    dyn = fading.extract_mesh().vertices[:, 2]
    old = static.extract_mesh().vertices[:, 2]
    # Fading: one surface, on the plane where it is now, none left where it was.
    assert len(dyn) > 0.5 * W * H / 4
    assert np.percentile(np.abs(dyn - z_b), 99) < 0.3
    assert not np.any(np.abs(dyn - z_a) < 1.0)
    if z_b - z_a > 2 * 3.0:
        # Static, far apart: both planes stay (a phantom at the old place).
        assert np.sum(np.abs(old - z_a) < 0.3) > 0.3 * len(old)
        assert np.sum(np.abs(old - z_b) < 0.3) > 0.3 * len(old)
    else:
        # Static, within the band: one surface averaged between the two.
        assert abs(np.median(old) - (z_a + z_b) / 2) < 0.3


def test_weights_halve_every_memory_time_and_the_grid_really_changes():
    fusion = FadingTsdfFusion(VolumeSettings(), memory_s=0.1, device="cpu")
    fusion.integrate(plane(60.0), GREY, K, np.eye(4), time_s=0.0)
    assert weights_of_active_blocks(fusion).max() == pytest.approx(1.0)
    # A plane far behind: the first plane's blocks are not observed again, only faded.
    fusion.integrate(plane(120.0), GREY, K, np.eye(4), time_s=0.1)
    assert weights_of_active_blocks(fusion, far_mm=90).max() == pytest.approx(0.5, abs=1e-6)  # a half-life later
    assert weights_of_active_blocks(fusion, near_mm=90).max() == pytest.approx(1.0)  # the new plane's observation
    fusion.integrate(plane(120.0), GREY, K, np.eye(4), time_s=0.3)
    assert weights_of_active_blocks(fusion, far_mm=90).max() == pytest.approx(0.5 * 0.25, abs=1e-6)
    assert weights_of_active_blocks(fusion, near_mm=90).max() == pytest.approx(1.25, abs=1e-6)
    # The threshold is half the weight of a voxel seen in all three frames: (0.5 + 1) / 4 + 1.
    assert fusion.min_weight() == pytest.approx(0.5 * 1.375)
    assert np.all(np.abs(fusion.extract_mesh().vertices[:, 2] - 120.0) < 0.3)


def test_the_same_memory_at_any_frame_rate():
    """Fading runs on frame time: 10 or 50 frames per second over the same second fade alike."""
    thresholds = []
    for fps in (10.0, 50.0):
        fusion = FadingTsdfFusion(VolumeSettings(), memory_s=0.25, device="cpu")
        for i in range(int(1.5 * fps)):  # 1 s at 60 mm, then 0.5 s (2 half-lives) at 120 mm
            fusion.integrate(plane(60.0 if i < fps else 120.0), GREY, K, np.eye(4), time_s=i / fps)
        # The old plane's weight relative to the threshold: about 2 x 2^-2 at both rates.
        thresholds.append(weights_of_active_blocks(fusion, far_mm=90).max() / fusion.min_weight())
    assert 0.4 < thresholds[0] < 0.6
    assert thresholds[0] == pytest.approx(thresholds[1], rel=0.05)


def test_faded_blocks_are_freed_and_start_again_unobserved():
    fusion = FadingTsdfFusion(VolumeSettings(), memory_s=0.05, device="cpu")
    fusion.integrate(plane(60.0), GREY, K, np.eye(4), time_s=0.0)
    at_a = fusion.blocks
    for i in range(1, 20):
        fusion.integrate(plane(90.0), GREY, K, np.eye(4), time_s=i / FPS)
    at_b = fusion.blocks - at_a
    assert fusion.free_faded_blocks() == at_a  # the old plane's blocks, not the current ones
    assert fusion.blocks == at_b and fusion.blocks_freed == at_a
    assert fusion.free_faded_blocks() == 0
    # The plane comes back: its blocks are allocated again and hold only the new observation.
    fusion.integrate(plane(60.0), GREY, K, np.eye(4), time_s=1.0)
    assert fusion.blocks == at_a + at_b
    assert weights_of_active_blocks(fusion).max() <= 1.0 + 1e-6


def test_frames_without_depth_fade_the_volume_but_do_not_raise_the_threshold():
    """Frames with no finite depth (an instrument covering the view, a dropped frame) add no
    observation: a plane seen for 0.2 s, then 8 empty frames (0.32 s, less than the memory), is
    still extracted, and its weights faded by the elapsed time all the same."""
    memory_s = 0.5
    fusion = FadingTsdfFusion(VolumeSettings(), memory_s=memory_s, device="cpu")
    seen, empty = 5, 8
    for i in range(seen):
        assert fusion.integrate(plane(60.0), GREY, K, np.eye(4), time_s=i / FPS)
    for i in range(seen, seen + empty):
        assert not fusion.integrate(plane(np.nan), GREY, K, np.eye(4), time_s=i / FPS)
    # A voxel seen in the 5 frames: sum of 2^(-age / memory) over their ages at the last frame.
    ages_s = (seen + empty - 1 - np.arange(seen)) / FPS
    expected = float(np.sum(0.5 ** (ages_s / memory_s)))
    assert weights_of_active_blocks(fusion).max() == pytest.approx(expected, rel=1e-4)
    z_mm = fusion.extract_mesh().vertices[:, 2]
    assert len(z_mm) > 0.5 * W * H / 4
    assert np.percentile(np.abs(z_mm - 60.0), 99) < 0.3


def test_memory_must_be_positive():
    with pytest.raises(InputError, match="--memory-s"):
        FadingTsdfFusion(memory_s=0.0, device="cpu")


# -- the pipeline ---------------------------------------------------------------------------------
FRAMES, EVERY = 6, 2
KEYFRAMES = [1, 3, 5]


@pytest.fixture(scope="module")
def case(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("dynamic") / "case"
    write_recording(folder, SynthConfig(size=(160, 128), frames=FRAMES, seed=4, motion="static", instruments=1,
                                        layout="images", effects=Effects.ideal()), progress=False)
    return folder


def settings(case: Path, **overrides) -> ReconstructSettings:
    return ReconstructSettings.load(case, **{"matcher": "sgbm", "scene": "dynamic", "keyframe_every": EVERY,
                                            "progress": False, **overrides})


@pytest.fixture(scope="module")
def dynamic_run(case, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dynamic_run") / "out"
    reconstruct(case, out, settings(case))
    return out


def sorted_vertices(mesh) -> np.ndarray:
    """The vertices in a fixed order (Open3D's order follows its hash map, which freeing reshuffles)."""
    v = np.round(mesh.vertices.astype(np.float64), 3)
    return v[np.lexsort(v.T[::-1])]


def mesh_frames(recording: Path) -> list[int]:
    """Frames at which the recording holds a mesh at ``/world/mesh``."""
    store = rr.chunk.RrdReader(recording).store()
    frames: list[int] = []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == "/world/mesh" and "frame" in chunk.timeline_names:
            batch = chunk.to_record_batch()
            vertices = batch.column("Mesh3D:vertex_positions").to_pylist()
            frames += [f for f, v in zip(batch.column("frame").to_pylist(), vertices) if v]
    return sorted(set(frames))


def test_dynamic_run_writes_keyframe_meshes(dynamic_run):
    for i in KEYFRAMES:
        mesh = read_mesh_ply(dynamic_run / "meshes" / f"{i:06d}.ply")
        # The tissue wall 40-160 mm away, in the first frame's raw left camera (mm).
        assert len(mesh.vertices) > 1000 and 30 < np.median(mesh.vertices[:, 2]) < 200
    assert sorted(p.name for p in (dynamic_run / "meshes").iterdir()) == [f"{i:06d}.ply" for i in KEYFRAMES]
    # mesh.ply is the model at the last frame, which is a keyframe here.
    last, final = read_mesh_ply(dynamic_run / "meshes" / "000005.ply"), read_mesh_ply(dynamic_run / "mesh.ply")
    assert len(last.vertices) == len(final.vertices)
    np.testing.assert_allclose(sorted_vertices(last), sorted_vertices(final), atol=2e-3)


def test_dynamic_run_report(dynamic_run):
    report = json.loads((dynamic_run / "report.json").read_text())
    assert report["settings"]["fusion"]["scene"] == "dynamic"
    assert report["fusion"]["scene"] == "dynamic" and report["fusion"]["memory_s"] == 0.5
    assert report["fusion"]["keyframe_every"] == EVERY
    assert report["outputs"]["meshes"] == "meshes/NNNNNN.ply"
    assert report["mesh"]["keyframes"]["count"] == 3 and report["mesh"]["keyframes"]["frames"] == KEYFRAMES
    assert report["timing"]["stages"]["keyframe"]["total_s"] > 0
    assert report["settings_fingerprint"]["fusion"]["scene"] == "dynamic"


def test_recording_has_the_mesh_at_every_keyframe(dynamic_run):
    assert mesh_frames(dynamic_run / "recording.rrd") == KEYFRAMES
    assert "/world/fusion/mesh" not in rr.chunk.RrdReader(dynamic_run / "recording.rrd").store().schema().entity_paths()


def test_dynamic_run_resumes(case, dynamic_run, tmp_path):
    out = tmp_path / "out"
    reconstruct(case, out, settings(case, end=4))  # frames 0-3, as if interrupted there
    kept = (out / "meshes" / "000003.ply").stat().st_mtime_ns
    summary = reconstruct(case, out, settings(case, resume=True))
    assert summary.report["frames"]["done_before"] == 4 and summary.report["frames"]["done_this_run"] == 2
    assert (out / "meshes" / "000003.ply").stat().st_mtime_ns == kept  # written before, kept
    assert summary.report["mesh"]["keyframes"]["frames"] == KEYFRAMES
    # Replayed frames are fused again in order: the same model as the uninterrupted run's.
    for i in KEYFRAMES:
        a = read_mesh_ply(out / "meshes" / f"{i:06d}.ply")
        b = read_mesh_ply(dynamic_run / "meshes" / f"{i:06d}.ply")
        assert len(a.vertices) == len(b.vertices), i
        np.testing.assert_allclose(sorted_vertices(a), sorted_vertices(b), atol=2e-3)
    assert mesh_frames(out / "recording.rrd") == KEYFRAMES  # replayed keyframes are sent again


def test_static_and_dynamic_runs_do_not_resume_each_other(case, dynamic_run):
    with pytest.raises(InputError, match="scene"):
        reconstruct(case, dynamic_run, settings(case, scene="static", resume=True))
    with pytest.raises(InputError, match="--memory-s"):
        reconstruct(case, dynamic_run, settings(case, memory_s=1.0, resume=True))


def test_static_fingerprint_leaves_the_dynamic_settings_out():
    static = ReconstructSettings.from_values(memory_s=2.0).fingerprint()["fusion"]
    assert static["scene"] == "static" and "memory_s" not in static and "keyframe_every" not in static
    assert ReconstructSettings.from_values(scene="dynamic").fingerprint()["fusion"]["memory_s"] == 0.5


def test_dynamic_settings_in_a_static_run_are_warned_about_not_refused(caplog):
    with caplog.at_level(logging.WARNING, logger="endostereo.pipeline"):
        ReconstructSettings.from_values(memory_s=2.0, keyframe_every=3).validate()  # static: runs, with a warning
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1
    assert "--memory-s 2" in warned[0] and "--keyframe-every 3" in warned[0] and "--scene dynamic" in warned[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="endostereo.pipeline"):
        ReconstructSettings.from_values(scene="dynamic", memory_s=2.0, keyframe_every=3).validate()
        ReconstructSettings().validate()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def test_bad_scene_settings_are_refused(case, tmp_path, capsys):
    code = main(["reconstruct", str(case), "--out", str(tmp_path / "o"), "--matcher", "sgbm", "--scene", "wobbly",
                 "--quiet", "--rerun", "off"])
    assert code == 2
    assert "--scene must be static or dynamic, got 'wobbly'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    for bad, message in (({"memory_s": 0.0}, "--memory-s"), ({"keyframe_every": 0}, "--keyframe-every")):
        with pytest.raises(InputError, match=message):
            ReconstructSettings.from_values(scene="dynamic", **bad).validate()
