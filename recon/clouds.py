"""Per-view point clouds from registered depth, with a confidence per point, and the table plane.

A CCM depth frame is registered to the **rgb** imager (its pixel grid and frame), so it is
back-projected with the rgb camera. Nothing here assumes where the table is: the calibration's
world ``z = 0`` is the board, which lies a few cm off the real table top and may be tilted, so
:func:`fit_table_plane` finds the plane from the points.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from calib.camera import Camera, Intrinsics

__all__ = [
    "ViewFrame",
    "ViewCloud",
    "CloudConfig",
    "Plane",
    "ContainerPoints",
    "PlaneNotFoundError",
    "camera_rays",
    "depth_edges",
    "view_cloud",
    "fit_table_plane",
    "fit_planes",
]


@dataclass(frozen=True)
class ViewFrame:
    """What one view holds at one instant, as arrays.

    Parameters
    ----------
    view : str
        ``"c1"`` ... ``"c4"``.
    camera : Camera or None
        The posed rgb imager; ``None`` for a view without extrinsics (the worn view c4).
    rgb : (h, w, 3) uint8
    depth : (h, w) float32 or None
        Metres along the optical axis, registered to the rgb imager, NaN where invalid;
        ``None`` when the view has no depth stream.
    ir1 : (h1, w1) uint8 or None
    ir1_camera : Camera or None
        The posed ir1 imager (to sample IR saturation for each point).
    intrinsics : Intrinsics or None
        The rgb imager's intrinsics, needed when ``camera`` is ``None`` (back-projection in the
        camera frame, for registration). Defaults to ``camera.intrinsics``.
    rgb_to_ir1 : (4, 4) float or None
        Rigid transform from the rgb to the ir1 camera frame (device-internal; lets a view
        without extrinsics still sample its IR). Derived from the cameras when both are posed.
    """

    view: str
    camera: Camera | None
    rgb: np.ndarray
    depth: np.ndarray | None
    ir1: np.ndarray | None = None
    ir1_camera: Camera | None = None
    intrinsics: Intrinsics | None = None
    rgb_to_ir1: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.intrinsics is None and self.camera is not None:
            object.__setattr__(self, "intrinsics", self.camera.intrinsics)
        if self.rgb_to_ir1 is None and self.camera is not None and self.ir1_camera is not None:
            object.__setattr__(
                self, "rgb_to_ir1", self.ir1_camera.world_to_camera @ self.camera.camera_to_world
            )
        if self.depth is not None and self.depth.shape != self.rgb.shape[:2]:
            raise ValueError(
                f"view {self.view}: depth {self.depth.shape} and rgb {self.rgb.shape[:2]} differ in size "
                "(depth must be registered to the rgb imager)"
            )
        intr = self.intrinsics
        if intr is not None and (intr.height, intr.width) != self.rgb.shape[:2]:
            raise ValueError(
                f"view {self.view}: rgb is {self.rgb.shape[1]}x{self.rgb.shape[0]}, its calibration "
                f"{intr.width}x{intr.height}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        return self.rgb.shape[:2]  # type: ignore[return-value]


@dataclass(frozen=True)
class CloudConfig:
    """How depth pixels become points, and how confident each point is.

    Parameters
    ----------
    min_range, max_range : float
        Depth outside ``[min_range, max_range]`` (m) is rejected (D435: ~0.2 m minimum; beyond
        ~4 m the error of a stereo camera with a 50 mm baseline exceeds several cm).
    good_range : float
        Up to this depth (m) the range factor of the confidence is 1; beyond, it falls like the
        inverse of the depth noise, which grows with z^2.
    edge_jump : float
        A pixel whose depth differs from a 4-neighbour by more than ``edge_jump * z^2 + 0.01`` m is
        a depth-edge pixel (mixed or flying): rejected. The z^2 follows the stereo error; the 1 cm
        floor stays above the 1 mm quantisation and noise at short range.
    edge_margin : int
        Pixels within this distance of an edge keep half confidence.
    ir_dark, ir_saturated : int
        IR (ir1) intensities at or below / at or above which the stereo match is unreliable
        (no texture or blooming): confidence scaled by ``ir_factor``.
    ir_factor : float
    stride : int
        Use every ``stride``-th pixel in both directions (1: all).
    """

    min_range: float = 0.2
    max_range: float = 4.0
    good_range: float = 1.5
    edge_jump: float = 0.02
    edge_margin: int = 1
    ir_dark: int = 8
    ir_saturated: int = 250
    ir_factor: float = 0.3
    stride: int = 1


@dataclass(frozen=True)
class ViewCloud:
    """The points of one view.

    Attributes
    ----------
    view : str
    points : (n, 3) float
        World coordinates (m), or the rgb camera frame when the view has no extrinsics and no
        pose was given (``frame == "camera"``).
    colors : (n, 3) uint8
    confidence : (n,) float
        In (0, 1].
    pixels : (n, 2) int
        ``(u, v)`` of each point in the rgb image.
    rejected : dict[str, int]
        Pixels dropped, by cause: ``invalid`` (no depth), ``range``, ``edge``.
    frame : {"world", "camera"}
    origin : (3,) float
        The camera centre in the same frame as ``points`` (to orient normals).
    normals : (n, 3) float or None
        Unit normals from the depth grid (zeros where undefined), facing the camera.
    """

    view: str
    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    pixels: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)
    frame: Literal["world", "camera"] = "world"
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normals: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, keep: np.ndarray) -> "ViewCloud":
        """The cloud restricted to ``keep`` ((n,) bool or indices)."""
        return ViewCloud(view=self.view, points=self.points[keep], colors=self.colors[keep],
                         confidence=self.confidence[keep], pixels=self.pixels[keep],
                         rejected=self.rejected, frame=self.frame, origin=self.origin,
                         normals=None if self.normals is None else self.normals[keep])


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . x = offset`` (unit normal pointing up, away from the floor).

    Attributes
    ----------
    normal : (3,) float
    offset : float
        Signed distance of the plane from the world origin along ``normal`` (m): for the table
        of a CCM calibration, its height above the board frame's ``z = 0``.
    inlier_rms : float
        RMS distance of the inliers to the plane (m).
    n_inliers : int
    """

    normal: np.ndarray
    offset: float
    inlier_rms: float
    n_inliers: int = 0

    def height(self, points: np.ndarray) -> np.ndarray:
        """(n,) float: signed height of points ``(n, 3)`` above the plane (m)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = self.normal
        # Not ``p @ n``: BLAS threads this small product, which on a loaded machine spends more
        # CPU time waiting than computing.
        return p[:, 0] * n[0] + p[:, 1] * n[1] + p[:, 2] * n[2] - self.offset

    @property
    def tilt_deg(self) -> float:
        """Angle between the normal and the world z axis (degrees)."""
        return float(np.degrees(np.arccos(np.clip(abs(self.normal[2]), -1.0, 1.0))))

    def to_dict(self) -> dict:
        return {"normal": [float(x) for x in self.normal], "offset_m": float(self.offset),
                "tilt_deg": self.tilt_deg, "inlier_rms_m": float(self.inlier_rms),
                "n_inliers": int(self.n_inliers)}


@dataclass(frozen=True)
class ContainerPoints:
    """The container's fused points, ready for primitive fitting.

    Attributes
    ----------
    points : (n, 3) float
        World coordinates, m.
    normals : (n, 3) float or None
        Unit normals oriented towards the camera that saw each point.
    view : (n,) int
        Index into ``views`` of the view each point came from.
    confidence : (n,) float
    views : tuple[str, ...]
    """

    points: np.ndarray
    normals: np.ndarray | None
    view: np.ndarray
    confidence: np.ndarray
    views: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.points)

    def per_view(self) -> dict[str, int]:
        counts = np.bincount(self.view.astype(np.int64), minlength=len(self.views)) if len(self.view) else []
        return {v: int(c) for v, c in zip(self.views, counts)}


class PlaneNotFoundError(RuntimeError):
    """No plane with enough support within the allowed tilt."""


_RAY_CACHE: dict[tuple, np.ndarray] = {}  # least recently used first
_RAY_CACHE_SIZE = 8
"""Imagers whose rays are kept (a CCM recording's three posed rgb imagers, a few strides): at
1280x720 one entry is 7.4 MB, and a worker sees a new calibration with every few recordings."""


def rotate(p: np.ndarray, R: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """``p @ R.T (+ t)`` for points ``(..., 3)``, in the points' dtype.

    A plain matrix product: with BLAS held at one thread, as ``fillmass estimate`` holds it in
    every process, it is 2.5-3.4x cheaper than three multiply-adds per column (921,600 points:
    9 against 32 ms in float32, 21 against 52 ms in float64). With BLAS on all its threads on a
    loaded machine the product can cost more CPU than that: hold the thread pools at one
    (``threadpoolctl``) in batch work.
    """
    R = np.asarray(R, dtype=p.dtype)
    out = p @ R.T
    if t is not None:
        out += np.asarray(t, dtype=p.dtype)
    return out


def _dot3(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``p @ n`` for points ``(m, 3)`` and one ``(3,)`` vector (see :func:`rotate`)."""
    return p @ np.asarray(n)


def camera_rays(intrinsics: Intrinsics, stride: int = 1) -> np.ndarray:
    """Undistorted normalised coordinates of every ``stride``-th pixel (cached per imager).

    Returns
    -------
    xy : (h', w', 2) float32
        ``x / z, y / z`` of each pixel's ray in the camera frame.
    """
    key = (intrinsics.K.tobytes(), intrinsics.dist.tobytes(), intrinsics.width, intrinsics.height, stride)
    xy = _RAY_CACHE.pop(key, None)
    if xy is None:
        v, u = np.mgrid[0 : intrinsics.height : stride, 0 : intrinsics.width : stride]
        uv = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
        xy = intrinsics.pixels_to_normalised(uv).reshape(v.shape + (2,)).astype(np.float32)
        while len(_RAY_CACHE) >= _RAY_CACHE_SIZE:
            del _RAY_CACHE[next(iter(_RAY_CACHE))]
    _RAY_CACHE[key] = xy  # (re)inserted last: the most recently used
    return xy


def depth_edges(depth: np.ndarray, *, jump: float = 0.02, floor: float = 0.01, step: int = 1) -> np.ndarray:
    """(h, w) bool: pixels whose depth jumps by more than ``jump z^2 + floor`` within ``step`` pixels.

    Each pixel is compared with the pixels ``1..step`` away along rows and columns; a wider
    ``step`` also catches the ramps of interpolated (flying) pixels that real stereo depth puts
    between an object and the background, each step of which is small. Invalid (NaN)
    neighbours do not make an edge. See :class:`CloudConfig` for the threshold.
    """
    d = np.asarray(depth, dtype=np.float32)
    tol = jump * d * d + floor
    edge = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        for k in range(1, max(1, int(step)) + 1):
            dx = np.abs(d[:, k:] - d[:, :-k])
            ex = dx > np.minimum(tol[:, k:], tol[:, :-k])
            edge[:, k:] |= ex
            edge[:, :-k] |= ex
            dy = np.abs(d[k:] - d[:-k])
            ey = dy > np.minimum(tol[k:], tol[:-k])
            edge[k:] |= ey
            edge[:-k] |= ey
    return edge


def view_cloud(
    frame: ViewFrame,
    *,
    config: CloudConfig = CloudConfig(),
    pose: np.ndarray | None = None,
    pixel_mask: np.ndarray | None = None,
) -> ViewCloud:
    """Back-project a view's depth (registered to rgb) into a coloured cloud with confidence.

    Parameters
    ----------
    frame : ViewFrame
    config : CloudConfig
    pose : (4, 4) float or None
        Camera-to-world transform of the rgb imager, overriding ``frame.camera`` (e.g. the
        worn view's registered pose). Without either, the points stay in the camera frame.
    pixel_mask : (h, w) bool or None
        Keep only these pixels (e.g. a region of interest or a container mask).

    Returns
    -------
    ViewCloud

    Raises
    ------
    ValueError
        If the frame has no depth or no intrinsics.
    """
    if frame.depth is None:
        raise ValueError(f"view {frame.view} has no depth")
    if frame.intrinsics is None:
        raise ValueError(f"view {frame.view} has no intrinsics")
    s = max(1, int(config.stride))
    depth = np.asarray(frame.depth, dtype=np.float32)
    h, w = depth.shape
    finite = np.isfinite(depth) & (depth > 0)
    edges = depth_edges(depth, jump=config.edge_jump)
    near_edge = edges
    if config.edge_margin > 0:
        import cv2

        k = 2 * config.edge_margin + 1
        near_edge = cv2.dilate(edges.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    with np.errstate(invalid="ignore"):
        in_range = (depth >= config.min_range) & (depth <= config.max_range)
    keep = finite & in_range & ~edges
    if pixel_mask is not None:
        if pixel_mask.shape != depth.shape:
            raise ValueError(f"view {frame.view}: pixel mask {pixel_mask.shape} vs depth {depth.shape}")
        keep &= pixel_mask
    rejected = {
        "invalid": int((~finite).sum()),
        "range": int((finite & ~in_range).sum()),
        "edge": int((finite & in_range & edges).sum()),
    }
    xy = camera_rays(frame.intrinsics, s)
    zs = depth[::s, ::s]
    keep_s = keep[::s, ::s]
    grid = np.empty(zs.shape + (3,), dtype=np.float32)
    grid[..., 0] = xy[..., 0] * zs
    grid[..., 1] = xy[..., 1] * zs
    grid[..., 2] = zs
    # Normals from the depth grid's central differences (cheaper than a k-NN fit, and what a
    # structured cloud allows); oriented towards the camera.
    # A baseline of ~4 full-resolution pixels averages the 1 mm depth quantisation steps that
    # otherwise tilt the normals of far surfaces.
    k = max(1, 2 // s)
    ddu = np.zeros_like(grid)
    ddv = np.zeros_like(grid)
    ddu[:, k:-k] = grid[:, 2 * k:] - grid[:, : -2 * k]
    ddv[k:-k] = grid[2 * k:] - grid[: -2 * k]
    ng = np.cross(ddu, ddv)
    flat = np.flatnonzero(keep_s)
    vs, us = np.divmod(flat, zs.shape[1])
    pc = grid.reshape(-1, 3)[flat].astype(np.float64)
    nc = ng.reshape(-1, 3)[flat].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        nc /= np.linalg.norm(nc, axis=1, keepdims=True)
    nc[~np.isfinite(nc).all(axis=1)] = 0.0
    flip = np.einsum("ij,ij->i", nc, pc) > 0
    nc[flip] *= -1
    z = pc[:, 2]
    u, v = us * s, vs * s

    conf = np.ones(len(z), dtype=np.float64)
    far = z > config.good_range
    conf[far] = (config.good_range / z[far]) ** 2
    conf[near_edge[v, u]] *= 0.5
    if frame.ir1 is not None and frame.rgb_to_ir1 is not None:
        ir_intr = frame.ir1_camera.intrinsics if frame.ir1_camera is not None else None
        if ir_intr is not None and frame.ir1.shape[:2] == (ir_intr.height, ir_intr.width):
            T = frame.rgb_to_ir1.astype(np.float32)
            p_ir = rotate(pc.astype(np.float32), T[:3, :3], T[:3, 3])
            with np.errstate(divide="ignore", invalid="ignore"):
                xy_ir = p_ir[:, :2] / p_ir[:, 2:3]
            if ir_intr.has_distortion:
                uv_ir = ir_intr.normalised_to_pixels(xy_ir)
            else:
                K = ir_intr.K.astype(np.float32)
                uv_ir = np.column_stack([K[0, 0] * xy_ir[:, 0] + K[0, 1] * xy_ir[:, 1] + K[0, 2],
                                         K[1, 1] * xy_ir[:, 1] + K[1, 2]])
            with np.errstate(invalid="ignore"):
                ui = np.rint(uv_ir[:, 0])
                vi = np.rint(uv_ir[:, 1])
                ok = (ui >= 0) & (ui < ir_intr.width) & (vi >= 0) & (vi < ir_intr.height)
            ir = frame.ir1 if frame.ir1.ndim == 2 else frame.ir1[..., 0]
            val = np.full(len(z), 128, dtype=np.int32)
            val[ok] = ir[vi[ok].astype(np.int64), ui[ok].astype(np.int64)]
            bad = (val <= config.ir_dark) | (val >= config.ir_saturated)
            conf[bad] *= config.ir_factor

    if pose is None and frame.camera is not None:
        pose = frame.camera.camera_to_world
    if pose is not None:
        pts = rotate(pc, pose[:3, :3], pose[:3, 3])
        nc = rotate(nc, pose[:3, :3])
        origin = pose[:3, 3].copy()
        where: Literal["world", "camera"] = "world"
    else:
        pts = pc
        origin = np.zeros(3)
        where = "camera"
    colors = frame.rgb[v, u].astype(np.uint8)
    return ViewCloud(view=frame.view, points=pts, colors=colors, confidence=conf,
                     pixels=np.column_stack([u, v]).astype(np.int64), rejected=rejected,
                     frame=where, origin=origin, normals=nc)


def _plane_from_samples(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normals and offsets of planes through point triples ``(k, 3, 3)``."""
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    norm[norm < 1e-12] = np.nan
    n = n / norm[:, None]
    n[n[:, 2] < 0] *= -1
    return n, np.einsum("ij,ij->i", n, p[:, 0])


def _refine(points: np.ndarray, inl: np.ndarray) -> tuple[np.ndarray, float]:
    q = points[inl]
    c = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - c, full_matrices=False)
    n = vt[2]
    if n[2] < 0:
        n = -n
    return n, float(n @ c)


def fit_planes(
    points: np.ndarray,
    *,
    up: np.ndarray = np.array([0.0, 0.0, 1.0]),
    max_tilt_deg: float = 15.0,
    threshold: float = 0.01,
    max_planes: int = 4,
    min_inliers: int = 500,
    iterations: int = 300,
    sample: int = 20000,
    seed: int = 0,
) -> list[Plane]:
    """Horizontal-ish planes of a cloud, largest first (sequential RANSAC, then least squares).

    Parameters
    ----------
    points : (n, 3) float
        World points, m.
    up : (3,) float
        The world's up direction; only planes within ``max_tilt_deg`` of it are kept (the
        calibration's z is only roughly up: the real CCM table is tilted ~3 degrees to it).
    threshold : float
        Inlier distance, m.
    max_planes, min_inliers, iterations, sample, seed
        Planes to extract, support needed, hypotheses per plane, points used for scoring
        (a random subset: the count is scaled back to all points), random seed.
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    remaining = np.arange(len(pts))
    planes: list[Plane] = []
    for _ in range(max_planes):
        if len(remaining) < max(3, min_inliers):
            break
        sub = remaining if len(remaining) <= sample else rng.choice(remaining, sample, replace=False)
        q = pts[sub]
        tri = q[rng.integers(0, len(q), size=(iterations, 3))]
        n, d = _plane_from_samples(tri)
        ok = np.isfinite(n).all(axis=1) & (np.abs(n @ up) >= cos_tilt)
        if not ok.any():
            break
        n, d = n[ok], d[ok]
        dist = np.abs(q @ n.T - d)  # (m, k)
        score = (dist < threshold).sum(axis=0)
        best = int(np.argmax(score))
        inl = np.abs(_dot3(pts[remaining], n[best]) - d[best]) < threshold
        if inl.sum() < min_inliers:
            break
        nn, dd = _refine(pts[remaining], inl)
        for _ in range(2):
            inl = np.abs(_dot3(pts[remaining], nn) - dd) < threshold
            if inl.sum() < 3:
                break
            nn, dd = _refine(pts[remaining], inl)
        if abs(nn @ up) < cos_tilt or inl.sum() < min_inliers:
            remaining = remaining[~inl]
            continue
        r = _dot3(pts[remaining[inl]], nn) - dd
        planes.append(Plane(normal=nn, offset=dd, inlier_rms=float(np.sqrt(np.mean(r * r))),
                            n_inliers=int(inl.sum())))
        remaining = remaining[~inl]
    return planes


def _largest_patch(pts: np.ndarray, inl: np.ndarray, normal: np.ndarray, cell: float = 0.02) -> np.ndarray:
    """The inliers of the largest 8-connected patch of a plane, on a ``cell`` grid in the plane."""
    import cv2

    idx = np.flatnonzero(inl)
    if len(idx) < 10:
        return inl
    a = np.cross(normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 0.1:
        a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    q = pts[idx]
    ij = np.floor(np.column_stack([q @ a, q @ b]) / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    shape = tuple(ij.max(axis=0) + 1)
    if shape[0] * shape[1] > 4e7:
        return inl
    occ = np.zeros(shape, dtype=np.uint8)
    occ[ij[:, 0], ij[:, 1]] = 1
    # A closing bridges the holes that objects standing on the table leave.
    occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(occ, connectivity=8)
    if n <= 2:
        return inl
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    out = np.zeros_like(inl)
    out[idx[lab[ij[:, 0], ij[:, 1]] == big]] = True
    return out


def fit_table_plane(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    normal_tol_deg: float = 25.0,
    max_tilt_deg: float = 15.0,
    threshold: float = 0.01,
    max_offset: float = 0.3,
    min_inliers: int = 500,
    seed: int = 0,
) -> Plane:
    """The table top: the best-supported horizontal plane near the calibration board.

    CCM calibrates with a board lying on the table, so the table is the horizontal plane that
    passes near the world origin (within ``max_offset`` m); the floor, a shelf or a window sill
    lie farther. Among the planes found (:func:`fit_planes`), the one with the most inliers
    within 1 m of the origin horizontally wins.

    Parameters
    ----------
    points : (n, 3) float
        World points, m (e.g. the clouds of the fixed views).
    normals : (n, 3) float or None
        Per-point normals; when given, only points whose normal is within ``normal_tol_deg``
        of vertical vote, so that thin horizontal slices of walls cannot pass for a plane.

    Returns
    -------
    Plane

    Raises
    ------
    PlaneNotFoundError
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ok = np.isfinite(pts).all(axis=1)
    if normals is not None:
        ok &= np.abs(np.asarray(normals).reshape(-1, 3)[:, 2]) >= np.cos(np.radians(normal_tol_deg))
    pts = pts[ok]
    planes = fit_planes(pts, max_tilt_deg=max_tilt_deg, threshold=threshold, min_inliers=min_inliers,
                        seed=seed)
    best, best_support = None, 0
    for pl in planes:
        if abs(pl.offset) > max_offset:
            continue
        inl = np.abs(pl.height(pts)) < threshold
        # The table is one connected patch: other horizontal things at its height (a window sill,
        # a slice of a wall where the noise tilts the normals) are dropped, then the plane refit.
        inl = _largest_patch(pts, inl, pl.normal)
        near = inl & (np.hypot(pts[:, 0], pts[:, 1]) < 1.0)
        support = int(near.sum())
        if support > best_support and inl.sum() >= 3:
            n, d = _refine(pts, inl)
            r = _dot3(pts[inl], n) - d
            pl = Plane(normal=n, offset=d, inlier_rms=float(np.sqrt(np.mean(r * r))), n_inliers=int(inl.sum()))
            best, best_support = pl, support
    if best is None or best_support < min_inliers:
        found = ", ".join(f"offset {p.offset:+.3f} m tilt {p.tilt_deg:.1f} deg ({p.n_inliers} pts)" for p in planes)
        raise PlaneNotFoundError(
            f"no horizontal plane within {max_offset} m of the calibration origin with >= {min_inliers} "
            f"points near it (planes found: {found or 'none'})"
        )
    return best
