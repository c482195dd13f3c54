"""Multi-view triangulation, and refinement of a rig by bundle adjustment (pycolmap).

Observations of ``n`` points in ``m`` views are one ``(m, n, 2)`` array of pixel coordinates
(fillmass convention, see :mod:`calib.camera`), NaN where a view does not see a point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .camera import Camera, Rig, View
from .colmap import ColmapModel

__all__ = [
    "TriangulationResult",
    "triangulate_points",
    "reprojection_errors",
    "BundleAdjustmentReport",
    "refine_rig",
]


def _check_observations(cameras: Sequence[Camera], uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    m = len(cameras)
    if uv.ndim != 3 or uv.shape[0] != m or uv.shape[2] != 2:
        raise ValueError(f"observations must have shape ({m} views, n points, 2), got {uv.shape}")
    # A half-missing observation (one coordinate NaN) is missing.
    bad = ~np.all(np.isfinite(uv), axis=2)
    uv = uv.copy()
    uv[bad] = np.nan
    return uv


def _rms(errors: np.ndarray, axis=None):
    """RMS over the finite entries (NaN where there are none, without a warning)."""
    ok = np.isfinite(errors)
    count = ok.sum(axis=axis)
    total = np.where(ok, errors, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(total.sum(axis=axis) / count)


def reprojection_errors(
    cameras: Sequence[Camera], points: np.ndarray, uv: np.ndarray
) -> np.ndarray:
    """Distance between observed and projected pixels.

    Parameters
    ----------
    cameras : sequence of m Camera
    points : (n, 3) float
        World points, metres (NaN rows allowed).
    uv : (m, n, 2) float
        Observations, pixels; NaN where missing.

    Returns
    -------
    errors : (m, n) float
        Pixels; NaN where the point is unobserved, NaN, or behind the camera.
    """
    uv = _check_observations(cameras, uv)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) != uv.shape[1]:
        raise ValueError(f"{len(points)} points but observations of {uv.shape[1]}")
    out = np.full(uv.shape[:2], np.nan)
    for i, cam in enumerate(cameras):
        proj, _ = cam.project(points)
        out[i] = np.linalg.norm(proj - uv[i], axis=1)
    return out


@dataclass(frozen=True)
class TriangulationResult:
    """Result of :func:`triangulate_points`.

    Attributes
    ----------
    points : (n, 3) float
        World points, metres; NaN where a point could not be triangulated.
    reprojection_errors : (m, n) float
        Pixels, per view and point; NaN where the view has no observation or the point is NaN.
    n_views : (n,) int
        Observations used per point.
    reasons : tuple of str
        Per point: ``""`` when triangulated, else why not.
    """

    points: np.ndarray
    reprojection_errors: np.ndarray
    n_views: np.ndarray
    reasons: tuple[str, ...]

    @property
    def valid(self) -> np.ndarray:
        """(n,) bool: triangulated points."""
        return np.all(np.isfinite(self.points), axis=1)

    @property
    def rms(self) -> float:
        """Reprojection RMS over all observations of triangulated points, pixels."""
        return float(_rms(self.reprojection_errors))

    @property
    def view_rms(self) -> np.ndarray:
        """(m,) float: reprojection RMS per view, pixels (NaN for a view with none)."""
        return _rms(self.reprojection_errors, axis=1)


def _dlt(cameras: Sequence[Camera], uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """Homogeneous DLT on undistorted normalised coordinates; (n, 4)."""
    m, n = seen.shape
    A = np.zeros((n, 2 * m, 4))
    for i, cam in enumerate(cameras):
        if not seen[i].any():
            continue
        xy = np.full((n, 2), np.nan)
        xy[seen[i]] = cam.intrinsics.pixels_to_normalised(uv[i, seen[i]])
        P = np.column_stack([cam.R, cam.t])
        r1 = xy[:, :1] * P[2] - P[0]
        r2 = xy[:, 1:] * P[2] - P[1]
        # Unit rows weigh the views alike; a zero row (missing view) adds nothing.
        for k, r in enumerate((r1, r2)):
            r = np.where(seen[i][:, None], r, 0.0)
            norm = np.linalg.norm(r, axis=1, keepdims=True)
            A[:, 2 * i + k] = np.divide(r, norm, out=np.zeros_like(r), where=norm > 0)
    _, _, Vt = np.linalg.svd(A)
    return Vt[:, -1, :]


def _residuals(
    cameras: Sequence[Camera], X: np.ndarray, uv: np.ndarray, seen: np.ndarray
) -> np.ndarray:
    """(n, 2m) pixel residuals, 0 where unseen (and where the point is behind a camera: 1e6)."""
    m, n = seen.shape
    r = np.zeros((n, 2 * m))
    for i, cam in enumerate(cameras):
        proj, z = cam.project(X)
        d = proj - uv[i]
        d[~seen[i]] = 0.0
        # Behind the camera: a large constant residual, so a step there is never accepted.
        d[seen[i] & ~(z > 0)] = 1e6
        r[:, 2 * i : 2 * i + 2] = d
    return r


def _refine(
    cameras: Sequence[Camera], X: np.ndarray, uv: np.ndarray, seen: np.ndarray, iters: int = 30
) -> np.ndarray:
    """Levenberg-Marquardt on each point's pixel reprojection error, all points at once."""
    X = X.copy()
    lam = np.full(len(X), 1e-3)
    r = _residuals(cameras, X, uv, seen)
    cost = np.sum(r**2, axis=1)
    active = np.ones(len(X), bool)
    for _ in range(iters):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        Xa, ra = X[idx], r[idx]
        # Central differences: exact enough (step 1 um at metres) and valid with distortion.
        h = 1e-6 * np.maximum(1.0, np.linalg.norm(Xa, axis=1))
        J = np.empty((len(idx), ra.shape[1], 3))
        for k in range(3):
            e = np.zeros_like(Xa)
            e[:, k] = h
            rp = _residuals(cameras, Xa + e, uv[:, idx], seen[:, idx])
            rm = _residuals(cameras, Xa - e, uv[:, idx], seen[:, idx])
            J[:, :, k] = (rp - rm) / (2 * h[:, None])
        JtJ = np.einsum("nki,nkj->nij", J, J)
        g = np.einsum("nki,nk->ni", J, ra)
        damping = np.eye(3) * np.diagonal(JtJ, axis1=1, axis2=2)[:, :, None] + 1e-12 * np.eye(3)
        H = JtJ + lam[idx, None, None] * damping
        step = -np.linalg.solve(H, g[:, :, None])[:, :, 0]
        Xn = Xa + step
        rn = _residuals(cameras, Xn, uv[:, idx], seen[:, idx])
        cn = np.sum(rn**2, axis=1)
        better = cn < cost[idx]
        X[idx[better]] = Xn[better]
        r[idx[better]] = rn[better]
        small = np.linalg.norm(step, axis=1) < 1e-10 * np.maximum(1.0, np.linalg.norm(Xa, axis=1))
        rel = (cost[idx] - cn) <= 1e-14 * np.maximum(cost[idx], 1e-30)
        cost[idx[better]] = cn[better]
        lam[idx] = np.where(better, lam[idx] * 0.1, lam[idx] * 10.0)
        done = (better & (small | rel)) | (lam[idx] > 1e8)
        active[idx[done]] = False
    return X


