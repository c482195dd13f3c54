"""Primitives fitted to container points (depth) by robust least squares.

Conventions
-----------
- Points are world coordinates, metres, ``(n, 3) float``; normals (optional) unit ``(n, 3)``.
- ``up`` is the prior direction of the container's axis (a table normal found from the data);
  it is one axis hypothesis among several, never imposed.
- Residuals are true point-to-surface distances (m): to the lateral surface of a cylinder or
  frustum, to the nearest face of a box. A soft-L1 loss with a scale of a few millimetres lets
  stray points (the hand, flying pixels) pull only weakly. Depth sees one side of the container:
  a height and a radius come out of the visible side, and a box's unseen extent is left to the
  silhouettes (see :mod:`recon.capacity`).

Axis hypotheses (never PCA alone, which fails on squat cups): the prior ``up``; the directions
most perpendicular to the normals (RANSAC on pairs of normals, whose cross product is the axis
of any surface of revolution they both lie on); a fixed set of directions over the hemisphere.
Each is scored by a robust circle fit of the points projected along it, the best few are refined.

Box or body of revolution (:func:`section_test`): about a given axis (a silhouette fit's), the
visible surface of a body of revolution is a frustum's, a box's the sides of a rectangle; the
points' distances to the best of each say which.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .primitives import Box, Cylinder, Frustum, Primitive, Revolution, pose_from_axis

__all__ = [
    "PointFit",
    "axis_hypotheses",
    "fit_round_points",
    "fit_box_points",
    "fit_revolution_points",
    "point_residuals",
    "SectionTest",
    "section_test",
]


@dataclass(frozen=True, eq=False)
class PointFit:
    """A primitive fitted to points.

    Attributes
    ----------
    kind : str
    primitive : Primitive or None
    status : {"ok", "failed"}
    reason : str
    rms : float
        RMS of the point-to-surface distances of the inliers, m (nan when failed).
    inliers : float
        Fraction of points within 3 x ``f_scale`` of the surface.
    n_params : int
    """

    kind: str
    primitive: Primitive | None
    status: Literal["ok", "failed"]
    reason: str
    rms: float = float("nan")
    inliers: float = 0.0
    n_params: int = 0


def _failed(kind: str, reason: str) -> PointFit:
    return PointFit(kind, None, "failed", reason)


def _fibonacci_hemisphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = i / n  # uniform in z on the upper hemisphere
    phi = np.pi * (1 + 5**0.5) * i
    r = np.sqrt(1 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def axis_hypotheses(points: np.ndarray, normals: np.ndarray | None = None, *,
                    up: np.ndarray | None = None, n_sphere: int = 60, n_ransac: int = 200,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """(k, 3) unit candidate axes: ``up``, RANSAC on normals, and a hemisphere grid."""
    rng = np.random.default_rng(0) if rng is None else rng
    cands = []
    if up is not None:
        cands.append(np.asarray(up, float) / np.linalg.norm(up))
    if normals is not None and len(normals) >= 10:
        n = np.asarray(normals, float)
        i, j = rng.integers(len(n), size=(2, n_ransac))
        a = np.cross(n[i], n[j])
        norm = np.linalg.norm(a, axis=1)
        good = norm > 0.2  # well-separated normals only
        a = a[good] / norm[good, None]
        if len(a):
            sub = n[rng.integers(len(n), size=min(len(n), 400))]
            score = (np.abs(a @ sub.T) < 0.1).sum(axis=1)
            for k in np.argsort(-score)[:3]:
                cands.append(a[k])
    cands.extend(_fibonacci_hemisphere(n_sphere))
    out = np.array(cands)
    out *= np.sign(out[:, 2:3] + 1e-12)  # the upper hemisphere: axis and its opposite are one
    return out


def _circle_fit(xy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Algebraic (Kasa) circle fit, then its robust residual: (centre (2,), radius, score)."""
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 1e-12)))
    d = np.abs(np.linalg.norm(xy - c, axis=1) - r)
    return c, r, float(np.median(d))


def _frustum_distance(local: np.ndarray, rb: float, rt: float, h: float) -> np.ndarray:
    """Signed distance (m, > 0 outside) of local points to a frustum's lateral surface line."""
    rho = np.hypot(local[:, 0], local[:, 1])
    z = local[:, 2]
    slope = (rt - rb) / h
    # Distance to the infinite generatrix rho = rb + slope z, measured normally.
    return (rho - (rb + slope * z)) / np.sqrt(1 + slope * slope)


