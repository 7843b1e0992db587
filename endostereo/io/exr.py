"""Single-channel float32 EXR images (depth in mm, disparity in px) through the OpenEXR package.

opencv-contrib 5.x reads and writes no EXR, so every EXR in endostereo goes through here.
NaN (no value) is stored as is and survives a round trip.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR

from endostereo.errors import InputError


def write_exr(path: str | Path, image: np.ndarray, channel: str = "Y") -> Path:
    """Write an H x W float image as a one-channel float32 EXR (ZIP-compressed, lossless).

    Args:
        path: destination; parent folders are created.
        image: H x W array, any real dtype (stored as float32).
        channel: EXR channel name; "Y" is what viewers show as grey.
    Returns:
        The path written.
    """
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"write_exr expects an H x W array, got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {channel: arr}) as exr:
        exr.write(str(path))
    return path


def read_exr(path: str | Path, channel: str | None = None) -> np.ndarray:
    """Read one channel of an EXR as an H x W float32 array.

    Args:
        path: the EXR file.
        channel: which channel; by default the only one, or "Y" / "Z" / "R" when there are several.
    Raises:
        InputError: the file is missing, not an EXR, or lacks the channel.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such EXR file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = exr.channels()
            names = list(channels)
            if channel is None:
                preferred = [c for c in ("Y", "Z", "R") if c in channels]
                channel = names[0] if len(names) == 1 else (preferred[0] if preferred else None)
            if channel not in channels:
                raise InputError(f"{path}: no channel {channel!r} (channels: {', '.join(names)})")
            pixels = np.asarray(channels[channel].pixels)
    except InputError:
        raise
    except Exception as exc:  # the binding raises plain RuntimeError on unreadable files
        raise InputError(f"{path}: cannot read as EXR ({exc})") from exc
    if pixels.ndim != 2:
        raise InputError(f"{path}: channel {channel!r} has shape {pixels.shape}, expected H x W")
    return pixels.astype(np.float32, copy=False)
