"""Cameras, calibration files, chessboard calibration, triangulation and bundle adjustment."""

from .calibfile import (
    CCM_IMAGE_SIZE,
    CCM_IMAGERS,
    CalibrationFileError,
    read_ccm_calibration,
    write_ccm_calibration,
)
from .camera import Camera, Intrinsics, MissingExtrinsicsError, Rig, View, look_at
from .chessboard import (
    ChessboardNotFoundError,
    IntrinsicsCalibration,
    RigCalibration,
    board_pose,
    calibrate_intrinsics,
    calibrate_rig,
    chessboard_points,
    find_chessboard_corners,
)
from .colmap import camera_from_pycolmap, camera_to_pycolmap
from .triangulation import (
    BundleAdjustmentReport,
    TriangulationResult,
    refine_rig,
    reprojection_errors,
    triangulate_points,
)

__all__ = [
    "CCM_IMAGE_SIZE",
    "CCM_IMAGERS",
    "BundleAdjustmentReport",
    "CalibrationFileError",
    "Camera",
    "ChessboardNotFoundError",
    "Intrinsics",
    "IntrinsicsCalibration",
    "MissingExtrinsicsError",
    "Rig",
    "RigCalibration",
    "TriangulationResult",
    "View",
    "board_pose",
    "calibrate_intrinsics",
    "calibrate_rig",
    "camera_from_pycolmap",
    "camera_to_pycolmap",
    "chessboard_points",
    "find_chessboard_corners",
    "look_at",
    "read_ccm_calibration",
    "refine_rig",
    "reprojection_errors",
    "triangulate_points",
    "write_ccm_calibration",
]