def point_residuals(prim: Primitive, points: np.ndarray) -> np.ndarray:
    """(n,) float: distance of each point to the primitive's surface, m (> 0 outside).

    Round primitives: the lateral surface (the base and rim caps are rarely seen by depth);
    boxes: the nearest face plane.
    """
    local = prim.to_local(points)
    if isinstance(prim, Box):
        half = np.array([prim.width / 2, prim.depth / 2])
        dx = np.abs(local[:, 0]) - half[0]
        dy = np.abs(local[:, 1]) - half[1]
        dz = np.maximum(-local[:, 2], local[:, 2] - prim.height)
        d = np.stack([dx, dy, dz], axis=1)
        k = np.argmax(d, axis=1)  # the face nearest from inside, or the one poked through
        return d[np.arange(len(d)), k]
    if isinstance(prim, Revolution):
        rho = np.hypot(local[:, 0], local[:, 1])
        return rho - prim.radius_at(local[:, 2])
    f = prim if isinstance(prim, Frustum) else prim.as_frustum()
    return _frustum_distance(local, f.radius_bottom, f.radius_top, f.height)


def fit_round_points(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    *,
    kind: Literal["cylinder", "frustum"] = "frustum",
    up: np.ndarray | None = None,
    f_scale: float = 0.003,
    n_refine: int = 2,
    min_points: int = 50,
    rng: np.random.Generator | None = None,
) -> PointFit:
    """Cylinder or frustum on container points: axis hypotheses, then robust least squares.

    Parameters
    ----------
    points : (n, 3) float
        World m.
    normals : (n, 3) float, optional
    kind : {"cylinder", "frustum"}
    up : (3,) float, optional
        Axis prior (table normal).
    f_scale : float
        Soft-L1 scale, m.
    n_refine : int
        Best axis hypotheses refined by least squares.
    min_points : int

    Returns
    -------
    PointFit
        The height is the span of the points along the axis (2nd to 98th percentile), the base at
        its low end.
    """
    from scipy.optimize import least_squares

    pts = np.asarray(points, float).reshape(-1, 3)
    if normals is not None:
        normals = np.asarray(normals, float).reshape(-1, 3)
        if len(normals) != len(pts):
            raise ValueError(f"{len(pts)} points but {len(normals)} normals")
    finite = np.all(np.isfinite(pts), axis=1)
    if normals is not None:
        finite &= np.all(np.isfinite(normals), axis=1)
        normals = normals[finite]
    pts = pts[finite]
    if len(pts) < min_points:
        return _failed(kind, f"{len(pts)} points, need {min_points}")
    rng = np.random.default_rng(0) if rng is None else rng
    if len(pts) > 1200:  # enough for the fit, and bounded time
        pick = rng.choice(len(pts), 1200, replace=False)
        pts = pts[pick]
        normals = None if normals is None else normals[pick]
    centre = np.median(pts, axis=0)
    # Stray points (hand, flying pixels, background through an edge) far from the bulk go first:
    # beyond 3 robust spreads of the distance to the median point.
    dist = np.linalg.norm(pts - centre, axis=1)
    mad = np.median(np.abs(dist - np.median(dist))) * 1.4826
    near = dist <= np.median(dist) + 3 * max(mad, 0.005)
    pts = pts[near]
    normals = None if normals is None else normals[near]
    if len(pts) < min_points:
        return _failed(kind, f"{len(pts)} points left after removing strays, need {min_points}")
    axes = axis_hypotheses(pts, normals, up=up, rng=rng)
    scored = []
    for a in axes:
        T = pose_from_axis(centre, a)
        xy = (pts - centre) @ T[:3, :2]
        c, r, score = _circle_fit(xy)
        if not 0.005 < r < 0.15:
            continue
        # Absolute circle residual: a relative one would favour the large radii that any
        # short, noisy arc also admits.
        scored.append((score, a, c, r))
    if not scored:
        return _failed(kind, "no axis hypothesis gives a plausible circle (radius 5-150 mm)")
    scored.sort(key=lambda x: x[0])

    def unpack(p, e1, e2, a0):
        a = a0 + p[3] * e1 + p[4] * e2
        a /= np.linalg.norm(a)
        return p[:3], a

    best = None
    for _, a0, c, r in scored[:n_refine]:
        T0 = pose_from_axis(centre, a0)
        e1, e2 = T0[:3, 0], T0[:3, 1]
        z = (pts - centre) @ a0
        z_lo = np.percentile(z, 2)
        base0 = centre + c[0] * e1 + c[1] * e2 + z_lo * a0
        h0 = max(np.percentile(z, 98) - z_lo, 0.01)

        def fun(p):
            b, a = unpack(p, e1, e2, a0)
            T = pose_from_axis(b, a)
            local = (pts - b) @ T[:3, :3]
            rb = p[5]
            rt = p[5] if kind == "cylinder" else p[6]
            return _frustum_distance(local, rb, rt, h0)

        p0 = np.concatenate([base0, [0.0, 0.0, r]] + ([] if kind == "cylinder" else [[r]]))
        sol = least_squares(fun, p0, loss="soft_l1", f_scale=f_scale, max_nfev=30, x_scale="jac")
        if best is None or sol.cost < best[0].cost:
            best = (sol, e1, e2, a0)
    sol, e1, e2, a0 = best
    b, a = unpack(sol.x, e1, e2, a0)
    # Height: the extent of the points along the refined axis.
    z = (pts - b) @ a
    z_lo, z_hi = np.percentile(z, 2), np.percentile(z, 98)
    base = b + z_lo * a
    h = float(z_hi - z_lo)
    rb = float(sol.x[5])
    rt = float(sol.x[5] if kind == "cylinder" else sol.x[6])
    if h <= 0.005 or min(rb, rt) <= 0.002:
        return _failed(kind, f"degenerate fit (height {h:.3f} m, radii {rb:.3f}, {rt:.3f} m)")
    # Radii were fitted with the base at the first guess: shift them to the refined base.
    slope = (rt - rb) / h0
    rb2 = rb + slope * z_lo
    rt2 = rb2 + slope * h
    pose = pose_from_axis(base, a)
    prim: Primitive
    if kind == "cylinder":
        prim = Cylinder(rb, h, pose=pose)
    else:
        if min(rb2, rt2) <= 0.002:
            return _failed(kind, "the fitted taper reaches the axis")
        prim = Frustum(rb2, rt2, h, pose=pose)
    d = point_residuals(prim, pts)
    inl = np.abs(d) < 3 * f_scale
    rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")
    return PointFit(kind, prim, "ok", "", rms=rms, inliers=float(inl.mean()),
                    n_params=7 if kind == "cylinder" else 8)


