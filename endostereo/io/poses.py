"""Camera pose files: reading the formats users bring, writing ``trajectory.txt`` (TUM).

A pose is a 4 x 4 ``world_from_cam`` matrix of the raw left camera (the calibration's camera 1),
translation in mm unless a unit is given. Formats read (``#`` starts a comment line):

* 16 numbers per line: a row-major 4 x 4 matrix for frame 0, 1, 2, ... (one line per frame);
* 17 numbers per line: ``frame m00 .. m33``;
* 18 numbers per line: ``frame time_s m00 .. m33`` (``endostereo synth``'s ``poses.txt``);
* 4 numbers per line, four lines per frame: stacked 4 x 4 matrices (SCARED-style text dumps);
* 8 numbers per line: TUM ``timestamp tx ty tz qx qy qz qw``, matched to frames by time;
* ``.npy``: an N x 4 x 4 array, frame i = entry i.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endostereo.errors import InputError

UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def quaternion_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """3 x 3 rotation of a unit quaternion given as (qx, qy, qz, qw)."""
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) with qw >= 0 of a 3 x 3 rotation (Shepperd's method, stable everywhere)."""
    R = np.asarray(R, dtype=np.float64)
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q if q[3] >= 0 else -q


@dataclass(frozen=True)
class PoseTable:
    """Poses read from a file: by frame index, or (TUM) by timestamp.

    Attributes:
        path: the file.
        by_index: frame index -> 4 x 4 world_from_cam (mm), when the file is indexed by frame.
        times_s, by_time: TUM timestamps (sorted) and their poses, when indexed by time.
    """

    path: Path
    by_index: dict[int, np.ndarray] | None = None
    times_s: np.ndarray | None = None
    by_time: list[np.ndarray] | None = None

    def pose(self, index: int, time_s: float, tolerance_s: float) -> np.ndarray:
        """Pose of frame ``index`` at ``time_s``; TUM entries match within ``tolerance_s``."""
        if self.by_index is not None:
            if index not in self.by_index:
                raise InputError(f"{self.path} has no pose for frame {index} ({len(self.by_index)} poses)")
            return self.by_index[index]
        i = int(np.argmin(np.abs(self.times_s - time_s)))
        if abs(self.times_s[i] - time_s) > tolerance_s:
            raise InputError(
                f"{self.path} has no pose within {tolerance_s * 1000:.0f} ms of frame {index} "
                f"(t = {time_s:.3f} s; nearest timestamp {self.times_s[i]:.3f} s)"
            )
        return self.by_time[i]


def _rows(path: Path) -> list[list[float]]:
    rows = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.split("#", 1)[0].replace(",", " ").strip()
        if not text:
            continue
        try:
            rows.append([float(v) for v in text.split()])
        except ValueError as exc:
            raise InputError(f"{path}:{number}: not a line of numbers ({exc})") from exc
    return rows


def _check(pose: np.ndarray, path: Path, where: str) -> np.ndarray:
    if not np.all(np.isfinite(pose)) or not np.allclose(pose[3], [0, 0, 0, 1], atol=1e-6):
        raise InputError(f"{path} {where}: not a rigid 4 x 4 pose (last row must be 0 0 0 1)")
    R = pose[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
        raise InputError(f"{path} {where}: the rotation part is not orthonormal")
    return pose


def read_poses(path: str | Path, unit: str = "mm") -> PoseTable:
    """Read a pose file (formats in the module docstring); translations scaled to mm.

    Raises:
        InputError: missing file, unknown layout, or a matrix that is not a rigid transform.
    """
    path = Path(path)
    if unit not in UNITS_MM:
        raise InputError(f"unknown pose unit {unit!r}; choose one of {', '.join(UNITS_MM)}")
    if not path.is_file():
        raise InputError(f"{path}: no such poses file")
    scale = UNITS_MM[unit]

    def scaled(pose: np.ndarray, where: str) -> np.ndarray:
        pose = _check(np.asarray(pose, dtype=np.float64).reshape(4, 4).copy(), path, where)
        pose[:3, 3] *= scale
        return pose

    if path.suffix.lower() == ".npy":
        arr = np.load(path)
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise InputError(f"{path}: expected an N x 4 x 4 array, got shape {arr.shape}")
        return PoseTable(path, by_index={i: scaled(p, f"entry {i}") for i, p in enumerate(arr)})
    rows = _rows(path)
    if not rows:
        raise InputError(f"{path}: no poses")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise InputError(f"{path}: lines hold different counts of numbers ({sorted(widths)})")
    width = widths.pop()
    if width == 16:
        return PoseTable(path, by_index={i: scaled(r, f"line {i + 1}") for i, r in enumerate(rows)})
    if width in (17, 18):
        return PoseTable(path, by_index={int(r[0]): scaled(r[width - 16:], f"frame {int(r[0])}") for r in rows})
    if width == 4:
        if len(rows) % 4:
            raise InputError(f"{path}: {len(rows)} rows of 4 numbers is not a whole number of 4 x 4 matrices")
        return PoseTable(path, by_index={i: scaled(rows[4 * i:4 * i + 4], f"matrix {i}") for i in range(len(rows) // 4)})
    if width == 8:
        table = np.asarray(rows, dtype=np.float64)
        table = table[np.argsort(table[:, 0])]
        poses = []
        for r in table:
            pose = np.eye(4)
            pose[:3, :3] = quaternion_to_matrix(r[4:8])
            pose[:3, 3] = r[1:4]
            poses.append(scaled(pose, f"t = {r[0]}"))
        return PoseTable(path, times_s=table[:, 0], by_time=poses)
    raise InputError(
        f"{path}: {width} numbers per line is no pose format endostereo reads (16: a 4 x 4 per line, "
        "17/18: frame [time] + 4 x 4, 4: stacked 4 x 4 rows, 8: TUM t tx ty tz qx qy qz qw)"
    )


def write_tum(path: str | Path, times_s: list[float], poses: list[np.ndarray], comment: str = "") -> Path:
    """Write poses in TUM format (``timestamp tx ty tz qx qy qz qw``), translation in mm, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for t, pose in zip(times_s, poses):
        q = matrix_to_quaternion(pose[:3, :3])
        tx, ty, tz = pose[:3, 3]
        lines.append(f"{t:.6f} {tx:.6f} {ty:.6f} {tz:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path
