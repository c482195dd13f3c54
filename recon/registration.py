"""The worn view (CCM c4) posed by registering its cloud to the fused cloud of the fixed views.

CCM gives view 4 no extrinsics. Its depth, back-projected in its own camera frame, is matched
to the fused world cloud of views 1-3.

``method="gravity"`` (the default) uses what is known about the scene rather than local
features alone. The worn camera looks down at the table, and the fixed views give the table
plane in the world (that of the fixed view that sees the table nearest and steepest, when the
caller says which view each point comes from: :func:`world_table_plane`): the table plane found
in view 4's own cloud (the largest plane facing the camera from below, with the camera
0.15-0.9 m above it, refit by least squares on its near inliers) fixes two angles (the tilt)
and the camera's height. What is left, a turn about the vertical and a shift along the table, is
searched exhaustively: for every yaw (4 degree steps) both clouds become top-down maps of the
height band (5 cm bands) of each cell's top-most point, and all shifts are scored at once by FFT
correlation: cells whose tops agree count for, cells both see with tops that disagree count
against, the table top counts little (it is alike everywhere). The best peaks are re-ranked by
free space (the fixed views' surfaces must not lie in front of what view 4 measured), then each
is refined on the points above the table only (container, hand, arm, person), keeping view 4's
table on the world's: a coarse-to-fine search over (yaw, shift) of the most view-4 points that
land within a voxel of the fixed views' (of those facing a camera of the other side), the
centre of the plateau of best counts. Why not the table: each side sees a part of it the other
does not (the fixed views nothing behind them, view 4 the far half), so ICP and fitness on the
whole cloud slide view 4's table towards the fixed views' (measured on dev_a: ICP started at the
true pose drifts 2-7 cm and 1-14 degrees while the fitness grows). Why not ICP on the object
points either (``refine="icp"``, the previous method): started at the true pose projected on
the tables, which scored best of all candidates, it drifted 8-49 degrees on 5 of 6 dev_b
recordings (the fixed views' object points are 1.5-2 m away, noisy, and partly other surfaces).
The winner is the candidate with the best ``object fitness x (1 - free-space violation)^2``.
Coloured ICP is not used here: it moved poses that were 2-3 cm off by 20-35 cm.

Poses found in a recording's other frames can be offered as more candidates
(``extra_poses``), and ``global_search=False`` refines only those (a frame-to-frame track).

``method="features"``: FPFH + RANSAC (several seeds) + FGR hypotheses, each refined by ICP on
the whole cloud, then coloured ICP (the previous method, kept for comparison and as the
reported fallback when no table plane is found).

Whether to trust a pose is decided by :func:`is_trusted` from the signals it reports.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from .pointfusion import to_o3d

__all__ = [
    "Registration",
    "RegistrationConfig",
    "register_cloud",
    "is_trusted",
    "pose_error",
    "project_points_mask",
    "posed_camera",
    "TRUST_FITNESS",
    "TRUST_OBJECT_FITNESS",
    "TRUST_RMSE",
    "TRUST_FREE_SPACE",
    "TRUST_MARGIN",
]

_DEBUG: dict = {}

TRUST_FITNESS = 0.3
"""Smallest fitness (share of view 4's points within 1.5 voxels of a fixed-view point) of a
trusted pose from the ``features`` method. The ``gravity`` method is judged by
:data:`TRUST_OBJECT_FITNESS` instead: even the right pose leaves most of view 4's cloud (the
far half of the table, the floor, the far wall) without a counterpart in the fixed views,
0.11 at the true pose of dev_a's recording 0."""

TRUST_OBJECT_FITNESS = 0.7
"""Smallest share of view 4's points above the table (container, hand, arm) within 1.5 voxels
of the fixed views' points above the table, for a ``gravity`` pose. With the search refinement
every candidate fits the objects better than after ICP (wrong poses reach 0.62-0.71): on the
first 12 recordings of dev_a and of dev_b (with :data:`TRUST_FREE_SPACE` 0.06, in-sample):
trusted 6, all within 5 deg / 2 cm (9 are), 3 within 2 deg / 1 cm (4 are). 0.6 let in poses
10 and 26 degrees off."""

TRUST_RMSE = 0.010
"""Largest inlier RMSE (m) of a trusted registration: above the ~3-6 mm of depth noise at the
worn view's 0.5-1.2 m range plus the fixed views' noise (7-9.5 mm on every dev pose, right or
wrong: a floor against nonsense, it does not tell right from wrong)."""

TRUST_FREE_SPACE = 0.06
"""Largest share of the fixed views' points (seen from view 4) that a trusted pose may put more
than 5 cm in front of view 4's measured depth. At the true poses of dev_a 0, 2, 6: 0.010,
0.053, 0.032; poses turned by 20-180 degrees: 0.1-0.5; right poses found on dev_b 0.048-0.058
(0.05 dropped two of them). A 32-degree pose of dev_a had 0.067."""

