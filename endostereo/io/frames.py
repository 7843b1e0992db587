"""Stereo frames and the sources that yield them, whatever the layout on disk.

A :class:`StereoSource` yields :class:`StereoFrame` (RGB at the raw image size) or, when a frame
cannot be decoded, :class:`SkippedFrame` naming the file and frame, so the caller decides whether
a corrupt frame is fatal.
"""
from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from endostereo.errors import InputError


@dataclass(frozen=True)
class StereoFrame:
    """One raw stereo pair.

    Attributes:
        index: frame number in the recording (0-based).
        time_s: ``index / fps``, seconds from the start of the recording.
        left, right: H x W x 3 RGB, uint8 (uint16 for 16-bit sequences read with ``keep_16bit``).
    """

    index: int
    time_s: float
    left: np.ndarray
    right: np.ndarray


@dataclass(frozen=True)
class SkippedFrame:
    """A frame that could not be decoded; ``reason`` names the file and frame."""

    index: int
    time_s: float
    reason: str


def natural_key(name: str) -> list:
    """Sort key that puts ``frame2`` before ``frame10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


@dataclass(frozen=True)
class FrameRange:
    """Frames ``start <= i < end`` taking every ``every``-th; ``end=None`` runs to the last."""

    start: int = 0
    end: int | None = None
    every: int = 1

    def __post_init__(self) -> None:
        if self.start < 0:
            raise InputError(f"--start must be >= 0, got {self.start}")
        if self.end is not None and self.end <= self.start:
            raise InputError(f"--end ({self.end}) must be greater than --start ({self.start})")
        if self.every < 1:
            raise InputError(f"--every must be >= 1, got {self.every}")

    def indices(self, frame_count: int) -> range:
        stop = frame_count if self.end is None else min(self.end, frame_count)
        return range(self.start, max(stop, self.start), self.every)


class StereoSource(ABC):
    """A stereo recording: its layout, size, frame count and frame rate, and its frames."""

    layout: str
    image_size: tuple[int, int]
    frame_count: int
    fps: float
    fps_source: str
    files: tuple[Path, ...]

    def time_of(self, index: int) -> float:
        return index / self.fps

    @abstractmethod
    def frames(self, frame_range: FrameRange = FrameRange()) -> Iterator[StereoFrame | SkippedFrame]:
        """Frames in ``frame_range`` in order; undecodable ones as :class:`SkippedFrame`."""

    def describe(self) -> dict:
        """What report.json records about the input."""
        return {
            "layout": self.layout,
            "files": [str(p) for p in self.files],
            "image_size": {"width": self.image_size[0], "height": self.image_size[1]},
            "frame_count": self.frame_count,
            "fps": self.fps,
            "fps_source": self.fps_source,
        }