def triangulate_points(
    cameras: Sequence[Camera],
    uv: np.ndarray,
    *,
    refine: bool = True,
    min_views: int = 2,
) -> TriangulationResult:
    """Triangulate points seen in several views: DLT, then minimal reprojection error.

    Parameters
    ----------
    cameras : sequence of m Camera
    uv : (m, n, 2) float
        Pixels; NaN where a view does not see a point.
    refine : bool
        Refine each DLT point by Levenberg-Marquardt on its pixel reprojection errors
        (with distortion): the maximum-likelihood point under Gaussian pixel noise.
    min_views : int
        Fewest observations to triangulate a point (at least 2).

    Returns
    -------
    TriangulationResult
        NaN points with a reason where there are too few views, the rays are parallel, or the
        point falls behind a camera that sees it.
    """
    cameras = list(cameras)
    if min_views < 2:
        raise ValueError(f"min_views must be at least 2, got {min_views}")
    uv = _check_observations(cameras, uv)
    m, n = uv.shape[:2]
    seen = np.all(np.isfinite(uv), axis=2)
    n_views = seen.sum(axis=0)
    reasons = [""] * n
    ok = n_views >= min_views
    for j in np.flatnonzero(~ok):
        reasons[j] = f"seen in {n_views[j]} view(s), need {min_views}"
    points = np.full((n, 3), np.nan)
    if ok.any():
        idx = np.flatnonzero(ok)
        Xh = _dlt(cameras, uv[:, idx], seen[:, idx])
        w = Xh[:, 3]
        scale = np.linalg.norm(Xh[:, :3], axis=1)
        finite = np.abs(w) > 1e-12 * scale
        X = np.full((len(idx), 3), np.nan)
        X[finite] = Xh[finite, :3] / w[finite, None]
        for j in idx[~finite]:
            reasons[j] = "rays are parallel (point at infinity)"
        # Cheirality: every view that sees the point must have it in front.
        front = np.ones(len(idx), bool)
        for i, cam in enumerate(cameras):
            z = cam.to_camera(np.nan_to_num(X))[:, 2]
            behind = seen[i, idx] & finite & ~(z > 0)
            for j in idx[behind]:
                if not reasons[j]:
                    reasons[j] = f"behind view {i}"
            front &= ~behind
        good = finite & front
        if refine and good.any():
            X[good] = _refine(cameras, X[good], uv[:, idx[good]], seen[:, idx[good]])
        X[~good] = np.nan
        points[idx] = X
    errors = reprojection_errors(cameras, points, uv)
    return TriangulationResult(
        points=points, reprojection_errors=errors, n_views=n_views, reasons=tuple(reasons)
    )