TRUST_MARGIN = 0.01
"""Smallest relative margin of the chosen pose's score over the best pose that differs from it
by more than 5 degrees or 5 cm (``1 - second / best``): two different poses that score alike
mean the scene does not decide. The search refinement brings the wrong candidates' scores close
to the right one's (right poses on dev_b had margins 0.015-0.094), so only a near tie fails."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Options of :func:`register_cloud`.

    Parameters
    ----------
    method : {"gravity", "features"}
        ``gravity``: table planes + an exhaustive (yaw, shift) search; ``features``: FPFH +
        RANSAC / FGR (see the module docstring).
    voxel : float
        Down-sampling of both clouds for ICP and scoring, m.
    camera_height : (float, float)
        Range of the worn camera's height above the table, m (a camera on the chest or the head
        of a person standing or sitting at the table). Source planes outside it are not the table.
    grid : float
        Cell of the top-down occupancy grids of the yaw/shift search, m.
    yaw_step_deg : float
    height_bands : tuple of float
        Edges of the height bands above the table (m) of the top-down maps; band 0 is
        everything below the first edge (the floor seen past the table's edge).
    search_range : float
        Only view 4's points within this distance (m) take part in the search (its far
        points, the far wall and floor, are never seen by the fixed views).
    disagreement_weight : float
        Weight of a cell both maps see with different tops, against 1 for one that agrees.
    table_weight : float
        Weight of agreeing table-top cells.
    peaks_per_yaw : int
        Shift peaks kept per yaw before the free-space re-ranking.
    icp_scales : tuple of float
        Correspondence distances of the ICP steps, in voxels (``refine="icp"``, and the
        ``features`` method).
    object_heights : (float, float)
        Heights above the table (m) of the points the gravity refinement uses.
    estimate_scale : bool
        Also fit view 4's depth scale (point-to-point ICP with scaling). Off: on dev_a it ran
        into its +-3 % bound and put the camera 2 cm too low.
    fine_search : bool
        ``refine="icp"``: after ICP, a shift-only search (+-2 cm, 4 mm steps) of the most object points within
        5 mm of the fixed views'.
    fine_yaw_deg : float
        Yaw range of that search (0: shift only; +-3 degrees made the yaw worse on dev_a).
    candidates : int
        (yaw, shift) peaks refined by ICP.
    source_planes : int
        Table candidates in view 4's cloud tried (largest first). 1: on dev_a + dev_b (48
        recordings) the largest plane was the table in 46, and no plane was in the other 2, while
        the second plane won the search in 3 of 24 (and 3 of 8 of the fresh set fresh_a, which is
        what made this change: see the README).
    free_space_points : int
        Fixed-view points sampled for the free-space re-ranking of the search's peaks.
    table_refit_band, table_refit_range : float
        View 4's table plane is refit by least squares on its points within this band (m) and
        within this many camera heights of the camera (0: RANSAC's plane as it is).
    global_voxel, hypotheses, fpfh_radius, normal_radius, ransac_iterations, ransac_confidence
        The ``features`` method: grid of the global step (m), RANSAC runs (FGR adds one), feature
        and normal radii (in voxels), RANSAC budget.
    icp : {"point_to_plane", "colored", "none"}
        Refinement of the ``features`` method (and of ``init``): coloured ICP runs after
        point-to-plane ICP on the chosen pose. The ``gravity`` method always refines as
        described in the module docstring.
    max_range : float
        Source points farther than this (m) are dropped: the worn view's far depth is noisy.
    seed : int
    refine : {"search", "icp"}
        How the ``gravity`` candidates are refined: ``search``, a coarse-to-fine search over
        (yaw, shift) of the most view-4 object points within a voxel of the fixed views'
        (``search_refine_steps``: (yaw range, yaw step) in degrees, (shift range, shift step) in m,
        per stage; the first two on a 1-voxel grid, the rest on a half-voxel one); ``icp``,
        point-to-plane ICP on the object points then a shift-only search (the previous method).
    search_refine_steps : tuple of (float, float, float, float)
    mutual_visibility : bool
        ``refine="search"`` counts only view 4's points facing a fixed camera against only the
        fixed views' points facing view 4 (turned by each candidate), when the caller gives the
        fixed cameras (``target_origins``).
    polish_icp : tuple of float
        After that search, point-to-plane ICP steps (correspondence distance in voxels, each
        projected back onto the table constraint).
    global_search : bool
        ``gravity``: run the (yaw, shift) search; off, only the ``extra_poses`` given to
        :func:`register_cloud` are refined and scored.
    """

    method: Literal["gravity", "features"] = "gravity"
    voxel: float = 0.01
    camera_height: tuple[float, float] = (0.15, 0.9)
    grid: float = 0.025
    yaw_step_deg: float = 4.0
    height_bands: tuple[float, ...] = tuple(float(x) for x in np.round(np.arange(-0.125, 0.676, 0.05), 3))
    search_range: float = 1.2
    disagreement_weight: float = 1.0
    table_weight: float = 0.1
    peaks_per_yaw: int = 4
    icp_scales: tuple[float, ...] = (4.0, 2.0, 1.5)
    object_heights: tuple[float, float] = (0.02, 0.6)
    estimate_scale: bool = False
    fine_search: bool = True
    fine_yaw_deg: float = 0.0
    candidates: int = 8
    source_planes: int = 1
    table_refit_band: float = 0.006
    free_space_points: int = 6000
    table_refit_range: float = 1.6
    global_voxel: float = 0.025
    hypotheses: int = 2
    fpfh_radius: float = 5.0
    normal_radius: float = 2.0
    ransac_iterations: int = 20000
    ransac_confidence: float = 0.999
    icp: Literal["point_to_plane", "colored", "none"] = "colored"
    max_range: float = 2.0
    seed: int = 0
    global_search: bool = True
    refine: Literal["search", "icp"] = "search"
    mutual_visibility: bool = True
    search_refine_steps: tuple[tuple[float, float, float, float], ...] = (
        (6.0, 1.5, 0.04, 0.01), (1.5, 0.5, 0.01, 0.005), (0.5, 0.25, 0.005, 0.0025))
    polish_icp: tuple[float, ...] = ()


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
        See :func:`is_trusted`.
    status : {"ok", "failed"}
    reason : str
    seconds : float
    method : str
        The method that gave the pose (``gravity``, ``features``, ``init``).
    signals : dict
        What the trust decision read: ``fitness``, ``inlier_rmse_m``, ``free_space_violation``,
        ``margin`` (see :data:`TRUST_MARGIN`), ``tilt_to_table_deg`` (angle between view 4's
        table normal, turned by the pose, and the fixed views'), ``hypotheses``.
    """

    pose: np.ndarray | None
    fitness: float
    inlier_rmse: float
    trusted: bool
    status: Literal["ok", "failed"]
    reason: str = ""
    seconds: float = 0.0
    method: str = ""
    signals: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"status": self.status, "reason": self.reason, "trusted": bool(self.trusted),
                "method": self.method,
                "fitness": float(self.fitness), "inlier_rmse_m": float(self.inlier_rmse),
                "signals": {k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else v)
                            for k, v in self.signals.items()},
                "pose_camera_to_world": None if self.pose is None else np.asarray(self.pose).tolist(),
                "seconds": round(float(self.seconds), 3)}


def is_trusted(signals: dict) -> tuple[bool, str]:
    """Whether a registration's signals pass the trust thresholds, and if not, why.

    Parameters
    ----------
    signals : dict
        As in :attr:`Registration.signals`; a missing signal is not checked.
    """
    why = []
    if "object_fitness" in signals:
        f = signals["object_fitness"]
        if f < TRUST_OBJECT_FITNESS:
            why.append(f"object fitness {f:.2f} (needs >= {TRUST_OBJECT_FITNESS})")
    else:
        f = signals.get("fitness", 0.0)
        if f < TRUST_FITNESS:
            why.append(f"fitness {f:.2f} (needs >= {TRUST_FITNESS})")
    r = signals.get("inlier_rmse_m", float("inf"))
    if not r <= TRUST_RMSE:
        why.append(f"inlier RMSE {r * 1000:.1f} mm (needs <= {TRUST_RMSE * 1000:.0f})")
    v = signals.get("free_space_violation")
    if v is not None and v > TRUST_FREE_SPACE:
        why.append(f"free-space violation {v:.2f} (needs <= {TRUST_FREE_SPACE})")
    m = signals.get("margin")
    if m is not None and m < TRUST_MARGIN:
        why.append(f"margin over the next distinct pose {m:.2f} (needs >= {TRUST_MARGIN})")
    return (not why), ("" if not why else "not trusted: " + ", ".join(why))


def _prep(points, colors, voxel, normal_radius, fpfh_radius, features=True):
    import open3d as o3d

    pc = to_o3d(points, colors).voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius * voxel, max_nn=30))
    if not features:
        return pc, None
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=fpfh_radius * voxel, max_nn=100))
    return pc, f


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:  # opposite: turn by pi about any axis perpendicular to a
        p = np.eye(3)[np.argmin(np.abs(a))]
        v = np.cross(a, p)
        v /= np.linalg.norm(v)
        return 2 * np.outer(v, v) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _plane_basis(n: np.ndarray) -> np.ndarray:
    """(2, 3): two orthonormal directions in the plane of normal ``n``."""
    p = np.eye(3)[np.argmin(np.abs(n))]
    e1 = np.cross(n, p)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def _source_tables(sp: np.ndarray, config: RegistrationConfig) -> list[tuple[np.ndarray, float, int]]:
    """Table candidates in the source's camera frame: (normal towards the camera, camera height, inliers)."""
    from .clouds import fit_planes

    # The worn camera looks down at the table: its up direction has a negative image-y (up in
    # the image) and a negative forward component; 70 degrees around it spans level to
    # straight-down views with a strong roll.
    up0 = np.array([0.0, -1.0, -1.0]) / np.sqrt(2.0)
    planes = fit_planes(sp, up=up0, max_tilt_deg=70.0, threshold=0.012, max_planes=5,
                        min_inliers=max(200, len(sp) // 50), seed=config.seed)
    out = []
    lo, hi = config.camera_height
    for pl in planes:
        n, d = np.asarray(pl.normal, float), float(pl.offset)
        if d > 0:  # orient the normal towards the camera (at the origin): n . 0 - d > 0
            n, d = -n, -d
        h = -d
        if n @ up0 < np.cos(np.radians(70.0)) or not lo <= h <= hi:
            continue
        n, h = _refit_source_table(sp, n, h, config)
        out.append((n, h, pl.n_inliers))
    out.sort(key=lambda x: -x[2])
    return out[: config.source_planes]


def _refit_source_table(sp: np.ndarray, n: np.ndarray, h: float, config: RegistrationConfig) -> tuple[np.ndarray, float]:
    """View 4's table plane refit by least squares on its near inliers (normal towards the camera, height).

    RANSAC's 12 mm band lets a plane tilt by 1-2 degrees over the table (the hand's and the
    container's feet, the depth noise far away); the tilt goes straight into the pose. Refit on
    the points within ``config.table_refit_band`` of the plane and ``config.table_refit_range`` camera
    heights of the camera, where the depth noise (~z^2) is smallest (first 12 of dev_a and of
    dev_b, measured with a fixed 0.8 m range, ~1.6 camera heights: tilt error against the truth
    median 0.22 -> 0.17 degrees, the worst 8.2 -> 1.7, 2.4 -> 0.4, 1.95 -> 0.23)."""
    if config.table_refit_band <= 0:
        return n, h
    r = np.linalg.norm(sp, axis=1)
    for _ in range(3):
        inl = (np.abs(sp @ n + h) < config.table_refit_band) & (r < config.table_refit_range * h)
        if inl.sum() < 100:
            break
        c = sp[inl].mean(axis=0)
        _, V = np.linalg.eigh(np.cov((sp[inl] - c).T))
        n2 = V[:, 0] * np.sign(V[:, 0] @ n)
        n, h = n2, float(-(n2 @ c))
    return n, h


def world_table_plane(points: np.ndarray, view: np.ndarray, origins: np.ndarray, plane, *,
                      normals: np.ndarray | None = None, max_angle_deg: float = 5.0,
                      max_offset: float = 0.05):
    """The table plane from the fixed view that sees the table best, and that view's index.

    The plane of all fixed views together is pulled by the views that see the table at a
    grazing angle from 1.5-2 m (a stereo camera's low-frequency disparity error grows with z^2
    and tilts what it sees far and flat): on dev_a + dev_b (24 recordings, stride-2 clouds) the
    joint plane was 0.06-2.8 degrees off the true table, the robot view's alone 0.07-0.67, the
    other two 0.04-5.1. Each view's plane is fitted on its own points of the fused cloud; the
    one whose inliers carry the most information, sum(cos^2 / z^4) over its inliers (cos: of the
    angle between the line of sight and the normal; z: the range), wins. Planes more than
    ``max_angle_deg`` / ``max_offset`` off the joint ``plane`` are not the table.

    Parameters
    ----------
    points : (n, 3) float
        The fused cloud of the fixed views (world), m.
    view : (n,) int
        Index into ``origins`` of the view each point comes from.
    origins : (k, 3) float
        Camera centres, m.
    plane : recon.clouds.Plane
        The joint table plane.
    normals : (n, 3) float or None

    Returns
    -------
    (Plane, int or None)
        ``plane`` itself and ``None`` when no view's own plane passes.
    """
    from .clouds import Plane, PlaneNotFoundError, fit_table_plane

    n0, d0 = np.asarray(plane.normal, float), float(plane.offset)
    best = None
    for vi in np.unique(view):
        sel = np.asarray(view) == vi
        if sel.sum() < 500:
            continue
        try:
            pl = fit_table_plane(points[sel], None if normals is None else normals[sel], min_inliers=300)
        except PlaneNotFoundError:
            continue
        n, d = np.asarray(pl.normal, float), float(pl.offset)
        if n @ n0 < 0:
            n, d = -n, -d
        if np.degrees(np.arccos(np.clip(n @ n0, -1, 1))) > max_angle_deg or abs(d - d0) > max_offset:
            continue
        inl = sel & (np.abs(points @ n - d) < 0.01)
        ray = points[inl] - origins[vi]
        z = np.linalg.norm(ray, axis=1)
        info = float(np.sum((ray @ n / z) ** 2 / z ** 4))
        if best is None or info > best[0]:
            best = (info, Plane(normal=n, offset=d, inlier_rms=pl.inlier_rms, n_inliers=pl.n_inliers), int(vi))
    return (plane, None) if best is None else (best[1], best[2])


def _top_bands(ab: np.ndarray, h: np.ndarray, edges: np.ndarray, lo: np.ndarray, shape, g: float) -> np.ndarray:
    """(k + 1, H, W) float32: per cell, the height band of its top-most point (a one-hot stack).

    Band 0 holds cells whose top lies below ``edges[0]`` (the floor seen past the table's edge);
    points above ``edges[-1]`` are dropped.
    """
    k = len(edges) - 1
    ij = np.floor((ab - lo) / g).astype(np.int64)
    ok = (h < edges[-1]) & (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    flat = ij[ok, 0] * shape[1] + ij[ok, 1]
    top = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(top, flat, h[ok])
    b = np.searchsorted(edges, top)  # 0: below edges[0]; 1..k: the bands
    out = np.zeros((k + 1, shape[0] * shape[1]), np.float32)
    have = np.isfinite(top)
    out[b[have], np.nonzero(have)[0]] = 1.0
    return out.reshape(k + 1, *shape)


def _pose_from_peak(pk, tables, n_w, d_w, E) -> np.ndarray:
    _, pi, psi, t1, t2 = pk
    n_s, h, _ = tables[pi]
    T = np.eye(4)
    T[:3, :3] = _axis_angle(n_w, psi) @ _rotation_between(n_s, n_w)
    T[:3, 3] = t1 * E[0] + t2 * E[1] + (d_w + h) * n_w
    return T


def _gravity_hypotheses(sp: np.ndarray, tp: np.ndarray, n_w: np.ndarray, d_w: float,
                        config: RegistrationConfig, free_space=None) -> tuple[list[np.ndarray], dict]:
    """Poses from the table planes and the exhaustive yaw/shift search, best first.

    Both clouds become top-down height maps (the height band of each cell's top-most point) in
    the world table's frame; for each yaw, every shift is scored at once by FFT correlation:
    cells whose tops agree (within one band) count for, cells that both see with tops that
    disagree count against. Cells that only one side sees count for nothing: the fixed views do
    not see what lies behind them (the far half of the table, the floor and wall there), nor
    the worn view what lies behind it (the person's own body).
    """
    import cv2

    info: dict = {}
    tables = _source_tables(sp, config)
    info["source_tables"] = len(tables)
    info["tables"] = tables
    info["table_of"] = []
    if not tables or not config.global_search:
        return [], info
    g = config.grid
    edges = np.asarray(config.height_bands, float)
    E = _plane_basis(n_w)
    ab_t = tp @ E.T
    h_t = tp @ n_w - d_w
    keep_t = h_t < edges[-1]
    ab_t, h_t = ab_t[keep_t], h_t[keep_t]
    lo_t = ab_t.min(axis=0)
    shape_t = tuple(int(x) for x in np.ceil((ab_t.max(axis=0) - lo_t) / g) + 1)
    tgt = _top_bands(ab_t, h_t, edges, lo_t, shape_t, g)
    # Agreement tolerates one cell and one band; the overlap uses the same footprint.
    kernel = np.ones((3, 3), np.uint8)
    tgt = np.stack([cv2.dilate(t, kernel) for t in tgt])
    tgt_agree = tgt.copy()
    tgt_agree[1:] = np.maximum(tgt_agree[1:], np.pad(tgt[1:], ((1, 0), (0, 0), (0, 0)))[:-1])
    tgt_agree[1:] = np.maximum(tgt_agree[1:], np.pad(tgt[1:], ((0, 1), (0, 0), (0, 0)))[1:])
    tgt_any = tgt.max(axis=0)
    # The worn view's far points (the far wall, the floor beyond the table) are never seen by
    # the fixed views: only its near field takes part in the search.
    near = np.linalg.norm(sp, axis=1) <= config.search_range
    sp = sp[near]
    r2 = config.search_range
    hs = int(np.ceil(2 * r2 / g)) + 2
    P, Q = shape_t[0] + hs, shape_t[1] + hs
    from scipy import fft as sfft

    # The table top is most of both maps and alike everywhere: it may not outvote the
    # container, the hand and the arm, which fix the shift and the turn.
    zero = int(np.searchsorted(edges, 0.0))
    wb = np.ones(len(tgt), np.float32)
    wb[zero] = config.table_weight
    Ft = sfft.rfft2(tgt_agree, s=(P, Q), workers=1)
    Ftw = Ft * wb[:, None, None]
    Fany = sfft.rfft2(tgt_any, s=(P, Q), workers=1)
    mu = config.disagreement_weight
    peaks = []  # (score, plane index, yaw, t1, t2)
    yaws = np.radians(np.arange(0.0, 360.0, config.yaw_step_deg))
    for pi, (n_s, h, _) in enumerate(tables):
        R0 = _rotation_between(n_s, n_w)
        q0 = sp @ R0.T
        ab0 = q0 @ E.T
        hh = q0 @ n_w + h
        for psi in yaws:
            c, s = np.cos(psi), np.sin(psi)
            # Turning by psi about n_w turns the in-plane coordinates by psi (E is right-handed
            # with n_w: e1 x e2 = n_w).
            ab = ab0 @ np.array([[c, s], [-s, c]])
            lo_s = ab.min(axis=0)
            src = _top_bands(ab, hh, edges, lo_s, (hs, hs), g)
            Fs = np.conj(sfft.rfft2(src, s=(P, Q), workers=1))
            agree_w = np.sum(Fs * Ftw, axis=0)
            agree = np.sum(Fs * Ft, axis=0)
            overlap = np.sum(Fs, axis=0) * Fany
            corr = sfft.irfft2(agree_w - mu * (overlap - agree), s=(P, Q), workers=1)
            for _ in range(config.peaks_per_yaw):
                idx = int(np.argmax(corr))
                i, j = divmod(idx, Q)
                val = float(corr[i, j])
                corr[max(0, i - 2):i + 3, max(0, j - 2):j + 3] = -np.inf
                si = i if i < shape_t[0] + 1 else i - P
                sj = j if j < shape_t[1] + 1 else j - Q
                t12 = lo_t - lo_s + np.array([si, sj]) * g
                peaks.append([val, pi, psi, t12[0], t12[1]])
    top = max(p[0] for p in peaks)
    if free_space is not None and top > 0:
        # The occupancy score cannot see the worn view's free space: a pose turned the wrong way
        # slides view 4's table over the fixed views' table just as well, but puts the fixed
        # views' surfaces (the person, the walls) in front of what view 4 measured.
        depth, intr = free_space
        tsub = tp[np.random.default_rng(config.seed).choice(len(tp), min(len(tp), config.free_space_points),
                                                             replace=False)]
        for pk in peaks:
            T = _pose_from_peak(pk, tables, n_w, d_w, E)
            viol = _free_space_violation(tsub, T, depth, intr)
            pk[0] = max(pk[0], 0.0) / top * (1.0 - viol) ** 2
    peaks.sort(key=lambda x: -x[0])
    chosen: list = []
    for pk in peaks:
        if len(chosen) >= config.candidates:
            break
        dist_ok = True
        for c in chosen:
            dyaw = abs((pk[2] - c[2] + np.pi) % (2 * np.pi) - np.pi)
            if pk[1] == c[1] and dyaw < np.radians(8) and np.hypot(pk[3] - c[3], pk[4] - c[4]) < 0.08:
                dist_ok = False
                break
        if dist_ok:
            chosen.append(pk)
    info["search_scores"] = [round(c[0], 3) for c in chosen]
    hyps = [_pose_from_peak(pk, tables, n_w, d_w, E) for pk in chosen]
    info["tables"] = tables
    info["table_of"] = [pk[1] for pk in chosen]
    return hyps, info


def _feature_hypotheses(src_p, target_points, config: RegistrationConfig) -> list[np.ndarray]:
    import open3d as o3d

    reg = o3d.pipelines.registration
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
    return hyps


def _occupancy(to: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """A voxel grid of the points ``to`` grown by one voxel (6-neighbours), and its corner."""
    lo = to.min(axis=0) - 0.05
    shape = tuple(int(x) for x in np.ceil((to.max(axis=0) + 0.05 - lo) / voxel) + 1)
    occ = np.zeros(shape, bool)
    ijk = np.floor((to - lo) / voxel).astype(np.int64)
    # Growing the occupied voxels directly: a dense binary dilation of the whole box took ~1 s.
    for d in ((0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        occ[ijk[:, 0] + d[0], ijk[:, 1] + d[1], ijk[:, 2] + d[2]] = True
    return occ, lo


def _fine_search(T: np.ndarray, so: np.ndarray, to: np.ndarray, n_w: np.ndarray, *, voxel: float = 0.01,
                 yaw_deg: float = 3.0, yaw_step_deg: float = 0.5, shift: float = 0.02, shift_step: float = 0.004,
                 occupancy: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The pose near ``T`` (turned about the table normal through the camera, shifted along the
    table) that puts the most source object points within one voxel of a target object point.
    ``occupancy``: :func:`_occupancy` of ``to`` at ``voxel``, when already computed."""
    occ, lo = _occupancy(to, voxel) if occupancy is None else occupancy
    shape = occ.shape
    E = _plane_basis(n_w)
    shifts = np.arange(-shift, shift + 1e-9, shift_step)
    d12 = np.array([(a, b) for a in shifts for b in shifts])
    dxyz = d12 @ E  # (m, 3)
    c = T[:3, 3]
    yaws = np.radians(np.arange(-yaw_deg, yaw_deg + 1e-9, yaw_step_deg))
    scores = np.zeros((len(yaws), len(dxyz)))
    for k_y, dpsi in enumerate(yaws):
        Rn = _axis_angle(n_w, dpsi) @ T[:3, :3]
        W = so @ Rn.T + c  # (n, 3)
        P = W[None, :, :] + dxyz[:, None, :]  # (m, n, 3)
        ijk = np.floor((P - lo) / voxel).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < np.array(shape)), axis=2)
        ijk = np.where(ok[..., None], ijk, 0)
        hit = occ[ijk[..., 0], ijk[..., 1], ijk[..., 2]] & ok
        scores[k_y] = hit.sum(axis=1)
    # Counting within a tolerance makes a plateau of equal scores around the optimum; its first
    # element (the argmax) sits at a corner of it, biased towards -yaw, -shift. Its centre is not.
    top = scores.max()
    iy, im = np.nonzero(scores >= top - max(1.0, 0.01 * top))
    best_T = np.eye(4)
    best_T[:3, :3] = _axis_angle(n_w, float(yaws[iy].mean())) @ T[:3, :3]
    best_T[:3, 3] = c + dxyz[im].mean(axis=0)
    return best_T


def _onto_table(T: np.ndarray, n_s: np.ndarray, h: float, n_w: np.ndarray, d_w: float) -> np.ndarray:
    """The pose nearest ``T`` that puts the source's table plane (normal ``n_s``, camera height
    ``h``) on the world's (``n_w . x = d_w``): turned about the camera centre, then lifted."""
    T = np.array(T, dtype=np.float64)
    T[:3, :3] = _rotation_between(T[:3, :3] @ n_s, n_w) @ T[:3, :3]
    c = T[:3, 3]
    T[:3, 3] = c + (d_w + h - n_w @ c) * n_w
    return T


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
    plane=None,
    source_normals: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
    target_view: np.ndarray | None = None,
    target_origins: np.ndarray | None = None,
    extra_poses: "Sequence[np.ndarray] | None" = None,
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
        An initial camera-to-world guess; skips the global step.
    source_depth : (h, w) float or None
        The source's depth image; with ``source_intrinsics``, poses are also scored by how few
        target points they put in the source camera's free space.
    source_intrinsics : calib.camera.Intrinsics or None
    plane : recon.clouds.Plane or None
        The table plane in the world (from the fixed views). ``None``: fitted to the target
        cloud here (``gravity`` only).
    source_normals, target_normals : (n, 3) float or None
        Unused by the search (normals are re-estimated on the down-sampled clouds); accepted so
        that callers can pass what they have. ``target_normals`` help find each view's table
        plane (below).
    target_view : (m,) int or None
        The fixed view each target point comes from (``FusedCloud.view``), with
        ``target_origins`` (``FusedCloud.origins``, (k, 3) float): the table plane that fixes
        view 4's tilt and height is then the one of the view that sees the table best
        (:func:`world_table_plane`), not the joint one.
    extra_poses : sequence of (4, 4) float or None
        ``gravity`` only: more candidate camera-to-world poses, refined and scored like the
        search's (the poses found in the recording's other frames: the room does not move, so a
        pose found where the scene decides is offered to the frames where it does not). With
        ``config.global_search=False`` they are the only candidates.

    Returns
    -------
    Registration
        ``status="failed"`` with the reason when there is too little to register; a pose with
        ``trusted=False`` and the reason when the checks of :func:`is_trusted` fail.
    """
    import open3d as o3d

    t0 = time.perf_counter()
    reg = o3d.pipelines.registration
    src_p = np.asarray(source_points, dtype=np.float64)
    keep = np.isfinite(src_p).all(axis=1) & (np.linalg.norm(src_p, axis=1) <= config.max_range)
    src_p = src_p[keep]
    src_c = None if source_colors is None else np.asarray(source_colors)[keep]
    tgt_p = np.asarray(target_points, dtype=np.float64)
    if len(src_p) < 200 or len(tgt_p) < 200:
        return Registration(None, 0.0, float("inf"), False, "failed",
                            f"too few points to register (source {len(src_p)}, target {len(tgt_p)})",
                            time.perf_counter() - t0, config.method)
    v = config.voxel
    o3d.utility.random.seed(config.seed)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * v, max_nn=30)
    src = to_o3d(src_p, src_c).voxel_down_sample(v)
    if config.method != "gravity" or init is not None:
        src.estimate_normals(search)
        src.orient_normals_towards_camera_location(np.zeros(3))
    tgt = to_o3d(tgt_p, target_colors).voxel_down_sample(v)
    if config.method != "gravity" or init is not None or plane is None:
        # The gravity refinement needs normals only on the points above the table (estimated
        # there, below: on the whole cloud they took ~1.5 s).
        tgt.estimate_normals(search)
    tp = np.asarray(tgt.points)
    sp_ds = np.asarray(src.points)
    signals: dict = {}
    have_fs = source_depth is not None and source_intrinsics is not None
    method = config.method if init is None else "init"
    n_w = d_w = None
    if plane is not None and target_view is not None and target_origins is not None and method == "gravity":
        tv = np.asarray(target_view)
        plane, vi = world_table_plane(tgt_p, tv, np.asarray(target_origins, float), plane,
                                      normals=None if target_normals is None else np.asarray(target_normals))
        signals["table_view"] = -1 if vi is None else vi
    if plane is not None:
        n_w, d_w = np.asarray(plane.normal, float), float(plane.offset)
    if init is not None:
        hyps = [np.asarray(init, dtype=np.float64)]
    elif config.method == "gravity":
        if n_w is None:
            from .clouds import PlaneNotFoundError, fit_table_plane

            try:
                pl = fit_table_plane(tp, np.asarray(tgt.normals))
                n_w, d_w = np.asarray(pl.normal, float), float(pl.offset)
            except PlaneNotFoundError as e:
                signals["fallback"] = f"no table plane in the target ({e}): features"
        hyps = []
        if n_w is not None:
            hyps, info = _gravity_hypotheses(sp_ds, tp, n_w, d_w, config,
                                             (source_depth, source_intrinsics) if have_fs else None)
            signals["source_tables"] = info["source_tables"]
            for P in ([] if extra_poses is None else extra_poses) if info["tables"] else []:
                # A pose found in another frame, put on this frame's table (the one it turns
                # nearest to the world's).
                P = np.asarray(P, dtype=np.float64)
                ti = int(np.argmax([(P[:3, :3] @ t[0]) @ n_w for t in info["tables"]]))
                hyps.append(_onto_table(P, info["tables"][ti][0], info["tables"][ti][1], n_w, d_w))
                info["table_of"].append(ti)
            if not hyps:
                signals["fallback"] = ("no table plane in the source within the camera height range "
                                       f"{config.camera_height} m: features" if not info["tables"] else
                                       "no candidate pose (global_search off, no extra_poses): features")
        if not hyps:
            method = "features"
            hyps = _feature_hypotheses(src_p, tgt_p, config)
            if not src.has_normals():
                src.estimate_normals(search)
                src.orient_normals_towards_camera_location(np.zeros(3))
            if not tgt.has_normals():
                tgt.estimate_normals(search)
    else:
        hyps = _feature_hypotheses(src_p, tgt_p, config)
    signals["hypotheses"] = len(hyps)

    room_lo, room_hi = np.percentile(tp, 2, axis=0), np.percentile(tp, 98, axis=0)
    constrained = method == "gravity"
    if constrained:
        # Refinement with the table taken out. Both views see the table, but each sees a part
        # the other does not (the fixed views nothing behind them, view 4 the far half): ICP and
        # fitness on the table slide view 4's table towards the fixed views' (measured: from the
        # true pose, ICP drifts 2-7 cm and 1-14 degrees, and the fitness grows). The tilt and the
        # height come from the two table planes; yaw and shift from what stands on or above the
        # table (container, hand, arm, the person): ICP on those points, each step projected back
        # onto the poses that put view 4's table plane on the world's.
        lo_h, hi_h = config.object_heights
        h_tp = tp @ n_w - d_w
        tgt_obj = tgt.select_by_index(np.nonzero((h_tp > lo_h) & (h_tp < hi_h))[0])
        if not tgt_obj.has_normals() and len(tgt_obj.points) >= 50:
            tgt_obj.estimate_normals(search)
        tables = info["tables"]
        src_obj = []
        for n_s, h, _ in tables:
            hs_ = sp_ds @ n_s + h
            src_obj.append(src.select_by_index(np.nonzero((hs_ > lo_h) & (hs_ < hi_h))[0]))
            if config.mutual_visibility and len(src_obj[-1].points) >= 50:
                src_obj[-1].estimate_normals(search)
                src_obj[-1].orient_normals_towards_camera_location(np.zeros(3))
        tgt_obj_n = None
        if config.mutual_visibility and target_origins is not None and tgt_obj.has_normals():
            # Unoriented normals, turned towards the fixed cameras (all on the far side of the
            # container from the person).
            tgt_obj_n = np.asarray(tgt_obj.normals).copy()
            to_cam = np.asarray(target_origins, float).mean(axis=0) - np.asarray(tgt_obj.points)
            tgt_obj_n[np.einsum("nk,nk->n", tgt_obj_n, to_cam) < 0] *= -1
    occ_obj = occ_fine = None
    scored = []  # (score, T, fitness, violation)
    for k_h, T in enumerate(hyps):
        T = np.asarray(T, dtype=np.float64)
        if constrained and len(tgt_obj.points) >= 50:
            ti = info["table_of"][k_h]
            so = src_obj[ti]
            if len(so.points) >= 50 and config.refine == "search":
                # Coarse to fine over (yaw, shift), maximising the object points that land on the
                # fixed views' object points: the same quantity the candidates are ranked by.
                # ICP on these points, started at the true pose (projected on the tables), drifted
                # 20 degrees on dev_a recording 0 (the fixed views' object points are 1.5-2 m away
                # and noisy; ICP follows their outliers), where the true pose scored best of all.
                spo = np.asarray(so.points)
                if tgt_obj_n is not None and so.has_normals():
                    # Only what both sides can see: view 4's points facing a fixed camera, the
                    # fixed views' points facing view 4 (the container's, the arm's far sides
                    # are seen by one side only and pull the yaw).
                    org = np.asarray(target_origins, float)
                    Wp = spo @ T[:3, :3].T + T[:3, 3]
                    Wn = np.asarray(so.normals) @ T[:3, :3].T
                    face = np.einsum("nk,nmk->nm", Wn, org[None, :, :] - Wp[:, None, :]) > 0
                    keep_s = face.any(axis=1)
                    po = np.asarray(tgt_obj.points)
                    keep_t = np.einsum("nk,nk->n", tgt_obj_n, T[:3, 3] - po) > 0
                    if keep_s.sum() >= 50 and keep_t.sum() >= 50:
                        spo = spo[keep_s]
                        occ_fine = (_occupancy(po[keep_t], v), _occupancy(po[keep_t], v / 2))
                    elif occ_fine is None:
                        occ_fine = (_occupancy(po, v), _occupancy(po, v / 2))
                elif occ_fine is None:
                    po = np.asarray(tgt_obj.points)
                    occ_fine = (_occupancy(po, v), _occupancy(po, v / 2))
                for k_s, (yd, ys, sh, ss) in enumerate(config.search_refine_steps):
                    T = _fine_search(T, spo, None, n_w, voxel=v if k_s < 2 else v / 2, yaw_deg=yd, yaw_step_deg=ys,
                                     shift=sh, shift_step=ss, occupancy=occ_fine[0 if k_s < 2 else 1])
                for k in config.polish_icp:
                    # Off by default: on a clean synthetic scene it settles the ~1 degree / 1 cm
                    # plateau of the count, but on dev_a / dev_b it dragged the true pose (projected
                    # on the tables) 10-15 degrees away in 3 of 12 recordings.
                    r = reg.registration_icp(so, tgt_obj, k * v, T,
                                             reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=k * v)),
                                             reg.ICPConvergenceCriteria(max_iteration=15))
                    T = _onto_table(r.transformation, tables[ti][0], tables[ti][1], n_w, d_w)
                f = float(reg.evaluate_registration(so, tgt_obj, 1.5 * v, T).fitness)
            elif len(so.points) >= 50:
                for k in config.icp_scales:
                    dist = k * v
                    r = reg.registration_icp(so, tgt_obj, dist, T,
                                             reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist)),
                                             reg.ICPConvergenceCriteria(max_iteration=15))
                    T = _onto_table(r.transformation, tables[ti][0], tables[ti][1], n_w, d_w)
                if config.fine_search:
                    if occ_obj is None:
                        occ_obj = _occupancy(np.asarray(tgt_obj.points), v / 2)
                    T = _fine_search(T, np.asarray(so.points), np.asarray(tgt_obj.points), n_w, voxel=v / 2,
                                     yaw_deg=config.fine_yaw_deg, occupancy=occ_obj)
                scale = 1.0
                if config.estimate_scale:
                    # A D435's depth scale is off by up to ~2 % (calibration drift): at 0.5-1 m
                    # that moves the camera by 1-2 cm. The scale of view 4's depth against the
                    # fixed views' is one more unknown of the fit.
                    r = reg.registration_icp(so, tgt_obj, 1.5 * v, T, reg.TransformationEstimationPointToPoint(True),
                                             reg.ICPConvergenceCriteria(max_iteration=30))
                    M = np.asarray(r.transformation)
                    scale = float(np.clip(np.cbrt(np.linalg.det(M[:3, :3])), 0.97, 1.03))
                    Ts = np.eye(4)
                    Ts[:3, :3] = M[:3, :3] / np.cbrt(np.linalg.det(M[:3, :3]))
                    Ts[:3, 3] = M[:3, 3]
                    T = _onto_table(Ts, tables[ti][0], tables[ti][1] * scale, n_w, d_w)
                S = np.diag([scale, scale, scale, 1.0])
                f = float(reg.evaluate_registration(so, tgt_obj, 1.5 * v, T @ S).fitness)
            else:
                f = 0.0
        else:
            if config.icp != "none":
                for k in config.icp_scales:
                    dist = k * v
                    r = reg.registration_icp(src, tgt, dist, T,
                                             reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist)),
                                             reg.ICPConvergenceCriteria(max_iteration=20))
                    T = r.transformation
            f = float(reg.evaluate_registration(src, tgt, 1.5 * v, T).fitness)
        viol = _free_space_violation(tp, T, source_depth, source_intrinsics) if have_fs else 0.0
        s = f * (1.0 - viol) ** 2
        # The worn camera is inside the room the fixed views see: a pose that puts it outside
        # (looking at the back of a wall, where no free-space test can object) is rejected.
        if not np.all((T[:3, 3] >= room_lo) & (T[:3, 3] <= room_hi)):
            s *= 0.1
        scored.append((s, T, f, viol))
    _DEBUG["scored"] = scored  # every candidate (before sorting), for the benches' diagnostics
    scored = sorted(scored, key=lambda x: -x[0])
    best_s, T = scored[0][0], scored[0][1]
    second = 0.0
    for s, T2, _, _ in scored[1:]:
        a, d = pose_error(T, T2)
        if a > 5.0 or d > 0.05:
            second = max(second, s)
    if constrained:
        signals["object_fitness"] = scored[0][2]
    elif config.icp == "colored" and src.has_colors() and tgt.has_colors():
        try:
            r = reg.registration_colored_icp(src, tgt, 1.5 * v, T, reg.TransformationEstimationForColoredICP(),
                                             reg.ICPConvergenceCriteria(max_iteration=30))
            T = r.transformation
        except RuntimeError:  # too few correspondences for the colour term: keep ICP's pose
            pass
    ev = reg.evaluate_registration(src, tgt, 1.5 * v, T)
    fitness, rmse = float(ev.fitness), float(ev.inlier_rmse) if ev.fitness > 0 else float("inf")
    signals.update(fitness=fitness, inlier_rmse_m=rmse)
    if have_fs:
        signals["free_space_violation"] = _free_space_violation(tp, T, source_depth, source_intrinsics)
    signals["margin"] = 1.0 - second / best_s if best_s > 0 else 0.0
    if n_w is not None:
        # View 4's own table plane, turned by the pose, against the fixed views' table.
        tables = _source_tables(sp_ds, config) if method == "gravity" else []
        if tables:
            n_s = np.asarray(T)[:3, :3] @ tables[0][0]
            signals["tilt_to_table_deg"] = float(np.degrees(np.arccos(np.clip(n_s @ n_w, -1, 1))))
    trusted, reason = is_trusted(signals)
    return Registration(np.asarray(T).copy(), fitness, rmse, trusted, "ok", reason, time.perf_counter() - t0,
                        method, signals)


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


def project_points_mask(points: np.ndarray, pose: np.ndarray, intrinsics, *, depth: np.ndarray | None = None,
                        radius: int = 4, tolerance: float = 0.03) -> np.ndarray:
    """(h, w) bool: the pixels of a posed camera that world points cover (e.g. a view's container mask).

    Parameters
    ----------
    points : (n, 3) float
        World points (the fused container points, or the visual hull's voxel centres), m.
    pose : (4, 4) float
        Camera-to-world transform of the camera (its registered pose).
    intrinsics : calib.camera.Intrinsics
    depth : (h, w) float or None
        The camera's depth; points more than ``tolerance`` behind it are hidden and dropped.
        Leave it ``None`` for the fixed views' container points: they lie on the container's
        far side (as seen from view 4), which its own near side hides, so a depth test drops
        most of them (dev sets, poses within 5 deg / 2 cm: median IoU with ``_gt`` 0.20 with
        it, 0.61 without).
    radius : int
        Each point is drawn as a disc of this radius (px, for 640x360; scale it with the
        image), then the mask is closed, so that the gaps between sparse points fill.
    """
    import cv2

    Ti = np.linalg.inv(np.asarray(pose, dtype=np.float64))
    pc = np.asarray(points, dtype=np.float64) @ Ti[:3, :3].T + Ti[:3, 3]
    pc = pc[pc[:, 2] > 0.05]
    h, w = intrinsics.height, intrinsics.width
    out = np.zeros((h, w), np.uint8)
    if not len(pc):
        return out.astype(bool)
    uv = intrinsics.normalised_to_pixels(pc[:, :2] / pc[:, 2:3])
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if depth is not None:
        d = np.full(len(u), np.nan)
        d[ok] = depth[v[ok], u[ok]]
        ok &= ~(np.isfinite(d) & (pc[:, 2] > d + tolerance))
    out[v[ok], u[ok]] = 1
    if radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        out = cv2.dilate(out, k)
        out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9)))
    return out.astype(bool)


def posed_camera(pose: np.ndarray, intrinsics):
    """The :class:`calib.camera.Camera` of a registered view (``pose``: camera-to-world, (4, 4))."""
    from calib.camera import Camera

    Ti = np.linalg.inv(np.asarray(pose, dtype=np.float64))
    U, _, Vt = np.linalg.svd(Ti[:3, :3])  # re-orthonormalise: ICP's products drift by ~1e-12
    return Camera(intrinsics, U @ Vt, Ti[:3, 3])


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and translation (m) error between two (4, 4) poses."""
    dR = np.asarray(estimate)[:3, :3].T @ np.asarray(truth)[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return ang, float(np.linalg.norm(np.asarray(estimate)[:3, 3] - np.asarray(truth)[:3, 3]))
