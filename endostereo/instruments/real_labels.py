"""Hand-drawn instrument outlines of real frames (``benchmarks/instruments_real_labels.json``).

The labels file gives ``image_size`` [w, h] and ``frames`` {file name: {"instruments": [polygons],
"ignore": [polygons]}}; polygons are [[x, y], ...] in the frames' own pixels (x right, y down).
The frames themselves are not shipped (docs/instruments.md, "Real da Vinci frames").
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError

#: Where the labels live in a source checkout.
DEFAULT_LABELS = Path(__file__).resolve().parents[2] / "benchmarks" / "instruments_real_labels.json"


def rasterise(polygons: list, image_size: tuple[int, int]) -> np.ndarray:
    """H x W bool mask of ``polygons`` (each [[x, y], ...], vertices at pixel centres, x right, y down)
    in an image of ``image_size`` (w, h). A polygon covers its outline's pixels and what they enclose;
    polygons are filled one by one, so overlapping ones add up (a keyhole slit inside one cuts a hole)."""
    w, h = image_size
    canvas = np.zeros((h, w), np.uint8)
    for polygon in polygons:
        cv2.fillPoly(canvas, [np.asarray(polygon, np.int32).reshape(-1, 1, 2)], 1)
    return canvas > 0


def _polygon_problem(polygon, size: list[int]) -> str | None:
    try:
        points = np.asarray(polygon, dtype=float)
    except (TypeError, ValueError):
        points = np.zeros((0, 0))
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 3:
        return "needs 3 or more [x, y] vertices (numbers)"
    if points.min() < 0 or points[:, 0].max() > size[0] or points[:, 1].max() > size[1]:
        return f"a vertex lies outside the {size[0]} x {size[1]} image"
    return None


def load_labels(path: Path) -> dict:
    """The labels file, checked: ``image_size`` [w, h] and ``frames`` {name: {"instruments": [polygons],
    "ignore": [polygons] (optional)}}, every polygon 3 or more [x, y] vertices inside the image."""
    try:
        labels = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable labels file ({exc}); give --labels a JSON file such as "
                         "benchmarks/instruments_real_labels.json") from exc
    size = labels.get("image_size") if isinstance(labels, dict) else None
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise InputError(f"{path}: 'image_size' must be [width, height] in pixels")
    frames = labels.get("frames")
    if not isinstance(frames, dict) or not frames:
        raise InputError(f"{path}: 'frames' must map frame file names to their polygons")
    for name, entry in frames.items():
        for key in ("instruments", "ignore"):
            polygons = entry.get(key, []) if isinstance(entry, dict) else None
            if not isinstance(polygons, list) or (key == "instruments" and key not in entry):
                raise InputError(f"{path}: frame {name}: '{key}' must be a list of polygons")
            for k, polygon in enumerate(polygons):
                problem = _polygon_problem(polygon, size)
                if problem:
                    raise InputError(f"{path}: frame {name}, {key} polygon {k}: {problem}")
    return labels


def find_frames(folder: Path, names: list[str]) -> tuple[dict[str, Path], list[str]]:
    """The labelled frames in ``folder`` ({name: path}) and the names of those not there."""
    present = {name: Path(folder) / name for name in names if (Path(folder) / name).is_file()}
    return present, [name for name in names if name not in present]


def tuning_half(names: list[str]) -> set[str]:
    """The frames priors are tuned on: sorted by name, every second one from the first."""
    return set(sorted(names)[::2])


@dataclass(frozen=True)
class LabelledFrame:
    """One labelled real frame: ``rgb`` H x W x 3 uint8, ``truth`` and ``ignore`` H x W bool."""

    name: str
    rgb: np.ndarray
    truth: np.ndarray
    ignore: np.ndarray


def read_labelled_frames(folder: str | Path, labels_path: str | Path = DEFAULT_LABELS,
                         only: str = "all") -> list[LabelledFrame]:
    """The labelled frames found in ``folder``, sorted by name; ``only`` "all", "tuning" (the
    :func:`tuning_half`) or "held out" (the others). Frames not in ``folder`` are left out; none
    there at all raises InputError."""
    from endostereo.io.images import read_rgb

    labels = load_labels(Path(labels_path))
    size = tuple(labels["image_size"])
    names = sorted(labels["frames"])
    present, _ = find_frames(Path(folder), names)
    if not present:
        raise InputError(f"{folder}: none of the {len(names)} frames {labels_path} labels is there "
                         "(docs/instruments.md, \"Real da Vinci frames\", says how to fetch them)")
    tuning = tuning_half(list(present))
    keep = {"all": lambda n: True, "tuning": lambda n: n in tuning, "held out": lambda n: n not in tuning}[only]
    frames = []
    for name in sorted(present):
        if not keep(name):
            continue
        rgb = read_rgb(present[name])
        if (rgb.shape[1], rgb.shape[0]) != size:
            raise InputError(f"{present[name]} is {rgb.shape[1]}x{rgb.shape[0]} px but {labels_path} labels "
                             f"{size[0]}x{size[1]} px frames")
        entry = labels["frames"][name]
        frames.append(LabelledFrame(name, rgb, rasterise(entry["instruments"], size),
                                    rasterise(entry.get("ignore", []), size)))
    return frames
