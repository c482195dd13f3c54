"""Masks of transparent containers (clear cups, glasses, stemmed glasses) from several posed views.

A depth camera looking at glass sees through it: an active-stereo sensor such as the D435
returns the background's depth through the glass (refracted, often a little off), drops the
pixels where the two imagers disagree (holes), and keeps only the rims, the filling and the
hand that holds it. The ``depth`` segmenter (:func:`recon.masks.segment_depth`) therefore finds
the rims or the filling at best, and often the torso behind the glass.

What the glass does leave, consistently across the views, is a patch of *holes*: pixels
without depth inside one surface. Ordinary surfaces lose depth along their depth edges (the
stereo shadow beside every jump), and those holes have a near surface at one end of their run
and a far one at the other (:func:`see_through_holes` drops them). This module carves the
calibrated views' hole patches into a voxel grid above the table plane (a visual hull of
"depth missing here"), keeps the object-sized blob the views agree on, and projects it back:

1. per view, the share of see-through holes in a window of ``window`` of the width
   (:func:`hole_density`), thresholded at ``density`` and opened (``opening``: what is left
   of the shadows are thin bands);
2. a coarse grid (``coarse_voxel``) over the handover region (``reach`` around the
   calibration board's origin, ``min_height``-``max_height`` above the table): a voxel is kept
   when every view that can testify sees a hole patch at its projection. A voxel outside a
   view's image is refused; a view that measured a valid surface more than ``occlusion`` in
   front of the voxel does not testify (the hand before the glass, a voxel behind the person);
   at least ``min_views`` views must testify;
3. of the 26-connected blobs, those of object size (``min_extent``-``max_extent``), the one
   with the largest evidence (voxels x density) is the container; one whose hole density is
   low on average (``min_mean_density``) is refused;
4. the blob again on a fine grid (``fine_voxel``, ``pad`` around it), now counting every hole
   (through glass the background's depth differs from side to side, so some of the glass's own
   holes read as shadows), projected into every posed view (each voxel splatted as its
   footprint) and filled;
5. less the hand in front of it (skin-coloured pixels whose valid depth lies at or before the
   blob's front at that pixel: the fingers around the glass; skin seen through the glass, the
   palm behind it, stays in), then snapped to the rgb outline by GrabCut in a band (the same
   :func:`recon.masks._rgb_refine` as the opaque masks).

Transparency is read from the data: the blob is the test itself (an object-sized region
without depth that all testifying views agree on). :func:`apply_transparent`, which
:func:`recon.masks.segment_depth` runs on its results (its ``transparent=`` keyword), replaces the
masks of the posed views when a blob is found, and says in each ``reason`` whether the opaque
stages agreed (their mask failed, looked like glass, or lay on the blob). When no blob is found
the opaque stages' result stands unchanged. On the synthetic dev sets of seeds 501, 502, 503 and
511 (66 recordings, frame 1) a blob was found for 24 of the 27 transparent containers and for
none of the 39 opaque ones.

Tried and left off (same data): the valid depth near the blob (rims, filling) joined to it
(``support``), the convex hull (``hull``), the opaque stages' agreeing outline joined to it
(``merge_agreed``), a lower density threshold, a larger window, a smaller opening, maps built
at half resolution at 1280x720, a GrabCut band of 12 px instead of 6: each lowered the median
IoU on at least one of the four dev sets.

Not used yet: rgb/IR edges of the glass (its symmetric outline), several frames (the static
room's holes do not move), the body-of-revolution constraint across the views.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .clouds import Plane, ViewFrame

__all__ = [
    "TransparentConfig",
    "TransparentResult",
    "hole_density",
    "find_transparent",
    "apply_transparent",
]


@dataclass(frozen=True)
class TransparentConfig:
    """Options of the transparent-container stage (see the module docstring).

    Parameters
    ----------
    enabled : bool
        Run the stage inside :func:`recon.masks.segment_depth`.
    work_width : int
        The hole maps are built on every f-th pixel, f = round(width / work_width) (0: full).
    window : float
        Side of the hole-density window, as a share of the image width.
    density, opening : float
        A view's hole patches: hole density at least ``density``, opened with a disk of
        ``opening`` of the width (removes the bands of holes along depth edges).
    jump : float
        Holes whose row or column ends differ by more than ``jump (1 + z^2)`` m are a depth
        edge's shadow and do not count in the search (:func:`see_through_holes`).
    all_holes_near, pad : bool, float
        Within ``pad`` m of the blob found, the fine pass counts every hole.
    min_mean_density : float
        A blob whose voxels' mean density is below this is refused (scattered dropouts).
    coarse_voxel, fine_voxel : float
        Voxel sides of the search and of the final blob, m.
    reach : float
        Horizontal half-size of the search region around the calibration board's origin, m.
    min_height, max_height : float
        Heights above the table plane searched, m.
    occlusion : float
        A view whose valid depth lies more than this in front of a voxel does not testify, m.
    min_views : int
        Views that must testify for a voxel.
    min_extent, max_extent : float
        Largest 3D extent of an accepted blob, m.
    refine, refine_band : bool, int
        Snap the projected blob to the rgb outline (GrabCut in a band of ``refine_band`` px at
        1280 wide, as the opaque masks).
    support : float
        Pixels near the blob's projection whose valid depth lies within ``support`` m of the
        blob's voxels join the mask (the rims and the filling); 0 turns it off.
    hand_margin : float
        Skin with valid depth less than this behind the blob's front is the hand in front, m.
    erode : float
        Erode the projected blob by this share of the width before the refinement (the hole
        density window widens it).
    hull : bool
        Take the projected blob's convex hull (less the hand).
    replace_overlap, merge_agreed : float
        The opaque stages' mask of a view agrees with the blob when it failed, looks like
        glass, or has at least ``replace_overlap`` of it on the blob's projection (reported);
        an agreeing mask whose IoU with the blob's is at least ``merge_agreed`` joins it (0:
        never).
    """

    enabled: bool = True
    work_width: int = 1280
    window: float = 0.012
    density: float = 0.12
    opening: float = 0.012
    jump: float = 0.04
    all_holes_near: bool = True
    pad: float = 0.03
    min_mean_density: float = 0.2
    coarse_voxel: float = 0.02
    fine_voxel: float = 0.004
    reach: float = 0.9
    min_height: float = 0.005
    max_height: float = 0.55
    occlusion: float = 0.03
    min_views: int = 2
    min_extent: float = 0.03
    max_extent: float = 0.32
    refine: bool = True
    refine_band: int = 6
    hand_margin: float = 0.015
    support: float = 0.0
    erode: float = 0.0
    hull: bool = False
    replace_overlap: float = 0.3
    merge_agreed: float = 0.0


@dataclass(frozen=True)
class TransparentResult:
    """The transparent container found by :func:`find_transparent`, or why none was.

    Attributes
    ----------
    status : {"ok", "failed"}
    reason : str
    masks : dict view -> (h, w) bool
        The blob's projection into each posed view (empty dict when failed).
    center : (3,) float or None
        The blob's centroid, world frame, m.
    extent : float
        The blob's largest extent, m (NaN when failed).
    density : dict view -> float
        Mean hole density under each view's mask.
    voxels : (n, 3) float
        Centres of the fine blob's voxels, world frame.
    """

    status: str
    reason: str = ""
    masks: dict = dataclasses.field(default_factory=dict)
    center: np.ndarray | None = None
    extent: float = float("nan")
    density: dict = dataclasses.field(default_factory=dict)
    voxels: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))


def _fill(d: np.ndarray, reverse: bool) -> np.ndarray:
    """Each pixel's nearest valid depth to its left (or right) in its row (NaN if none)."""
    x = d[:, ::-1] if reverse else d
    ok = np.isfinite(x)
    idx = np.where(ok, np.arange(x.shape[1])[None], 0)
    np.maximum.accumulate(idx, axis=1, out=idx)
    out = np.take_along_axis(x, idx, axis=1)
    out[~np.take_along_axis(ok, idx, axis=1)] = np.nan
    return out[:, ::-1] if reverse else out


