"""Fusing the per-view clouds of the fixed views: voxel grid, outlier removal, normals, TSDF.

Everything is in the world frame of the calibration. The voxel grid keeps, per voxel, the
confidence-weighted mean position and colour, the highest confidence and the view that gave
most of its weight, so later steps still know where each point came from.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .clouds import ViewCloud, ViewFrame

__all__ = [
    "FusedCloud",
    "FusionConfig",
    "Roi",
    "voxel_downsample",
    "remove_outliers",
    "estimate_normals",
    "fuse_clouds",
    "tsdf_mesh",
    "to_o3d",
    "ViewAlignment",
    "align_views",
    "project_to_surface",
]


@dataclass(frozen=True)
class Roi:
    """An axis-aligned world box (m)."""

    lo: np.ndarray
    hi: np.ndarray

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points).reshape(-1, 3)
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)

    @classmethod
    def around(cls, points: np.ndarray, margin: float = 0.1) -> "Roi":
        p = np.asarray(points).reshape(-1, 3)
        return cls(p.min(axis=0) - margin, p.max(axis=0) + margin)

    def to_dict(self) -> dict:
        return {"lo": [float(x) for x in self.lo], "hi": [float(x) for x in self.hi]}


@dataclass(frozen=True)
class FusionConfig:
    """Options of :func:`fuse_clouds`.

    Parameters
    ----------
    voxel : float
        Voxel size, m (5 mm: below the container walls' curvature, above the depth noise at
        ~1 m).
    outliers : {"statistical", "radius", "none"}
    nb_neighbors, std_ratio : statistical outlier removal (Open3D). 8 neighbours: the k-NN
        query is most of the fusion's time (20 neighbours: 0.84 s, 8: 0.53 s for 3 views at
        half resolution, 1 cm voxels, on the loaded 2-core machine).
    radius, min_points : radius outlier removal (Open3D).
    normals : {"grid", "knn", "none"}
        ``grid``: averaged from the per-view depth-grid normals (free); ``knn``: Open3D's PCA
        normals over ``normal_radius``, oriented towards the camera of each point's view.
    normal_radius : float
    """

    voxel: float = 0.005
    outliers: Literal["statistical", "radius", "none"] = "statistical"
    nb_neighbors: int = 8
    std_ratio: float = 2.0
    radius: float = 0.02
    min_points: int = 6
    normals: Literal["grid", "knn", "none"] = "grid"
    normal_radius: float = 0.02


@dataclass(frozen=True)
class FusedCloud:
    """The fused cloud of several views.

    Attributes
    ----------
    points : (n, 3) float
    colors : (n, 3) uint8
    confidence : (n,) float
    view : (n,) int
        Index into ``views``.
    normals : (n, 3) float or None
    views : tuple[str, ...]
    origins : (k, 3) float
        Camera centre of each view.
    stats : dict
        Points per view before and after, outliers removed.
    """

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray
    view: np.ndarray
    normals: np.ndarray | None
    views: tuple[str, ...]
    origins: np.ndarray
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, keep: np.ndarray) -> "FusedCloud":
        return FusedCloud(self.points[keep], self.colors[keep], self.confidence[keep], self.view[keep],
                          None if self.normals is None else self.normals[keep], self.views, self.origins,
                          self.stats)


def to_o3d(points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None):
    """An ``open3d.geometry.PointCloud`` of the arrays (colours uint8 or [0, 1] float)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None and len(colors):
        c = np.asarray(colors, dtype=np.float64)
        if np.asarray(colors).dtype == np.uint8:
            c = c / 255.0
        pc.colors = o3d.utility.Vector3dVector(c)
    if normals is not None and len(normals):
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def voxel_downsample(
    points: np.ndarray,
    voxel: float,
    *,
    colors: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    view: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
) -> tuple:
    """Confidence-weighted voxel-grid averaging that keeps each voxel's dominant view.

    Parameters
    ----------
    points : (n, 3) float
    voxel : float
        m.
    colors, normals, view, confidence : per-point attributes (optional).

    Returns
    -------
    tuple
        ``points`` followed by the attributes that were given, in the order
        ``colors, normals, view, confidence`` (normals re-normalised; confidence the max).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(p)) if confidence is None else np.asarray(confidence, dtype=np.float64)
    if len(p) == 0:
        out = [p]
        for a in (colors, normals, view, confidence):
            if a is not None:
                out.append(np.asarray(a)[:0])
        return tuple(out)
    key = np.floor(p / voxel).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    lin = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    uniq, inv = np.unique(lin, return_inverse=True)
    inv = inv.ravel()
    m = len(uniq)
    wsum = np.bincount(inv, weights=w, minlength=m)
    wsum[wsum == 0] = 1.0

    def avg(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)
        return np.column_stack([np.bincount(inv, weights=a[:, j] * w, minlength=m) for j in range(a.shape[1])]) / wsum[:, None]

    out = [avg(p)]
    if colors is not None:
        out.append(np.clip(np.rint(avg(colors)), 0, 255).astype(np.uint8))
    if normals is not None:
        n = avg(normals)
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        out.append(np.where(ln > 1e-9, n / np.maximum(ln, 1e-12), 0.0))
    if view is not None:
        v = np.asarray(view, dtype=np.int64)
        nv = int(v.max()) + 1
        votes = np.bincount(inv * nv + v, weights=w, minlength=m * nv).reshape(m, nv)
        out.append(np.argmax(votes, axis=1))
    if confidence is not None:
        # Max per voxel without np.maximum.at (slow): sort by voxel then weight, take the last.
        order = np.lexsort((w, inv))
        last = np.r_[np.flatnonzero(np.diff(inv[order])), len(order) - 1]
        out.append(w[order][last])
    return tuple(out)


def remove_outliers(
    points: np.ndarray,
    *,
    method: Literal["statistical", "radius"] = "statistical",
    nb_neighbors: int = 20,
    std_ratio: float = 2.0,
    radius: float = 0.02,
    min_points: int = 6,
) -> np.ndarray:
    """(n,) bool: points kept by Open3D's statistical or radius outlier removal."""
    keep = np.zeros(len(points), bool)
    if len(points) == 0:
        return keep
    pc = to_o3d(points)
    if method == "statistical":
        _, idx = pc.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    elif method == "radius":
        _, idx = pc.remove_radius_outlier(nb_points=min_points, radius=radius)
    else:
        raise ValueError(f"unknown outlier method {method!r}")
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def estimate_normals(points: np.ndarray, origins: np.ndarray, *, radius: float = 0.02, max_nn: int = 30) -> np.ndarray:
    """(n, 3) PCA normals (Open3D), each flipped to face its ``origins`` row ((n, 3) or (3,))."""
    import open3d as o3d

    pc = to_o3d(points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    n = np.asarray(pc.normals)
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), n.shape)
    flip = np.einsum("ij,ij->i", n, o - points) < 0
    n[flip] *= -1
    return n