# --------------------------------------------------------------------------------------------
# Bundle adjustment


@dataclass(frozen=True)
class BundleAdjustmentReport:
    """What :func:`refine_rig` did.

    Attributes
    ----------
    rms_before, rms_after : float
        Reprojection RMS over all used observations, pixels: before, with the initial cameras
        and the initial (given or triangulated) points; after, with the refined ones.
    view_rms_before, view_rms_after : (m,) float
        The same per view.
    n_points, n_fixed_points, n_observations : int
        In the adjustment.
    dropped : tuple of (int, str)
        Points left out, with the reason.
    gauge : str
        What fixed the world frame.
    termination : str
        Ceres' termination type.
    solver_report : str
        Ceres' brief report.
    """

    rms_before: float
    rms_after: float
    view_rms_before: np.ndarray
    view_rms_after: np.ndarray
    n_points: int
    n_fixed_points: int
    n_observations: int
    dropped: tuple[tuple[int, str], ...]
    gauge: str
    termination: str
    solver_report: str




def _unpack(
    rig_or_cameras: Rig | Sequence[Camera] | Mapping[str, Camera], imager: str
) -> tuple[list[str], list[Camera]]:
    if isinstance(rig_or_cameras, Rig):
        cams = rig_or_cameras.cameras(imager)
        return list(cams), list(cams.values())
    if isinstance(rig_or_cameras, Mapping):
        return [str(k) for k in rig_or_cameras], list(rig_or_cameras.values())
    cams = list(rig_or_cameras)
    return [str(i) for i in range(len(cams))], cams


def _moved_view(view: View, imager: str, new: Camera, fix_intrinsics: bool) -> View:
    """The view with ``imager`` at ``new``'s pose and the other imagers moved rigidly with it."""
    old = view.camera(imager)
    intrinsics = dict(view.intrinsics)
    if not fix_intrinsics:
        intrinsics[imager] = new.intrinsics
    extrinsics = {}
    for k in view.imagers:
        c = view.camera(k)
        # k_from_world' = k_from_imager . imager_from_world'
        R_rel = c.R @ old.R.T
        t_rel = c.t - R_rel @ old.t
        extrinsics[k] = (R_rel @ new.R, R_rel @ new.t + t_rel)
    return View(name=view.name, intrinsics=intrinsics, extrinsics=extrinsics)


