"""Conversions between :class:`~calib.camera.Camera` and pycolmap's cameras and poses.

Two conventions differ between the two:

- Pixels: fillmass (like OpenCV) puts the centre of the top-left pixel at ``(0, 0)``; COLMAP
  puts it at ``(0.5, 0.5)``. The principal point and every pixel coordinate therefore gain
  :data:`COLMAP_PIXEL_OFFSET` on the way to pycolmap and lose it on the way back.
- Distortion: COLMAP's ``OPENCV`` model is OpenCV's ``k1, k2, p1, p2`` and ``FULL_OPENCV`` is
  its rational model ``k1, k2, p1, p2, k3, k4, k5, k6``; ``PINHOLE`` has none. COLMAP has no
  skew, so a camera matrix with skew is refused rather than silently changed.

Poses are the same in both: world-to-camera, ``x_cam = R x_world + t`` (``cam_from_world``).
pycolmap is imported where it is used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np

from .camera import Camera, Intrinsics

if TYPE_CHECKING:  # pragma: no cover
    import pycolmap

__all__ = [
    "COLMAP_PIXEL_OFFSET",
    "ColmapModel",
    "intrinsics_to_pycolmap",
    "intrinsics_from_pycolmap",
    "pose_to_pycolmap",
    "pose_from_pycolmap",
    "camera_to_pycolmap",
    "camera_from_pycolmap",
    "pixels_to_pycolmap",
    "pixels_from_pycolmap",
]

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP pixel coordinate minus fillmass (OpenCV) pixel coordinate of the same point."""

ColmapModel = Literal["auto", "PINHOLE", "OPENCV", "FULL_OPENCV"]


def _choose_model(intr: Intrinsics) -> str:
    d = intr.dist
    if not np.any(d != 0):
        return "PINHOLE"
    if not np.any(d[4:] != 0):
        return "OPENCV"
    return "FULL_OPENCV"


def intrinsics_to_pycolmap(
    intrinsics: Intrinsics, *, camera_id: int = 1, model: ColmapModel = "auto"
) -> pycolmap.Camera:
    """A pycolmap camera with the same projection.

    Parameters
    ----------
    intrinsics : Intrinsics
    camera_id : int
    model : {"auto", "PINHOLE", "OPENCV", "FULL_OPENCV"}
        ``"auto"``: the smallest model that holds the distortion.

    Returns
    -------
    pycolmap.Camera

    Raises
    ------
    ValueError
        If the camera matrix has skew, or the distortion does not fit the model.
    """
    import pycolmap

    K = intrinsics.K
    skew = abs(K[0, 1]) > 1e-9 * abs(K[0, 0])
    if skew or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"COLMAP cameras have no skew; K = {K.tolist()}")
    needed = _choose_model(intrinsics)
    order = ["PINHOLE", "OPENCV", "FULL_OPENCV"]
    if model == "auto":
        model = needed
    if model not in order:
        raise ValueError(f"model must be 'auto' or one of {order}, got {model!r}")
    if order.index(model) < order.index(needed):
        raise ValueError(f"distortion {intrinsics.dist.tolist()} needs model {needed}, not {model}")
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    params = [fx, fy, cx, cy]
    if model == "OPENCV":
        params += list(intrinsics.dist[:4])
    elif model == "FULL_OPENCV":
        params += list(intrinsics.dist)
    return pycolmap.Camera(
        camera_id=int(camera_id),
        model=model,
        width=intrinsics.width,
        height=intrinsics.height,
        params=np.array(params, dtype=np.float64),
    )


def intrinsics_from_pycolmap(camera: pycolmap.Camera) -> Intrinsics:
    """Intrinsics of a pycolmap camera.

    Supports ``SIMPLE_PINHOLE``, ``PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV`` and
    ``FULL_OPENCV`` (the models that are OpenCV's distortion with some terms at zero).

    Raises
    ------
    ValueError
        For any other model (fisheye and others have no OpenCV equivalent here).
    """
    name = camera.model_name
    p = np.asarray(camera.params, dtype=np.float64)
    dist = np.zeros(8)
    if name == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif name == "PINHOLE":
        fx, fy, cx, cy = p[:4]
    elif name in ("SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist[: len(p) - 3] = p[3:]  # k1 (, k2)
    elif name in ("OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist[: len(p) - 4] = p[4:]
    else:
        raise ValueError(f"pycolmap camera {camera.camera_id}: model {name} has no OpenCV form")
    K = np.array(
        [[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]]
    )
    return Intrinsics(K=K, width=int(camera.width), height=int(camera.height), dist=dist)


def pose_to_pycolmap(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    """World-to-camera ``(R (3, 3), t (3,))`` as a pycolmap ``Rigid3d`` (``cam_from_world``)."""
    import pycolmap

    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def pose_from_pycolmap(cam_from_world: pycolmap.Rigid3d) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,))`` of a pycolmap ``Rigid3d``, re-orthonormalised."""
    M = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    U, _, Vt = np.linalg.svd(M[:, :3])
    return U @ Vt, M[:, 3].copy()


def camera_to_pycolmap(
    camera: Camera, *, camera_id: int = 1, model: ColmapModel = "auto"
) -> tuple[pycolmap.Camera, pycolmap.Rigid3d]:
    """A posed camera as pycolmap's camera and ``cam_from_world`` pose.

    Parameters
    ----------
    camera : Camera
    camera_id : int
    model : {"auto", "PINHOLE", "OPENCV", "FULL_OPENCV"}

    Returns
    -------
    camera : pycolmap.Camera
    cam_from_world : pycolmap.Rigid3d
    """
    return (
        intrinsics_to_pycolmap(camera.intrinsics, camera_id=camera_id, model=model),
        pose_to_pycolmap(camera.R, camera.t),
    )


def camera_from_pycolmap(camera: pycolmap.Camera, cam_from_world: pycolmap.Rigid3d) -> Camera:
    """The :class:`Camera` of a pycolmap camera and its ``cam_from_world`` pose."""
    R, t = pose_from_pycolmap(cam_from_world)
    return Camera(intrinsics_from_pycolmap(camera), R, t)


def pixels_to_pycolmap(uv: np.ndarray) -> np.ndarray:
    """fillmass pixel coordinates ``(..., 2)`` to COLMAP's (adds 0.5)."""
    return np.asarray(uv, dtype=np.float64) + COLMAP_PIXEL_OFFSET


def pixels_from_pycolmap(uv: np.ndarray) -> np.ndarray:
    """COLMAP pixel coordinates ``(..., 2)`` to fillmass's (subtracts 0.5)."""
    return np.asarray(uv, dtype=np.float64) - COLMAP_PIXEL_OFFSET
