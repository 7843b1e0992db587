"""A VIDEO_DIR opened for reconstruction: frames, calibration checked against them, rectification."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from endostereo.calibration.model import StereoCalibration
from endostereo.io.video_dir import Manifest, StereoSource, load_calibration, open_video_dir
from endostereo.rectify import DEFAULT_ALPHA, Rectification


@dataclass
class Recording:
    """A VIDEO_DIR opened and checked: frames, calibration, rectification."""

    video_dir: Path
    source: StereoSource
    calibration: StereoCalibration
    rectification: Rectification
    manifest: Manifest


def open_recording(video_dir: str | Path, layout: str | None = None, calibration: str | Path | None = None,
                   fps: float | None = None, alpha: float = DEFAULT_ALPHA, keep_16bit: bool = False) -> Recording:
    """Open ``video_dir`` and its calibration and build the rectification; every check that can
    fail (layout, unreadable video, frame counts, calibration, image size) fails here."""
    video_dir = Path(video_dir)
    manifest = Manifest.load(video_dir)
    source = open_video_dir(video_dir, layout=layout, fps=fps, manifest=manifest, keep_16bit=keep_16bit)
    calib = load_calibration(video_dir, source.image_size, source_name=", ".join(p.name for p in source.files),
                             path=calibration, manifest=manifest)
    return Recording(video_dir, source, calib, Rectification.from_calibration(calib, alpha=alpha), manifest)