def refine_rig(
    rig_or_cameras: Rig | Sequence[Camera] | Mapping[str, Camera],
    observations: np.ndarray,
    *,
    imager: str = "rgb",
    points: np.ndarray | None = None,
    fixed_points: np.ndarray | None = None,
    fixed_views: Sequence[int | str] = (),
    fix_intrinsics: bool = True,
    refine_principal_point: bool = False,
    model: ColmapModel = "auto",
    loss: Literal["trivial", "huber", "cauchy", "soft_l1"] = "trivial",
    loss_scale: float = 1.0,
    max_iterations: int = 100,
) -> tuple[Rig | list[Camera] | dict[str, Camera], np.ndarray, BundleAdjustmentReport]:
    """Refine camera poses (and optionally intrinsics) and points by pycolmap's bundle adjustment.

    Parameters
    ----------
    rig_or_cameras : Rig, sequence of Camera, or mapping of name to Camera
        The initial cameras. For a :class:`Rig`, the ``imager`` camera of each posed view, in
        the rig's order (views without extrinsics, like CCM c4, are not part of it).
    observations : (m, n, 2) float
        Pixels of n points in the m cameras; NaN where not seen.
    imager : str
        Which imager of a rig's views the observations are from.
    points : (n, 3) float, optional
        Initial or known world points, metres; NaN rows (or ``None``) are triangulated from the
        initial cameras.
    fixed_points : (n,) bool, optional
        Points whose ``points`` coordinates are known (e.g. board corners) and held constant;
        three or more fix the world frame. Like every point, one needs two views (COLMAP's
        bundle adjuster refuses a track of one).
    fixed_views : sequence of int or str
        Views (index, or name for a rig or mapping) whose poses are held constant.
    fix_intrinsics : bool
        Hold the intrinsics; otherwise refine the focal lengths, distortion and, with
        ``refine_principal_point``, the principal point.
    refine_principal_point : bool
    model : {"auto", "PINHOLE", "OPENCV", "FULL_OPENCV"}
        pycolmap camera model; pick ``"OPENCV"`` to estimate distortion starting from none.
    loss : {"trivial", "huber", "cauchy", "soft_l1"}
        Robust loss on the pixel residuals, with scale ``loss_scale`` pixels.
    loss_scale : float
    max_iterations : int

    Returns
    -------
    refined : same kind as ``rig_or_cameras``
        A :class:`Rig` (every imager of a refined view moved rigidly with ``imager``; views
        without extrinsics unchanged), a list, or a dict of :class:`Camera`.
    points : (n, 3) float
        Refined points (fixed points unchanged); NaN for dropped points.
    report : BundleAdjustmentReport

    Notes
    -----
    Gauge (the world frame and scale, which image residuals cannot fix): three or more fixed
    points define it; else two or more fixed views do; else the pose of the first fixed view
    (or of view 0) is held with COLMAP's ``TWO_CAMS_FROM_WORLD`` gauge, and, without fixed
    points, the result is scaled about that view's centre so that the sum of its distances to
    the other views' centres is the initial rig's (``report.gauge`` says which).

    Bundle adjustment is pycolmap's (Ceres, COLMAP's reprojection cost); only the initial
    points come from :func:`triangulate_points`.
    """
    import pycolmap

    if loss not in ("trivial", "huber", "cauchy", "soft_l1"):
        raise ValueError(f"loss must be 'trivial', 'huber', 'cauchy' or 'soft_l1', got {loss!r}")
    from .colmap import (
        camera_from_pycolmap,
        camera_to_pycolmap,
        pixels_to_pycolmap,
    )

    names, cameras = _unpack(rig_or_cameras, imager)
    m = len(cameras)
    if m < 2:
        raise ValueError(f"bundle adjustment needs at least 2 posed cameras, got {m}")
    uv = _check_observations(cameras, observations)
    n = uv.shape[1]
    seen = np.all(np.isfinite(uv), axis=2)

    fixed = np.zeros(n, bool) if fixed_points is None else np.asarray(fixed_points, bool).ravel()
    if fixed.shape != (n,):
        raise ValueError(f"fixed_points must have shape ({n},), got {fixed.shape}")
    init = np.full((n, 3), np.nan)
    if points is not None:
        init = np.array(points, dtype=np.float64).reshape(-1, 3)
        if len(init) != n:
            raise ValueError(f"points has {len(init)} rows, observations have {n} points")
    if fixed.any() and not np.all(np.isfinite(init[fixed])):
        raise ValueError("every fixed point needs finite coordinates in points")
    fixed_idx = []
    for v in fixed_views:
        if isinstance(v, str):
            if v not in names:
                raise KeyError(f"fixed view {v!r} is not among {names}")
            fixed_idx.append(names.index(v))
        else:
            if not 0 <= int(v) < m:
                raise IndexError(f"fixed view {v} out of range for {m} views")
            fixed_idx.append(int(v))

    dropped: list[tuple[int, str]] = []
    todo = ~np.all(np.isfinite(init), axis=1) & ~fixed
    if todo.any():
        tri = triangulate_points(cameras, np.where(todo[None, :, None], uv, np.nan), refine=True)
        for j in np.flatnonzero(todo):
            if tri.valid[j]:
                init[j] = tri.points[j]
    use = np.zeros(n, bool)
    for j in range(n):
        k = int(seen[:, j].sum())
        if k < 2:
            dropped.append((j, f"seen in {k} view(s), need 2"))
        elif not np.all(np.isfinite(init[j])):
            dropped.append((j, "could not be triangulated from the initial cameras"))
        else:
            use[j] = True
    obs_mask = seen & use[None, :]
    n_obs = int(obs_mask.sum())
    if n_obs == 0:
        raise ValueError("no usable observations")

    rec = pycolmap.Reconstruction()
    for i, cam in enumerate(cameras):
        pc, pose = camera_to_pycolmap(cam, camera_id=i + 1, model=model)
        rec.add_camera_with_trivial_rig(pc)
        kp = pixels_to_pycolmap(np.where(obs_mask[i][:, None], uv[i], 0.0))
        image = pycolmap.Image(name=names[i], keypoints=kp, camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pose)
    point_ids = {}
    for j in np.flatnonzero(use):
        track = pycolmap.Track()
        for i in np.flatnonzero(obs_mask[:, j]):
            track.add_element(int(i + 1), int(j))
        point_ids[j] = rec.add_point3D(init[j], track)

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = not fix_intrinsics
    options.refine_extra_params = not fix_intrinsics
    options.refine_principal_point = (not fix_intrinsics) and refine_principal_point
    options.ceres.loss_function_type = pycolmap.LossFunctionType(loss.upper())
    options.ceres.loss_function_scale = float(loss_scale)
    options.ceres.solver_options.max_num_iterations = int(max_iterations)
    config = pycolmap.BundleAdjustmentConfig()
    for i in range(m):
        config.add_image(i + 1)
    for i in fixed_idx:
        config.set_constant_rig_from_world_pose(rec.image(i + 1).frame_id)
    for j, pid in point_ids.items():
        (config.add_constant_point if fixed[j] else config.add_variable_point)(pid)
    n_fixed = int((fixed & use).sum())
    if n_fixed >= 3:
        gauge = f"{n_fixed} fixed points"
    elif len(set(fixed_idx)) >= 2:
        gauge = f"fixed views {sorted(names[i] for i in set(fixed_idx))}"
    else:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        ref = fixed_idx[0] if fixed_idx else 0
        gauge = f"COLMAP TWO_CAMS_FROM_WORLD: pose of view {names[ref]} held"
        gauge += f", {n_fixed} fixed point(s)" if n_fixed else ", scale of the initial baselines"
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()

    refined = [
        camera_from_pycolmap(rec.camera(i + 1), rec.image(i + 1).cam_from_world()) for i in range(m)
    ]
    out_points = np.full((n, 3), np.nan)
    for j, pid in point_ids.items():
        out_points[j] = init[j] if fixed[j] else rec.point3D(pid).xyz
    if fix_intrinsics:
        # The round trip through pycolmap must not perturb held intrinsics (nor their dist size).
        refined = [Camera(c.intrinsics, r.R, r.t) for c, r in zip(cameras, refined)]
    if gauge.startswith("COLMAP") and n_fixed == 0:
        # COLMAP fixes the scale by one translation coordinate of a second view, which a pose
        # error of the initial rig shifts by percent. Rescale about the held view instead, so
        # that the sum of its baselines to the other views is the initial rig's; a similarity
        # leaves every reprojection error unchanged.
        C_ref = cameras[ref].center
        before = sum(np.linalg.norm(c.center - C_ref) for c in cameras)
        after = sum(np.linalg.norm(c.center - refined[ref].center) for c in refined)
        k = before / after
        C_ba = refined[ref].center
        refined = [
            Camera(c.intrinsics, c.R, -c.R @ (C_ref + k * (c.center - C_ba))) for c in refined
        ]
        out_points = C_ref + k * (out_points - C_ba)
    for i in set(fixed_idx):
        # Held poses come back bit for bit (the quaternion round trip would change the last digit).
        refined[i] = Camera(refined[i].intrinsics, cameras[i].R, cameras[i].t)

    mask_uv = np.where(obs_mask[:, :, None], uv, np.nan)
    e0 = reprojection_errors(cameras, np.where(use[:, None], init, np.nan), mask_uv)
    e1 = reprojection_errors(refined, out_points, mask_uv)
    report = BundleAdjustmentReport(
        rms_before=float(_rms(e0)),
        rms_after=float(_rms(e1)),
        view_rms_before=_rms(e0, axis=1),
        view_rms_after=_rms(e1, axis=1),
        n_points=int(use.sum()),
        n_fixed_points=n_fixed,
        n_observations=n_obs,
        dropped=tuple(dropped),
        gauge=gauge,
        termination=str(summary.termination_type).split(".")[-1],
        solver_report=summary.brief_report(),
    )

    if isinstance(rig_or_cameras, Rig):
        new_views = {}
        by_name = dict(zip(names, refined))
        for view in rig_or_cameras:
            if view.name in by_name:
                new_views[view.name] = _moved_view(view, imager, by_name[view.name], fix_intrinsics)
            else:
                new_views[view.name] = view
        result = Rig(new_views)
    elif isinstance(rig_or_cameras, Mapping):
        result = dict(zip(rig_or_cameras.keys(), refined))
    else:
        result = refined
    return result, out_points, report