def see_through_holes(depth: np.ndarray, *, jump: float = 0.04) -> np.ndarray:
    """(h, w) bool: pixels without depth that are not a depth edge's shadow.

    A stereo sensor loses depth beside every depth jump (the background one imager sees and the
    other does not, along the baseline): such a run of holes has a near surface at one end and
    a far one at the other. A run inside one surface, with about the same depth at both ends
    (along the row and along the column), is what glass and other see-through or unmatched
    surfaces leave.

    Parameters
    ----------
    depth : (h, w) float
        Metres, NaN (or 0) where invalid.
    jump : float
        Ends further apart than ``jump (1 + z^2)`` m make the run an edge's shadow.
    """
    d = np.asarray(depth, dtype=np.float32).copy()
    d[~(d > 0)] = np.nan
    inv = ~np.isfinite(d)
    out = inv.copy()
    for arr, tr in ((d, False), (d.T, True)):
        left, right = _fill(arr, False), _fill(arr, True)
        with np.errstate(invalid="ignore"):
            zmin = np.fmin(left, right)
            edge = np.abs(left - right) > jump * (1.0 + zmin ** 2)
        out &= ~(edge.T if tr else edge)
    return out


def hole_density(depth: np.ndarray, *, window: float = 0.012, jump: float | None = 0.04) -> np.ndarray:
    """(h, w) float32: share of see-through holes (:func:`see_through_holes`) around each pixel.

    Parameters
    ----------
    depth : (h, w) float
        Metres, NaN (or 0) where the sensor returned nothing.
    window : float
        Side of the square window as a share of the width.
    jump : float or None
        Passed to :func:`see_through_holes`; ``None`` counts every pixel without depth.
    """
    import cv2

    d = np.asarray(depth, dtype=np.float32)
    inv = (see_through_holes(d, jump=jump) if jump is not None else ~(d > 0)).astype(np.float32)
    k = max(3, int(round(window * d.shape[1])) | 1)
    return cv2.blur(inv, (k, k), borderType=cv2.BORDER_REFLECT)


