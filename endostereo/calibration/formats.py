"""Reading stereo calibration files (writing them: :mod:`endostereo.calibration.writing`).

Formats (``load`` detects which from the content, not the name):

``endostereo``
    Our own versioned YAML (``calibration.yaml``, key ``format: endostereo-calibration``):
    units, image size, distortion model, both cameras, R, T and free-form metadata.
``scared``
    SCARED's ``endoscope_calibration.yaml``: OpenCV FileStorage YAML with ``M1, D1, M2, D2, R,
    T``; both ``%YAML:1.0`` (what OpenCV writes) and ``%YAML 1.2`` headers are read. It carries
    no image size.
``json``
    OpenCV FileStorage JSON with ``K1, D1, K2, D2, R, T`` (the SCARED toolkit's
    ``calibration.json``). Its ``image_size`` is a 2 x 1 matrix ``[height, width]`` (the toolkit
    stores ``image.shape[:2]``).
``opencv``
    OpenCV's stereo sample pair ``intrinsics.yml`` (``M1, D1, M2, D2``) + ``extrinsics.yml``
    (``R, T, R1, R2, P1, P2, Q``); ``load`` takes either file or their folder.

Foreign formats do not name a distortion model or units: 8 coefficients read as ``rational``, 5
as ``opencv``, 4 as ``opencv`` with ``k3 = 0`` appended (pass ``distortion_model="fisheye"`` for a
fisheye file), units as mm. So that every format round-trips exactly, ``writing.save`` adds the keys
``distortion_model``, ``units`` and the image size (``image_width``/``image_height`` in YAML,
``image_size`` in JSON) to foreign files; OpenCV readers ignore keys they do not ask for. Floats
are written with 17 significant digits, so a round trip is bit-exact.

Image size: when a file has none (SCARED), pass ``image_size=(width, height)``, the size of the
frames the calibration is for (``endostereo reconstruct`` passes its video frame size). Without
it :func:`load` raises :class:`CalibrationError`; it never guesses from the principal point.
When the file has a size and ``image_size`` is given too, they must agree.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from endostereo.calibration.model import StereoCalibration
from endostereo.errors import CalibrationError

Format = Literal["endostereo", "scared", "opencv", "json"]
FORMATS: tuple[str, ...] = ("endostereo", "scared", "opencv", "json")

#: Key that marks our own file, and its current version.
FORMAT_KEY = "endostereo-calibration"
FORMAT_VERSION = 1

#: Default file names per format, in the order :func:`find_in_dir` looks for them.
OWN_NAME = "calibration.yaml"
SCARED_NAME = "endoscope_calibration.yaml"
JSON_NAME = "calibration.json"
INTRINSICS_NAME = "intrinsics.yml"
EXTRINSICS_NAME = "extrinsics.yml"

_DIRECTIVE = re.compile(r"^\s*%YAML[:\s]\s*\d+\.\d+\s*$", re.MULTILINE)


# -- reading ------------------------------------------------------------------------------
class _OpenCVLoader(yaml.SafeLoader):
    """Safe YAML loader that understands OpenCV FileStorage's ``!!opencv-matrix`` nodes."""


def _construct_cv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> np.ndarray:
    fields = loader.construct_mapping(node, deep=True)
    return _matrix_from_fields(fields)


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_cv_matrix)


def _matrix_from_fields(fields: dict) -> np.ndarray:
    try:
        rows, cols = int(fields["rows"]), int(fields["cols"])
        data = np.asarray(fields["data"], dtype=np.float64).ravel()
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"malformed opencv-matrix ({exc})") from exc
    if data.size != rows * cols:
        raise ValueError(f"opencv-matrix has {data.size} values for {rows} x {cols}")
    return data.reshape(rows, cols)


def _json_matrices(obj: Any) -> Any:
    """Turn ``{"type_id": "opencv-matrix", ...}`` objects of OpenCV JSON into arrays."""
    if isinstance(obj, dict):
        if obj.get("type_id") == "opencv-matrix":
            return _matrix_from_fields(obj)
        return {k: _json_matrices(v) for k, v in obj.items()}
    return obj


