"""endostereo: surgical stereo reconstruction.

Data flow (one module per stage, each testable alone)::

    io (VIDEO_DIR -> StereoFrame) -> rectify -> matching (STTR | SGBM)
      -> depth (filter, disparity -> depth_mm) -> fusion (Open3D TSDF)
      -> sinks (files, Rerun, progress)
"""

import os as _os

# GNU OpenMP (torch's CPU threads) spins for a long time at every barrier. When other processes
# load the cores, spinning threads keep the one they wait for off the CPU: the built-in sample ran
# 16x slower beside a training job. A short spin keeps the unloaded speed (docs/benchmarks.md).
# Only a default: a value in the environment wins, and it must be set before torch is imported.
_os.environ.setdefault("GOMP_SPINCOUNT", "10000")

__version__ = "0.2.0"
