"""Synthetic scenes that move: breathing tissue (--deform), working instruments
(--instrument-motion) and their per-frame ground truth."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest
import yaml

from endostereo.errors import InputError
from endostereo.io.exr import read_exr
from endostereo.io.images import read_rgb
from endostereo.io.poses import read_poses
from endostereo.synth.recording import SynthConfig, write_recording

SIZE = (128, 96)


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _mask(out, i):
    return read_rgb(out / "ground_truth" / "instrument" / f"{i:06d}.png")[..., 0] > 0


def _depth(out, i):
    return read_exr(out / "ground_truth" / "depth" / f"{i:06d}.exr")


def _scene(path):
    mesh = o3d.t.io.read_triangle_mesh(str(path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertex.positions.to(o3c.float32), mesh.triangle.indices.to(o3c.uint32))
    return scene, mesh.vertex.positions.numpy().astype(np.float64)


def _surface_samples(path, n, rng):
    """n points spread uniformly over the surface of a PLY mesh."""
    mesh = o3d.t.io.read_triangle_mesh(str(path))
    v, f = mesh.vertex.positions.numpy().astype(np.float64), mesh.triangle.indices.numpy()
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random((n, 1))), rng.random((n, 1))
    return (1 - r1) * a[tri] + r1 * (1 - r2) * b[tri] + r1 * r2 * c[tri]


def test_still_options_render_what_the_defaults_render(tmp_path):
    base = dict(size=SIZE, frames=2, seed=5, layout="images")
    write_recording(tmp_path / "default", SynthConfig(**base), progress=False)
    write_recording(tmp_path / "still", SynthConfig(**base, deform_mm=0.0, instrument_motion=False), progress=False)
    default, still = _files(tmp_path / "default"), _files(tmp_path / "still")
    assert default.keys() == still.keys() and "ground_truth/depth/000001.exr" in default
    assert all(default[k] == still[k] for k in default)
    assert not (tmp_path / "still" / "ground_truth" / "mesh").exists()  # static tissue: mesh.ply only


def test_frame_0_of_a_breathing_recording_is_the_still_scene(tmp_path):
    # Breathing starts at rest, so frame 0 matches the still recording; later frames do not.
    base = dict(size=SIZE, frames=3, seed=5, fps=2.0, layout="images", motion="static")
    still, moving = tmp_path / "still", tmp_path / "moving"
    write_recording(still, SynthConfig(**base), progress=False)
    write_recording(moving, SynthConfig(**base, deform_mm=3.0), progress=False)
    for sub in ("left/000000.png", "right/000000.png", "ground_truth/depth/000000.exr",
                "ground_truth/occlusion/000000.png"):
        assert (still / sub).read_bytes() == (moving / sub).read_bytes(), sub
    assert not np.array_equal(_depth(still, 2), _depth(moving, 2))
    manifest = yaml.safe_load((moving / "endostereo.yaml").read_text())["synthetic"]
    assert manifest["deform_mm"] == 3.0 and "instrument_motion" not in manifest
    # A still recording's manifest names no moving-scene option (as before they existed).
    still_manifest = yaml.safe_load((still / "endostereo.yaml").read_text())["synthetic"]
    assert "deform_mm" not in still_manifest and "instrument_motion" not in still_manifest


def test_breathing_moves_the_tissue_by_the_amplitude_and_comes_back_within_a_period(tmp_path):
    """--deform A: every point recedes by 0.5-1 x A (mostly along the view) and returns; the
    period is 3-6 s. Sampled every 0.5 s over 6.5 s, the median depth change peaks above
    0.35 A (0.5 A, less the lateral part, less the sampling of the peak) and stays below A, and
    falls back near zero 3-6 s after frame 0."""
    amplitude, fps = 4.0, 2.0
    out = tmp_path / "breath"
    write_recording(out, SynthConfig(size=SIZE, frames=14, seed=2, fps=fps, layout="images", motion="static",
                                     instruments=0, deform_mm=amplitude), progress=False)
    d0 = _depth(out, 0)
    change = np.array([np.median(_depth(out, i) - d0) for i in range(14)])
    assert change[0] == 0.0
    assert change.max() > 0.35 * amplitude and np.abs(change).max() <= amplitude * 1.02, change
    assert change[1:].min() > -0.05 * amplitude  # it recedes, never comes closer than at rest
    peak = int(np.argmax(change))
    back = [i for i in range(peak, 14) if change[i] < 0.2 * amplitude]
    assert back, change
    assert 3.0 - 0.5 <= back[0] / fps <= 6.0 + 0.5, (back[0] / fps, change)


@pytest.fixture(scope="module")
def working(tmp_path_factory):
    """One instrument through its whole cycle (it lasts at most 3.1 s, then waits out of view
    at least 0.4 s), breathing 3 mm, sampled every 0.2 s, hand-held camera."""
    out = tmp_path_factory.mktemp("motion") / "rec"
    config = SynthConfig(size=SIZE, frames=18, seed=3, fps=5.0, layout="images", motion="handheld",
                         instruments=1, deform_mm=3.0, instrument_motion=True)
    write_recording(out, config, progress=False)
    return out, config


def test_per_frame_mesh_and_pose_reproduce_the_depth_ground_truth(working):
    out, config = working
    gt = out / "ground_truth"
    saved = yaml.safe_load((gt / "rectification.yaml").read_text())
    R1, P1 = np.array(saved["R1"]), np.array(saved["P1"])
    K = P1[:, :3]
    table = read_poses(gt / "poses.txt")
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ R1  # raw-left frame, z_rect = 1
    meshes = []
    for i in (0, 6, 12):
        pose = table.pose(i, i / config.fps, 0.01)
        scene, vertices = _scene(gt / "mesh" / f"{i:06d}.ply")
        meshes.append(vertices)
        rays = np.c_[np.tile(pose[:3, 3], (len(rays_cam), 1)), rays_cam @ pose[:3, :3].T].astype(np.float32)
        t = scene.cast_rays(o3c.Tensor(rays))["t_hit"].numpy().reshape(h, w)
        tissue = ~_mask(out, i)
        err = np.abs(t - _depth(out, i))[tissue]
        assert (err < 0.01).mean() > 0.999 and np.median(err) < 1e-3, np.percentile(err, [50, 99.9])
    assert np.abs(meshes[1] - meshes[0]).max() > 0.5  # the tissue moved
    first = o3d.t.io.read_triangle_mesh(str(gt / "mesh.ply")).vertex.positions.numpy()
    np.testing.assert_allclose(first, meshes[0], atol=1e-4)  # mesh.ply: frame 0's surface


def test_instrument_enters_works_and_leaves_the_view(working):
    out, config = working
    area = np.array([_mask(out, i).mean() for i in range(config.frames)])
    assert area[0] == 0.0  # the cycle starts out of view
    seen = np.flatnonzero(area > 0.002)
    assert len(seen) >= 4 and len(set(np.round(area[seen], 4))) >= 3  # in view, moving
    assert (area[seen[-1] + 1:] == 0).any() and seen[-1] < config.frames - 1  # retracted out of view
    assert all((out / "ground_truth" / "instruments" / f"{i:06d}.ply").is_file() for i in range(config.frames))


def test_instruments_never_enter_the_tissue_and_dent_it_at_the_grasp(working):
    """Points sampled on the instruments' surface, in view and within 5 mm of the tissue, are in
    front of it: a ray from such a point towards the scope's side (-z) crosses the tissue an even
    number of times (once behind the wall, once inside an organ)."""
    out, config = working
    gt = out / "ground_truth"
    table = read_poses(gt / "poses.txt")
    saved = yaml.safe_load((gt / "rectification.yaml").read_text())
    K_R1 = np.array(saved["P1"])[:, :3] @ np.array(saved["R1"])
    w, h = SIZE
    closest, checked = [], 0
    for i in range(config.frames):
        samples = _surface_samples(gt / "instruments" / f"{i:06d}.ply", 20000, np.random.default_rng(i))
        scene, _ = _scene(gt / "mesh" / f"{i:06d}.ply")
        dist = scene.compute_distance(o3c.Tensor(samples.astype(np.float32))).numpy()
        pose = table.pose(i, i / config.fps, 0.01)
        uvw = (samples - pose[:3, 3]) @ pose[:3, :3] @ K_R1.T  # world -> raw left -> rectified pixels
        in_view = (uvw[:, 2] > 0) & (np.abs(uvw[:, 0] / uvw[:, 2] - w / 2) < w / 2) & (np.abs(uvw[:, 1] / uvw[:, 2] - h / 2) < h / 2)
        closest.append(dist[in_view].min() if in_view.any() else np.inf)
        near = samples[in_view & (dist < 5.0)]
        if len(near) == 0:
            continue
        checked += len(near)
        rays = np.c_[near, np.tile([0.0, 0.0, -1.0], (len(near), 1))].astype(np.float32)
        crossings = scene.count_intersections(o3c.Tensor(rays)).numpy()
        assert (crossings % 2 == 0).all(), (i, (crossings % 2).sum(), len(near))
    grasp = int(np.argmin(closest))
    assert checked > 1000 and closest[grasp] < 2.0, closest  # it did reach the tissue
    _, at_rest = _scene(gt / "mesh" / "000000.ply")
    _, grasped = _scene(gt / "mesh" / f"{grasp:06d}.ply")
    dent = grasped[:, 2] - at_rest[:, 2]
    # Breathing moves every point by at most 3 mm; the push adds 2-4 mm where it grasps.
    assert dent.max() > 3.0 + 1.0 and dent.max() < 3.0 + 8.0, dent.max()


@pytest.mark.parametrize("deform", [-1.0, 25.0, float("nan")])
def test_bad_deform_is_rejected(deform):
    with pytest.raises(InputError, match="--deform"):
        SynthConfig(deform_mm=deform)


@pytest.mark.parametrize("argv, message", [(["--deform", "-2"], "--deform"), (["--deform", "50"], "0 to 20")])
def test_cli_rejects_bad_deform(tmp_path, capsys, argv, message):
    from endostereo.cli import main
    assert main(["synth", str(tmp_path / "x"), "--quiet", *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
