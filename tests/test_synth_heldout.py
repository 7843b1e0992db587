"""The held-out scene family (`endostereo synth --family heldout`): exact ground truth for its
analytic shapes, its own rig ranges, reproducible, runs through `reconstruct`, never trains."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from endostereo.errors import InputError
from endostereo.synth.dataset import SyntheticStereoDataset
from endostereo.synth.heldout_scene import (HELDOUT_RIG, MIN_HELDOUT_DEPTH_MM, Superellipsoid, WavyWall,
                                            sample_heldout_scene, tissue_mesh)
from endostereo.synth.heldout_shading import sample_appearance
from endostereo.synth.materials import sample_materials
from endostereo.synth.noise import NoiseField
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.render import StereoRenderer
from endostereo.synth.rig import sample_rig
from endostereo.synth.scene import Scene
from endostereo.synth.sensor import Effects
from endostereo.synth.truth import OCCLUDED, OUTSIDE, VISIBLE, stereo_truth

SIZE = (128, 96)
WALL_MM = 70.0
SPHERE_C_MM, SPHERE_R_MM = np.array([3.0, -2.0, 32.0]), 7.0


def _ray_sphere(origin: np.ndarray, dirs: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Nearest positive t of ``origin + t dirs`` on the sphere (N,), NaN where the ray misses."""
    oc = origin - centre
    a = np.einsum("ij,ij->i", dirs, dirs)
    b = 2.0 * dirs @ oc
    c = oc @ oc - radius ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, (-b - np.sqrt(disc)) / (2 * a), np.nan)


