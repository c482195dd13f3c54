"""Cameras, calibration files, chessboard calibration and triangulation."""

from .calibfile import (
    CCM_IMAGE_SIZE,
    CCM_IMAGERS,
    CalibrationFileError,
    read_ccm_calibration,
    write_ccm_calibration,
)
from .camera import Camera, Intrinsics, MissingExtrinsicsError, Rig, View, look_at

__all__ = [
    "CCM_IMAGE_SIZE",
    "CCM_IMAGERS",
    "CalibrationFileError",
    "Camera",
    "Intrinsics",
    "MissingExtrinsicsError",
    "Rig",
    "View",
    "look_at",
    "read_ccm_calibration",
    "write_ccm_calibration",
]
