"""Where calibration views come from: a folder of stereo pairs or a stereo video.

Folder of pairs: files whose names contain ``left`` / ``right`` (``left01.jpg`` + ``right01.jpg``,
``cam_left_3.png`` + ``cam_right_3.png``), or subfolders ``left/`` and ``right/`` with equal file
names. Anything else with video frames is read as a recording (:func:`iter_video_pairs`).
"""
from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".webm")
_SIDE = re.compile(r"(left|right)", re.IGNORECASE)


@dataclass(frozen=True)
class PairFiles:
    """One stereo pair on disk; ``name`` identifies it in reports (e.g. ``left01.jpg``)."""

    name: str
    left: Path
    right: Path


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _natural_key(text: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def _match(lefts: dict[str, Path], rights: dict[str, Path], where: Path) -> list[PairFiles]:
    only_left = sorted(set(lefts) - set(rights))
    only_right = sorted(set(rights) - set(lefts))
    if only_left or only_right:
        details = []
        if only_left:
            details.append("no right image for " + ", ".join(lefts[k].name for k in only_left[:5]))
        if only_right:
            details.append("no left image for " + ", ".join(rights[k].name for k in only_right[:5]))
        raise InputError(
            f"{where}: {len(lefts)} left and {len(rights)} right images do not pair up ({'; '.join(details)})"
        )
    keys = sorted(lefts, key=_natural_key)
    return [PairFiles(lefts[k].name, lefts[k], rights[k]) for k in keys]


def list_pairs(folder: str | Path) -> list[PairFiles]:
    """Stereo pairs in ``folder`` (``left/`` + ``right/`` subfolders, or ``left*``/``right*`` files).

    Raises:
        InputError: no pairs, or left and right images that do not pair up one to one.
    """
    folder = Path(folder)
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        lefts = {p.name: p for p in _images(folder / "left")}
        rights = {p.name: p for p in _images(folder / "right")}
        pairs = _match(lefts, rights, folder)
        return [PairFiles(f"left/{p.name}", p.left, p.right) for p in pairs]
    lefts, rights = {}, {}
    for path in _images(folder):
        sides = _SIDE.findall(path.name)
        if len(sides) != 1:
            continue
        key = _SIDE.sub("{}", path.name).lower()
        (lefts if sides[0].lower() == "left" else rights)[key] = path
    if not lefts and not rights:
        raise InputError(f"no stereo pairs in {folder}: expected leftNN/rightNN images or left/ and right/ subfolders")
    return _match(lefts, rights, folder)


def is_pair_folder(path: Path) -> bool:
    """True when ``path`` holds still image pairs rather than a recording."""
    if not path.is_dir():
        return False
    if (path / "left").is_dir() and (path / "right").is_dir():
        return True
    return any(_SIDE.search(p.name) for p in _images(path))


def read_image(path: Path) -> np.ndarray:
    """H x W [x C] image as stored (8/16 bit, gray/RGB/RGBA; colour as RGB), InputError if unreadable."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read image {path} (missing, corrupt or not an image)")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    return img


def iter_pair_images(pairs: list[PairFiles]) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) for every pair, checking that all images have one size."""
    size: tuple[int, int] | None = None
    first: Path | None = None
    for pair in pairs:
        left, right = read_image(pair.left), read_image(pair.right)
        for path, img in ((pair.left, left), (pair.right, right)):
            this = (img.shape[1], img.shape[0])
            if size is None:
                size, first = this, path
            elif this != size:
                raise InputError(
                    f"{path} is {this[0]}x{this[1]} px but {first.name} is {size[0]}x{size[1]} px: "
                    "all calibration images must have one size"
                )
        yield pair.name, left, right


def iter_video_pairs(source: Path, every: int = 1) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left RGB, right RGB) of every ``every``-th frame of a stereo recording.

    Uses the recording reader of ``endostereo reconstruct`` (``endostereo.io.video_dir``), so any
    layout it reads works here too.
    """
    from endostereo.io import video_dir

    for frame in video_dir.iter_frames(source, every=every):
        yield f"frame{frame.index:06d}", frame.left, frame.right
