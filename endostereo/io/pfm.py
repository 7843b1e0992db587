"""PFM (portable float map) images: Middlebury and Scene Flow ship disparities in it.

PFM stores rows bottom-to-top; a negative scale in the header means little-endian. ``read_pfm``
returns rows top-to-bottom like every other image in endostereo.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from endostereo.errors import InputError


def read_pfm(path: str | Path) -> np.ndarray:
    """H x W (``Pf``) or H x W x 3 (``PF``) float32 array of a PFM file, top row first.

    Raises:
        InputError: missing file or a malformed header / size.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such PFM file")
    with path.open("rb") as fh:
        kind = fh.readline().strip()
        if kind not in (b"PF", b"Pf"):
            raise InputError(f"{path}: not a PFM file (header {kind[:8]!r})")
        try:
            width, height = (int(v) for v in fh.readline().split())
            scale = float(fh.readline().strip())
        except ValueError as exc:
            raise InputError(f"{path}: malformed PFM header") from exc
        channels = 3 if kind == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        data = np.fromfile(fh, dtype=dtype, count=width * height * channels)
    if data.size != width * height * channels:
        raise InputError(f"{path}: PFM data holds {data.size} values, the header says {width}x{height}x{channels}")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(data.reshape(shape)[::-1]).astype(np.float32)


def write_pfm(path: str | Path, image: np.ndarray) -> Path:
    """Write an H x W or H x W x 3 float image as little-endian PFM."""
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] != 3):
        raise ValueError(f"write_pfm expects H x W or H x W x 3, got shape {arr.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    kind = b"PF" if arr.ndim == 3 else b"Pf"
    with path.open("wb") as fh:
        fh.write(kind + b"\n" + f"{arr.shape[1]} {arr.shape[0]}\n".encode() + b"-1.0\n")
        np.ascontiguousarray(arr[::-1]).astype("<f4").tofile(fh)
    return path