def fit_box_points(points: np.ndarray, *, up: np.ndarray | None = None, f_scale: float = 0.003,
                   min_points: int = 50) -> PointFit:
    """Box on points: Open3D's minimal oriented box, then least squares on point-to-face distances.

    The box's local ``z`` is the box axis closest to ``up`` (default world ``z``). The extent the
    depth does not see (behind the visible faces) is only bounded by the points; combine with the
    silhouettes for it.
    """
    import open3d as o3d
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < min_points:
        return _failed("box", f"{len(pts)} points, need {min_points}")
    if len(pts) > 800:  # enough for the fit, and bounded time
        pts = pts[np.random.default_rng(0).choice(len(pts), 800, replace=False)]
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    try:
        obb = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(pc.points)
    except RuntimeError as e:
        return _failed("box", f"no oriented box ({e})")
    R = np.asarray(obb.R)
    ext = np.asarray(obb.extent)
    k = int(np.argmax(np.abs(R.T @ up)))
    order = [i for i in range(3) if i != k] + [k]
    R = R[:, order] * np.array([1, 1, np.sign(R[:, k] @ up)])
    if np.linalg.det(R) < 0:
        R[:, 0] = -R[:, 0]
    ext = ext[order]
    centre = np.asarray(obb.center)
    rot0 = Rotation.from_matrix(R)

    def build(p):
        Rm = (Rotation.from_rotvec(p[3:6]) * rot0).as_matrix()
        T = np.eye(4)
        T[:3, :3] = Rm
        T[:3, 3] = p[:3] - Rm[:, 2] * np.exp(p[8]) / 2
        return Box(*np.exp(p[6:9]), pose=T)

    def fun(p):
        return point_residuals(build(p), pts)

    p0 = np.concatenate([centre, np.zeros(3), np.log(np.maximum(ext, 0.005))])
    sol = least_squares(fun, p0, loss="soft_l1", f_scale=f_scale, max_nfev=40, x_scale="jac")
    prim = build(sol.x)
    d = point_residuals(prim, pts)
    inl = np.abs(d) < 3 * f_scale
    rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")
    return PointFit("box", prim, "ok", "", rms=rms, inliers=float(inl.mean()), n_params=9)


