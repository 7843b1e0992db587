"""End to end on synthetic recordings with exact ground truth: ``endostereo reconstruct``'s
outputs, mesh accuracy and completeness, dropped occluded / visible pixels, raw-frame depth,
poses from a file and estimated, and STTR through the same pipeline.

The matcher is SGBM, whose accuracy on these recordings is known and steady, so the bounds
below are SGBM's; STTR's own run through the pipeline is checked separately.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from endostereo.cli import main
from endostereo.io.exr import read_exr
from endostereo.io.ply import read_mesh_ply
from endostereo.io.poses import read_poses
from endostereo.matching.consensus import RULES, TRUSTED_RULES
from endostereo.mesh_eval import surface_metrics, synthetic_reference_points
from endostereo.pipeline import ReconstructSettings, is_complete, reconstruct
from endostereo.synth.recording import SynthConfig, write_recording
from endostereo.synth.sensor import Effects

VISIBLE = 0  # ground_truth/occlusion PNG: 0 visible, 128 outside the right image, 255 occluded


def synth_case(folder: Path, **config) -> Path:
    write_recording(folder, SynthConfig(**config), progress=False)
    return folder


@pytest.fixture(scope="module")
def static_case(tmp_path_factory) -> Path:
    """Organs in front of a tissue wall (occlusions), fixed camera, no instruments (the true
    mesh is the whole scene), no photometric differences between the views."""
    return synth_case(tmp_path_factory.mktemp("static") / "case", size=(320, 256), frames=4, seed=3,
                      motion="static", instruments=0, effects=Effects.ideal())


@pytest.fixture(scope="module")
def static_run(static_case) -> Path:
    out = static_case / "endostereo"
    # No instruments in the scene: masks off, so the bounds below judge matching, filtering and
    # fusion alone (the segmenter has its own tests and benchmark).
    code = main(["reconstruct", str(static_case), "--matcher", "sgbm", "--depth-frame", "raw", "--quiet",
                 "--instrument-masks", "off"])
    assert code == 0
    return out


def test_outputs_units_and_report(static_run, static_case):
    out = static_run
    for name in ("mesh.ply", "trajectory.txt", "rectification.yaml", "report.json", "frames.jsonl"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "complete" and is_complete(out)
    assert report["frames"]["done"] == 4 and report["frames"]["skipped"] == {}
    assert report["settings"]["matching"]["matcher"] == "sgbm" and report["input"]["layout"] == "separate"
    assert report["input"]["fps"] == 25.0 and report["versions"]["open3d"]
    # The depth range follows the rig: nearest where the disparity is half the width.
    rectification = report["rectification"]
    near, far = rectification["depth_range_mm"]
    assert near == pytest.approx(rectification["focal_px"] * rectification["baseline_mm"] / (320 / 2), rel=1e-9)
    assert far == 250.0 and report["settings"]["filtering"]["depth_range_mm"] is None
    for i in range(4):
        depth = read_exr(out / "depth" / f"{i:06d}.exr")
        conf = read_exr(out / "confidence" / f"{i:06d}.exr")
        occ = cv2.imread(str(out / "occlusion" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth.shape == conf.shape == occ.shape == (256, 320) and occ.dtype == np.uint8
        assert np.isnan(depth).any() and np.nanmin(depth) >= near and np.nanmax(depth) <= far
        assert 0 <= conf.min() and conf.max() <= 1
    # The trajectory of a static camera is the identity at the frame times.
    traj = read_poses(out / "trajectory.txt")
    assert np.allclose(traj.pose(3, 0.12, 0.01), np.eye(4), atol=1e-6)
    # Rerun recording, when the Rerun sink is installed.
    if report["outputs"].get("recording"):
        assert (out / "recording.rrd").stat().st_size > 10_000


def test_seconds_per_stage_and_throughput_in_report(static_run):
    timing = json.loads((static_run / "report.json").read_text())["timing"]
    for stage in ("decode", "rectify", "match", "filter", "fuse", "write"):
        assert timing["stages"][stage]["total_s"] > 0, stage
    assert {"reader", "matcher", "fusion", "writer"} <= set(timing["thread_busy_s"])
    assert any(k.startswith("sink 0 (RerunSink)") for k in timing["thread_busy_s"])  # on its own thread
    assert timing["bottleneck"] in timing["thread_busy_s"]
    assert 0 < timing["matcher_busy_fraction"] <= 1.0
    assert timing["frames_per_s"] > 0 and timing["matcher_frames_per_s"] >= timing["frames_per_s"]


def test_mesh_accuracy_and_completeness_against_the_true_surface(static_run, static_case):
    mesh = read_mesh_ply(static_run / "mesh.ply")
    truth = read_mesh_ply(static_case / "ground_truth" / "mesh.ply")
    metrics = surface_metrics(mesh, truth, synthetic_reference_points(static_case, [0, 3]), threshold_mm=3.0)
    # Stated bounds (SGBM at 320 x 256, f = 253 px, B = 5.2 mm, 65-116 mm away: 0.3 px of
    # disparity noise is ~2 mm of depth): measured median 1.4 mm, completeness 0.98.
    assert metrics.accuracy_median_mm <= 2.0
    assert metrics.accuracy_p90_mm <= 5.0
    assert metrics.completeness >= 0.9


def test_occluded_pixels_dropped_visible_kept(static_run, static_case):
    occluded, visible = [], []
    for i in range(4):
        dropped = ~np.isfinite(read_exr(static_run / "depth" / f"{i:06d}.exr"))
        occ = cv2.imread(str(static_case / "ground_truth" / "occlusion" / f"{i:06d}.png"), cv2.IMREAD_GRAYSCALE)
        occluded.append(dropped[occ != VISIBLE])
        visible.append(dropped[occ == VISIBLE])
    occluded, visible = np.concatenate(occluded), np.concatenate(visible)
    assert occluded.size > 1000  # the case has occlusions to find
    assert occluded.mean() >= 0.80  # measured 0.90
    assert visible.mean() <= 0.05  # measured 0.02


def test_depth_matches_ground_truth_in_both_frames(static_run, static_case):
    for kind in ("depth", "depth_raw"):
        errors = []
        for i in range(4):
            est = read_exr(static_run / kind / f"{i:06d}.exr")
            truth = read_exr(static_case / "ground_truth" / kind / f"{i:06d}.exr")
            errors.append(np.abs(est - truth)[np.isfinite(est) & np.isfinite(truth)])
        errors = np.concatenate(errors)
        assert errors.size > 0.7 * 4 * 320 * 256, kind
        assert np.median(errors) < 2.5, kind  # measured 1.7 mm (rectified)


@pytest.fixture(scope="module")
def orbit_case(tmp_path_factory) -> Path:
    return synth_case(tmp_path_factory.mktemp("orbit") / "case", size=(320, 256), frames=4, seed=2,
                      motion="orbit", instruments=0, layout="images", effects=Effects.ideal())


def _pose_errors(trajectory: Path, truth: Path, frames: list[int], fps: float = 25.0) -> tuple[float, float]:
    est, gt = read_poses(trajectory), read_poses(truth)
    trans, rot = [], []
    for i in frames:
        e, g = est.pose(i, i / fps, 0.01), gt.pose(i, i / fps, 0.01)
        trans.append(np.linalg.norm(e[:3, 3] - g[:3, 3]))
        cos = np.clip((np.trace(e[:3, :3].T @ g[:3, :3]) - 1) / 2, -1, 1)
        rot.append(np.degrees(np.arccos(cos)))
    return max(trans), max(rot)


def test_poses_estimated_by_frame_to_model_tracking(orbit_case, tmp_path):
    settings = ReconstructSettings.load(orbit_case, matcher="sgbm", poses="estimate", rerun="off", progress=False)
    summary = reconstruct(orbit_case, tmp_path / "est", settings)
    assert summary.report["fusion"]["poses"] == "estimate"
    trans, rot = _pose_errors(tmp_path / "est" / "trajectory.txt", orbit_case / "ground_truth" / "poses.txt", [1, 2, 3])
    motion = np.linalg.norm(read_poses(orbit_case / "ground_truth" / "poses.txt").pose(3, 0, 1)[:3, 3])
    assert motion > 0.7  # the camera moves, so static poses would be this wrong
    assert trans < 0.4 and rot < 0.5  # measured ~0.1 mm, ~0.1 degree
    journal = [json.loads(l) for l in (tmp_path / "est" / "frames.jsonl").read_text().splitlines()]
    assert all(r["tracking_fitness"] > 0.3 for r in journal)


def test_poses_from_a_file(orbit_case, tmp_path):
    truth = orbit_case / "ground_truth" / "poses.txt"
    settings = ReconstructSettings.load(orbit_case, matcher="sgbm", poses=str(truth), rerun="off", progress=False,
                                        start=1, end=4)
    reconstruct(orbit_case, tmp_path / "file", settings)
    est, gt = read_poses(tmp_path / "file" / "trajectory.txt"), read_poses(truth)
    first = np.linalg.inv(gt.pose(1, 0, 1))  # the world is the first processed frame's camera
    for i in (1, 2, 3):
        assert np.allclose(est.pose(i, i / 25, 0.01), first @ gt.pose(i, 0, 1), atol=1e-5)


def test_sttr_through_the_pipeline_with_a_checkpoint(tmp_path):
    """Plumbing only: a tiny random STTR, saved and given as --model FILE (with SGBM, the default)."""
    from endostereo import sttr

    case = synth_case(tmp_path / "case", size=(160, 128), frames=2, seed=5, motion="static", layout="images")
    torch.manual_seed(0)
    model = sttr.build({"channel_dim": 16, "num_attn_layers": 1, "nheads": 2, "cal_num_blocks": 1,
                        "cal_feat_dim": 8, "cal_expansion_ratio": 2})
    weights = sttr.save(model, tmp_path / "tiny.pt")
    code = main(["reconstruct", str(case), "--out", str(tmp_path / "out"), "--model", str(weights),
                 "--rerun", "off", "--quiet", "--stride", "2", "--occlusion-threshold", "1.0", "--agreement", "1.5"])
    assert code == 0
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    # The default matcher: the checkpoint's STTR checked by SGBM, with the flags given.
    assert report["matcher"]["name"] == "sttr+sgbm" and report["matcher"]["agreement_px"] == 1.5
    assert report["matcher"]["sttr"]["stride"] == 2 and report["matcher"]["sgbm"]["name"] == "sgbm"
    assert report["frames"]["done"] == 2
    assert read_exr(tmp_path / "out" / "confidence" / "000001.exr").shape == (128, 160)
    # Each frame's journal line says how far STTR was shifted onto SGBM: at most twice the agreement.
    lines = [json.loads(line) for line in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert [line["index"] for line in lines] == [0, 1]
    assert all(abs(line["sttr_offset_px"]) <= 3.0 for line in lines)
    # ... and which share of the frame each of the consensus's rules decided: the trusted rules'
    # share is the share the confidence map trusts (up to the journal's rounding).
    for line in lines:
        shares = line["consensus_rules"]
        assert set(shares) <= set(RULES) and sum(shares.values()) == pytest.approx(1.0, abs=1e-3)
        trusted = (read_exr(tmp_path / "out" / "confidence" / f"{line['index']:06d}.exr") > 0).mean()
        assert sum(v for k, v in shares.items() if k in TRUSTED_RULES) == pytest.approx(trusted, abs=1e-3)


def test_default_sttr_weights_missing_is_a_clear_error(tmp_path, capsys):
    from endostereo.sttr.checkpoint import DEFAULT_WEIGHTS

    case = synth_case(tmp_path / "case", size=(160, 128), frames=1, seed=6, layout="images")
    code = main(["reconstruct", str(case), "--rerun", "off", "--quiet"])
    if DEFAULT_WEIGHTS.exists():
        assert code == 0
    else:
        assert code == 2
        assert "no default STTR weights" in capsys.readouterr().err
