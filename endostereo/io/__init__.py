"""Input/output: VIDEO_DIR layouts and frame sources, EXR float images, PLY helpers."""
