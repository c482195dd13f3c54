"""Container primitives: cylinder, frustum, box and profile of revolution, posed in the world.

Conventions
-----------
- Every primitive has a ``pose``: the (4, 4) local-to-world transform of its own frame, whose
  origin is the centre of the base and whose ``z`` axis points up the container's axis (a box:
  its vertical centre line, width along local ``x``, depth along local ``y``).
- Lengths in metres, volumes in cubic metres.
- ``outer_volume`` is the volume of the outer envelope closed by the rim's plane (what CCM
  annotates for boxes); ``capacity(wall=..., bottom=...)`` is the inner cavity left by a
  horizontal wall thickness and a bottom thickness (what CCM annotates for cups and glasses).
  A stemmed glass (a :class:`Revolution` with ``stem_height > 0``) holds only its bowl.
- Closed forms are of the smooth solids; ``mesh(segments=n)`` of a round primitive holds exactly
  :func:`recon.meshes.polygon_area_factor` ``(n)`` times ``outer_volume``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

import numpy as np
import trimesh

from calib.camera import Camera

from .meshes import frustum_volume, revolve_profile

__all__ = [
    "Cylinder",
    "Frustum",
    "Box",
    "Revolution",
    "Primitive",
    "pose_from_axis",
    "project_outline",
    "project_points",
    "render_silhouette",
]


def _pose(pose) -> np.ndarray:
    T = np.array(np.eye(4) if pose is None else pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose must be a finite (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("pose rotation must be orthonormal with det +1")
    T.setflags(write=False)
    return T


def _positive(name: str, **values: float) -> None:
    for k, v in values.items():
        if not np.isfinite(v) or v <= 0:
            raise ValueError(f"{name}: {k} must be positive and finite, got {v}")


def pose_from_axis(base: np.ndarray, axis: np.ndarray, *, yaw: float = 0.0) -> np.ndarray:
    """Pose whose origin is ``base`` and whose ``z`` axis is ``axis``.

    Parameters
    ----------
    base : (3,) float
        World position of the base centre, m.
    axis : (3,) float
        Direction of the container's axis (normalised here).
    yaw : float
        Rotation about the axis, radians (the direction of a box's width).

    Returns
    -------
    pose : (4, 4) float
    """
    z = np.asarray(axis, dtype=np.float64)
    n = np.linalg.norm(z)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"axis must be a non-zero finite vector, got {axis}")
    z = z / n
    # A reference direction that is never parallel to z, chosen continuously near world z up.
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, np.asarray(base, dtype=np.float64)
    return T


class _Posed:
    """Frame helpers shared by the primitives (needs ``self.pose``)."""

    pose: np.ndarray

    @property
    def axis(self) -> np.ndarray:
        """(3,) float: the local ``z`` axis in world coordinates."""
        return self.pose[:3, 2].copy()

    @property
    def base_center(self) -> np.ndarray:
        """(3,) float: the centre of the base in world coordinates, m."""
        return self.pose[:3, 3].copy()

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Local points ``(n, 3)`` to world ``(n, 3)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.pose[:3, :3].T + self.pose[:3, 3]

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points ``(n, 3)`` to the primitive's frame ``(n, 3)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return (p - self.pose[:3, 3]) @ self.pose[:3, :3]

    def silhouette(self, camera: Camera, *, segments: int = 64) -> np.ndarray:
        """(h, w) bool: the pixels the primitive covers in ``camera`` (its image size)."""
        return render_silhouette(self, camera, segments=segments)


def _ring(r: float, z: float, segments: int) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, int(segments), endpoint=False)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.full(a.shape, z)])


@dataclass(frozen=True, eq=False)
class Frustum(_Posed):
    """A tapered cylinder (truncated cone).

    Parameters
    ----------
    radius_bottom, radius_top : float
        Outer radii at the base and at the rim, m.
    height : float
        m.
    pose : (4, 4) float
        Local-to-world transform, origin at the base centre, ``z`` up the axis.
    """

    radius_bottom: float
    radius_top: float
    height: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        _positive(type(self).__name__, radius_bottom=self.radius_bottom,
                  radius_top=self.radius_top, height=self.height)
        for k in ("radius_bottom", "radius_top", "height"):
            object.__setattr__(self, k, float(getattr(self, k)))
        object.__setattr__(self, "pose", _pose(self.pose))

    @property
    def width_top(self) -> float:
        return 2 * self.radius_top

    @property
    def width_bottom(self) -> float:
        return 2 * self.radius_bottom

    @property
    def outer_volume(self) -> float:
        return float(frustum_volume(self.radius_bottom, self.radius_top, self.height))

    def radius_at(self, z: np.ndarray) -> np.ndarray:
        """Outer radius at local heights ``z`` (m), clipped to the primitive."""
        s = np.clip(np.asarray(z, float) / self.height, 0.0, 1.0)
        return self.radius_bottom + (self.radius_top - self.radius_bottom) * s

    def capacity(self, *, wall: float = 0.0, bottom: float = 0.0) -> float:
        """Inner cavity, m^3: radii less ``wall`` (horizontal), floor raised by ``bottom``.

        0 when the walls leave no cavity.
        """
        if wall < 0 or bottom < 0:
            raise ValueError(f"wall and bottom must be >= 0, got {wall}, {bottom}")
        h = self.height - bottom
        if h <= 0:
            return 0.0
        r0 = float(self.radius_at(bottom)) - wall
        r1 = self.radius_top - wall
        return float(_clipped_frustum_volume(np.array([r0, r1]), np.array([bottom, self.height])))

    def profile(self) -> tuple[np.ndarray, np.ndarray]:
        """Outer profile ``(z, r)``: (k,) heights from 0 to ``height`` and (k,) radii, m."""
        return np.array([0.0, self.height]), np.array([self.radius_bottom, self.radius_top])

    def mesh(self, *, segments: int = 64) -> trimesh.Trimesh:
        """Watertight outer solid in world coordinates."""
        z, r = self.profile()
        return _revolution_mesh(z, r, segments, self.pose)

    def outline_points(self, *, segments: int = 64) -> list[np.ndarray]:
        """World points whose projections' convex hulls make up the silhouette: [(2 s, 3)]."""
        pts = np.vstack([_ring(self.radius_bottom, 0.0, segments),
                         _ring(self.radius_top, self.height, segments)])
        return [self.to_world(pts)]


@dataclass(frozen=True, eq=False)
class Cylinder(_Posed):
    """A straight cylinder.

    Parameters
    ----------
    radius : float
        Outer radius, m.
    height : float
        m.
    pose : (4, 4) float
        Local-to-world transform, origin at the base centre, ``z`` up the axis.
    """

    radius: float
    height: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        _positive("Cylinder", radius=self.radius, height=self.height)
        object.__setattr__(self, "radius", float(self.radius))
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "pose", _pose(self.pose))

    def as_frustum(self) -> Frustum:
        return Frustum(self.radius, self.radius, self.height, pose=self.pose)

    @property
    def width_top(self) -> float:
        return 2 * self.radius

    @property
    def width_bottom(self) -> float:
        return 2 * self.radius

    @property
    def outer_volume(self) -> float:
        return float(np.pi * self.radius**2 * self.height)

    def radius_at(self, z: np.ndarray) -> np.ndarray:
        return np.full(np.shape(z), self.radius, dtype=float)

    def capacity(self, *, wall: float = 0.0, bottom: float = 0.0) -> float:
        """Inner cavity ``pi (r - wall)^2 (h - bottom)``, m^3 (0 when the walls fill it)."""
        return self.as_frustum().capacity(wall=wall, bottom=bottom)

    def profile(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([0.0, self.height]), np.array([self.radius, self.radius])

    def mesh(self, *, segments: int = 64) -> trimesh.Trimesh:
        """Watertight outer solid in world coordinates."""
        return self.as_frustum().mesh(segments=segments)

    def outline_points(self, *, segments: int = 64) -> list[np.ndarray]:
        return self.as_frustum().outline_points(segments=segments)


@dataclass(frozen=True, eq=False)
class Box(_Posed):
    """A cuboid.

    Parameters
    ----------
    width : float
        Size along local ``x``, m (CORSMAL's width at the top and at the bottom).
    depth : float
        Size along local ``y``, m.
    height : float
        Size along local ``z``, m.
    pose : (4, 4) float
        Local-to-world transform, origin at the centre of the bottom face.
    """

    width: float
    depth: float
    height: float
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        _positive("Box", width=self.width, depth=self.depth, height=self.height)
        for k in ("width", "depth", "height"):
            object.__setattr__(self, k, float(getattr(self, k)))
        object.__setattr__(self, "pose", _pose(self.pose))

    @property
    def width_top(self) -> float:
        return self.width

    @property
    def width_bottom(self) -> float:
        return self.width

    @property
    def outer_volume(self) -> float:
        return self.width * self.depth * self.height

    def capacity(self, *, wall: float = 0.0, bottom: float = 0.0, lid: float = 0.0) -> float:
        """Inner cuboid ``(w - 2 wall)(d - 2 wall)(h - bottom - lid)``, m^3 (0 if none left)."""
        if min(wall, bottom, lid) < 0:
            raise ValueError(f"wall, bottom and lid must be >= 0, got {wall}, {bottom}, {lid}")
        dims = (self.width - 2 * wall, self.depth - 2 * wall, self.height - bottom - lid)
        return float(np.prod(dims)) if min(dims) > 0 else 0.0

    def corners(self) -> np.ndarray:
        """(8, 3) float: world corners (bottom four, then top four)."""
        hx, hy = self.width / 2, self.depth / 2
        sq = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        local = np.vstack([np.column_stack([sq, np.zeros(4)]),
                           np.column_stack([sq, np.full(4, self.height)])])
        return self.to_world(local)

    def mesh(self, *, segments: int = 64) -> trimesh.Trimesh:
        """Watertight outer cuboid in world coordinates (``segments`` is ignored)."""
        T = np.array(self.pose) @ np.array([[1, 0, 0, 0], [0, 1, 0, 0],
                                            [0, 0, 1, self.height / 2], [0, 0, 0, 1.0]])
        return trimesh.creation.box(extents=(self.width, self.depth, self.height), transform=T)

    def outline_points(self, *, segments: int = 64) -> list[np.ndarray]:
        return [self.corners()]


@dataclass(frozen=True, eq=False)
class Revolution(_Posed):
    """A body of revolution: outer radius as a piecewise-linear function of height.

    Parameters
    ----------
    z : (k,) float
        Strictly increasing local heights from 0 (the base) to the rim, m; ``k >= 2``.
    radius : (k,) float
        Outer radius at each height, m (> 0).
    stem_height : float
        Height of the stem and foot of a stemmed glass (where the bowl's outer surface begins),
        m; 0 for a cup or tumbler. The cavity starts at ``stem_height + bottom``.
    pose : (4, 4) float
        Local-to-world transform, origin at the base centre, ``z`` up the axis.
    """

    z: np.ndarray
    radius: np.ndarray
    stem_height: float = 0.0
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        z = np.array(self.z, dtype=np.float64).ravel()
        r = np.array(self.radius, dtype=np.float64).ravel()
        if z.shape != r.shape or z.size < 2:
            raise ValueError(f"Revolution: z and radius need the same length >= 2, got {z.size}, {r.size}")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(r))):
            raise ValueError("Revolution: z and radius must be finite")
        if abs(z[0]) > 1e-12 or np.any(np.diff(z) <= 0):
            raise ValueError("Revolution: z must start at 0 and increase strictly")
        if np.any(r <= 0):
            raise ValueError("Revolution: radii must be positive")
        if not 0 <= self.stem_height < z[-1]:
            raise ValueError(f"Revolution: stem_height must be in [0, height), got {self.stem_height}")
        z.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "stem_height", float(self.stem_height))
        object.__setattr__(self, "pose", _pose(self.pose))

    @property
    def height(self) -> float:
        return float(self.z[-1])

    @property
    def width_top(self) -> float:
        return float(2 * self.radius[-1])

    @property
    def width_bottom(self) -> float:
        return float(2 * self.radius[0])

    @property
    def max_width(self) -> float:
        return float(2 * self.radius.max())

    @property
    def outer_volume(self) -> float:
        return float(np.sum(frustum_volume(self.radius[:-1], self.radius[1:], np.diff(self.z))))

    def radius_at(self, z: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(z, float), self.z, self.radius)

    def capacity(self, *, wall: float = 0.0, bottom: float = 0.0) -> float:
        """Inner cavity, m^3: radii less ``wall``, floor at ``stem_height + bottom``.

        Exact for the polyline: where ``r - wall`` crosses zero the segment is split there.
        """
        if wall < 0 or bottom < 0:
            raise ValueError(f"wall and bottom must be >= 0, got {wall}, {bottom}")
        z0 = self.stem_height + bottom
        if z0 >= self.height:
            return 0.0
        zz = np.concatenate([[z0], self.z[self.z > z0]])
        rr = self.radius_at(zz) - wall
        return _clipped_frustum_volume(rr, zz)

    def profile(self) -> tuple[np.ndarray, np.ndarray]:
        return self.z.copy(), self.radius.copy()

    def mesh(self, *, segments: int = 64) -> trimesh.Trimesh:
        """Watertight outer solid in world coordinates."""
        return _revolution_mesh(self.z, self.radius, segments, self.pose)

    def outline_points(self, *, segments: int = 64) -> list[np.ndarray]:
        """One convex band per profile segment (a body of revolution need not be convex)."""
        out = []
        for i in range(len(self.z) - 1):
            pts = np.vstack([_ring(self.radius[i], self.z[i], segments),
                             _ring(self.radius[i + 1], self.z[i + 1], segments)])
            out.append(self.to_world(pts))
        return out


