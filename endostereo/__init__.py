"""endostereo: surgical stereo reconstruction.

Data flow (one module per stage, each testable alone)::

    io (VIDEO_DIR -> StereoFrame) -> rectify -> matching (STTR | SGBM)
      -> depth (filter, disparity -> depth_mm) -> fusion (Open3D TSDF)
      -> sinks (files, Rerun, progress)
"""

__version__ = "0.1.0"
