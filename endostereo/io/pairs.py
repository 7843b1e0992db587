"""Stereo pairs from a folder of pairs or a stereo recording: the views `endostereo calibrate` reads.

Folder of pairs: files whose names contain ``left`` / ``right`` (``left01.jpg`` + ``right01.jpg``,
``cam_left_3.png`` + ``cam_right_3.png``), or subfolders ``left/`` and ``right/`` with equal file
names. Anything else is a recording in any layout ``endostereo reconstruct`` reads
(``endostereo.io.video_dir``: two videos, one stacked video, ...).
"""
from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from endostereo.errors import InputError
from endostereo.io.frames import FrameRange, SkippedFrame, StereoSource, natural_key
from endostereo.io.images import IMAGE_EXTENSIONS, read_rgb
from endostereo.io.manifest import Manifest
from endostereo.io.video_dir import open_video_dir

_SIDE = re.compile(r"(left|right)", re.IGNORECASE)


@dataclass(frozen=True)
class PairFiles:
    """One stereo pair on disk; ``name`` identifies it in reports (e.g. ``left01.jpg``)."""

    name: str
    left: Path
    right: Path


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)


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
    keys = sorted(lefts, key=natural_key)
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


def iter_pair_images(pairs: list[PairFiles]) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) for every pair, checking that all images have one size."""
    size: tuple[int, int] | None = None
    first: Path | None = None
    for pair in pairs:
        left, right = read_rgb(pair.left), read_rgb(pair.right)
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


def open_source(source: Path, layout: str | None = None) -> StereoSource:
    """The recording at ``source`` (a VIDEO_DIR, or a single video file inside one)."""
    source = Path(source)
    if source.is_file():
        # A video named directly: its folder is the VIDEO_DIR, the file its stacked video.
        return open_video_dir(source.parent, layout=layout, manifest=Manifest(video=source.name))
    return open_video_dir(source, layout=layout)


def iter_recording(recording: StereoSource, every: int = 1, skipped: list[str] | None = None,
                   ) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name ``frameNNNNNN``, left RGB, right RGB) of every ``every``-th frame.

    Frames that cannot be decoded are left out; their reasons are appended to ``skipped``.
    """
    for frame in recording.frames(FrameRange(every=max(1, int(every)))):
        if isinstance(frame, SkippedFrame):
            if skipped is not None:
                skipped.append(frame.reason)
            continue
        yield f"frame{frame.index:06d}", frame.left, frame.right
