"""Ingest and file formats: recordings, stereo pairs, images, EXR, PFM, PLY, poses.

``video_dir`` (VIDEO_DIR layouts), ``manifest`` (``endostereo.yaml``), ``frames`` (frames and
their sources), ``pairs`` (calibration views from pair folders or recordings), ``images`` (RGB at
the boundary), ``exr`` (float EXR), ``pfm`` (PFM disparities), ``ply`` (triangle meshes),
``poses`` (pose files, TUM).
"""

from endostereo.io.frames import FrameRange, SkippedFrame, StereoFrame, StereoSource
from endostereo.io.manifest import Manifest
from endostereo.io.video_dir import open_video_dir

__all__ = ["FrameRange", "Manifest", "SkippedFrame", "StereoFrame", "StereoSource", "open_video_dir"]
