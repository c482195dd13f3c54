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
