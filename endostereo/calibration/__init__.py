"""Stereo calibration: the model, file formats, board detection, solving, reports and rectification."""

from endostereo.calibration.formats import find_in_dir, load
from endostereo.calibration.writing import save
from endostereo.calibration.model import StereoCalibration

__all__ = ["StereoCalibration", "find_in_dir", "load", "save"]