def _plane_frame(plane: Plane) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = np.asarray(plane.normal, float)
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    # The board's origin dropped onto the table: the handover happens above it.
    o = -(n @ np.zeros(3) - plane.offset) * n
    return o, a, b, n


def _evidence(P: np.ndarray, views: Mapping[str, tuple], cfg: TransparentConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per voxel centre: the smallest hole density over the views that testify (NaN where one
    of them sees no hole patch there), and how many testify.

    A voxel outside a view's image is refused (the handover region is seen by every fixed
    view); a view that measured a valid surface in front of the voxel does not testify.
    """
    vmin = np.full(len(P), np.inf, np.float32)
    nv = np.zeros(len(P), np.int16)
    alive = np.arange(len(P))
    # The view with the fewest patches first: it refuses the most voxels, and the other views
    # project only what is left.
    for cam, dens, depth, patch in sorted(views.values(), key=lambda v: float(v[3].mean())):
        if not len(alive):
            break
        uv, z = cam.project(P[alive])
        h, w = depth.shape
        with np.errstate(invalid="ignore"):
            u = np.floor(uv[:, 0] + 0.5)
            v = np.floor(uv[:, 1] + 0.5)
            inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z > 0.05)
        alive, u, v, z = alive[inside], u[inside].astype(np.int64), v[inside].astype(np.int64), z[inside]
        dz = depth[v, u]
        with np.errstate(invalid="ignore"):
            occluded = np.isfinite(dz) & (dz < z - cfg.occlusion)
        ok = occluded | patch[v, u]
        alive, u, v, occluded = alive[ok], u[ok], v[ok], occluded[ok]
        t = ~occluded
        vmin[alive[t]] = np.minimum(vmin[alive[t]], dens[v[t], u[t]])
        nv[alive[t]] += 1
    out_v = np.zeros(len(P), np.float32)
    out_n = np.zeros(len(P), np.int16)
    out_v[alive] = np.where(np.isfinite(vmin[alive]), vmin[alive], 0.0)
    out_n[alive] = nv[alive]
    return out_v, out_n


def _blobs(keep: np.ndarray, val: np.ndarray, P: np.ndarray) -> list[tuple]:
    """26-connected blobs of kept voxels: (label, flat indices, extent m, evidence, mean density)."""
    from scipy import ndimage

    lab, n = ndimage.label(keep, structure=np.ones((3, 3, 3), bool))
    out = []
    if n == 0:
        return out
    flat = lab.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(1, n + 2))
    for i in range(n):
        idx = order[bounds[i]: bounds[i + 1]]
        if len(idx) < 4:
            continue
        p = P[idx]
        lo, hi = np.percentile(p, [2, 98], axis=0)
        ext = float(np.max(hi - lo))
        out.append((i + 1, idx, ext, float(val[idx].sum()), float(val[idx].mean())))
    return out


def _grid(o, a, b, n, lo, hi, vox) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Voxel centres (n, 3) of a box in the table's frame (origin ``o``, axes a, b, up n)."""
    ia = np.arange(lo[0], hi[0] + 1e-9, vox)
    ib = np.arange(lo[1], hi[1] + 1e-9, vox)
    ic = np.arange(lo[2], hi[2] + 1e-9, vox)
    A, B, C = np.meshgrid(ia, ib, ic, indexing="ij")
    P = o + A[..., None] * a + B[..., None] * b + C[..., None] * n
    return P.reshape(-1, 3), A.shape