def fit_revolution_points(points: np.ndarray, around: Primitive, *, n_bins: int = 24,
                          min_per_bin: int = 8) -> PointFit:
    """Profile of revolution along the axis of ``around``: the median radius in height bins.

    Bins with fewer than ``min_per_bin`` points take the neighbours' radius (interpolated).
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    local = around.to_local(pts)
    h = around.height
    z, rho = local[:, 2], np.hypot(local[:, 0], local[:, 1])
    edges = np.linspace(0, h, n_bins + 1)
    mids = (edges[:-1] + edges[1:]) / 2
    r = np.full(n_bins, np.nan)
    for i in range(n_bins):
        sel = (z >= edges[i]) & (z < edges[i + 1])
        if sel.sum() >= min_per_bin:
            r[i] = np.median(rho[sel])
    good = np.isfinite(r)
    if good.sum() < 2:
        return _failed("revolution", f"only {good.sum()} height bins with >= {min_per_bin} points")
    r = np.interp(mids, mids[good], r[good])
    zz = np.concatenate([[0.0], mids, [h]])
    rr = np.maximum(np.concatenate([[r[0]], r, [r[-1]]]), 1e-4)
    prim = Revolution(zz, rr, pose=np.array(around.pose))
    d = point_residuals(prim, pts[(z >= 0) & (z <= h)])
    inl = np.abs(d) < 0.009
    rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("nan")
    return PointFit("revolution", prim, "ok", "", rms=rms, inliers=float(inl.mean()),
                    n_params=8 + n_bins)


@dataclass(frozen=True, eq=False)
class SectionTest:
    """Box or body of revolution, from the container points' cross-section about an axis.

    Attributes
    ----------
    status : {"ok", "failed"}
    reason : str
    circle : float
        Median distance (m) of the points to the best circle of the cross-section.
    rectangle : float
        Median distance (m) of the points to the nearest side of the best rectangle.
    radius : float
        The circle's radius, m.
    yaw : float
        The rectangle's orientation about the axis, radians, in the ``pose_from_axis`` frame of
        ``around``'s axis (a box's width direction).
    n_points : int
    """

    status: Literal["ok", "failed"]
    reason: str = ""
    circle: float = float("nan")
    rectangle: float = float("nan")
    radius: float = float("nan")
    yaw: float = float("nan")
    n_points: int = 0

    def vote(self, reference_radius: float, *, flat: float = 2.5) -> float:
        """> 0 for a box, < 0 for a body of revolution: the log of the ratio of the circle's
        median residual to the rectangle's, clipped to [-1, 1]; 0 when the test failed.

        A circle wider than ``flat`` x ``reference_radius`` (the silhouettes' half-width) is a
        flat face, which a body of that width cannot show: at least 0.3 for the box.
        """
        if self.status != "ok":
            return 0.0
        v = float(np.clip(np.log(max(self.circle, 1e-6) / max(self.rectangle, 1e-6)), -1.0, 1.0))
        if self.radius > flat * reference_radius:
            v = max(v, 0.3)
        return v


def _robust_circle(xy: np.ndarray, iters: int = 4) -> tuple[np.ndarray, float, np.ndarray]:
    w = np.ones(len(xy))
    c, r = xy.mean(axis=0), 0.0
    for _ in range(iters):
        A = np.column_stack([2 * xy, np.ones(len(xy))]) * w[:, None]
        b = (xy**2).sum(axis=1) * w
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        c = sol[:2]
        r = float(np.sqrt(max(sol[2] + c @ c, 1e-12)))
        d = np.abs(np.linalg.norm(xy - c, axis=1) - r)
        s = max(1.4826 * np.median(d), 1e-4)
        w = 1.0 / np.maximum(1.0, d / (2 * s))  # Huber-like: far points pull less
    return c, r, np.abs(np.linalg.norm(xy - c, axis=1) - r)


def section_test(points: np.ndarray, around: Primitive, *, max_points: int = 500, n_yaw: int = 30,
                 reach: float = 1.6, min_points: int = 60, f_scale: float = 0.003,
                 heights: tuple[float, float] = (0.1, 0.8)) -> SectionTest:
    """Is the container a box or a body of revolution? The points' cross-section tells.

    The points are taken into the frame of ``around`` (a silhouette fit: its axis and base) and
    two surfaces parallel to (or, for the round one, tapering about) that axis are fitted by
    robust least squares, each free to tilt its axis a little and to move across it: a body of
    revolution's visible surface is a frustum's (distance from the axis linear in height, the
    normals turning about the axis), a box's visible faces (one or two, at a right angle) are
    the sides of a rectangle (its yaw scanned first, its sides started at robust extremes of the
    points). The two are compared by the median distance of the points to them. Points beyond
    ``reach`` x ``around``'s widest radius from the axis, or off its height, are not the
    container (the forearm, the person behind) and are left out, and so are those near the
    base and the rim (``heights``, fractions of ``around``'s height): through a cup's mouth the
    depth sees the far wall's inside, and the table or the foot meets the base.

    Parameters
    ----------
    points : (n, 3) float
        World m (opaque containers only: depth through glass is the background).
    around : Primitive
        Axis, base, height and widest radius (a silhouette frustum fit).
    f_scale : float
        Soft-L1 scale of both fits, m (the depth noise).
    """
    from scipy.optimize import least_squares

    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    local = around.to_local(pts)
    h = around.height
    r_ref = 0.5 * max(around.width_top, around.width_bottom)
    rho = np.hypot(local[:, 0], local[:, 1])
    keep = (local[:, 2] > heights[0] * h) & (local[:, 2] < heights[1] * h) & (rho < reach * r_ref)
    local = local[keep]
    if len(local) < min_points:
        return SectionTest("failed", f"{len(local)} points near the fitted shape, need {min_points}",
                           n_points=len(local))
    if len(local) > max_points:
        local = local[np.random.default_rng(0).choice(len(local), max_points, replace=False)]
    x, y, z = local[:, 0], local[:, 1], local[:, 2] - 0.5 * h

    def tilted(p):
        # A small tilt of the axis: x, y move with the height (first order).
        return x - p[0] * z, y - p[1] * z

    c0, r0, _ = _robust_circle(local[:, :2])

    def round_res(p):
        u, v = tilted(p)
        return np.hypot(u - p[2], v - p[3]) - (p[4] + p[5] * z)

    sol = least_squares(round_res, [0.0, 0.0, c0[0], c0[1], r0, 0.0], loss="soft_l1", f_scale=f_scale,
                        max_nfev=30, x_scale="jac")
    d_round = np.abs(round_res(sol.x))
    radius = float(sol.x[4])

    def sides(u, v, yaw):
        c, s = np.cos(yaw), np.sin(yaw)
        return u * c + v * s, -u * s + v * c

    best, best_yaw = np.inf, 0.0
    for yaw in np.linspace(0, np.pi / 2, n_yaw, endpoint=False):
        a, b = sides(x, y, yaw)
        a0, a1 = np.percentile(a, [3, 97])
        b0, b1 = np.percentile(b, [3, 97])
        m = float(np.median(np.minimum(np.minimum(np.abs(a - a0), np.abs(a - a1)),
                                       np.minimum(np.abs(b - b0), np.abs(b - b1)))))
        if m < best:
            best, best_yaw = m, float(yaw)
    a, b = sides(x, y, best_yaw)

    def box_res(p):
        u, v = tilted(p)
        a, b = sides(u, v, p[2])
        return np.minimum(np.minimum(np.abs(a - p[3]), np.abs(a - p[4])),
                          np.minimum(np.abs(b - p[5]), np.abs(b - p[6])))

    p0 = [0.0, 0.0, best_yaw, *np.percentile(a, [3, 97]), *np.percentile(b, [3, 97])]
    sol_b = least_squares(box_res, p0, loss="soft_l1", f_scale=f_scale, max_nfev=40, x_scale="jac")
    d_box = box_res(sol_b.x)
    return SectionTest("ok", circle=float(np.median(d_round)), rectangle=float(np.median(d_box)),
                       radius=radius, yaw=float(sol_b.x[2] % (np.pi / 2)), n_points=len(local))
