"""``VIDEO_DIR/endostereo.yaml``: the optional manifest of a recording folder.

It names the layout, the files, the calibration, the frame rate, the frame range and a poses
file; a section ``reconstruct:`` holds settings of ``endostereo reconstruct``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml

from endostereo.errors import InputError

LAYOUTS: tuple[str, ...] = ("separate", "top-bottom", "side-by-side", "images", "pair")
MANIFEST_NAME = "endostereo.yaml"


@dataclass(frozen=True)
class Manifest:
    """Contents of ``VIDEO_DIR/endostereo.yaml``; every key is optional.

    Attributes:
        path: the manifest file (None when there is none).
        layout: one of :data:`LAYOUTS`.
        left, right: file names (videos, images or folders) of the two views, relative to VIDEO_DIR.
        video: the single stacked video (top-bottom / side-by-side), relative to VIDEO_DIR.
        calibration: calibration file, relative to VIDEO_DIR.
        fps: frame rate of the recording, frames per second.
        start, end, every: frame range (``end`` exclusive) and step.
        poses: camera poses file, relative to VIDEO_DIR.
        reconstruct: settings of ``endostereo reconstruct`` (names as in ``ReconstructSettings``).
    """

    path: Path | None = None
    layout: str | None = None
    left: str | None = None
    right: str | None = None
    video: str | None = None
    calibration: str | None = None
    fps: float | None = None
    start: int | None = None
    end: int | None = None
    every: int | None = None
    poses: str | None = None
    reconstruct: dict = field(default_factory=dict)

    @classmethod
    def load(cls, video_dir: str | Path) -> "Manifest":
        """Read ``video_dir/endostereo.yaml``; an empty manifest when the file does not exist.

        Keys not listed above are ignored (other tools keep their own notes in the file).
        Raises InputError for unreadable YAML or values of the wrong type.
        """
        path = Path(video_dir) / MANIFEST_NAME
        if not path.is_file():
            return cls()
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise InputError(f"{path}: cannot read the manifest ({exc})") from exc
        if not isinstance(data, dict):
            raise InputError(f"{path}: the manifest must be a key/value mapping")
        values: dict = {"path": path}
        for key, kind in (("layout", str), ("left", str), ("right", str), ("video", str),
                          ("calibration", str), ("poses", str), ("fps", float),
                          ("start", int), ("end", int), ("every", int)):
            if data.get(key) is not None:
                values[key] = _typed(data[key], kind, f"{path}: {key}")
        if values.get("layout") is not None and values["layout"] not in LAYOUTS:
            raise InputError(f"{path}: layout {values['layout']!r} is not one of {', '.join(LAYOUTS)}")
        section = data.get("reconstruct") or {}
        if not isinstance(section, dict):
            raise InputError(f"{path}: 'reconstruct' must be a mapping of settings")
        values["reconstruct"] = dict(section)
        return cls(**values)

    def resolve(self, video_dir: Path, name: str | None) -> Path | None:
        return None if name is None else (Path(video_dir) / name)


def _typed(value, kind: type, what: str):
    """``value`` as ``kind`` (str, float or a whole-number int); InputError otherwise."""
    if kind is str and isinstance(value, str):
        return value
    if kind in (int, float) and isinstance(value, (int, float)) and not isinstance(value, bool):
        if kind is float or float(value).is_integer():
            return kind(value)
    raise InputError(f"{what} must be {'a whole number' if kind is int else 'a ' + kind.__name__}, got {value!r}")
