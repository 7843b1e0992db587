"""Review apps built on the library: runs side by side, and a synthetic case against its truth."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import rerun as rr

from endostereo.io.exr import write_exr
from tests.conftest import REPO
from tests.test_rerun_sink import frame_values, record_run, synthetic_frame, synthetic_mesh

FRAMES = 3
OFFSET_MM = 0.2


def run_app(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "apps" / name), *map(str, args)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)


def test_compare_runs_puts_runs_side_by_side(tmp_path):
    for name in ("sttr", "sgbm"):
        record_run(tmp_path / name / "endostereo" / "recording.rrd", FRAMES, size=(160, 128))
    out = tmp_path / "compare.rrd"
    done = run_app("compare_runs.py", tmp_path / "sttr", tmp_path / "sgbm" / "endostereo", "--out", out)
    assert done.returncode == 0, done.stderr
    assert "sttr, sgbm" in done.stdout
    reader = rr.chunk.RrdReader(out)
    store = reader.store()
    paths = set(store.schema().entity_paths())
    for label in ("sttr", "sgbm"):
        assert {f"/{label}/world/points", f"/{label}/world/camera/left/depth", f"/{label}/world/mesh"} <= paths
        assert frame_values(store, f"/{label}/world/camera/left/image") == list(range(FRAMES))
    assert not any(p.startswith("/world") for p in paths)
    assert len(reader.blueprints()) == 1


def test_compare_runs_refuses_a_single_run(tmp_path):
    record_run(tmp_path / "a" / "recording.rrd", 1, size=(160, 128))
    done = run_app("compare_runs.py", tmp_path / "a", "--out", tmp_path / "c.rrd")
    assert done.returncode == 2 and "at least two runs" in done.stderr


def _synthetic_case(root: Path) -> tuple[Path, Path]:
    """A case in the layout of 'endostereo synth' and a run in the layout of 'endostereo
    reconstruct': the run's depth is the truth + OFFSET_MM where kept, NaN where dropped."""
    case, run = root / "case", root / "case" / "endostereo"
    gt = case / "ground_truth"
    for i in range(FRAMES):
        frame = synthetic_frame(i, (160, 128))
        name = f"{i:06d}"
        true_depth = frame.depth_mm.copy()
        true_depth[~frame.keep] = 65.0  # the truth has depth everywhere; the run dropped these
        write_exr(gt / "depth" / f"{name}.exr", true_depth)
        occlusion = np.where(frame.occlusion_prob > 0.5, 255, 0).astype(np.uint8)
        (gt / "occlusion").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(gt / "occlusion" / f"{name}.png"), occlusion)
        write_exr(run / "depth" / f"{name}.exr", np.where(frame.keep, true_depth + OFFSET_MM, np.nan))
    m = synthetic_mesh()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices.astype(np.float64)),
                                     o3d.utility.Vector3iVector(m.triangles))
    o3d.io.write_triangle_mesh(str(gt / "mesh.ply"), mesh)
    record_run(run / "recording.rrd", FRAMES, size=(160, 128))
    return case, run


def test_synthetic_truth_adds_error_maps_and_drop_outcomes(tmp_path):
    case, run = _synthetic_case(tmp_path)
    done = run_app("synthetic_truth.py", case)
    assert done.returncode == 0, done.stderr
    rows = [line.split() for line in done.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert [int(r[0]) for r in rows] == list(range(FRAMES))
    for r in rows:
        assert float(r[1]) == pytest.approx(OFFSET_MM, abs=1e-3)  # median |error|
        assert r[3] == "100.0%" and r[4] == "0.0%"  # every occluded pixel dropped, no visible one
    out = run / "truth.rrd"
    store = rr.chunk.RrdReader(out).store()
    paths = set(store.schema().entity_paths())
    assert {"/world/points", "/world/mesh", "/world/truth/mesh"} <= paths  # the run and the true surface
    for layer in ("depth", "error", "outcome"):
        assert frame_values(store, f"/world/camera/left/truth/{layer}") == list(range(FRAMES))
    assert frame_values(store, "/stats/truth/error_mm/median") == list(range(FRAMES))
    chunks = [c for c in store.stream().to_chunks() if c.entity_path == "/stats/truth/drops/hidden_dropped"]
    values = [v for c in chunks for v in c.to_record_batch().column("Scalars:scalars").to_pylist()]
    assert values == [[1.0]] * FRAMES


def test_synthetic_truth_scores_instrument_masks(tmp_path):
    case, run = _synthetic_case(tmp_path)
    truth = np.zeros((128, 160), np.uint8)
    truth[20:60, 40:80] = 255  # 1600 px of instrument
    masked = np.zeros_like(truth)
    masked[20:60, 60:100] = 255  # half of it found, 800 px of tissue masked: IoU 800 / 2400
    for i in range(FRAMES):
        for folder, mask in ((case / "ground_truth" / "instrument", truth), (run / "instrument", masked)):
            folder.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / f"{i:06d}.png"), mask)
    done = run_app("synthetic_truth.py", case)
    assert done.returncode == 0, done.stderr
    assert "instrument IoU" in done.stdout
    rows = [line.split() for line in done.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert [float(r[5]) for r in rows] == pytest.approx([1 / 3] * FRAMES, abs=1e-3)
    store = rr.chunk.RrdReader(run / "truth.rrd").store()
    assert frame_values(store, "/world/camera/left/truth/instruments") == list(range(FRAMES))
    assert frame_values(store, "/stats/truth/instrument_iou") == list(range(FRAMES))


def _plane_ply(path: Path, z_mm: float) -> None:
    """A 40 x 40 mm square at depth ``z_mm`` (two triangles), as Open3D writes PLY."""
    corners = np.array([[-20, -20, z_mm], [20, -20, z_mm], [20, 20, z_mm], [-20, 20, z_mm]], np.float64)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(corners),
                                     o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))
    path.parent.mkdir(parents=True, exist_ok=True)
    assert o3d.io.write_triangle_mesh(str(path), mesh)


def test_synthetic_truth_shows_a_moving_true_surface_on_the_timeline(tmp_path):
    # Moving tissue: ground_truth/mesh/NNNNNN.ply per frame (here frames 0 and 2, two planes).
    case, run = _synthetic_case(tmp_path)
    _plane_ply(case / "ground_truth" / "mesh" / "000000.ply", 60.0)
    _plane_ply(case / "ground_truth" / "mesh" / "000002.ply", 75.0)
    done = run_app("synthetic_truth.py", case)
    assert done.returncode == 0, done.stderr
    store = rr.chunk.RrdReader(run / "truth.rrd").store()
    assert frame_values(store, "/world/truth/mesh") == [0, 2]
    chunks = [c for c in store.stream().to_chunks() if c.entity_path == "/world/truth/mesh"]
    # No static truth mesh (frame 0's mesh.ply would hide the timeline's).
    assert all("frame" in c.timeline_names for c in chunks)
    z_by_frame = {}
    for c in chunks:
        batch = c.to_record_batch()
        for frame, positions in zip(batch.column("frame").to_pylist(),
                                    batch.column("Mesh3D:vertex_positions").to_pylist()):
            z_by_frame[frame] = sorted({round(p[2], 3) for p in positions})
    assert z_by_frame == {0: [60.0], 2: [75.0]}


def test_synthetic_truth_names_what_is_missing(tmp_path):
    record_run(tmp_path / "run" / "recording.rrd", 1, size=(160, 128))
    done = run_app("synthetic_truth.py", tmp_path, "--run", tmp_path / "run")
    assert done.returncode == 2 and "ground_truth" in done.stderr