def fuse_clouds(
    clouds: Sequence[ViewCloud] | Mapping[str, ViewCloud],
    *,
    config: FusionConfig = FusionConfig(),
    roi: Roi | None = None,
) -> FusedCloud:
    """Fuse world-frame clouds: region of interest, voxel grid, outlier removal, normals.

    Parameters
    ----------
    clouds : ViewClouds in the world frame (views without extrinsics must be posed first).
    config : FusionConfig
    roi : Roi or None
        Keep only points inside (e.g. around the container, or the table and what is above).
    """
    cl = list(clouds.values()) if isinstance(clouds, Mapping) else list(clouds)
    cl = [c for c in cl if c.frame == "world"]
    names = tuple(c.view for c in cl)
    stats: dict = {"points_in": {}, "points_out": {}}
    P, C, N, V, W = [], [], [], [], []
    for i, c in enumerate(cl):
        keep = roi.contains(c.points) if roi is not None else slice(None)
        p = c.points[keep]
        stats["points_in"][c.view] = int(len(p))
        P.append(p)
        C.append(c.colors[keep])
        N.append(c.normals[keep] if c.normals is not None else np.zeros_like(p))
        V.append(np.full(len(p), i))
        W.append(c.confidence[keep])
    origins = np.array([c.origin for c in cl]).reshape(-1, 3)
    if not P or sum(len(p) for p in P) == 0:
        z = np.zeros((0, 3))
        return FusedCloud(z, np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(0, int), z.copy(), names, origins, stats)
    p, col, nrm, vid, w = (np.concatenate(a) for a in (P, C, N, V, W))
    if config.voxel > 0:
        p, col, nrm, vid, w = voxel_downsample(p, config.voxel, colors=col, normals=nrm, view=vid, confidence=w)
    if config.outliers != "none" and len(p) > config.nb_neighbors:
        keep = remove_outliers(p, method=config.outliers, nb_neighbors=config.nb_neighbors,
                               std_ratio=config.std_ratio, radius=config.radius, min_points=config.min_points)
        stats["outliers_removed"] = int((~keep).sum())
        p, col, nrm, vid, w = p[keep], col[keep], nrm[keep], vid[keep], w[keep]
    normals: np.ndarray | None = nrm
    if config.normals == "knn":
        normals = estimate_normals(p, origins[vid], radius=config.normal_radius)
    elif config.normals == "none":
        normals = None
    for i, n in enumerate(names):
        stats["points_out"][n] = int((vid == i).sum())
    return FusedCloud(p, col, w, vid.astype(int), normals, names, origins, stats)


