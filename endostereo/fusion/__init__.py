"""Fusion of per-frame depth into one surface: ``tsdf`` (the TSDF volume and its mesh),
``fading`` (the same with old observations fading, for moving scenes) and ``poses`` (where
each frame's camera is: static, from a file, or tracked against the model).

Everything is in mm; poses are 4 x 4 ``world_from_cam`` matrices, the world frame the first
processed frame's raw left camera (the calibration's camera 1).
"""
from endostereo.fusion.fading import DEFAULT_KEYFRAME_EVERY, DEFAULT_MEMORY_S, FadingTsdfFusion
from endostereo.fusion.poses import FilePoses, ModelTracker, StaticPoses
from endostereo.fusion.settings import FusionSettings
from endostereo.fusion.tsdf import (
    DEFAULT_TRUNCATION_MM, DEFAULT_VOXEL_SIZE_MM, TsdfFusion, VolumeSettings, select_device,
)

__all__ = ["DEFAULT_KEYFRAME_EVERY", "DEFAULT_MEMORY_S", "DEFAULT_TRUNCATION_MM", "DEFAULT_VOXEL_SIZE_MM",
           "FadingTsdfFusion", "FilePoses", "FusionSettings", "ModelTracker", "StaticPoses", "TsdfFusion",
           "VolumeSettings", "select_device"]
