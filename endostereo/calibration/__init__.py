"""Stereo calibration: the model, file formats, board detection, solving and reports."""

from endostereo.calibration.formats import find_in_dir, load, save
from endostereo.calibration.model import StereoCalibration

__all__ = ["StereoCalibration", "find_in_dir", "load", "save"]