def find_transparent(
    frames: Mapping[str, ViewFrame],
    plane: Plane,
    *,
    config: TransparentConfig = TransparentConfig(),
    hint: np.ndarray | None = None,
) -> TransparentResult:
    """The see-through container the posed views agree on, as a mask per view.

    Parameters
    ----------
    frames : mapping view -> ViewFrame
        Views without a camera or depth are skipped.
    plane : Plane
        The table plane (from the data).
    config : TransparentConfig
    hint : (3,) float or None
        Where the ``depth`` segmenter put the object (world, m): among blobs of similar
        evidence the nearer one wins.

    Returns
    -------
    TransparentResult
    """
    import cv2

    cfg = config
    views, views_all = {}, {}
    for name, fr in frames.items():
        if fr.camera is None or fr.depth is None:
            continue
        d = np.asarray(fr.depth, np.float32)
        h, w = d.shape
        dd = np.where(d > 0, d, np.nan)
        # The maps are smooth: build them on a grid at most ``work_width`` wide (every f-th
        # pixel; the hole runs and their ends are kept) and bring them back to full size.
        f = max(1, int(round(w / cfg.work_width))) if cfg.work_width > 0 else 1
        ds = d[::f, ::f]
        # Patches, not lines: what is left of the holes along depth edges forms bands a few
        # pixels wide, which the opening removes.
        k = max(3, int(round(cfg.opening * ds.shape[1])) | 1)
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))

        def maps(jump):
            dens = hole_density(ds, window=cfg.window, jump=jump)
            patch = cv2.morphologyEx((dens >= cfg.density).astype(np.uint8), cv2.MORPH_OPEN, disk)
            if f > 1:
                dens = cv2.resize(dens, (w, h), interpolation=cv2.INTER_LINEAR)
                patch = cv2.resize(patch, (w, h), interpolation=cv2.INTER_NEAREST)
            return dens, patch.astype(bool)

        dens, patch = maps(cfg.jump)
        views[name] = (fr.camera, dens, dd, patch)
        # Around the blob found, every hole counts: through glass the background's depth
        # differs from side to side, so some of the glass's own holes read as edges' shadows.
        dens_all, patch_all = maps(None)
        views_all[name] = (fr.camera, dens_all, dd, patch_all)
    if len(views) < cfg.min_views:
        return TransparentResult("failed", f"needs {cfg.min_views} posed views with depth, has {len(views)}")
    o, a, b, n = _plane_frame(plane)
    r = cfg.reach
    P, shape = _grid(o, a, b, n, (-r, -r, cfg.min_height), (r, r, cfg.max_height), cfg.coarse_voxel)
    val, nv = _evidence(P, views, cfg)
    keep = nv >= cfg.min_views
    blobs = _blobs(keep.reshape(shape), val, P)
    blobs = [bl for bl in blobs if cfg.min_extent <= bl[2] <= cfg.max_extent]
    if not blobs:
        return TransparentResult("failed", "no object-sized region without depth that the views agree on")

    def score(bl):
        s = bl[3]
        if hint is not None:
            c = P[bl[1]].mean(axis=0)
            s /= 1.0 + (np.linalg.norm(c - hint) / 0.15) ** 2
        return s

    best = max(blobs, key=score)
    if best[4] < cfg.min_mean_density:
        return TransparentResult("failed", f"the best region without depth is sparse (mean hole density "
                                           f"{best[4]:.2f} < {cfg.min_mean_density})")
    # Fine pass around the coarse blob.
    q = P[best[1]] - o
    loc = np.column_stack([q @ a, q @ b, q @ n])
    pad = cfg.pad
    lo = loc.min(axis=0) - pad
    hi = loc.max(axis=0) + pad
    lo[2] = max(lo[2], cfg.min_height)
    Pf, shape_f = _grid(o, a, b, n, lo, hi, cfg.fine_voxel)
    valf, nvf = _evidence(Pf, views_all if cfg.all_holes_near else views, cfg)
    keepf = nvf >= cfg.min_views
    blobs_f = _blobs(keepf.reshape(shape_f), valf, Pf)
    if not blobs_f:
        return TransparentResult("failed", "the region without depth vanished on the fine grid")
    c0 = P[best[1]].mean(axis=0)
    fb = max(blobs_f, key=lambda bl: bl[3] / (1.0 + (np.linalg.norm(Pf[bl[1]].mean(0) - c0) / 0.05) ** 2))
    V = Pf[fb[1]]
    masks, dens = {}, {}
    for name, fr in frames.items():
        if fr.camera is None:
            continue
        cam = fr.camera
        h, w = cam.height, cam.width
        uv, z = cam.project(V)
        ok = np.isfinite(uv).all(axis=1) & (z > 0.05)
        m = np.zeros((h, w), np.uint8)
        if ok.any():
            f = float(cam.K[0, 0])
            rad = max(1, int(np.ceil(0.5 * cfg.fine_voxel * f / float(np.median(z[ok])))))
            u = np.clip(np.round(uv[ok, 0]).astype(int), 0, w - 1)
            v = np.clip(np.round(uv[ok, 1]).astype(int), 0, h - 1)
            m[v, u] = 1
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1)))
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        mb = m.astype(bool)
        if mb.any():
            from scipy import ndimage

            ys, xs = np.nonzero(mb)
            sub = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
            mb[sub] = ndimage.binary_fill_holes(mb[sub])
        masks[name] = mb
        if name in views and mb.any():
            dens[name] = float(views_all[name][1][mb].mean())
    ext = float(np.max(np.percentile(V, 98, axis=0) - np.percentile(V, 2, axis=0)))
    return TransparentResult("ok", "", masks, V.mean(axis=0), ext, dens, V)