def _read_mapping(path: Path) -> dict:
    """Parse a YAML (any OpenCV header) or JSON file into a dict; CalibrationError if not."""
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"cannot read calibration file {path}: {exc}") from exc
    try:
        if text.lstrip().startswith("{"):
            data = _json_matrices(json.loads(text))
        else:
            # PyYAML reads neither OpenCV's "%YAML:1.0" nor a "%YAML 1.2" directive.
            data = yaml.load(_DIRECTIVE.sub("", text, count=1), Loader=_OpenCVLoader)
    except (yaml.YAMLError, json.JSONDecodeError, ValueError) as exc:
        raise CalibrationError(f"calibration file {path} is not valid YAML/JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"calibration file {path} holds no key/value mapping")
    return data


def _get(data: dict, path: Path, *names: str) -> Any:
    """The first of ``names`` present in ``data``; CalibrationError naming the file if none is."""
    for name in names:
        if name in data:
            return data[name]
    raise CalibrationError(f"calibration file {path} lacks the key {' or '.join(names)}")


def _array(value: Any, path: Path, name: str, size: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: {name} is not numeric ({exc})") from exc
    if size is not None and arr.size != size:
        raise CalibrationError(f"{path}: {name} has {arr.size} values, expected {size}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: {name} contains NaN or infinite values")
    return arr


def _distortion_model(d1: np.ndarray, d2: np.ndarray, declared: str | None, path: Path) -> str:
    if declared is not None:
        return declared
    n = {d1.size, d2.size}
    if n == {8}:
        return "rational"
    if n <= {4, 5}:
        return "opencv"
    raise CalibrationError(
        f"{path}: distortion vectors with {d1.size} and {d2.size} coefficients are not supported "
        "(expected 4/5 opencv, 8 rational or 4 fisheye)"
    )


def _coefficients(d: np.ndarray, model: str) -> np.ndarray:
    """OpenCV reads 4 pinhole coefficients as k1 k2 p1 p2 with k3 = 0; make that explicit."""
    d = d.ravel()
    return np.append(d, 0.0) if model == "opencv" and d.size == 4 else d


def _size_from_file(data: dict, path: Path) -> tuple[int, int] | None:
    """(width, height) stored in a foreign file, or None when it has none."""
    if "image_width" in data and "image_height" in data:
        return int(data["image_width"]), int(data["image_height"])
    if "image_size" not in data:
        return None
    value = data["image_size"]
    arr = _array(value, path, "image_size", size=2).ravel()
    if isinstance(value, np.ndarray):
        # An opencv-matrix: the SCARED toolkit stores image.shape[:2] = (height, width).
        return int(arr[1]), int(arr[0])
    return int(arr[0]), int(arr[1])  # a plain sequence: cv::Size, (width, height)


def _resolve_size(found: tuple[int, int] | None, given: tuple[int, int] | None, path: Path) -> tuple[int, int]:
    if found is not None and given is not None and tuple(found) != tuple(given):
        raise CalibrationError(
            f"{path} is a calibration for {found[0]}x{found[1]} px images, not {given[0]}x{given[1]} px; "
            "resize the frames or use StereoCalibration.scaled()"
        )
    size = found if found is not None else given
    if size is None:
        raise CalibrationError(
            f"{path} carries no image size (SCARED files do not): pass image_size=(width, height) "
            "of the frames it calibrates"
        )
    return int(size[0]), int(size[1])


def _from_opencv_keys(data: dict, path: Path, image_size, distortion_model) -> StereoCalibration:
    """Build the calibration from M1/K1, D1, M2/K2, D2, R, T keys (SCARED, JSON, OpenCV pair)."""
    K1 = _array(_get(data, path, "M1", "K1"), path, "M1", 9)
    K2 = _array(_get(data, path, "M2", "K2"), path, "M2", 9)
    D1 = _array(_get(data, path, "D1"), path, "D1").ravel()
    D2 = _array(_get(data, path, "D2"), path, "D2").ravel()
    R = _array(_get(data, path, "R"), path, "R", 9)
    T = _array(_get(data, path, "T"), path, "T", 3)
    model = _distortion_model(D1, D2, distortion_model or data.get("distortion_model"), path)
    size = _resolve_size(_size_from_file(data, path), image_size, path)
    try:
        return StereoCalibration(
            image_size=size, K1=K1, D1=_coefficients(D1, model), K2=K2, D2=_coefficients(D2, model),
            R=R, T=T, distortion_model=model, units=str(data.get("units", "mm")),
            metadata={"source": str(path)},
        )
    except ValueError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def _from_own(data: dict, path: Path, image_size) -> StereoCalibration:
    version = data.get("version")
    if version != FORMAT_VERSION:
        raise CalibrationError(f"{path}: unsupported {FORMAT_KEY} version {version!r} (this endostereo reads {FORMAT_VERSION})")
    size_node = _get(data, path, "image_size")
    try:
        found = (int(size_node["width"]), int(size_node["height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(f"{path}: image_size needs integer width and height") from exc
    cams = [_get(data, path, key) for key in ("camera1", "camera2")]
    for key, cam in zip(("camera1", "camera2"), cams):
        if not isinstance(cam, dict) or "K" not in cam or "D" not in cam:
            raise CalibrationError(f"{path}: {key} needs K and D")
    try:
        return StereoCalibration(
            image_size=_resolve_size(found, image_size, path),
            K1=_array(cams[0]["K"], path, "camera1.K", 9), D1=_array(cams[0]["D"], path, "camera1.D"),
            K2=_array(cams[1]["K"], path, "camera2.K", 9), D2=_array(cams[1]["D"], path, "camera2.D"),
            R=_array(_get(data, path, "R"), path, "R", 9), T=_array(_get(data, path, "T"), path, "T", 3),
            distortion_model=_get(data, path, "distortion_model"), units=str(_get(data, path, "units")),
            metadata={**(data.get("metadata") or {}), "source": str(path)},
        )
    except ValueError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


def _partner(path: Path, mine: str, other: str) -> Path:
    """The other file of an intrinsics/extrinsics pair: same folder, ``mine`` -> ``other`` in the name."""
    if mine in path.name:
        candidate = path.with_name(path.name.replace(mine, other))
        if candidate.is_file():
            return candidate
    for suffix in (".yml", ".yaml"):
        candidate = path.parent / f"{other}{suffix}"
        if candidate.is_file():
            return candidate
    raise CalibrationError(f"{path} is an OpenCV {mine} file but no {other}.yml lies beside it")


def load(path: str | Path, image_size: tuple[int, int] | None = None,
         distortion_model: str | None = None) -> StereoCalibration:
    """Read a calibration in any supported format (a file, or a folder searched by :func:`find_in_dir`).

    Args:
        path: calibration file, or a folder holding one.
        image_size: (width, height) px of the frames; required when the file has no size
            (SCARED), checked against the file's size otherwise.
        distortion_model: overrides the model of foreign files, which do not name one
            (e.g. "fisheye" for a 4-coefficient fisheye file). Ignored for our own format.

    Raises:
        CalibrationError: missing/unreadable file, missing keys, bad values, no image size.
    """
    path = Path(path)
    if path.is_dir():
        found = find_in_dir(path)
        if found is None:
            raise CalibrationError(missing_message(path))
        path = found
    data = _read_mapping(path)
    if data.get("format") == FORMAT_KEY:
        return _from_own(data, path, image_size)
    has_intrinsics = any(k in data for k in ("M1", "K1"))
    has_extrinsics = "R" in data or "T" in data
    if has_intrinsics and not has_extrinsics:
        data = {**_read_mapping(_partner(path, "intrinsics", "extrinsics")), **data}
    elif has_extrinsics and not has_intrinsics:
        data = {**data, **_read_mapping(_partner(path, "extrinsics", "intrinsics"))}
    elif not has_intrinsics:
        raise CalibrationError(
            f"{path} is not a stereo calibration: no 'format: {FORMAT_KEY}' key and no OpenCV "
            "M1/K1, D1, M2/K2, D2, R, T keys"
        )
    return _from_opencv_keys(data, path, image_size, distortion_model)


def find_in_dir(directory: str | Path) -> Path | None:
    """The calibration file in ``directory``, or None when it holds none.

    Order: our ``calibration.yaml`` (only if it has the ``format: endostereo-calibration`` key),
    ``endoscope_calibration.yaml``, ``calibration.json``, ``intrinsics.yml`` + ``extrinsics.yml``
    (returns the intrinsics file; ``.yaml`` spellings count too).

    Raises:
        CalibrationError: ``calibration.yaml`` cannot be read or parsed and no other format is
            there (the message names the file and the parser's error): a broken file is never
            reported as no file.
    """
    directory = Path(directory)
    own, broken = directory / OWN_NAME, None
    if own.is_file():
        try:
            if _read_mapping(own).get("format") == FORMAT_KEY:
                return own
        except CalibrationError as exc:
            broken = exc  # another tool's file may share the name: the other formats still count
    for name in (SCARED_NAME, JSON_NAME):
        if (directory / name).is_file():
            return directory / name
    for ext in (".yml", ".yaml"):
        intr = directory / f"intrinsics{ext}"
        if intr.is_file() and any((directory / f"extrinsics{e}").is_file() for e in (".yml", ".yaml")):
            return intr
    if broken is not None:
        raise broken
    return None


def missing_message(directory: str | Path) -> str:
    """What to tell a user whose ``directory`` holds no calibration :func:`find_in_dir` accepts."""
    directory = Path(directory)
    text = (f"no calibration in {directory}: expected {OWN_NAME}, {SCARED_NAME}, {JSON_NAME} or "
            f"{INTRINSICS_NAME} + {EXTRINSICS_NAME}")
    if (directory / OWN_NAME).is_file():
        text += f" ({directory / OWN_NAME} has no 'format: {FORMAT_KEY}' key, so it is not read as ours)"
    intr = [directory / f"intrinsics{e}" for e in (".yml", ".yaml") if (directory / f"intrinsics{e}").is_file()]
    if intr:
        text += f" ({intr[0]} has no extrinsics.yml beside it)"
    return text
