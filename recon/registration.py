"""The worn view (CCM c4) posed by registering its cloud to the fused cloud of the fixed views.

CCM gives view 4 no extrinsics. Its depth, back-projected in its own camera frame, is matched
to the fused world cloud of views 1-3: FPFH features + RANSAC for a global pose (no initial
guess is needed), then point-to-plane ICP, then coloured ICP where both clouds have colour.
Fitness (share of source points with a target point within the ICP distance) and inlier RMSE
tell whether to trust it: see :data:`TRUST_FITNESS` and :data:`TRUST_RMSE`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from .pointfusion import to_o3d

__all__ = ["Registration", "RegistrationConfig", "register_cloud", "pose_error", "TRUST_FITNESS", "TRUST_RMSE", "TRUST_FREE_SPACE"]

TRUST_FITNESS = 0.3
"""Fitness (at an inlier distance of 1.5 voxels) from which a registration may be trusted. The
worn view sees the table, the container and the hands from above, the fixed views the same
scene from the sides: even the right pose leaves much of view 4's cloud (floor, the person's
body from above) without a counterpart; measured at the true pose of seed 71001's recording 1:
0.37. Necessary, not sufficient: see :data:`TRUST_FREE_SPACE`."""

TRUST_RMSE = 0.010
"""Largest inlier RMSE (m) of a trusted registration: above the ~3-6 mm of depth noise at the
worn view's 0.5-1.2 m range plus the fixed views' noise."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Options of :func:`register_cloud`.

    Parameters
    ----------
    voxel : float
        Down-sampling of both clouds for ICP, m.
    global_voxel : float
        Down-sampling for FPFH features and the global step, m.
    hypotheses : int
        RANSAC runs (different seeds); FGR adds one more hypothesis.
    fpfh_radius, normal_radius : float
        Feature and normal radii, in voxels.
    ransac_iterations, ransac_confidence : RANSAC budget.
    icp : {"point_to_plane", "colored", "none"}
        Refinement after RANSAC (coloured ICP runs after point-to-plane ICP).
    max_range : float
        Source points farther than this (m) are dropped: the worn view's far depth is noisy.
    seed : int
    """

    voxel: float = 0.01
    global_voxel: float = 0.025
    hypotheses: int = 2
    fpfh_radius: float = 5.0
    normal_radius: float = 2.0
    ransac_iterations: int = 20000
    ransac_confidence: float = 0.999
    icp: Literal["point_to_plane", "colored", "none"] = "colored"
    max_range: float = 2.0
    seed: int = 0


@dataclass(frozen=True)
class Registration:
    """The pose of a view found by registration.

    Attributes
    ----------
    pose : (4, 4) float or None
        Camera-to-world transform of the source's camera frame.
    fitness : float
    inlier_rmse : float
        m.
    trusted : bool
        ``fitness >= TRUST_FITNESS``, ``inlier_rmse <= TRUST_RMSE`` and (with the source depth)
        free-space violation ``<= TRUST_FREE_SPACE``.
    status : {"ok", "failed"}
    reason : str
    seconds : float
    """

    pose: np.ndarray | None
    fitness: float
    inlier_rmse: float
    trusted: bool
    status: Literal["ok", "failed"]
    reason: str = ""
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"status": self.status, "reason": self.reason, "trusted": bool(self.trusted),
                "fitness": float(self.fitness), "inlier_rmse_m": float(self.inlier_rmse),
                "pose_camera_to_world": None if self.pose is None else np.asarray(self.pose).tolist(),
                "seconds": round(float(self.seconds), 3)}


TRUST_FREE_SPACE = 0.05
"""Largest share of the fixed views' points that a trusted pose may put > 5 cm in front of the
worn view's measured depth (measured at the true pose of seed 71001's recording 1: 0.01; the
pose turned by 180 degrees: 0.59). Fitness alone does not tell right from wrong poses: on the
synthetic sets of seeds 71001 and 71002, 11 of 14 wrong poses had fitness >= 0.35."""


def _prep(points, colors, voxel, normal_radius, fpfh_radius, features=True):
    import open3d as o3d

    pc = to_o3d(points, colors).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius * voxel, max_nn=30))
    if not features:
        return pc, None
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=fpfh_radius * voxel, max_nn=100))
    return pc, f


def register_cloud(
    source_points: np.ndarray,
    target_points: np.ndarray,
    *,
    source_colors: np.ndarray | None = None,
    target_colors: np.ndarray | None = None,
    config: RegistrationConfig = RegistrationConfig(),
    init: np.ndarray | None = None,
    source_depth: np.ndarray | None = None,
    source_intrinsics=None,
) -> Registration:
    """Pose of a cloud given in its camera frame, by registration to a world cloud.

    Parameters
    ----------
    source_points : (n, 3) float
        The worn view's points in its rgb camera frame, m.
    target_points : (m, 3) float
        The fused world cloud of the posed views, m.
    source_colors, target_colors : (n, 3) uint8 or None
    config : RegistrationConfig
    init : (4, 4) float or None
        An initial camera-to-world guess; skips the global (RANSAC) step.
    source_depth : (h, w) float or None
        The source's depth image; with ``source_intrinsics``, poses are also scored by how few
        target points they put in the source camera's free space.
    source_intrinsics : calib.camera.Intrinsics or None

    Returns
    -------
    Registration
    """
    import time

    import open3d as o3d

    t0 = time.perf_counter()
    reg = o3d.pipelines.registration
    src_p = np.asarray(source_points, dtype=np.float64)
    keep = np.linalg.norm(src_p, axis=1) <= config.max_range
    src_p = src_p[keep]
    src_c = None if source_colors is None else np.asarray(source_colors)[keep]
    if len(src_p) < 200 or len(target_points) < 200:
        return Registration(None, 0.0, float("inf"), False, "failed",
                            f"too few points to register (source {len(src_p)}, target {len(target_points)})",
                            time.perf_counter() - t0)
    v = config.voxel
    o3d.utility.random.seed(config.seed)
    src, _ = _prep(src_p, src_c, v, config.normal_radius, config.fpfh_radius, features=False)
    tgt, _ = _prep(target_points, target_colors, v, config.normal_radius, config.fpfh_radius, features=False)
    if init is None:
        # Global step on a coarser grid (features of planar rooms need a wide support), several
        # hypotheses (RANSAC with different seeds, FGR); each is refined by ICP and the best
        # fitness after ICP wins: RANSAC's own fitness at the coarse scale often prefers a pose
        # that slides the table plane.
        vc = config.global_voxel
        srcc, fsc = _prep(src_p, None, vc, config.normal_radius, config.fpfh_radius)
        tgtc, ftc = _prep(target_points, None, vc, config.normal_radius, config.fpfh_radius)
        hyps = []
        for k in range(config.hypotheses):
            o3d.utility.random.seed(config.seed + k)
            res = reg.registration_ransac_based_on_feature_matching(
                srcc, tgtc, fsc, ftc, True, 1.5 * vc,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * vc)],
                reg.RANSACConvergenceCriteria(config.ransac_iterations, config.ransac_confidence),
            )
            hyps.append(res.transformation)
        try:
            res = reg.registration_fgr_based_on_feature_matching(
                srcc, tgtc, fsc, ftc, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * vc))
            hyps.append(res.transformation)
        except RuntimeError:
            pass
        # The room and the table are near box-shaped: the 180-degree turn about the vertical
        # through the source's centroid fits the planes equally; try it, free space decides.
        sp = np.asarray(srcc.points)
        for T in list(hyps):
            c = sp.mean(axis=0) @ T[:3, :3].T + T[:3, 3]
            F = np.diag([-1.0, -1.0, 1.0, 1.0])
            F[:3, 3] = c - F[:3, :3] @ c
            hyps.append(F @ T)
    else:
        hyps = [np.asarray(init, dtype=np.float64)]
    tp = np.asarray(tgt.points)
    room_lo, room_hi = np.percentile(tp, 2, axis=0), np.percentile(tp, 98, axis=0)
    best_T, best_fit = hyps[0], -1.0
    for T in hyps:
        if config.icp != "none":
            # Coarse-to-fine: a wide ICP first pulls in a global pose that is a few cm off.
            for dist in (4.0 * v, 2.0 * v, 1.5 * v):
                r = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPlane(),
                                         reg.ICPConvergenceCriteria(max_iteration=30))
                T = r.transformation
        f = reg.evaluate_registration(src, tgt, 1.5 * v, T).fitness
        # The worn camera is inside the room the fixed views see: a pose that puts it outside
        # (looking at the back of a wall, where no free-space test can object) is rejected.
        if not np.all((T[:3, 3] >= room_lo) & (T[:3, 3] <= room_hi)):
            f *= 0.1
        if source_depth is not None and source_intrinsics is not None:
            # Free space: the fixed views' surfaces must not lie in front of what the worn view
            # sees. A pose turned by 180 degrees in a box-shaped room fits the planes as well as
            # the right one, but puts the room's other half in the worn camera's line of sight.
            f *= 1.0 - _free_space_violation(np.asarray(tgt.points), T, source_depth, source_intrinsics)
        if f > best_fit:
            best_T, best_fit = T, f
    T = best_T
    if config.icp != "none":
        if config.icp == "colored" and src.has_colors() and tgt.has_colors():
            try:
                r = reg.registration_colored_icp(src, tgt, 1.5 * v, T,
                                                 reg.TransformationEstimationForColoredICP(),
                                                 reg.ICPConvergenceCriteria(max_iteration=30))
                T = r.transformation
            except RuntimeError:  # too few correspondences for the colour term: keep ICP's pose
                pass
    ev = reg.evaluate_registration(src, tgt, 1.5 * v, T)
    fitness, rmse = float(ev.fitness), float(ev.inlier_rmse) if ev.fitness > 0 else float("inf")
    violation = (_free_space_violation(np.asarray(tgt.points), T, source_depth, source_intrinsics)
                 if source_depth is not None and source_intrinsics is not None else 0.0)
    trusted = fitness >= TRUST_FITNESS and rmse <= TRUST_RMSE and violation <= TRUST_FREE_SPACE
    reason = "" if trusted else (f"not trusted: fitness {fitness:.2f} (needs >= {TRUST_FITNESS}), "
                                 f"inlier RMSE {rmse * 1000:.1f} mm (needs <= {TRUST_RMSE * 1000:.0f}), "
                                 f"free-space violation {violation:.2f} (needs <= {TRUST_FREE_SPACE})")
    return Registration(np.asarray(T).copy(), fitness, rmse, trusted, "ok", reason, time.perf_counter() - t0)


def _free_space_violation(target: np.ndarray, T: np.ndarray, depth: np.ndarray, intr, margin: float = 0.05) -> float:
    """Share of the target points seen by the source camera that lie > margin in front of its depth."""
    Ti = np.linalg.inv(T)
    pc = target @ Ti[:3, :3].T + Ti[:3, 3]
    front = pc[:, 2] > 0.15
    if front.sum() < 50:
        return 1.0
    pc = pc[front]
    uv = intr.normalised_to_pixels(pc[:, :2] / pc[:, 2:3])
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    if ok.sum() < 50:
        return 1.0
    d = depth[v[ok], u[ok]]
    seen = np.isfinite(d)
    if seen.sum() < 50:
        return 1.0
    return float(np.mean(pc[ok][seen, 2] < d[seen] - margin))


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and translation (m) error between two (4, 4) poses."""
    dR = np.asarray(estimate)[:3, :3].T @ np.asarray(truth)[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return ang, float(np.linalg.norm(np.asarray(estimate)[:3, 3] - np.asarray(truth)[:3, 3]))