def _front_depth(voxels: np.ndarray, cam, shape: tuple[int, int], rad: int) -> np.ndarray:
    """(h, w) float32: the blob's nearest depth at each pixel, m (1e6 off the blob)."""
    import cv2

    h, w = shape
    zf = np.full((h, w), np.inf, np.float32)
    uv, z = cam.project(voxels)
    ok = np.isfinite(uv).all(axis=1) & (z > 0.05)
    u = np.clip(np.round(uv[ok, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(uv[ok, 1]).astype(int), 0, h - 1)
    np.minimum.at(zf, (v, u), z[ok].astype(np.float32))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rad + 1, 2 * rad + 1))
    # Grey erosion spreads the minimum over each voxel's footprint (off the blob: 1e6 m).
    return cv2.erode(np.where(np.isinf(zf), np.float32(1e6), zf), k)


def _depth_support(mask: np.ndarray, fr: ViewFrame, voxels: np.ndarray, cfg: TransparentConfig) -> np.ndarray:
    """(h, w) bool: pixels near the projected blob whose valid depth lies on the blob (within
    ``support`` m of its voxels): the rims and the filling, which the sensor does see."""
    import cv2
    from scipy.spatial import cKDTree

    h, w = mask.shape
    d = np.asarray(fr.depth, np.float32) if fr.depth is not None else None
    out = np.zeros((h, w), bool)
    if d is None or not mask.any():
        return out
    k = max(3, int(round(0.02 * w)) | 1)
    near = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool) & (d > 0)
    ys, xs = np.nonzero(near)
    if len(ys) == 0:
        return out
    P = fr.camera.back_project(np.column_stack([xs, ys]).astype(float), d[ys, xs])
    dist, _ = cKDTree(voxels).query(P, distance_upper_bound=cfg.support)
    ok = np.isfinite(dist)
    out[ys[ok], xs[ok]] = True
    return out


