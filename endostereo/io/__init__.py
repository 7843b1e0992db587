"""Input/output: VIDEO_DIR layouts and frame sources, EXR float images, PLY helpers.

``video_dir`` (layouts, manifest, frames, calibration lookup), ``images`` (RGB at the boundary),
``poses`` (pose files, TUM), ``pfm`` (PFM disparities), ``exr`` (float EXR).
"""

from endostereo.io.video_dir import (
    FrameRange, Manifest, SkippedFrame, StereoFrame, StereoSource, load_calibration, open_video_dir,
)

__all__ = ["FrameRange", "Manifest", "SkippedFrame", "StereoFrame", "StereoSource", "load_calibration",
           "open_video_dir"]