Primitive = Union[Cylinder, Frustum, Box, Revolution]
"""Any primitive of this module."""


def _clipped_frustum_volume(r: np.ndarray, z: np.ndarray) -> float:
    """Volume of the revolved polyline ``max(r, 0)`` over heights ``z`` (exact)."""
    total = 0.0
    for i in range(len(z) - 1):
        r0, r1, h = float(r[i]), float(r[i + 1]), float(z[i + 1] - z[i])
        if r0 <= 0 and r1 <= 0:
            continue
        if r0 < 0 or r1 < 0:  # the radius reaches the axis inside the segment: a cone
            s = r0 / (r0 - r1) * h
            total += float(frustum_volume(0.0, max(r0, r1), h - s if r0 < 0 else s))
            continue
        total += float(frustum_volume(r0, r1, h))
    return total


def _revolution_mesh(z: np.ndarray, r: np.ndarray, segments: int, pose: np.ndarray) -> trimesh.Trimesh:
    loop = np.vstack([[[0.0, 0.0]], np.column_stack([r, z]), [[0.0, z[-1]]], [[0.0, 0.0]]])
    mesh = revolve_profile(loop, segments)
    mesh.apply_transform(np.array(pose))
    return mesh


def project_points(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Pixels ``(..., 2)`` of world points ``(..., 3)``; NaN at or behind the camera.

    :meth:`calib.Camera.project` on column arithmetic: numpy's ``(n, 3) @ (3, 3)`` is several
    times slower than three fused multiply-adds per coordinate at these sizes.
    """
    if camera.intrinsics.has_distortion:
        uv, _ = camera.project(points.reshape(-1, 3))
        return uv.reshape(points.shape[:-1] + (2,))
    R, t, K = camera.R, camera.t, camera.K
    X, Y, Z = points[..., 0], points[..., 1], points[..., 2]
    xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    zc = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zi = np.where(zc > 1e-9, 1.0 / zc, np.nan)
    xn, yn = xc * zi, yc * zi
    return np.stack([K[0, 0] * xn + K[0, 1] * yn + K[0, 2], K[1, 1] * yn + K[1, 2]], axis=-1)


def project_outline(primitive: Primitive, camera: Camera, *, segments: int = 64) -> list[np.ndarray]:
    """The silhouette of ``primitive`` in ``camera`` as convex polygons whose union it is.

    Parameters
    ----------
    primitive : Primitive
    camera : calib.Camera
    segments : int
        Points per ring of a round primitive.

    Returns
    -------
    polygons : list of (k, 2) float
        Pixel convex hulls, counter-clockwise in image coordinates.

    Raises
    ------
    ValueError
        When part of the primitive is at or behind the camera.
    """
    import cv2

    polys = []
    for pts in primitive.outline_points(segments=segments):
        uv = project_points(camera, pts)
        if not np.all(np.isfinite(uv)):
            raise ValueError("primitive reaches behind the camera")
        hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        polys.append(hull)
    return polys


def render_silhouette(primitive: Primitive, camera: Camera, *, segments: int = 64) -> np.ndarray:
    """(h, w) bool mask of the pixels whose centres the primitive covers in ``camera``."""
    import cv2

    mask = np.zeros((camera.height, camera.width), np.uint8)
    shift = 4  # sub-pixel vertices: cv2 rasterises fixed-point coordinates
    for poly in project_outline(primitive, camera, segments=segments):
        pts = np.round(poly * (1 << shift)).astype(np.int64)
        if np.abs(pts).max() > 2**30:
            pts = np.clip(pts, -(2**30), 2**30)
        cv2.fillConvexPoly(mask, pts.astype(np.int32), 1, lineType=cv2.LINE_8, shift=shift)
    return mask.astype(bool)