def _rim(mask: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` or not with an 8-neighbour on the other side."""
    out = np.zeros_like(mask)
    for shift in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)):
        out |= mask != np.roll(mask, shift, (0, 1))
    return out


@pytest.fixture(scope="module")
def sphere_scene():
    """A sphere 32 mm away in front of a flat wall 70 mm away, seen by a held-out rig."""
    rng = np.random.default_rng(5)
    rig = sample_rig(rng, SIZE, HELDOUT_RIG)
    wall = WavyWall(WALL_MM, np.zeros(2), 0.0, np.zeros((0, 4)))
    sphere = Superellipsoid(SPHERE_C_MM, np.full(3, SPHERE_R_MM), (1.0, 1.0), np.eye(3))
    tissue = tissue_mesh(wall, [sphere], 90.0, 60)
    scene = Scene(tissue, (), sample_materials(rng), NoiseField(rng), 32.0, appearance=sample_appearance(rng))
    renderer = StereoRenderer(scene, rig, Effects(noise=0.0)).at(0.0)
    left, right = renderer.cast("rect_left", np.eye(4)), renderer.cast("rect_right", np.eye(4))
    truth = stereo_truth(rig.rect, left, right, renderer.caster)
    # Analytic expectation: rectified left pixel (u, v) looks along R1^T K^-1 [u v 1] (z = 1 in
    # the rectified camera, so t is the depth); the first of the sphere and the plane z = 70.
    w, h = SIZE
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rect_dirs = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(rig.rect.P1[:3, :3]).T
    dirs = rect_dirs @ rig.rect.R1  # rows: R1^T d
    t_sphere = _ray_sphere(np.zeros(3), dirs, SPHERE_C_MM, SPHERE_R_MM)
    t_wall = WALL_MM / dirs[:, 2]
    on_sphere = np.isfinite(t_sphere)
    depth = np.where(on_sphere, t_sphere, t_wall)
    return rig, truth, dirs, depth.reshape(h, w), on_sphere.reshape(h, w), t_wall.reshape(h, w)


def test_sphere_depth_and_disparity_are_analytic(sphere_scene):
    rig, truth, _, depth, on_sphere, _ = sphere_scene
    f, baseline = rig.rect.P1[0, 0], -rig.rect.P2[0, 3] / rig.rect.P2[0, 0]
    # The sphere's centre pixel: the centre projected through the rectified left camera.
    x = rig.rect.P1[:3, :3] @ (rig.rect.R1 @ SPHERE_C_MM)
    u, v = (int(round(c)) for c in x[:2] / x[2])
    assert on_sphere[v, u]
    assert truth.depth_mm[v, u] == pytest.approx(depth[v, u], abs=2e-3)
    assert truth.disparity_px[v, u] == pytest.approx(f * baseline / depth[v, u], abs=1e-3)
    assert depth[v, u] < SPHERE_C_MM[2] - 0.9 * SPHERE_R_MM  # it is the front of the sphere
    # Everywhere away from the silhouette (the tessellated rim), sphere and wall alike.
    interior = ~_rim(on_sphere)
    err = np.abs(truth.depth_mm - depth)[interior]
    assert interior.sum() > 0.9 * on_sphere.size and err.max() < 5e-3, err.max()
    np.testing.assert_allclose(truth.disparity_px, f * baseline / truth.depth_mm, rtol=1e-5)


def test_occlusion_marks_the_sphere_shadow(sphere_scene):
    """A wall pixel is hidden from the right camera iff the segment from its point to the right
    camera's centre passes within the sphere's radius of its centre (checked with a 2 % margin)."""
    rig, truth, dirs, depth, on_sphere, t_wall = sphere_scene
    w, h = SIZE
    points = dirs * t_wall.reshape(-1, 1)
    centre_r = -rig.calib.R.T @ rig.calib.T
    seg = centre_r - points
    s = np.clip(np.einsum("ij,ij->i", SPHERE_C_MM - points, seg) / np.einsum("ij,ij->i", seg, seg), 0.0, 1.0)
    miss = np.linalg.norm(points + s[:, None] * seg - SPHERE_C_MM, axis=1).reshape(h, w)
    f, baseline = rig.rect.P1[0, 0], -rig.rect.P2[0, 3] / rig.rect.P2[0, 0]
    x_right = np.arange(w)[None, :] - f * baseline / depth
    wall = ~on_sphere & ~_rim(on_sphere) & (np.abs(miss - SPHERE_R_MM) > 0.02 * SPHERE_R_MM)
    hidden = wall & (miss < SPHERE_R_MM)
    outside = x_right < -0.5
    assert hidden.sum() > 30 and (wall & ~hidden & ~outside).sum() > 1000
    assert (truth.occlusion[hidden & ~outside] == OCCLUDED).all()
    assert (truth.occlusion[wall & ~hidden & ~outside] == VISIBLE).all()
    assert (truth.occlusion[outside & (x_right < -0.6)] == OUTSIDE).all()


def test_rig_ranges_over_20_seeds():
    """Baselines 3-6 mm (some below the training family's 4 mm), focal lengths 0.57-1.06 x width,
    and distortion that every pixel of a 1280 x 1024 sensor can be undistorted through."""
    w, h = 1280, 1024
    baselines, focal = [], []
    for seed in range(20):
        rig = sample_rig(np.random.default_rng(seed), (w, h), HELDOUT_RIG)
        c = rig.calib
        baselines.append(float(np.linalg.norm(c.T)))
        focal.append(c.K1[0, 0] / w)
        for K, D in ((c.K1, c.D1), (c.K2, c.D2)):
            k1, k2 = D[0], D[1]
            corner = max(np.hypot((x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1]) for x in (0, w) for y in (0, h))
            r = np.linspace(0.0, 3.0, 30001)
            r_d = r * (1 + k1 * r ** 2 + k2 * r ** 4)
            rises = np.diff(r_d) > 0
            top = r_d[np.argmin(rises)] if not rises.all() else r_d[-1]
            assert top > corner, (seed, k1, k2, corner)
    assert all(3.0 <= b <= 6.0 for b in baselines) and min(baselines) < 4.0, baselines
    assert all(0.57 <= f <= 1.06 for f in focal) and max(focal) - min(focal) > 0.2, focal


def test_scenes_come_near_but_never_closer_than_15_mm():
    half_fov = np.array([0.55, 0.45])
    near_seeds = 0
    for seed in range(8):
        scene = sample_heldout_scene(np.random.default_rng(seed), half_fov, instruments=0, cells=80)
        v = scene.tissue.vertices.astype(float)
        assert v[:, 2].min() >= MIN_HELDOUT_DEPTH_MM - 1e-3
        in_view = (np.abs(v[:, 0] / v[:, 2]) < half_fov[0]) & (np.abs(v[:, 1] / v[:, 2]) < half_fov[1])
        near_seeds += bool((v[in_view, 2] < 40.0).any())
    assert near_seeds >= 2


@pytest.fixture(scope="module")
def heldout_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("heldout") / "rec"
    config = SynthConfig(size=(96, 80), frames=2, seed=4, family="heldout", layout="images", instruments=1)
    return out, config, write_recording(out, config, progress=False)


def test_same_seed_same_recording_and_the_layout_of_the_default(heldout_recording, tmp_path):
    out, config, summary = heldout_recording
    again = tmp_path / "again"
    write_recording(again, config, progress=False)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert all((out / p).read_bytes() == (again / p).read_bytes() for p in files)
    default = tmp_path / "default"
    write_recording(default, SynthConfig(size=(96, 80), frames=2, seed=4, layout="images", instruments=1),
                    progress=False)
    # Everything the default family writes, and not the same pictures.
    assert files == sorted(p.relative_to(default) for p in default.rglob("*") if p.is_file())
    assert (out / "left/000000.png").read_bytes() != (default / "left/000000.png").read_bytes()
    manifest = yaml.safe_load((out / "endostereo.yaml").read_text())
    assert manifest["synthetic"]["family"] == "heldout"
    assert "family" not in yaml.safe_load((default / "endostereo.yaml").read_text())["synthetic"]
    assert 3.0 <= summary.baseline_mm <= 6.0


def test_dataset_refuses_the_heldout_family():
    with pytest.raises(InputError, match="held-out family is for reporting"):
        SyntheticStereoDataset(size=(96, 64), length=2, family="heldout")
    with pytest.raises(InputError, match="--family"):
        SynthConfig(family="other")


def test_reconstruct_sgbm_completes_on_heldout(heldout_recording, tmp_path):
    from endostereo.cli import main

    out, _, _ = heldout_recording
    code = main(["reconstruct", str(out), "--out", str(tmp_path / "o"), "--matcher", "sgbm", "--rerun", "off",
                 "--quiet", "--instrument-masks", "off"])
    assert code == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["status"] == "complete" and report["frames"]["done"] == 2
