"""Pinhole cameras with OpenCV distortion, and the named cameras of a recording (a rig).

Conventions
-----------
- World-to-camera: ``x_cam = R @ x_world + t`` (metres), as in OpenCV and in the CCM
  calibration pickles.
- Camera frame: x right, y down, z forward (optical axis); depth is the z coordinate.
- Pixels: ``(u, v)`` with ``u`` the column and ``v`` the row; the centre of the top-left pixel
  is ``(0, 0)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

__all__ = [
    "Intrinsics",
    "Camera",
    "View",
    "Rig",
    "MissingExtrinsicsError",
    "look_at",
]


class MissingExtrinsicsError(LookupError):
    """A view of a rig has no extrinsics (e.g. CCM view 4, worn by the person)."""


def _readonly(a: np.ndarray | list, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite values")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Intrinsics:
    """Intrinsics of one imager.

    Parameters
    ----------
    K : (3, 3) float
        Camera matrix, pixels.
    width, height : int
        Image size, pixels.
    dist : (n,) float
        OpenCV distortion ``k1, k2, p1, p2[, k3[, k4, k5, k6]]``: 0, 4, 5 or 8 values
        (missing values are zeros).
    """

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _readonly(self.K, (3, 3), "K"))
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5, 8):
            raise ValueError(f"dist must have 0, 4, 5 or 8 values, got {dist.size}")
        dist = np.concatenate([dist, np.zeros(8 - dist.size)])
        object.__setattr__(self, "dist", _readonly(dist, (8,), "dist"))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Apply the distortion to normalised image coordinates.

        Parameters
        ----------
        xy : (n, 2) float
            Normalised coordinates ``(x / z, y / z)``.

        Returns
        -------
        xy_d : (n, 2) float
        """
        if not self.has_distortion:
            return xy
        k1, k2, p1, p2, k3, k4, k5, k6 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort(self, xy_d: np.ndarray) -> np.ndarray:
        """Invert :meth:`distort` (OpenCV's iterative solver).

        Parameters
        ----------
        xy_d : (n, 2) float
            Distorted normalised coordinates.

        Returns
        -------
        xy : (n, 2) float
        """
        if not self.has_distortion:
            return xy_d
        import cv2

        pts = np.ascontiguousarray(xy_d, dtype=np.float64).reshape(-1, 1, 2)
        out = cv2.undistortPointsIter(
            pts,
            np.eye(3),
            self.dist,
            None,
            None,
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12),
        )
        return out.reshape(-1, 2)

    def pixels_to_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Pixels ``(n, 2)`` to undistorted normalised coordinates ``(n, 2)``."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        fx, fy, cx, cy, s = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2], self.K[0, 1]
        y = (uv[:, 1] - cy) / fy
        x = (uv[:, 0] - cx - s * y) / fx
        return self.undistort(np.stack([x, y], axis=1))

    def normalised_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates ``(n, 2)`` to pixels ``(n, 2)``."""
        xy_d = self.distort(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        h = np.column_stack([xy_d, np.ones(len(xy_d))])
        return (h @ self.K.T)[:, :2]

    def scaled(self, factor: float) -> "Intrinsics":
        """The same imager at ``factor`` times the resolution (for fast previews)."""
        S = np.diag([factor, factor, 1.0])
        K = S @ self.K
        # Pixel centres: continuous coordinate of pixel i is i, so the shift is (factor - 1) / 2.
        K[0, 2] += (factor - 1) / 2
        K[1, 2] += (factor - 1) / 2
        return Intrinsics(
            K=K,
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
            dist=self.dist,
        )


@dataclass(frozen=True)
class Camera:
    """A posed imager: intrinsics plus the world-to-camera transform.

    Parameters
    ----------
    intrinsics : Intrinsics
    R : (3, 3) float
        World-to-camera rotation.
    t : (3,) float
        World-to-camera translation, metres.
    """

    intrinsics: Intrinsics
    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        R = _readonly(self.R, (3, 3), "R")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", _readonly(np.ravel(self.t), (3,), "t"))

    # Convenience accessors, so a Camera reads like OpenCV's (K, dist, R, t).
    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def dist(self) -> np.ndarray:
        return self.intrinsics.dist

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def center(self) -> np.ndarray:
        """(3,) float: the camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def projection_matrix(self) -> np.ndarray:
        """(3, 4) float: ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.column_stack([self.R, self.t])

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) float homogeneous world-to-camera transform."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) float homogeneous camera-to-world transform (the camera's pose)."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``(n, 3)`` to camera coordinates ``(n, 3)``."""
        return np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.R.T + self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Parameters
        ----------
        points : (n, 3) float
            World points, metres.

        Returns
        -------
        uv : (n, 2) float
            Pixel coordinates; NaN for points at or behind the camera.
        depth : (n,) float
            z in the camera frame, metres (negative behind the camera).
        """
        pc = self.to_camera(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / z[:, None]
        uv = self.intrinsics.normalised_to_pixels(xy)
        uv[z <= 1e-9] = np.nan
        return uv, z

    def back_project(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels and depths (z along the optical axis) to world points.

        Parameters
        ----------
        uv : (n, 2) float
            Pixel coordinates.
        depth : (n,) float
            z in the camera frame, metres.

        Returns
        -------
        points : (n, 3) float
            World points, metres.
        """
        xy = self.intrinsics.pixels_to_normalised(uv)
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        pc = np.column_stack([xy * depth[:, None], depth])
        return (pc - self.t) @ self.R

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Viewing rays through pixels.

        Parameters
        ----------
        uv : (n, 2) float

        Returns
        -------
        origins : (n, 3) float
            The camera centre, repeated.
        directions : (n, 3) float
            Unit directions in world coordinates.
        """
        xy = self.intrinsics.pixels_to_normalised(uv)
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d = d_cam @ self.R  # R^T applied to each row
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d

    def pixel_rays(self, *, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every ``stride``-th pixel centre, row-major.

        Returns
        -------
        origins, directions : (h * w, 3) float
            With ``h = ceil(height / stride)`` and ``w = ceil(width / stride)``.
        """
        v, u = np.mgrid[0 : self.height : stride, 0 : self.width : stride]
        return self.rays(np.column_stack([u.ravel(), v.ravel()]).astype(np.float64))

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(n,) bool: pixel coordinates inside the image (NaN is outside)."""
        u, v = uv[:, 0], uv[:, 1]
        with np.errstate(invalid="ignore"):
            return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def with_intrinsics(self, intrinsics: Intrinsics) -> "Camera":
        return Camera(intrinsics=intrinsics, R=self.R, t=self.t)


def look_at(
    eye: np.ndarray, target: np.ndarray, *, up: np.ndarray = np.array([0.0, 0.0, 1.0])
) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` of a camera at ``eye`` looking at ``target``.

    Parameters
    ----------
    eye, target : (3,) float
        World points, metres.
    up : (3,) float
        World direction that appears up in the image.

    Returns
    -------
    R : (3, 3) float
    t : (3,) float
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


@dataclass(frozen=True)
class View:
    """One sensor of a rig (for CCM, a RealSense: imagers ``rgb``, ``ir1``, ``ir2``).

    Parameters
    ----------
    name : str
        E.g. ``"c1"``.
    intrinsics : Mapping[str, Intrinsics]
        Per imager.
    extrinsics : Mapping[str, tuple[(3, 3) float, (3,) float]] or None
        World-to-camera ``(R, t)`` per imager; ``None`` when the view was not calibrated
        against the world (CCM view 4).
    """

    name: str
    intrinsics: Mapping[str, Intrinsics]
    extrinsics: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "intrinsics", MappingProxyType(dict(self.intrinsics)))
        if self.extrinsics is not None:
            missing = set(self.intrinsics) - set(self.extrinsics)
            if missing:
                raise ValueError(f"view {self.name}: extrinsics lack imagers {sorted(missing)}")
            # Validate once here so that a bad rotation fails at load time.
            cams = {k: Camera(self.intrinsics[k], *self.extrinsics[k]) for k in self.intrinsics}
            object.__setattr__(self, "_cameras", MappingProxyType(cams))
            object.__setattr__(
                self, "extrinsics", MappingProxyType({k: (c.R, c.t) for k, c in cams.items()})
            )

    @property
    def has_extrinsics(self) -> bool:
        return self.extrinsics is not None

    @property
    def imagers(self) -> tuple[str, ...]:
        return tuple(self.intrinsics)

    def camera(self, imager: str = "rgb") -> Camera:
        """The posed camera of one imager.

        Raises
        ------
        MissingExtrinsicsError
            If the view has no extrinsics.
        KeyError
            If the imager does not exist.
        """
        if imager not in self.intrinsics:
            raise KeyError(f"view {self.name} has no imager {imager!r} (has {list(self.intrinsics)})")
        if self.extrinsics is None:
            raise MissingExtrinsicsError(f"view {self.name} has no extrinsics")
        return self._cameras[imager]  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Rig:
    """The views of one recording, by name (``c1`` ... ``c4`` in CCM)."""

    views: Mapping[str, View]

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", MappingProxyType(dict(self.views)))

    def __getitem__(self, name: str) -> View:
        try:
            return self.views[name]
        except KeyError:
            raise KeyError(f"rig has no view {name!r} (has {list(self.views)})") from None

    def __iter__(self) -> Iterator[View]:
        return iter(self.views.values())

    def __len__(self) -> int:
        return len(self.views)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.views)

    def posed_views(self) -> tuple[View, ...]:
        """The views that have extrinsics, in order."""
        return tuple(v for v in self.views.values() if v.has_extrinsics)

    def cameras(self, imager: str = "rgb") -> dict[str, Camera]:
        """Posed cameras of one imager for every view with extrinsics."""
        return {v.name: v.camera(imager) for v in self.posed_views()}

    def camera(self, view: str, imager: str = "rgb") -> Camera:
        return self[view].camera(imager)
