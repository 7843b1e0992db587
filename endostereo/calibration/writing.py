"""Writing calibration files: our YAML, SCARED's YAML, OpenCV JSON, OpenCV intrinsics + extrinsics.

Every file is written atomically (beside its name, then renamed) and reads back bit for bit with
:func:`endostereo.calibration.formats.load`; foreign formats also carry the rectification OpenCV's
stereo sample writes (informative; never read back).
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from endostereo.calibration.formats import (
    EXTRINSICS_NAME, FORMAT_KEY, FORMAT_VERSION, FORMATS, INTRINSICS_NAME, JSON_NAME, OWN_NAME, SCARED_NAME, Format,
)
from endostereo.calibration.model import StereoCalibration
from endostereo.calibration.rectify import Rectification
from endostereo.errors import CalibrationError
from endostereo.plain import to_builtin


def _num(x: float) -> str:
    """Shortest text that reads back to the same float64 (Python's repr is round-trip exact)."""
    x = float(x)
    if not math.isfinite(x):
        raise CalibrationError(f"cannot write a non-finite value ({x}) to a calibration file")
    return repr(x)


def _cv_yaml_matrix(name: str, arr: np.ndarray) -> str:
    arr = np.atleast_2d(np.asarray(arr, dtype=np.float64))
    values = ", ".join(_num(v) for v in arr.ravel())
    return f"{name}: !!opencv-matrix\n   rows: {arr.shape[0]}\n   cols: {arr.shape[1]}\n   dt: d\n   data: [ {values} ]\n"


def _cv_yaml(entries: dict[str, Any]) -> str:
    """OpenCV FileStorage YAML text (``%YAML:1.0``), readable by cv2.FileStorage and :func:`load`."""
    lines = ["%YAML:1.0\n---\n"]
    for key, value in entries.items():
        if isinstance(value, np.ndarray):
            lines.append(_cv_yaml_matrix(key, value))
        elif isinstance(value, str):
            lines.append(f'{key}: "{value}"\n')
        elif isinstance(value, (int, np.integer)):
            lines.append(f"{key}: {int(value)}\n")
        else:
            lines.append(f"{key}: {_num(value)}\n")
    return "".join(lines)


def _foreign_extras(calib: StereoCalibration) -> dict[str, Any]:
    return {
        "image_width": calib.width, "image_height": calib.height,
        "distortion_model": calib.distortion_model, "units": calib.units,
    }


def _pinhole_keys(calib: StereoCalibration, k: str) -> dict[str, np.ndarray]:
    return {
        f"{k}1": calib.K1, "D1": calib.D1.reshape(1, -1), f"{k}2": calib.K2, "D2": calib.D2.reshape(1, -1),
    }


def _rectification_keys(calib: StereoCalibration) -> dict[str, Any]:
    """R1, R2, P1, P2, Q as OpenCV's stereo sample writes them (informative; never read back)."""
    rect = Rectification.from_calibration(calib)
    return {**{k: np.asarray(getattr(rect, k)) for k in ("R1", "R2", "P1", "P2", "Q")}, "rect_alpha": rect.alpha}


def _own_text(calib: StereoCalibration) -> str:
    def listed(a: np.ndarray) -> list:
        return np.asarray(a, dtype=np.float64).tolist()

    doc = {
        "format": FORMAT_KEY,
        "version": FORMAT_VERSION,
        "units": calib.units,
        "image_size": {"width": calib.width, "height": calib.height},
        "distortion_model": calib.distortion_model,
        "camera1": {"name": "left", "K": listed(calib.K1), "D": listed(calib.D1)},
        "camera2": {"name": "right", "K": listed(calib.K2), "D": listed(calib.D2)},
        "R": listed(calib.R),
        "T": listed(calib.T),
        "metadata": to_builtin({k: v for k, v in calib.metadata.items() if k != "source"}),
    }
    header = (
        "# endostereo stereo calibration. Camera 1 = left. X2 = R @ X1 + T (T in `units`).\n"
        "# K in px; D: opencv k1 k2 p1 p2 k3 | rational k1 k2 p1 p2 k3 k4 k5 k6 | fisheye k1..k4.\n"
    )
    return header + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)


def _json_text(calib: StereoCalibration) -> str:
    def mat(a: np.ndarray) -> dict:
        a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        return {"type_id": "opencv-matrix", "rows": a.shape[0], "cols": a.shape[1], "dt": "d",
                "data": [float(v) for v in a.ravel()]}

    doc: dict[str, Any] = {"image_size": mat(np.array([[calib.height], [calib.width]], dtype=np.float64))}
    doc.update({k: mat(v) for k, v in _pinhole_keys(calib, "K").items()})
    doc.update({"R": mat(calib.R), "T": mat(calib.T.reshape(3, 1))})
    rect = _rectification_keys(calib)
    doc.update({k: (mat(v) if isinstance(v, np.ndarray) else v) for k, v in rect.items()})
    doc.update({"distortion_model": calib.distortion_model, "units": calib.units})
    return json.dumps(doc, indent=4) + "\n"


def _opencv_paths(path: Path) -> tuple[Path, Path]:
    """(intrinsics, extrinsics) file paths for ``save(..., format="opencv")``."""
    if path.is_dir() or not path.suffix:
        return path / INTRINSICS_NAME, path / EXTRINSICS_NAME
    if "extrinsics" in path.name:
        return path.with_name(path.name.replace("extrinsics", "intrinsics")), path
    if "intrinsics" in path.name:
        return path, path.with_name(path.name.replace("intrinsics", "extrinsics"))
    return path.parent / INTRINSICS_NAME, path.parent / EXTRINSICS_NAME


def save(calib: StereoCalibration, path: str | Path, format: Format = "endostereo") -> Path:
    """Write ``calib`` to ``path`` in ``format``; returns the path :func:`load` should be given.

    ``path`` may be a folder (an existing one, or a name without suffix): the format's usual name
    is used inside it (``calibration.yaml``, ``endoscope_calibration.yaml``, ``calibration.json``).
    ``format="opencv"`` writes ``intrinsics.yml`` and ``extrinsics.yml``: ``path`` is their folder
    or one of the two files (the other is named by swapping intrinsics/extrinsics). Parent folders
    are created. The texts are composed completely before anything is written.
    """
    if format not in FORMATS:
        raise CalibrationError(f"unknown calibration format {format!r}; choose one of {', '.join(FORMATS)}")
    path = Path(path)
    if format != "opencv" and (path.is_dir() or not path.suffix):
        path = path / {"endostereo": OWN_NAME, "scared": SCARED_NAME, "json": JSON_NAME}[format]
    if format == "endostereo":
        files = {path: _own_text(calib)}
    elif format == "scared":
        entries = {**_pinhole_keys(calib, "M"), "R": calib.R, "T": calib.T.reshape(3, 1), **_foreign_extras(calib)}
        files = {path: _cv_yaml(entries)}
    elif format == "json":
        files = {path: _json_text(calib)}
    else:
        intr, extr = _opencv_paths(path)
        files = {
            intr: _cv_yaml({**_pinhole_keys(calib, "M"), **_foreign_extras(calib)}),
            extr: _cv_yaml({"R": calib.R, "T": calib.T.reshape(3, 1), **_rectification_keys(calib)}),
        }
    for target, text in files.items():
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text, encoding="utf-8")
    return next(iter(files))
