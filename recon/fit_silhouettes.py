"""Primitives fitted to multi-view silhouettes by least squares, and profiles of revolution.

Conventions
-----------
- Cameras are :class:`calib.Camera` of the rgb imagers with extrinsics; masks are ``(h, w)``
  bool arrays in the same pixel grids, True on the container.
- ``up`` is the prior direction of the container's axis (the table normal when a table plane
  was found, else world ``z``); the fit tilts the axis away from it freely.
- Residuals are pixels: each primitive's projected outline is sampled and looked up in the mask's
  signed distance field (outline to mask), and the mask's contour is measured against the
  projected outline (mask to outline: how far each contour sample lies outside the polygon's
  edge lines, exact inside and along the edges, a lower bound past a corner). Distance fields
  are built at most 160 px a side (a larger mask reduced by an integer factor). Both directions together behave like an IoU and pin the
  extent a single view leaves free. A robust loss (``soft_l1`` with a few pixels of scale) lets
  a hand's notch in a silhouette pull only weakly.

The profile of revolution follows the issue's construction: a slice of a body of revolution at
height ``s`` is a circle whose projection every silhouette must contain (each silhouette edge is
a tangent of it), so the largest circle about the fitted axis that fits inside a view's mask
bounds the radius from above; the profile takes, per height, the mean of these bounds over the
views a hand does not cut (a notch shows as a bound far below the others' and is dropped; the
mean, because each bound scatters by a fraction of a pixel either way and a minimum would be
biased low by it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from calib.camera import Camera

from .lode import lode
from .primitives import Box, Cylinder, Frustum, Primitive, Revolution, pose_from_axis, project_outline
from .primitives import project_points as _project

__all__ = [
    "SilhouetteFit",
    "MaskField",
    "fit_silhouettes",
    "revolution_profile",
    "revolution_from_fit",
    "refine_extents",
    "silhouette_iou",
    "initial_guess",
    "box_yaw",
]

Kind = Literal["cylinder", "frustum", "box", "revolution"]


@dataclass(frozen=True, eq=False)
class MaskField:
    """A mask prepared for fitting: signed distance (pixels, > 0 outside) and contour samples.

    Build with :meth:`from_mask`. The field covers a window around the mask; beyond it the
    distance grows with the distance to the window.
    """

    sdf: np.ndarray
    origin: tuple[int, int]
    contour: np.ndarray
    mask: np.ndarray
    area: int

    scale: float = 1.0

    @classmethod
    def from_mask(cls, mask: np.ndarray, *, n_contour: int = 96, max_side: int | None = 160) -> "MaskField":
        """Prepare ``mask``; ``max_side`` (pixels) caps the distance field's longer side.

        A field bigger than that is computed on the mask reduced by an integer factor (pixel
        areas averaged, then thresholded at half) and looked up scaled back: the fit samples
        ~100 outline points per view, so a field finer than the mask's size / 160 adds cost,
        not information (a 1280x720 mask's field is 4-9x cheaper to build).
        """
        import cv2

        m = np.asarray(mask) != 0
        if not m.any():
            raise ValueError("empty mask")
        vs, us = np.nonzero(m)
        size = max(vs.max() - vs.min(), us.max() - us.min()) + 1
        pad = int(max(20, 0.6 * size))
        v0, v1 = max(vs.min() - pad, 0), min(vs.max() + pad + 1, m.shape[0])
        u0, u1 = max(us.min() - pad, 0), min(us.max() + pad + 1, m.shape[1])
        sub = m[v0:v1, u0:u1].astype(np.uint8)
        contours, _ = cv2.findContours(sub, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        pts = np.vstack([c.reshape(-1, 2) for c in contours]).astype(np.float64)
        idx = np.linspace(0, len(pts), num=min(n_contour, len(pts)), endpoint=False).astype(int)
        contour = pts[idx] + [u0, v0]
        k = 1
        if max_side is not None and size > max_side:
            k = int(np.ceil(size / max_side))
        if k > 1:
            hh, ww = (sub.shape[0] // k) * k, (sub.shape[1] // k) * k
            small = sub[:hh, :ww].reshape(hh // k, k, ww // k, k).mean(axis=(1, 3))
            sub = (small >= 0.5).astype(np.uint8)
        # Distances to the boundary between pixel centres: half a pixel either side of it.
        d_out = cv2.distanceTransform(1 - sub, cv2.DIST_L2, 5)
        d_in = cv2.distanceTransform(sub, cv2.DIST_L2, 5)
        sdf = np.where(sub > 0, 0.5 - d_in, d_out - 0.5).astype(np.float64)
        return cls(sdf=sdf, origin=(int(u0), int(v0)), contour=contour, mask=m, area=int(m.sum()),
                   scale=float(k))

    def lookup(self, uv: np.ndarray) -> np.ndarray:
        """Signed distance (pixels, > 0 outside) at image points ``(n, 2)``, bilinear."""
        k = self.scale
        # A reduced pixel k covers full pixels [k i, k i + k): its centre is at k i + (k - 1) / 2.
        u = (uv[:, 0] - (self.origin[0] + (k - 1) / 2)) / k
        v = (uv[:, 1] - (self.origin[1] + (k - 1) / 2)) / k
        h, w = self.sdf.shape
        uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
        if h < 2 or w < 2:
            from scipy.ndimage import map_coordinates

            d = map_coordinates(self.sdf, [vc, uc], order=1, mode="nearest")
        else:
            # Bilinear by hand: map_coordinates' set-up costs more than the interpolation here.
            j0 = np.minimum(uc.astype(np.intp), w - 2)
            i0 = np.minimum(vc.astype(np.intp), h - 2)
            fu, fv = uc - j0, vc - i0
            f = self.sdf
            top = f[i0, j0] + fu * (f[i0, j0 + 1] - f[i0, j0])
            bot = f[i0 + 1, j0] + fu * (f[i0 + 1, j0 + 1] - f[i0 + 1, j0])
            d = top + fv * (bot - top)
        return (d + np.hypot(u - uc, v - vc)) * k


def _resample_polygon(poly: np.ndarray, n: int) -> np.ndarray:
    closed = np.concatenate([poly, poly[:1]])
    step = closed[1:] - closed[:-1]
    seg = np.hypot(step[:, 0], step[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] <= 0:
        return np.repeat(poly[:1], n, axis=0)
    s = np.arange(n) * (cum[-1] / n)
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    f = (s - cum[i]) / np.where(seg[i] > 0, seg[i], 1.0)
    return closed[i] + f[:, None] * step[i]


def _signed_distance_to_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (> 0 outside) from points ``(n, 2)`` to a convex polygon ``(k, 2)``."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip(np.einsum("nkj,kj->nk", ap, ab) / np.maximum(np.einsum("kj,kj->k", ab, ab), 1e-12), 0, 1)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=2).min(axis=1)
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    area = np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    inside = np.all(cross * np.sign(area) >= 0, axis=1)
    return np.where(inside, -d, d)


def _outside_convex(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """How far (pixels, >= 0) points ``(n, 2)`` lie outside a convex polygon ``(k, 2)``.

    The largest signed distance to the polygon's edge lines: exact inside and along the edges,
    a lower bound (the distance to the nearer edge line) beyond a corner; one matrix product
    instead of the point-to-segment distances of :func:`_signed_distance_to_convex`.
    """
    a = poly
    nxt = np.concatenate([poly[1:], poly[:1]])
    e = nxt - a
    area = np.sum(a[:, 0] * nxt[:, 1] - nxt[:, 0] * a[:, 1])
    # Outward normals: for a counter-clockwise polygon (positive area) the edge turned right.
    sgn = 1.0 if area >= 0 else -1.0
    nx, ny = sgn * e[:, 1], -sgn * e[:, 0]
    norm = np.hypot(nx, ny)
    good = norm > 1e-9
    if not good.any():
        return np.hypot(points[:, 0] - poly[0, 0], points[:, 1] - poly[0, 1])
    nx, ny, norm, a = nx[good] / norm[good], ny[good] / norm[good], norm[good], a[good]
    d = np.outer(points[:, 0], nx) + np.outer(points[:, 1], ny) - (a[:, 0] * nx + a[:, 1] * ny)
    return np.maximum(d.max(axis=1), 0.0)


@dataclass(frozen=True, eq=False)
class SilhouetteFit:
    """A primitive fitted to silhouettes.

    Attributes
    ----------
    kind : {"cylinder", "frustum", "box", "revolution"}
    primitive : Primitive or None
    status : {"ok", "failed"}
    reason : str
    rms : float
        RMS of the residuals at the solution, in pixels of a 40-pixel-wide mask (a view's
        pixels are divided by ``max(1, sqrt(area) / 40)``); nan when failed.
    iou : (m,) float
        Intersection over union of the rendered primitive and each mask.
    n_params : int
        Free parameters (for a complexity penalty).
    """

    kind: str
    primitive: Primitive | None
    status: Literal["ok", "failed"]
    reason: str
    rms: float = float("nan")
    iou: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_params: int = 0


def _failed(kind: str, reason: str) -> SilhouetteFit:
    return SilhouetteFit(kind, None, "failed", reason)


def _frame(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T = pose_from_axis(np.zeros(3), up)
    return T[:3, 0], T[:3, 1], T[:3, 2]


class _Model:
    """Parameter vector <-> primitive for one kind (axis tilt relative to ``up``)."""

    def __init__(self, kind: str, up: np.ndarray):
        self.kind = kind
        self.e1, self.e2, self.up = _frame(up)

    def axis(self, ax: float, ay: float) -> np.ndarray:
        a = self.up + ax * self.e1 + ay * self.e2
        return a / np.linalg.norm(a)

    def build(self, p: np.ndarray) -> Primitive:
        base = p[:3]
        if self.kind == "box":
            pose = pose_from_axis(base, self.axis(p[3], p[4]), yaw=p[5])
            return Box(*np.exp(p[6:9]), pose=pose)
        pose = pose_from_axis(base, self.axis(p[3], p[4]))
        if self.kind == "cylinder":
            return Cylinder(np.exp(p[6]), np.exp(p[5]), pose=pose)
        return Frustum(np.exp(p[6]), np.exp(p[7]), np.exp(p[5]), pose=pose)

    def vector(self, prim: Primitive, yaw: float | None = None) -> np.ndarray:
        base = prim.base_center
        if yaw is None:
            yaw = box_yaw(prim) if isinstance(prim, Box) else 0.0
        ax = float(prim.axis @ self.e1 / max(prim.axis @ self.up, 1e-6))
        ay = float(prim.axis @ self.e2 / max(prim.axis @ self.up, 1e-6))
        if self.kind == "box":
            w, d, h = (prim.width, prim.depth, prim.height) if isinstance(prim, Box) else (
                prim.width_top, prim.width_top * 0.6, prim.height)
            return np.array([*base, ax, ay, yaw, np.log(w), np.log(d), np.log(h)])
        rb = prim.width_bottom / 2
        rt = prim.width_top / 2
        if self.kind == "cylinder":
            return np.array([*base, ax, ay, np.log(prim.height), np.log((rb + rt) / 2)])
        return np.array([*base, ax, ay, np.log(prim.height), np.log(rb), np.log(rt)])


def box_yaw(box: Primitive) -> float:
    """A box's rotation about its axis, radians, in the frame ``pose_from_axis(base, axis)`` gives
    that axis (the ``yaw`` that rebuilds its pose)."""
    T0 = pose_from_axis(box.base_center, box.axis)
    x = np.asarray(box.pose)[:3, 0]
    return float(np.arctan2(x @ T0[:3, 1], x @ T0[:3, 0]))


def _residuals(prim: Primitive, cameras, fields, n_outline: int, segments: int) -> np.ndarray:
    out = []
    for cam, f in zip(cameras, fields):
        polys = project_outline(prim, cam, segments=segments)
        poly = polys[0]
        samples = _resample_polygon(poly, n_outline)
        # Pixels scaled to the mask's size, so a close view (a big mask) does not outweigh the
        # others; 40 px across counts as one pixel.
        scale = max(1.0, np.sqrt(f.area) / 40.0)
        out.append(f.lookup(samples) / (scale * np.sqrt(n_outline)))
        # The mask must lie inside the outline; mask contour inside it is no error: that is
        # where a hand (or the image border) cuts the visible silhouette.
        d = _outside_convex(f.contour, poly)
        out.append(d / (scale * np.sqrt(len(f.contour))))
    return np.concatenate(out)


def silhouette_iou(prim: Primitive, cameras: Sequence[Camera], masks: Sequence[np.ndarray]) -> np.ndarray:
    """(m,) float: IoU of the primitive's rendered silhouette with each mask."""
    out = []
    for cam, m in zip(cameras, masks):
        try:
            s = prim.silhouette(cam)
        except ValueError:
            out.append(0.0)
            continue
        m = np.asarray(m, bool)
        union = np.count_nonzero(s | m)
        out.append(np.count_nonzero(s & m) / union if union else 0.0)
    return np.array(out)


def _lode_start(cameras, masks, pair, up) -> Frustum | None:
    res = lode([cameras[i] for i in pair], [masks[i] for i in pair])
    if res.status != "ok":
        return None
    r = res.radii[res.converged]
    # LoDE's span runs ~1-2 cm past both ends (circles off the body still fit): start inside.
    h = max(res.height - 0.02, 0.02)
    z0 = res.z_bottom + 0.01
    rm = float(np.median(r))
    if not (np.isfinite(rm) and rm > 0 and np.all(np.isfinite(res.centroid))):
        return None
    base = np.array([res.centroid[0], res.centroid[1], z0])
    return Frustum(rm, rm, h, pose=pose_from_axis(base, up))


def initial_guess(cameras: Sequence[Camera], masks: Sequence[np.ndarray], up: np.ndarray | None = None,
                  *, min_iou: float = 0.3) -> tuple[Frustum | None, np.ndarray]:
    """A frustum from LoDE on a pair of views, and its IoU with every view's mask.

    The pair is the two views with the largest masks, unless that start leaves a view below
    ``min_iou``: then every pair is tried and the start whose median IoU over all the views is
    highest is kept (a mask that shows something else, the forearm or another object, must not
    place the start; with three or more views the others outvote it).

    Returns
    -------
    start : Frustum or None
        None when LoDE finds no circle in any pair.
    iou : (m,) float
        The start's IoU with each mask (zeros without a start).
    """
    from itertools import combinations

    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    m = len(masks)
    order = [int(i) for i in np.argsort([-np.count_nonzero(mk) for mk in masks])]
    first = tuple(order[:2])
    pairs = [first] + [p for p in combinations(range(m), 2) if set(p) != set(first)][:5]
    best, best_iou, best_score = None, np.zeros(m), -1.0
    for k, pair in enumerate(pairs):
        start = _lode_start(cameras, masks, pair, up)
        if start is None:
            continue
        try:
            iou = silhouette_iou(start, cameras, masks)
        except ValueError:
            continue
        score = float(np.median(iou)) if m >= 3 else float(np.mean(iou))
        if score > best_score:
            best, best_iou, best_score = start, iou, score
        if k == 0 and (m < 3 or iou.min() >= min_iou):
            break
    return best, best_iou


def _initial_guess(cameras, masks, up) -> Frustum | None:
    return initial_guess(cameras, masks, up)[0]


def fit_silhouettes(
    cameras: Sequence[Camera],
    masks: Sequence[np.ndarray],
    *,
    kind: Kind = "frustum",
    init: Primitive | None = None,
    up: np.ndarray | None = None,
    n_outline: int = 64,
    segments: int = 32,
    f_scale: float = 1.5,
    max_nfev: int = 20,
    fields: Sequence[MaskField] | None = None,
    points: np.ndarray | None = None,
    point_scale: float = 0.004,
    point_weight: float = 1.0,
    max_points: int = 200,
    loss: Literal["soft_l1", "cauchy", "arctan", "huber", "linear"] = "soft_l1",
    box_starts: int = 2,
    box_yaws: Sequence[float] | None = None,
) -> SilhouetteFit:
    """Fit a primitive's pose and dimensions to the masks of two or more views.

    Parameters
    ----------
    cameras : sequence of m Camera
    masks : sequence of m (h, w) bool
    kind : {"cylinder", "frustum", "box", "revolution"}
        ``revolution`` fits a frustum, then the profile along its axis
        (:func:`revolution_profile`).
    init : Primitive, optional
        Start (a point fit, or a previous frame's fit); by default from LoDE on the two views
        with the largest masks.
    up : (3,) float, optional
        Prior axis direction (the table normal); default world ``z``.
    n_outline : int
        Samples along each projected outline.
    segments : int
        Points per ring of the round primitives' outlines.
    f_scale : float
        Pixels: the soft-L1 scale beyond which residuals count linearly.
    max_nfev : int
        Cap on residual evaluations of each least-squares run (per start).
    fields : sequence of m MaskField, optional
        The masks already prepared (:meth:`MaskField.from_mask`), to share them between fits.
    points : (n, 3) float, optional
        Depth points on the container (world m): their distance to the primitive's surface
        (:func:`recon.fit_points.point_residuals`) joins the objective, ``point_scale`` metres
        counting as one (40-pixel-normalised) pixel of one view, the whole term weighted like
        ``point_weight`` views; the same soft-L1 loss makes the hand's and the background's
        points pull only weakly. Leave them out for transparent containers.
    max_points : int
        Points used (a fixed random subset beyond it).
    box_starts : int
        A box is started at six yaws (or at ``box_yaws``) and the ``box_starts`` lowest-cost
        starts are refined; a box ``init`` (a previous frame's fit) is refined from its own pose
        alone.
    box_yaws : sequence of float, optional
        The yaws (radians, about the axis of ``init``) to start a box at instead of six spread
        over a half turn: the orientation the depth points show
        (:func:`recon.fit_points.section_test`), and a quarter turn from it.
    loss : {"soft_l1", "cauchy", "arctan", "huber", "linear"}
        ``scipy.optimize.least_squares``' robust loss (``cauchy`` and ``arctan`` let a mask's
        large excess, a forearm, pull less than ``soft_l1``'s linear tail).

    Returns
    -------
    SilhouetteFit
        ``status="failed"`` with the reason on empty masks, fewer than two views or a fit that
        cannot start.
    """
    from scipy.optimize import least_squares

    cameras, masks = list(cameras), [np.asarray(m) != 0 for m in masks]
    if len(cameras) != len(masks):
        raise ValueError(f"{len(cameras)} cameras but {len(masks)} masks")
    keep = [i for i, m in enumerate(masks) if np.count_nonzero(m) >= 20]
    if len(keep) < 2:
        return _failed(kind, f"need masks in two views, have {len(keep)} non-empty (>= 20 px)")
    cameras, masks = [cameras[i] for i in keep], [masks[i] for i in keep]
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    fields = [MaskField.from_mask(m) for m in masks] if fields is None else [fields[i] for i in keep]
    if init is None:
        init = _initial_guess(cameras, masks, up)
        if init is None:
            return _failed(kind, "no start: LoDE found no circle inside the masks")
    base_kind = "frustum" if kind == "revolution" else kind
    model = _Model(base_kind, up)
    pts = None
    if points is not None:
        from .fit_points import point_residuals

        pts = np.asarray(points, float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) > max_points:
            pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
        if len(pts) < 10:
            pts = None
    n_pts = 0 if pts is None else len(pts)
    n_res = sum(n_outline + len(f.contour) for f in fields) + n_pts
    # Point residuals normalised like one view's outline samples (sum of squares = mean).
    w_pts = point_weight / (point_scale * np.sqrt(max(n_pts, 1)))

    def fun(p):
        try:
            prim = model.build(p)
            r = _residuals(prim, cameras, fields, n_outline, segments)
            if pts is not None:
                r = np.concatenate([r, point_residuals(prim, pts) * w_pts])
        except ValueError:  # behind a camera, or a degenerate size
            return np.full(n_res + 1, 1e3)
        # One soft prior: no side of a box under a fifth of its longest (boxes are not plates;
        # silhouettes from one side of the room leave the depth of a box weakly seen).
        thin = 0.0
        if base_kind == "box":
            thin = max(0.0, np.max(p[6:9]) - np.min(p[6:9]) - np.log(5.0))
        return np.append(r, 10.0 * thin)

    starts = [model.vector(init)]
    if base_kind == "box" and not isinstance(init, Box):
        # Square starts at six yaws (a box's yaw is its only ambiguity beyond a quarter turn);
        # rank them by their starting cost and refine the best ``box_starts``.
        w0 = max(init.width_top, init.width_bottom)
        sq = Box(w0, 0.7 * w0, init.height, pose=np.array(init.pose))
        yaws = np.linspace(0, np.pi, 6, endpoint=False) if box_yaws is None else box_yaws
        starts = [model.vector(sq, float(yaw)) for yaw in yaws]
        costs = [np.sum(np.minimum(np.abs(fun(s)), 50.0)) for s in starts]
        starts = [starts[i] for i in np.argsort(costs)[: max(1, box_starts)]]
    best = None
    for p0 in starts:
        sol = least_squares(fun, p0, loss=loss, f_scale=f_scale / np.sqrt(n_outline),
                            diff_step=1e-4, max_nfev=max_nfev, x_scale="jac")
        if best is None or sol.cost < best.cost:
            best = sol
    prim = model.build(best.x)
    r = fun(best.x)[:-1]
    r = r[: len(r) - n_pts]
    rms = float(np.sqrt(np.mean((r * np.sqrt(n_outline)) ** 2)))
    if kind == "revolution":
        prim = _revolution_around(cameras, masks, prim, fields)
        if prim is None:
            return _failed(kind, "no slice circle fits inside the masks along the fitted axis")
    iou = silhouette_iou(prim, cameras, masks)
    n_params = {"cylinder": 7, "frustum": 8, "box": 9, "revolution": 8 + 6}[kind]
    return SilhouetteFit(kind, prim, "ok", "", rms=rms, iou=iou, n_params=n_params)


def _revolution_around(cameras, masks, frustum: Primitive, fields=None) -> Revolution | None:
    prof = revolution_profile(cameras, masks, frustum, fields=fields)
    if prof is None:
        return None
    # A frustum misplaces the ends of a non-convex body (a stem, a foot): move them to where
    # the end circles of the profile touch the masks' extremes along the axis, then redo the
    # profile on that span.
    span = refine_extents(cameras, masks, prof)
    if span is not None:
        z0, z1 = span
        moved = pose_from_axis(prof.base_center + z0 * prof.axis, prof.axis)
        guide = Frustum(prof.width_bottom / 2, prof.width_top / 2, z1 - z0, pose=moved)
        again = revolution_profile(cameras, masks, guide, r_max=0.8 * prof.max_width, fields=fields)
        if again is not None:
            prof = again
    return prof


def revolution_from_fit(cameras: Sequence[Camera], masks: Sequence[np.ndarray],
                        fit: SilhouetteFit, *, fields: Sequence[MaskField] | None = None) -> SilhouetteFit:
    """The profile of revolution about an existing (frustum) silhouette fit, without refitting."""
    if fit.status != "ok" or fit.primitive is None:
        return _failed("revolution", fit.reason or "no fit to start from")
    keep = [i for i, m in enumerate(masks) if np.count_nonzero(m) >= 20]
    cameras, masks = [cameras[i] for i in keep], [np.asarray(masks[i]) != 0 for i in keep]
    fields = None if fields is None else [fields[i] for i in keep]
    prim = _revolution_around(cameras, masks, fit.primitive, fields)
    if prim is None:
        return _failed("revolution", "no slice circle fits inside the masks along the fitted axis")
    return SilhouetteFit("revolution", prim, "ok", "", rms=fit.rms,
                         iou=silhouette_iou(prim, cameras, masks), n_params=fit.n_params + 6)


def revolution_profile(
    cameras: Sequence[Camera],
    masks: Sequence[np.ndarray],
    around: Primitive,
    *,
    n_heights: int = 48,
    n_radii: int = 64,
    n_angles: int = 36,
    notch: float = 0.85,
    stem_ratio: float = 0.35,
    r_max: float | None = None,
    fields: Sequence[MaskField] | None = None,
) -> Revolution | None:
    """Per-height inscribed radii along the axis of ``around``: a profile of revolution.

    Parameters
    ----------
    cameras, masks : sequences of m
    around : Primitive
        Gives the axis, the base and the height (a silhouette frustum fit).
    n_heights : int
        Slices from the base to the rim.
    n_radii, n_angles : int
        The scan of each slice (radii from 1.6 x the widest of ``around`` down to 1 mm); the
        bound is where the largest signed distance of the circle's points to the mask crosses
        zero, interpolated between radii (sub-pixel).
    notch : float
        A view's bound below ``notch`` x the median of the views' bounds at that height is taken
        for a hand's notch and dropped (when another view remains).
    stem_ratio : float
        Slices narrower than this fraction of the widest, from the base up, make a stem: the
        profile's ``stem_height`` is where the bowl begins.
    r_max : float, optional
        Largest radius scanned, m (default 0.8 x the widest width of ``around``).
    fields : sequence of m MaskField, optional
        The masks already prepared.

    Returns
    -------
    Revolution or None
        None when no slice fits in any view.
    """
    axis, base, h = around.axis, around.base_center, around.height
    s = (np.arange(n_heights) + 0.5) / n_heights * h
    centers = base + s[:, None] * axis
    if r_max is None:
        r_max = 0.8 * max(around.width_top, around.width_bottom)
    radii = np.linspace(r_max, 0.001, n_radii)
    angles = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    T = pose_from_axis(base, axis)
    ring = np.cos(angles)[:, None] * T[:3, 0] + np.sin(angles)[:, None] * T[:3, 1]  # (A, 3)
    bounds = []
    if fields is None:
        fields = [MaskField.from_mask(m) for m in masks]
    rows = np.arange(len(s))

    def worst_at(cam, f, r):  # (H, k) radii per height -> (H, k) largest distance on the circle
        pts = centers[:, None, None, :] + r[:, :, None, None] * ring[None, None]  # (H, k, A, 3)
        uv = _project(cam, pts).reshape(-1, 2)
        return f.lookup(np.nan_to_num(uv, nan=-1e6)).reshape(r.shape[0], r.shape[1], len(angles)).max(axis=2)

    # Coarse to fine: every ``refine``-th radius first, then the radii between the largest
    # fitting coarse one and the coarse one above it (a quarter of the projections of the full
    # scan, the same result where the fit is monotonic in the radius, as a slice's circle is).
    refine = 4
    coarse = np.arange(0, n_radii, refine)
    if coarse[-1] != n_radii - 1:
        coarse = np.append(coarse, n_radii - 1)
    for cam, f in zip(cameras, fields):
        wc = worst_at(cam, f, np.broadcast_to(radii[coarse], (len(s), len(coarse))))
        inside_c = wc <= 0
        ok = inside_c.any(axis=1)
        jc = np.argmax(inside_c, axis=1)
        top = coarse[np.maximum(jc - 1, 0)]  # the coarse radius above the first fitting one
        idx = np.minimum(top[:, None] + np.arange(refine + 1)[None], n_radii - 1)  # (H, refine + 1)
        worst = worst_at(cam, f, radii[idx])
        inside = worst <= 0
        k = np.argmax(inside, axis=1)
        ok &= inside.any(axis=1)
        first = idx[rows, k]
        # Sub-pixel: interpolate the zero crossing of the worst distance between the first
        # fitting radius and the next larger one.
        k_hi = np.maximum(k - 1, 0)
        r_hi = radii[idx[rows, k_hi]]
        r_lo = radii[first]
        d_hi = worst[rows, k_hi]
        d_lo = worst[rows, k]
        frac = np.where((k > 0) & (d_hi > d_lo), -d_lo / np.maximum(d_hi - d_lo, 1e-12), 0.0)
        bound = r_lo + np.clip(frac, 0, 1) * (r_hi - r_lo)
        bounds.append(np.where(ok, bound, np.nan))
    b = np.array(bounds)  # (m, H)
    if not np.isfinite(b).any():
        return None
    with np.errstate(invalid="ignore"):
        med = np.nanmedian(np.where(np.isfinite(b).any(axis=0), b, 0.0), axis=0)
    notched = b < notch * med
    # Keep at least one view per height.
    notched &= np.isfinite(b).sum(axis=0) > 1
    kept = np.where(notched, np.nan, b)
    r = np.full(len(s), np.nan)
    has = np.isfinite(kept).any(axis=0)
    # The views' bounds scatter by a fraction of a pixel either way: their mean, not their
    # minimum (which is biased low by that scatter), once notches are out.
    r[has] = np.nanmean(kept[:, has], axis=0)
    good = np.isfinite(r)
    if good.sum() < 2:
        return None
    r = np.interp(s, s[good], r[good])
    # The slices at the base and rim hold the ends of the profile (extrapolated flat).
    z = np.concatenate([[0.0], s, [h]])
    rr = np.concatenate([[r[0]], r, [r[-1]]])
    widest = rr.max()
    narrow = rr < stem_ratio * widest
    stem_height = 0.0
    if narrow.any():
        # A stem: narrow slices above a foot, below the bowl; the bowl starts after the last
        # narrow slice in the lower half.
        low = np.flatnonzero(narrow & (z < 0.6 * h))
        if low.size:
            stem_height = float(z[min(low[-1] + 1, len(z) - 1)])
    if stem_height >= h * 0.9:
        stem_height = 0.0
    return Revolution(z, np.maximum(rr, 1e-4), stem_height=stem_height, pose=T)


def refine_extents(cameras: Sequence[Camera], masks: Sequence[np.ndarray], prof: Revolution, *,
                   n_steps: int = 121, n_angles: int = 36) -> tuple[float, float] | None:
    """Heights (along the axis of ``prof``, m) of the base and the rim that the masks show.

    In each view, the rim circle (radius of the profile's top) is slid along the axis until its
    projection's extreme along the image of the axis reaches the mask's extreme there, and the
    base circle (the widest of the lowest slices) likewise at the other end; the median over views
    is kept. Only mask pixels within the profile's widest projected radius of the axis count, so a
    hand beside the container does not move the ends.

    Returns
    -------
    (z0, z1) : tuple of float or None
        Relative to the base of ``prof``; None when no view gives both ends.
    """
    axis, base, h = prof.axis, prof.base_center, prof.height
    T = pose_from_axis(base, axis)
    ang = np.linspace(0, 2 * np.pi, n_angles, endpoint=False)
    ring = np.cos(ang)[:, None] * T[:3, 0] + np.sin(ang)[:, None] * T[:3, 1]
    s = np.linspace(-0.35 * h, 1.35 * h, n_steps)
    low = prof.z <= prof.z[0] + 0.12 * h
    r_bot = float(prof.radius[low].max())
    r_top = float(prof.radius[-1])
    lows, highs = [], []
    for cam, m in zip(cameras, masks):
        uv_axis, zc = cam.project(np.array([base, base + h * axis]))
        if np.any(zc <= 0) or not np.all(np.isfinite(uv_axis)):
            continue
        d = uv_axis[1] - uv_axis[0]
        if np.linalg.norm(d) < 3:  # the axis points at the camera: no extent along it
            continue
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        vs, us = np.nonzero(m)
        P = np.column_stack([us, vs]).astype(float)
        uv_w, _ = cam.project(base + (h / 2) * axis + prof.max_width / 2 * ring)
        half = np.max(np.abs((uv_w - uv_axis[0]) @ n))
        near = np.abs((P - uv_axis[0]) @ n) <= half + 1.0
        if near.sum() < 10:
            continue
        t = (P[near] - uv_axis[0]) @ d
        t_max, t_min = t.max() + 0.5, t.min() - 0.5
        pts_top = base + s[:, None, None] * axis + r_top * ring[None]
        pts_bot = base + s[:, None, None] * axis + r_bot * ring[None]
        uv_t = _project(cam, pts_top).reshape(-1, 2)
        uv_b = _project(cam, pts_bot).reshape(-1, 2)
        top = ((uv_t - uv_axis[0]) @ d).reshape(len(s), -1).max(axis=1)
        bot = ((uv_b - uv_axis[0]) @ d).reshape(len(s), -1).min(axis=1)
        if np.all(np.diff(top) > 0) and top[0] <= t_max <= top[-1]:
            highs.append(float(np.interp(t_max, top, s)))
        if np.all(np.diff(bot) > 0) and bot[0] <= t_min <= bot[-1]:
            lows.append(float(np.interp(t_min, bot, s)))
    if not lows or not highs:
        return None
    z0, z1 = float(np.median(lows)), float(np.median(highs))
    if z1 - z0 < 0.2 * h:
        return None
    return z0, z1
