"""Reading and writing single images at the module boundary: OpenCV's BGR(A) in, RGB out.

Every image endostereo hands between modules is H x W x 3 RGB; 8-bit unless a caller asks to
keep 16 bits (``endostereo rectify`` does, so 16-bit sequences stay 16-bit).
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from endostereo.errors import InputError

#: File extensions read as still images (lower case, with the dot).
IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")


def to_rgb(image: np.ndarray, keep_16bit: bool = False) -> np.ndarray:
    """Convert what ``cv2.imread(..., IMREAD_UNCHANGED)`` / ``VideoCapture.read`` returns to RGB.

    Args:
        image: H x W (grey), H x W x 3 (BGR) or H x W x 4 (BGRA), uint8 or uint16.
        keep_16bit: keep uint16 input as uint16; otherwise it is scaled to uint8 (x / 257).
    Returns:
        H x W x 3 RGB, uint8 (or uint16 when ``keep_16bit`` and the input is 16-bit).
    """
    if image.dtype == np.uint16 and not keep_16bit:
        # 65535 / 257 = 255 exactly: full range maps to full range.
        image = np.round(image.astype(np.float32) / 257.0).astype(np.uint8)
    elif image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"unsupported image dtype {image.dtype} (expected 8- or 16-bit)")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    channels = image.shape[2]
    if channels == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2RGB)
    if channels == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if channels == 4:
        # Alpha carries nothing for stereo (SCARED's PNGs are fully opaque): drop it.
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    raise ValueError(f"unsupported channel count {channels}")


def read_rgb(path: str | Path, keep_16bit: bool = False) -> np.ndarray:
    """Read an image file as H x W x 3 RGB (see :func:`to_rgb`).

    Raises:
        InputError: the file is missing, unreadable or not an 8/16-bit image.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise InputError(f"{path}: cannot be decoded as an image (corrupt or unsupported)")
    try:
        return to_rgb(image, keep_16bit=keep_16bit)
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from exc


def image_size_of(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file, px."""
    image = read_rgb(path, keep_16bit=True)
    return int(image.shape[1]), int(image.shape[0])


def write_rgb(path: str | Path, image: np.ndarray) -> Path:
    """Write an H x W x 3 RGB (uint8 or uint16) or H x W grey image atomically.

    The file appears under its name only once complete (written beside it, then renamed), so an
    interrupted run never leaves a truncated image behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(path.suffix or ".png", data)
    if not ok:
        raise OSError(f"cannot encode {path}")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(encoded.tobytes())
    os.replace(tmp, path)
    return path