def tsdf_mesh(
    frames: Sequence[ViewFrame],
    *,
    voxel: float = 0.005,
    trunc: float | None = None,
    roi: Roi | None = None,
    weight_threshold: float = 0.5,
    depth_max: float = 3.0,
    poses: Mapping[str, np.ndarray] | None = None,
):
    """A triangle mesh by TSDF fusion of the views' depth (Open3D tensor ``VoxelBlockGrid``).

    Open3D's integration takes the **world-to-camera** extrinsic (what CCM stores), not the
    camera pose. With only three fixed views most surface voxels are seen by one view, so the
    weight threshold of the mesh extraction must stay below 1 (the default 3.0 of Open3D's
    examples, meant for hundreds of frames of a moving camera, would return an empty mesh).

    Parameters
    ----------
    frames : ViewFrames with depth and an rgb camera (or a pose in ``poses``).
    voxel : float
        m.
    trunc : float or None
        Truncation distance, m (default 4 voxels).
    roi : Roi or None
        Depth outside the box is dropped before integration (the container region is small;
        the room is not worth the time).
    weight_threshold : float
    depth_max : float
        m.
    poses : mapping view -> (4, 4) camera-to-world, for views without extrinsics.

    Returns
    -------
    open3d.geometry.TriangleMesh (legacy), world frame, vertex colours from rgb.
    """
    import open3d as o3d
    import open3d.core as o3c

    trunc = 4 * voxel if trunc is None else trunc
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=8,
        block_count=20000,
        device=o3c.Device("CPU:0"),
    )
    n_int = 0
    for fr in frames:
        if fr.depth is None:
            continue
        if poses is not None and fr.view in poses:
            extr = np.linalg.inv(poses[fr.view])
        elif fr.camera is not None:
            extr = fr.camera.world_to_camera
        else:
            continue
        K = fr.intrinsics.K
        d = np.nan_to_num(np.asarray(fr.depth, dtype=np.float32), nan=0.0)
        if roi is not None:
            xy = __import__("recon.clouds", fromlist=["camera_rays"]).camera_rays(fr.intrinsics, 1)
            pc = np.stack([xy[..., 0] * d, xy[..., 1] * d, d], -1)
            Tw = np.linalg.inv(extr)
            pw = pc @ Tw[:3, :3].T.astype(np.float32) + Tw[:3, 3].astype(np.float32)
            d = np.where(roi.contains(pw.reshape(-1, 3)).reshape(d.shape), d, 0.0).astype(np.float32)
        if not (d > 0).any():
            continue
        depth_t = o3d.t.geometry.Image(o3c.Tensor(d))
        color_t = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(fr.rgb).astype(np.float32) / 255.0))
        intr = o3c.Tensor(K, o3c.float64)
        ext = o3c.Tensor(extr, o3c.float64)
        blocks = vbg.compute_unique_block_coordinates(depth_t, intr, ext, 1.0, depth_max, trunc_voxel_multiplier=trunc / voxel)
        vbg.integrate(blocks, depth_t, color_t, intr, intr, ext, 1.0, depth_max, trunc_voxel_multiplier=trunc / voxel)
        n_int += 1
    if n_int == 0:
        raise ValueError("no view with depth and a pose to integrate")
    mesh = vbg.extract_triangle_mesh(weight_threshold=weight_threshold)
    return mesh.to_legacy()


