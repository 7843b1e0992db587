"""Pose files: every format read, TUM written and read back, units, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from endostereo.errors import InputError
from endostereo.io.poses import matrix_to_quaternion, quaternion_to_matrix, read_poses, write_tum


def random_pose(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-np.pi, np.pi)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    pose = np.eye(4)
    pose[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    pose[:3, 3] = rng.uniform(-50, 50, 3)
    return pose


def test_quaternion_round_trip_including_half_turns():
    rng = np.random.default_rng(0)
    rotations = [random_pose(rng)[:3, :3] for _ in range(50)]
    rotations += [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in rotations:
        q = matrix_to_quaternion(R)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1)
        assert np.allclose(quaternion_to_matrix(q), R, atol=1e-9)


def test_tum_written_and_read_back_by_time(tmp_path):
    rng = np.random.default_rng(1)
    poses = [random_pose(rng) for _ in range(4)]
    times = [0.0, 0.04, 0.08, 0.12]
    path = write_tum(tmp_path / "traj.txt", times, poses, comment="test")
    assert path.read_text().startswith("# test\n# timestamp tx ty tz qx qy qz qw\n")
    table = read_poses(path)
    assert np.allclose(table.pose(2, 0.081, tolerance_s=0.02), poses[2], atol=1e-6)
    with pytest.raises(InputError, match="no pose within"):
        table.pose(9, 0.5, tolerance_s=0.02)


@pytest.mark.parametrize("layout", ["16", "17", "18", "4x4", "npy"])
def test_matrix_formats_are_indexed_by_frame(tmp_path, layout):
    rng = np.random.default_rng(2)
    poses = [random_pose(rng) for _ in range(3)]
    if layout == "npy":
        path = tmp_path / "poses.npy"
        np.save(path, np.stack(poses))
    else:
        path = tmp_path / "poses.txt"
        lines = ["# a comment line"]
        for i, p in enumerate(poses):
            flat = " ".join(f"{v:.12g}" for v in p.ravel())
            if layout == "16":
                lines.append(flat)
            elif layout == "17":
                lines.append(f"{i} {flat}")
            elif layout == "18":
                lines.append(f"{i} {i / 25:.4f} {flat}")
            else:
                lines += [" ".join(f"{v:.12g}" for v in row) for row in p]
        path.write_text("\n".join(lines) + "\n")
    table = read_poses(path)
    for i, p in enumerate(poses):
        assert np.allclose(table.pose(i, 0.0, 0.02), p)


def test_pose_unit_scales_translations(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [0.01, 0.0, -0.002]  # metres
    path = tmp_path / "p.txt"
    path.write_text(" ".join(map(str, pose.ravel())) + "\n")
    assert np.allclose(read_poses(path, unit="m").pose(0, 0, 1)[:3, 3], [10.0, 0.0, -2.0])


def test_bad_pose_files(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("1 2 3\n")
    with pytest.raises(InputError, match="3 numbers per line"):
        read_poses(path)
    not_rigid = np.eye(4)
    not_rigid[0, 0] = 2.0
    path.write_text(" ".join(map(str, not_rigid.ravel())) + "\n")
    with pytest.raises(InputError, match="not orthonormal"):
        read_poses(path)
    with pytest.raises(InputError, match="no pose for frame 5"):
        path.write_text(" ".join(map(str, np.eye(4).ravel())) + "\n")
        read_poses(path).pose(5, 0, 1)
    with pytest.raises(InputError, match="no such poses file"):
        read_poses(tmp_path / "missing.txt")