def _finish(mask: np.ndarray, fr: ViewFrame, voxels: np.ndarray, cfg: TransparentConfig) -> np.ndarray:
    """The projected blob less the hand in front of it, optionally snapped to the rgb outline.

    The hand is the skin-coloured pixels whose valid depth lies at or before the blob's front
    at that pixel (the fingers around the glass); skin seen through the glass (the palm behind
    it) lies behind the front and stays in.
    """
    import cv2

    from .masks import DepthSegmenterConfig, _rgb_refine, skin_mask

    cam = fr.camera
    d = np.asarray(fr.depth, np.float32) if fr.depth is not None else np.full(mask.shape, np.nan, np.float32)
    f = float(cam.K[0, 0])
    _, z = cam.project(voxels)
    rad = max(1, int(np.ceil(cfg.fine_voxel * f / max(0.1, float(np.median(z))))))
    zf = _front_depth(voxels, cam, mask.shape, rad)
    skin = skin_mask(fr.rgb)
    with np.errstate(invalid="ignore"):
        hand = skin & np.isfinite(d) & (d < zf + cfg.hand_margin)
    hand = cv2.morphologyEx(hand.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    m = mask.copy()
    if cfg.support > 0 and len(voxels):
        m |= _depth_support(mask, fr, voxels, cfg)
    m &= ~hand
    if cfg.erode > 0:
        k = max(1, int(round(cfg.erode * mask.shape[1])))
        m = cv2.erode(m.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)
    if cfg.hull and m.sum() >= 20:
        hull = np.zeros(m.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(cv2.findNonZero(m.astype(np.uint8))), 1)
        m = hull.astype(bool) & ~hand
    if cfg.refine and m.sum() >= 50:
        m = _rgb_refine(m, fr, hand, DepthSegmenterConfig(refine_band=cfg.refine_band))
    return m


def apply_transparent(
    frames: Mapping[str, ViewFrame],
    plane: Plane,
    masks: Mapping[str, object],
    *,
    config: TransparentConfig = TransparentConfig(),
) -> dict:
    """The ``depth`` segmenter's results with transparent containers' masks put in.

    Parameters
    ----------
    frames : mapping view -> ViewFrame
    plane : Plane
    masks : mapping view -> MaskResult
        What the opaque stages of the segmenter found.
    config : TransparentConfig

    Returns
    -------
    dict view -> MaskResult
        The input results, or for every posed view a result from :func:`find_transparent` when
        the data say the container is see-through; the reason says which.
    """
    from .masks import MaskResult, mask_iou

    out = dict(masks)
    if not config.enabled:
        return out
    posed = {n: f for n, f in frames.items() if f.camera is not None and f.depth is not None}
    if len(posed) < config.min_views:
        return out
    res = find_transparent(posed, plane, config=config)
    if res.status != "ok":
        return out
    # The blob is the transparency test itself: an object-sized region without depth that
    # every testifying view agrees on (on the dev sets no opaque container gave one).
    # Whether the segmenter's own result agreed (failed, looked like glass, or lay on the
    # blob) is only reported.
    agreed = []
    for name, proj in res.masks.items():
        r = out.get(name)
        if r is None or r.mask is None or r.status != "ok" or "glass-like" in r.reason:
            agreed.append(name)
        elif float((r.mask & proj).sum()) / max(1, int(r.mask.sum())) >= config.replace_overlap:
            agreed.append(name)
    for name, proj in res.masks.items():
        fr = frames[name]
        m = _finish(proj, fr, res.voxels, config)
        r = out.get(name)
        if (config.merge_agreed and name in agreed and r is not None and r.mask is not None
                and r.status == "ok" and mask_iou(r.mask, m) >= config.merge_agreed):
            # The opaque stages' glass-like outline holds the rims and the filling the sensor
            # does see, which the holes leave out.
            m = m | r.mask
        if m.sum() < 20:
            continue
        out[name] = MaskResult(name, "rgb", m, "ok",
                               reason=f"transparent: the views' region without depth (hole density "
                                      f"{res.density.get(name, float('nan')):.2f}, extent {res.extent * 100:.1f} cm; "
                                      f"the opaque stages {'agreed' if name in agreed else 'found another object'})",
                               score=float(res.density.get(name, float("nan"))))
    return out