@dataclass(frozen=True)
class ViewAlignment:
    """Per-view translations that make the views' points of one surface agree.

    Attributes
    ----------
    offsets : (k, 3) float
        Translation (m) added to each view's points; zero for a view that shares too little
        surface with the others.
    pairs : (k, k) int
        Correspondences used between each pair of views in the last iteration.
    rms_before, rms_after : float
        Robust RMS point-to-plane residual between the views (m), before and after.
    iterations : int
    """

    offsets: np.ndarray
    pairs: np.ndarray
    rms_before: float
    rms_after: float
    iterations: int

    def apply(self, points: np.ndarray, view: np.ndarray) -> np.ndarray:
        """(n, 3) float: ``points`` moved by their view's offset."""
        return np.asarray(points, dtype=np.float64) + self.offsets[np.asarray(view, dtype=np.int64)]


def _local_planes(points: np.ndarray, tree, radius: float, min_neighbors: int = 6,
                  weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane of each point's neighbourhood within ``radius`` in ``tree`` (its own points).

    Returns ``(centroids, normals, ok)``: the (weighted) centroid and the unoriented PCA normal
    of each neighbourhood, valid where it holds at least ``min_neighbors`` points.
    """
    nb = tree.query_ball_point(points, radius, workers=1)
    cnt = np.fromiter((len(x) for x in nb), dtype=np.int64, count=len(nb))
    ok = cnt >= min_neighbors
    c = np.zeros_like(points)
    nrm = np.zeros_like(points)
    if not ok.any():
        return c, nrm, ok
    idx = np.concatenate([np.asarray(x, dtype=np.int64) for x, g in zip(nb, ok) if g])
    owner = np.repeat(np.flatnonzero(ok), cnt[ok])
    data = tree.data[idx]
    ww = np.ones(len(idx)) if weights is None else np.asarray(weights, dtype=np.float64)[idx]
    wsum = np.bincount(owner, weights=ww, minlength=len(points))
    wsum[wsum <= 0] = 1.0
    for j in range(3):
        c[:, j] = np.bincount(owner, weights=data[:, j] * ww, minlength=len(points)) / wsum
    d = data - c[owner]
    cov = np.zeros((len(points), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = np.bincount(owner, weights=ww * d[:, a] * d[:, b], minlength=len(points))
            cov[:, a, b] = v
            cov[:, b, a] = v
    _, vec = np.linalg.eigh(cov[ok])
    nrm[ok] = vec[:, :, 0]
    return c, nrm, ok


def align_views(
    points: np.ndarray,
    view: np.ndarray,
    *,
    max_distance: float = 0.008,
    scale: float = 0.003,
    iterations: int = 8,
    min_pairs: int = 40,
    max_shift: float = 0.02,
    normal_radius: float = 0.008,
    damping: float = 1e-6,
    max_points: int = 1500,
    view_sigma: np.ndarray | None = None,
    effective_pairs: float = 30.0,
    min_information: float = 0.05,
) -> ViewAlignment:
    """Translate each view's points so that the views agree on the surface they share.

    Each view's container points carry a view-wide error: the calibration of its extrinsics
    (a few mm at the container for a ~0.2 degree rotation error at 1.5 m), the depth scale of
    its camera (1 % is 12 mm at 1.2 m) and the part of the sensor's smooth depth error that is
    constant over the container. Where two views see the same surface, point-to-plane
    residuals between them measure the difference of their translations; a joint least squares
    over every pair (Cauchy weights, ``scale``) gives one translation per view, each with a
    zero-mean prior of its expected size (``view_sigma``): the views cannot tell where the
    truth lies, only how they disagree, so a (weighted) average of their errors stays.
    Directions the shared surface does not fix (along a cylinder's axis) stay put; rotations
    are not estimated (a container is too small for them to be observable above the noise).

    Parameters
    ----------
    points : (n, 3) float
        World points of one object from several views.
    view : (n,) int
        The view of each point.
    max_distance : float
        Correspondences farther apart (m) are not used.
    scale : float
        Scale of the robust (Cauchy) weight of a residual, m.
    iterations : int
    min_pairs : int
        A pair of views with fewer correspondences does not constrain their translations.
    max_shift : float
        Translations are clipped to this length (m): a larger disagreement is not a
        calibration error but a different surface (a mask taking something else).
    normal_radius : float
        Radius (m) of the PCA normals of the target points.
    damping : float
        Extra Tikhonov weight, relative to the mean diagonal of the normal equations.
    max_points : int
        Each view is sub-sampled (fixed seed) to at most this many points.
    view_sigma : (k,) float or None
        Expected size (m, per axis) of each view's error at the points (default 5 mm each):
        the prior of its translation.
    effective_pairs : float
        The correspondences of one pair of views count as at most this many independent
        residuals of standard deviation ``scale`` (their depth errors are correlated).
    min_information : float
        Directions of the translations whose information (eigenvalue of the normal
        equations) is below this fraction of the best-fixed direction's are not moved.

    Returns
    -------
    ViewAlignment
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(view, dtype=np.int64).reshape(-1)
    k = int(v.max()) + 1 if len(v) else 0
    t = np.zeros((k, 3))
    pairs = np.zeros((k, k), dtype=np.int64)
    present = [i for i in range(k) if (v == i).sum() >= min_pairs]
    if len(present) < 2:
        return ViewAlignment(t, pairs, float("nan"), float("nan"), 0)
    # A few thousand points per view fix three translations; more only cost k-NN time.
    rng = np.random.default_rng(0)
    sig = np.full(k, 0.005) if view_sigma is None else np.asarray(view_sigma, dtype=np.float64).reshape(-1)
    if len(sig) < k:
        raise ValueError(f"view_sigma has {len(sig)} values for {k} views")
    sig = sig[:k]
    own = {}
    for i in present:
        q = p[v == i]
        own[i] = q if len(q) <= max_points else q[rng.choice(len(q), max_points, replace=False)]
    trees = {i: cKDTree(own[i]) for i in present}
    normals = {i: _local_planes(own[i], trees[i], normal_radius)[1:] for i in present}

    def residuals(tt):
        out = []
        for i in present:
            for j in present:
                if i == j:
                    continue
                src = own[i] + tt[i] - tt[j]  # i's points in j's (unmoved) frame
                d, nn = trees[j].query(src, distance_upper_bound=max_distance, workers=1)
                ok = np.isfinite(d)
                nj, okj = normals[j]
                ok[ok] &= okj[nn[ok]]
                if not ok.any():
                    out.append((i, j, np.zeros((0, 3)), np.zeros(0)))
                    continue
                n = nj[nn[ok]]
                r = np.einsum("ij,ij->i", n, src[ok] - own[j][nn[ok]])
                out.append((i, j, n, r))
        return out

    def robust_rms(res):
        r = np.concatenate([x[3] for x in res]) if res else np.zeros(0)
        if not len(r):
            return float("nan")
        return float(np.sqrt(np.median(r * r)))

    rms0 = None
    it = 0
    for it in range(1, iterations + 1):
        res = residuals(t)
        if rms0 is None:
            rms0 = robust_rms(res)
        A = np.zeros((3 * k, 3 * k))
        b = np.zeros(3 * k)
        pairs[:] = 0
        for i, j, n, r in res:
            pairs[i, j] = len(r)
            if len(r) < min_pairs:
                continue
            w = 1.0 / (1.0 + (r / scale) ** 2)
            # The residuals of neighbouring points share the smooth depth error: they count as
            # ``effective_pairs`` independent ones at most.
            w *= min(1.0, effective_pairs / len(r)) / scale ** 2
            # r(t + dt) = r + n . (dt_i - dt_j)
            H = (n * w[:, None]).T @ n
            g = (n * (w * r)[:, None]).sum(axis=0)
            si, sj = slice(3 * i, 3 * i + 3), slice(3 * j, 3 * j + 3)
            A[si, si] += H
            A[sj, sj] += H
            A[si, sj] -= H
            A[sj, si] -= H
            b[si] -= g
            b[sj] += g
        if not A.any():
            break
        # Only the directions the shared surface fixes well are solved for: on two views of a
        # cylinder the overlap's normals fix the shift across it, while along it only the
        # curvature does, and there the nearest-neighbour pairs of truncated arcs slide.
        lam, vec = np.linalg.eigh(A)
        strong = lam >= min_information * lam.max()
        proj = vec[:, strong] @ vec[:, strong].T
        A = (vec[:, strong] * lam[strong]) @ vec[:, strong].T
        b = proj @ b
        # Each view's translation has a prior N(0, view_sigma^2): a view moves as far as the
        # data between the views outweighs what its own error is expected to be, directions the
        # shared surface does not fix stay, and where the views disagree the truth is taken
        # nearer the views with the smaller expected error.
        prior = np.repeat(1.0 / sig ** 2, 3)
        A += np.diag(prior) + damping * np.trace(A) / (3 * k) * np.eye(3 * k)
        b -= prior * t.reshape(-1)
        dt = np.linalg.solve(A, b).reshape(k, 3)
        t += dt
        ln = np.linalg.norm(t, axis=1)
        over = ln > max_shift
        t[over] *= (max_shift / ln[over])[:, None]
        if np.abs(dt).max() < 5e-5:
            break
    rms1 = robust_rms(residuals(t))
    return ViewAlignment(t, pairs, float(rms0), rms1, it)


def project_to_surface(
    points: np.ndarray,
    *,
    radius: float = 0.005,
    min_neighbors: int = 8,
    weights: np.ndarray | None = None,
    max_move: float | None = None,
) -> np.ndarray:
    """Move each point onto the plane fitted to its neighbours (one step of moving least squares).

    The move is along the local normal only, so the outline of a surface stays where it is
    (averaging positions, as a voxel grid does, pulls the points of a rim inwards and shrinks a
    container); on a surface of curvature radius R the plane's offset from the surface is about
    ``radius**2 / (4 R)`` (0.2 mm for 5 mm on a 3 cm cup). Where several views see the same
    surface their points are averaged, which is what fusion can take off each view's noise.

    Parameters
    ----------
    points : (n, 3) float
    radius : float
        Neighbourhood radius, m.
    min_neighbors : int
        Points with fewer neighbours stay where they are.
    weights : (n,) float or None
        Confidence of each point in the plane fits.
    max_move : float or None
        Points farther than this (m) from their plane stay (off the surface; default 3 x radius).

    Returns
    -------
    (n, 3) float
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < min_neighbors:
        return p.copy()
    c, nrm, ok = _local_planes(p, cKDTree(p), radius, min_neighbors, weights)
    out = p.copy()
    if not ok.any():
        return out
    n = nrm[ok]
    off = np.einsum("ij,ij->i", p[ok] - c[ok], n)
    lim = 3 * radius if max_move is None else max_move
    move = np.abs(off) <= lim
    sel = np.flatnonzero(ok)[move]
    out[sel] = p[sel] - off[move, None] * n[move]
    return out
