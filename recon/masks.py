"""Container masks in every view, behind one interface: ``given``, ``depth`` and ``maskrcnn``.

Each segmenter returns, per view, a :class:`MaskResult`: a boolean mask on the view's rgb grid,
or no mask with the reason. :func:`visual_hull` carves the masks of the posed views into a voxel
hull, flags the masks that disagree with it and offers its re-projection as a cleaned mask;
:func:`container_points` keeps the fused points that fall inside the masks.

The ``depth`` segmenter (the default, no learned weights) works on the registered depth:

1. every posed view is cut into smooth-depth regions: a pixel is a boundary when it has no depth,
   sits on a depth jump (:func:`recon.clouds.depth_edges` with a tighter threshold than the
   cloud's), lies on or below the table plane (found from the data), or looks like skin
   (hue 8-36 deg, saturation 0.2-0.7: the hand that holds the container, whose depth is
   continuous with the container's where the fingers touch it). With a single posed view the
   large planes of the room (walls) are boundaries too; with several, their agreement rules
   the walls out and the planes (which also slice through containers held near a wall) are
   not fitted;
2. a region is a candidate when its 3D extent is object-sized (2-45 cm: walls, the torso and
   the floor are larger), it stands above the table (its top at least 3.5 cm above the plane:
   lower, flat pieces are the table lifted by the sensor's smooth depth error), no higher than
   65 cm (the head), within reach of the calibration board, and it is not mostly skin.
   Regions too large are split once more 3 cm above the table (an object standing on the
   table joins it where the table's depth is lifted). A candidate's score is its area,
   discounted beyond a 25 cm extent (the torso), at the image border (furniture, the robot),
   and raised when skin touches it (the hand holds the container);
3. across views the candidate supported by the most other views (3D centroids within 12 cm)
   wins. In each view the largest candidate of the winning cluster is the object; pieces of
   the same view join it only when they touch it in 3D (within 1.2 cm: a container cut by a
   label or a handle), so a forearm near the hand stays out. A view with no candidate in the
   cluster (its container merged with the torso or a wall) takes its pixels whose points lie
   within 1.5 cm of the other views' object points;
4. the region grows back over the depth-edge pixels on its side of the jump, and becomes its
   convex hull (container outlines are nearly convex in the image) less the hand and, on an
   opaque container, the pixels whose depth lies more than 3 cm behind it (the background
   seen through a handle). The hand is told from skin-coloured print by geometry and colour
   contrast: a skin blob not within the hull is the hand when it reaches more than 3 px (at
   640 wide) beyond the hull (the palm and forearm lie outside the outline, while print on
   the outline spills over it by the 1-2 px of mixed pixels only), or when its colour is
   close to that of its surroundings inside the hull (the skin test finds a finger in pieces,
   and the rest of the finger, shaded skin, surrounds each piece; print differs from the
   container around it);
5. rgb outline: the depth outline sits a few pixels off the rgb one (the stereo window's
   ramps, the depth-to-rgb registration; on the real CCM id12 box 38 px at 1280 wide). A
   shift of the mask (up to 3 % of the width) is taken when it puts the outline on clearly
   stronger rgb edges (1.3x, edges blurred by 1 % of the width so that the usual small
   offsets do not move it); then GrabCut (OpenCV) in a band of 6 px (at 1280 wide) either
   side of the outline, with the mask's core as certain foreground and the hand as certain
   background. When the mask was shifted, :attr:`MaskResult.depth_mask` keeps where the
   container's depth lies, for :func:`container_points`.

Resolution: steps 1-4 run on a working grid about 640 px wide whatever the input (a 1280x720
CCM frame at every 2nd pixel: depth subsampled, never averaged across the outline or invalid
pixels; rgb area-averaged; the camera scaled to that grid), where the pixel sizes above were
tuned; the mask then comes back to full resolution and step 5 snaps it on the full-resolution
rgb. At 1280x720 this halves the segmenter's time and the thresholds in pixels mean the same
thing at every resolution (``DepthSegmenterConfig.work_width``).

Hand and arm, in short: skin colour cuts the hand out of the depth regions (step 1), skin
blobs reaching out of the outline, or continuing the shaded skin around them, are removed
from it (step 4) and are certain background for GrabCut (step 5); the sleeved forearm is
left out by geometry (step 3: it does not touch the container in 3D; the hand between them
was cut), and :func:`container_points` drops what the other views see, at its depth, outside
their masks. IR is not used by the segmenter (not tried yet); :func:`recon.clouds.view_cloud`
lowers the confidence of points on dark or saturated IR, which
``container_points(min_confidence=...)`` can drop. Not handled: a container whose colour
passes the skin test all over (cut out like a hand: no region), and a pale hand that does not
pass it (saturation below 0.2: it stays in the container's region and hull).

Transparent containers: depth passes through glass, so step 1 finds only the rims, a
container's filling and the surfaces behind; a region whose hull is mostly without depth or
with depth behind it is taken for glass and its hull is kept whole. Then the see-through stage
(:mod:`recon.transparent`, ``segment_depth(transparent=...)``) looks for what glass leaves in
every posed view, a patch of depth holes that are not stereo shadows, carves the views' patches
into a voxel blob above the table and, when one is found, replaces the masks with its
projection (the reason says so); when none is found the result above stands and says why.

Speed: a caller that already has the views' clouds (:func:`recon.clouds.view_cloud`, world
frame) passes them (``clouds=``), or the dense world points (``world_points=``, as
:func:`world_grid` makes them), and nothing is back-projected twice.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from calib.camera import Camera, Intrinsics

from .clouds import ContainerPoints, Plane, ViewCloud, ViewFrame, camera_rays, depth_edges, rotate
from .transparent import TransparentConfig, apply_transparent

__all__ = [
    "MaskResult",
    "DepthSegmenterConfig",
    "MaskMethod",
    "METHODS",
    "COCO_CONTAINER_CLASSES",
    "MaskRCNNWeightsError",
    "segment_container",
    "segment_depth",
    "segment_given",
    "segment_maskrcnn",
    "skin_mask",
    "HullResult",
    "visual_hull",
    "container_points",
    "mask_iou",
    "world_grid",
]

MaskMethod = Literal["given", "depth", "maskrcnn"]
METHODS: tuple[str, ...] = ("given", "depth", "maskrcnn")

COCO_CONTAINER_CLASSES: dict[int, str] = {44: "bottle", 46: "wine glass", 47: "cup", 84: "book", 86: "vase"}
"""COCO category ids (torchvision's 91-index numbering) of the classes that stand for CCM
containers, as LoDE and the seed used them: cups, glasses, bottles, vases, and books for boxes."""


@dataclass(frozen=True)
class MaskResult:
    """The container mask of one view (rgb imager), or why there is none.

    Attributes
    ----------
    view : str
    imager : str
    mask : (h, w) bool or None
    status : {"ok", "failed"}
    reason : str
        Empty when ``ok``, else what went wrong; may also note a fallback.
    score : float
        Segmenter-specific confidence (NaN when not applicable).
    depth_mask : (h, w) bool or None
        Where the depth of the container lies, when that differs from ``mask`` (the ``depth``
        segmenter moved the mask onto the rgb outline because the registered depth is offset
        from it, as in real CCM frames); ``None``: ``mask`` holds for the depth too.
    """

    view: str
    imager: str
    mask: np.ndarray | None
    status: Literal["ok", "failed"]
    reason: str = ""
    score: float = float("nan")
    depth_mask: np.ndarray | None = None

    @property
    def area(self) -> int:
        return 0 if self.mask is None else int(self.mask.sum())

    def to_dict(self) -> dict:
        return {"status": self.status, "reason": self.reason, "area_px": self.area,
                "score": None if not np.isfinite(self.score) else float(self.score)}


def _failed(view: str, reason: str, imager: str = "rgb") -> MaskResult:
    return MaskResult(view=view, imager=imager, mask=None, status="failed", reason=reason)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


# ---------------------------------------------------------------------------------------------
# given


def segment_given(frames: Mapping[str, ViewFrame], given: Mapping[str, np.ndarray | None]) -> dict[str, MaskResult]:
    """Masks supplied from elsewhere (by hand or another tool), checked against each view.

    Parameters
    ----------
    frames : mapping view -> ViewFrame
    given : mapping view -> (h, w) array or None
        Non-zero is the container; ``None`` (or a missing key) when no mask was supplied.
    """
    out = {}
    for name, fr in frames.items():
        m = given.get(name)
        if m is None:
            out[name] = _failed(name, "no given mask for this view")
            continue
        m = np.asarray(m)
        if m.ndim == 3:
            m = m[..., 0]
        if m.shape != fr.shape:
            out[name] = _failed(name, f"given mask is {m.shape[1]}x{m.shape[0]}, the rgb frame "
                                      f"{fr.shape[1]}x{fr.shape[0]}")
            continue
        mb = m > (m.max() / 2 if m.dtype != bool and m.max() > 1 else 0)
        if not mb.any():
            out[name] = MaskResult(name, "rgb", mb, "failed", "given mask is empty")
            continue
        out[name] = MaskResult(name, "rgb", mb, "ok")
    return out


# ---------------------------------------------------------------------------------------------
# depth


@dataclass(frozen=True)
class DepthSegmenterConfig:
    """Options of the ``depth`` segmenter (see the module docstring for the method).

    Parameters
    ----------
    edge_jump, edge_floor : float
        A depth jump between 4-neighbours above ``edge_jump z^2 + edge_floor`` (m) separates
        regions. 0.008 z^2 is ~4 sigma of the difference of two D435-like depth samples.
    edge_step : int
        Compare pixels up to this far apart (at 1280 pixels wide; scaled with the width): real
        depth ramps over a few pixels at object outlines (the real id12 box joins the wall
        through such a ramp at ``edge_step=1``).
    crease_deg, crease_step : float, int
        Surface normals (from ``crease_step``-pixel differences) turning by more than
        ``crease_deg`` between pixels ``2 crease_step`` apart also separate regions: the side
        face of a box held against the chest is continuous in depth with the chest (the real
        id12 box is), but meets the front face at a crease. Off by default (180): on the
        synthetic sets it split the torso into container-sized pieces (median IoU 0.88 ->
        0.53 on seed 71001), and the real id12 box is found without it.
    hull_clean, hull_voxel, hull_half_size, hull_tolerance : bool, float, float, int
        With three masks, intersect each with the re-projection of their visual hull (voxels of
        ``hull_voxel`` m in a cube of ``2 hull_half_size`` m around the object, masks dilated
        by ``hull_tolerance`` px for calibration error). Off by default: on the synthetic set
        of seed 71002 (realistic calibration errors) it lowered the median opaque IoU from
        0.69 to 0.52 (seed 71001: 0.88 either way).
    wall_planes, wall_threshold, wall_min_span : int, float, float
        The static background: up to ``wall_planes`` planes (RANSAC, any orientation) whose
        inliers (within ``wall_threshold`` m) span at least ``wall_min_span`` m both ways are
        walls, floor or furniture, and their pixels are boundaries, like the table's.
    table_clearance : float
        Points lower than this above the table plane (m) are the table (or below it).
    min_extent, max_extent : float
        Object-sized: the largest 3D extent (5th-95th percentile) of a region, m.
    max_height : float
        Highest centroid above the table, m.
    reach : float
        Largest horizontal distance of a candidate from the calibration board (the world
        origin, on the table), m.
    max_skin : float
        Largest share of skin-coloured pixels in a candidate region.
    min_area : float
        Smallest region, as a share of the image.
    link : float
        Candidates of different views whose centroids are closer than this (m) are the same object.
    merge_factor : float
        In each view, the candidates within ``merge_factor * link`` of the agreed object are
        merged into its mask.
    use_skin : bool
        Cut regions at skin-coloured pixels (the hand).
    single_view_wall_planes : int
        Wall planes fitted when only one posed view is given (``wall_planes`` applies with
        several; 0 by default: with 6, the planes sliced through held containers on the
        synthetic set of seed 501, median opaque IoU 0.60 -> 0.82 without them).
    min_top : float
        A candidate's top (95th percentile of its heights) must be this far above the table, m.
    split_clearance : float
        Too-large regions are split again above this height over the table, m.
    typical_extent : float
        Candidates larger than this (m) have their score discounted by ``(typical / extent)^2``.
    touch, cross_view_tolerance : float
        A region of the view joins the object when its points come within ``touch`` m of it; a
        view without a region takes the pixels within ``cross_view_tolerance`` m of the other
        views' object points.
    convex_outline, print_inside, print_margin, behind, glass_share, max_hull_growth
        Step 4: take the hull; a skin blob is print (kept) when ``print_inside`` of it lies in
        the hull eroded by ``print_margin`` px; pixels more than ``behind`` m behind the object
        are background (opaque only); a hull with at least ``glass_share`` of its pixels
        without depth or behind is glass; a hull larger than ``max_hull_growth`` times the
        region is not used.
    rgb_refine, refine_band, refine_iterations, refine_glass
        Step 5: GrabCut in a band of ``refine_band`` px (at 1280 wide) around the outline,
        ``refine_iterations`` iterations, on glass too when ``refine_glass``; a box larger
        than ``refine_max_px`` pixels is solved at a lower resolution.
    align_max, align_min, align_gain
        Step 5: search shifts up to ``align_max`` of the width; take one larger than
        ``align_min`` of the width that raises the mean (blurred) rgb edge strength along the
        outline by ``align_gain``.
    print_area : float
        Skin-coloured blobs smaller than this (m^2, at their depth) do not cut regions (step
        1): print and highlights, not the hand. Off (0) by default: at 4e-4 it kept a
        print-covered box whole in one full_a view (IoU 0.47 -> 0.93), but on the synthetic
        recording of seed 5 the hand holding a red cup, found in small pieces, then no longer
        parted the cup from the arm (IoU 0.93-1.0 -> 0.0-0.15).
    hand_reach : int
        Step 4: a skin blob is the hand only when part of it lies more than this many pixels
        (at 640 wide) outside the hull: print on the outline spills over it by the mixed band
        of 1-2 pixels only, the hand reaches out to the palm and forearm. 0: the earlier rule
        (any blob not within the hull is the hand).
    hand_contrast : float
        Step 4: a skin blob that does not reach out is the hand all the same when its mean
        colour (CIELAB a, b; OpenCV's 8-bit scale) is within this of its surroundings inside
        the hull: the rest of the finger (shaded skin) around a piece the skin test found, not
        a container's print. 0: off.
    finger_gap : float
        Step 4: skin pieces closer than this (m, at the object's depth) are one blob for that
        test (the skin test finds a hand in pieces: a fingertip on the outline goes with its
        palm beyond it). Off (0): on dev_a (seed 501) it lowered a box's view from 0.96 to 0.76
        and did not bring back the fingers that ``hand_reach`` lets into the hull.
    work_width : int
        Steps 1-4 run on a working grid about this many pixels wide, whatever the input (a
        1280x720 CCM frame is read at every 2nd pixel: the depth subsampled, never averaged
        across invalid or far pixels, the rgb area-averaged, the camera scaled with it); step 5
        snaps the mask on the full-resolution rgb. The pixel sizes above (kernels, margins) were
        tuned at 640 wide, and a 1280x720 frame costs 4x the time for the same regions. 0: work at
        the input resolution.
    """

    edge_jump: float = 0.008
    edge_floor: float = 0.008
    edge_step: int = 2
    crease_deg: float = 180.0
    crease_step: int = 3
    hull_clean: bool = False
    hull_voxel: float = 0.005
    hull_half_size: float = 0.25
    hull_tolerance: int = 2
    wall_planes: int = 0
    wall_threshold: float = 0.04
    wall_min_span: float = 0.6
    table_clearance: float = 0.012
    min_extent: float = 0.02
    max_extent: float = 0.45
    max_height: float = 0.65
    reach: float = 1.3
    max_skin: float = 0.5
    min_area: float = 2e-4
    link: float = 0.12
    merge_factor: float = 1.5
    use_skin: bool = True
    single_view_wall_planes: int = 6
    min_top: float = 0.035
    split_clearance: float = 0.03
    typical_extent: float = 0.25
    touch: float = 0.012
    convex_outline: bool = True
    print_inside: float = 0.95
    print_margin: int = 2
    behind: float = 0.03
    glass_share: float = 0.35
    max_hull_growth: float = 2.0
    rgb_refine: bool = True
    refine_band: int = 6
    refine_iterations: int = 3
    refine_glass: bool = True
    refine_max_px: int = 40000
    align_max: float = 0.03
    align_min: float = 0.012
    align_gain: float = 1.3
    cross_view_tolerance: float = 0.015
    work_width: int = 640
    print_area: float = 0.0
    hand_reach: int = 3
    finger_gap: float = 0.0
    hand_contrast: float = 8.0


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """(h, w) bool: skin-coloured pixels (hue 8-36 deg, saturation 0.2-0.7, not too dark; pure
    reds such as the CCM red cup, hue < 8 deg, are not skin)."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    return (h >= 4) & (h <= 18) & (s >= 51) & (s <= 180) & (v >= 50)


@dataclass
class _Region:
    view: str
    label: int
    centroid: np.ndarray
    extent: float
    area: int
    score: float


def _hand_sized(skin: np.ndarray, depth: np.ndarray, fx: float, min_area: float,
                smooth: np.ndarray) -> np.ndarray:
    """(h, w) bool: the skin that cuts depth regions: skin blobs (8-connected) except the small
    ones (below ``min_area`` m^2 at their depth) that lie within a smooth surface.

    A hand seen from 1-2 m shows 10-300 cm^2 of skin (fingers, palm, forearm); the skin-coloured
    dots of a print are a few cm^2 each (2-5 cm^2 on the synthetic set of seed 503), and lie
    inside the container's surface: ``smooth`` (valid depth, no depth edge) all around them.
    A small blob on an outline (a print dot at the container's edge, a fingertip) still cuts:
    there it may be all that parts the container from what lies behind.
    """
    import cv2

    if min_area <= 0 or not skin.any():
        return skin
    n, cc, st, _ = cv2.connectedComponentsWithStats(skin.astype(np.uint8), connectivity=8)
    z = np.where(np.isfinite(depth), depth, 0.0).ravel()
    flat = cc.ravel()
    zs = np.bincount(flat, weights=z, minlength=n)
    zn = np.bincount(flat, weights=(z > 0).astype(np.float64), minlength=n)
    zm = np.where(zn > 0, zs / np.maximum(zn, 1), np.inf)  # no depth: keep it as a cut
    area = st[:, cv2.CC_STAT_AREA] * (zm / fx) ** 2
    # Each blob's ring of neighbours (a 3x3 max of the labels: where two blobs are two pixels
    # apart the larger label takes the ring, which only makes both more likely to cut).
    grown = cv2.dilate(cc.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int64)
    ring = (cc == 0) & (grown > 0)
    rl = grown[ring]
    bad = np.bincount(rl, weights=(~smooth[ring]).astype(np.float64), minlength=n)
    tot = np.bincount(rl, minlength=n)
    enclosed = bad <= 0.02 * np.maximum(tot, 1)
    cut = ~((area < min_area) & enclosed)
    cut[0] = False
    return cut[cc]


def _creases(pw: np.ndarray, k: int, deg: float) -> np.ndarray:
    """(h, w) bool: pixels between which the surface normal turns by more than ``deg``."""
    du = np.full_like(pw, np.nan)
    dv = np.full_like(pw, np.nan)
    du[:, k:-k] = pw[:, 2 * k:] - pw[:, : -2 * k]
    dv[k:-k] = pw[2 * k:] - pw[: -2 * k]
    n = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=2, keepdims=True)
    c = np.cos(np.radians(deg))
    out = np.zeros(pw.shape[:2], bool)
    with np.errstate(invalid="ignore"):
        a = np.einsum("ijk,ijk->ij", n[:, 2 * k:], n[:, : -2 * k]) < c
        out[:, k:-k] |= a
        b = np.einsum("ijk,ijk->ij", n[2 * k:], n[: -2 * k]) < c
        out[k:-k] |= b
    return out


def _background_planes(frames: Mapping[str, ViewFrame], cfg: DepthSegmenterConfig,
                       clouds: Mapping[str, ViewCloud] | None = None) -> list[Plane]:
    """Large planes of the static scene (walls, floor, table sides) from a sample of the views."""
    from .clouds import CloudConfig, fit_planes, view_cloud

    pts = []
    for n, fr in frames.items():
        c = clouds.get(n) if clouds else None
        if c is not None and c.frame == "world" and len(c):
            pts.append(c.points[:: max(1, len(c) // 15000)])
            continue
        c = view_cloud(fr, config=CloudConfig(stride=4, edge_margin=0))
        pts.append(c.points)
    P = np.concatenate(pts)
    planes = fit_planes(P, max_tilt_deg=90.0, threshold=cfg.wall_threshold, max_planes=cfg.wall_planes,
                        min_inliers=200, iterations=400)
    big = []
    for pl in planes:
        inl = P[np.abs(pl.height(P)) < cfg.wall_threshold]
        a = np.cross(pl.normal, [1.0, 0, 0] if abs(pl.normal[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(pl.normal, a)
        span = [np.subtract(*np.percentile(inl @ ax, [95, 5])) for ax in (a, b)]
        if min(span) >= cfg.wall_min_span:
            big.append(pl)
    return big


def world_grid(fr: ViewFrame, cloud: ViewCloud | None = None) -> np.ndarray:
    """(h, w, 3) float32: each rgb pixel's depth back-projected to world (NaN without depth).

    With ``cloud`` (that view's :func:`recon.clouds.view_cloud` at stride 1, world frame) its
    points are scattered onto the grid instead of back-projecting again; the pixels it rejected
    (no depth, out of range, depth edges) stay NaN.
    """
    depth = np.asarray(fr.depth, dtype=np.float32)
    h, w = depth.shape
    if (cloud is not None and cloud.frame == "world" and len(cloud)
            and len(cloud) > 0.5 * np.isfinite(depth).sum()):
        pw = np.full((h, w, 3), np.nan, np.float32)
        px = cloud.pixels
        pw[px[:, 1], px[:, 0]] = cloud.points
        return pw
    cam = fr.camera
    xy = camera_rays(cam.intrinsics, 1)
    pc = np.empty((h, w, 3), dtype=np.float32)
    pc[..., 0] = xy[..., 0] * depth
    pc[..., 1] = xy[..., 1] * depth
    pc[..., 2] = depth
    Rw = cam.R.T.astype(np.float32)
    return rotate(pc, Rw, cam.center.astype(np.float32))


def _regions(fr: ViewFrame, plane: Plane, cfg: DepthSegmenterConfig, walls: list[Plane] = (),
             pw: np.ndarray | None = None):
    import cv2

    depth = np.asarray(fr.depth, dtype=np.float32)
    h, w = depth.shape
    if pw is None:
        pw = world_grid(fr)
    nz = plane.normal.astype(np.float32)
    height = pw[..., 0] * nz[0] + pw[..., 1] * nz[1] + pw[..., 2] * nz[2] - np.float32(plane.offset)
    # A grid scattered from a cloud lacks the pixels the cloud rejected: no depth for us either.
    valid = np.isfinite(depth) & np.isfinite(pw[..., 0])
    # The ramps span a given number of sensor pixels: scale the step with the resolution.
    step = max(1, int(round(cfg.edge_step * w / 1280)))
    edges = depth_edges(depth, jump=cfg.edge_jump, floor=cfg.edge_floor, step=step)
    with np.errstate(invalid="ignore"):
        low = height < cfg.table_clearance
    skin = skin_mask(fr.rgb) if cfg.use_skin else np.zeros((h, w), bool)
    for wl in walls:
        with np.errstate(invalid="ignore"):
            low |= np.abs(pw @ wl.normal.astype(np.float32) - np.float32(wl.offset)) < cfg.wall_threshold
    # Skin cuts the hand out; small skin-coloured blobs (print, highlights) would only cut the
    # container into pieces.
    cut = (_hand_sized(skin, depth, fr.camera.K[0, 0], cfg.print_area, valid & ~edges)
           if cfg.use_skin else skin)
    free = valid & ~edges & ~low & ~cut
    n, lab, stats, _ = cv2.connectedComponentsWithStats(free.astype(np.uint8), connectivity=4)
    min_area = max(20, int(cfg.min_area * h * w))
    regions: list[_Region] = []
    too_big = np.zeros(n, bool)

    def consider(i: int, lab: np.ndarray, stats: np.ndarray) -> None:
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < min_area:
            return
        x0, y0, bw, bh = stats[i, :4]
        sub = lab[y0 : y0 + bh, x0 : x0 + bw] == i
        p = pw[y0 : y0 + bh, x0 : x0 + bw][sub]
        if len(p) > 4000:
            p = p[:: len(p) // 4000 + 1]
        lo, hi = np.percentile(p, [5, 95], axis=0)
        extent = float(np.max(hi - lo))
        c = np.median(p, axis=0)
        hc = float(plane.height(c[None])[0])
        if extent > cfg.max_extent:
            if i < len(too_big):
                too_big[i] = True
            return
        if extent < cfg.min_extent:
            return
        if not (0.0 < hc <= cfg.max_height) or np.hypot(c[0], c[1]) > cfg.reach:
            return
        # A flat piece no higher than a few cm is the table itself, where the smooth depth
        # error (~1 cm at 1.5 m) lifts it above the fitted plane.
        if np.percentile(plane.height(p), 95) < cfg.min_top:
            return
        # Skin share of the region with its boundary ring (skin pixels are cut out of it).
        ring = cv2.dilate(sub.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        sk = skin[y0 : y0 + bh, x0 : x0 + bw][ring].mean() if cfg.use_skin else 0.0
        if sk > cfg.max_skin:
            return
        # A region cut by the image border is rarely the held container (the handover happens
        # in the middle of the fixed views), more often the robot or furniture close by.
        border = x0 <= 1 or y0 <= 1 or x0 + bw >= w - 1 or y0 + bh >= h - 1
        # The held container touches the hand: skin on its outline makes it likelier.
        # Containers are hand-sized: a region approaching the torso's size (the extent limit
        # lets the largest boxes through) is discounted.
        size = min(1.0, (cfg.typical_extent / extent) ** 2)
        score = area * size * (0.2 if border else 1.0) * (2.0 if sk >= 0.02 else 1.0)
        regions.append(_Region(fr.view, i, c, extent, area, float(score)))

    for i in range(1, n):
        consider(i, lab, stats)
    if cfg.crease_deg < 180 and too_big.any():
        # Regions too large to be the container may be the container joined to the chest or a
        # wall by a face seen edge-on: split those (only those) at creases and look again.
        big = np.isin(lab, np.flatnonzero(too_big))
        cr = _creases(pw, cfg.crease_step, cfg.crease_deg)
        n2, lab2, stats2, _ = cv2.connectedComponentsWithStats((big & ~cr).astype(np.uint8), connectivity=4)
        lab = np.where(lab2 > 0, lab2 + n, np.where(big, 0, lab)).astype(lab.dtype)
        stats_all = np.concatenate([stats, stats2])
        stats_all[n] = 0
        for j in range(1, n2):
            consider(n + j, lab, stats_all)
        edges = edges | (big & cr)
    if cfg.split_clearance > cfg.table_clearance and too_big.any():
        # An object standing on the table joins it where the smooth depth error lifts the
        # table above the clearance: split the too-large regions (only those) higher up, and
        # let the mask grow back down (``_finish_mask``) afterwards.
        big = np.isin(lab, np.flatnonzero(too_big))
        with np.errstate(invalid="ignore"):
            high = height >= cfg.split_clearance
        n0 = int(lab.max()) + 1
        n2, lab2, stats2, _ = cv2.connectedComponentsWithStats((big & high).astype(np.uint8), connectivity=4)
        lab = np.where(lab2 > 0, lab2 + n0, np.where(big, 0, lab)).astype(lab.dtype)
        stats_all = np.zeros((n0 + n2, stats2.shape[1]), stats2.dtype)
        stats_all[n0:] = stats2
        stats_all[n0] = 0
        too_big = np.zeros(n0 + n2, bool)
        for j in range(1, n2):
            consider(n0 + j, lab, stats_all)
    grow_ok = valid & ~low & ~cut
    return regions, lab, edges, depth, pw, grow_ok


def _finish_mask(lab: np.ndarray, labels: list[int], edges: np.ndarray, depth: np.ndarray,
                 pw: np.ndarray, grow_ok: np.ndarray, *, grow: float = 0.012, steps: int = 3) -> np.ndarray:
    import cv2
    from scipy import ndimage
    from scipy.spatial import cKDTree

    m = np.isin(lab, labels)
    # Grow into neighbouring pixels whose 3D point touches the object's points: surfaces seen
    # at a grazing angle and the mixed pixels along the outline are cut off by the depth-edge
    # test, although they belong to the object.
    ys, xs = np.nonzero(m)
    ref = pw[ys, xs]
    ref = ref[np.isfinite(ref).all(axis=1)]
    if len(ref) < 3:
        return ndimage.binary_fill_holes(m)
    if len(ref) > 20000:
        ref = ref[:: len(ref) // 20000 + 1]
    tree = cKDTree(ref)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(steps):
        ring = cv2.dilate(m.astype(np.uint8), kernel, iterations=2).astype(bool) & ~m & grow_ok
        ry, rx = np.nonzero(ring)
        if len(ry) == 0:
            break
        q = pw[ry, rx]
        fin = np.isfinite(q).all(axis=1)
        ry, rx, q = ry[fin], rx[fin], q[fin]
        if len(ry) == 0:
            break
        d, _ = tree.query(q, distance_upper_bound=grow)
        ok = np.isfinite(d)
        if not ok.any():
            break
        m[ry[ok], rx[ok]] = True
        tree = cKDTree(np.concatenate([tree.data, pw[ry[ok], rx[ok]]]))
    # Pixels without depth on the outline (mixed pixels the sensor dropped) go with the object.
    ring = cv2.dilate(m.astype(np.uint8), kernel).astype(bool) & ~m
    m |= ring & ~np.isfinite(depth)
    m = ndimage.binary_fill_holes(m)
    return m


def _region_points(lab: np.ndarray, pw: np.ndarray, labels: list[int], cap: int = 6000) -> np.ndarray:
    """(n, 3) float: world points of the given labels (subsampled to ``cap``)."""
    p = pw[np.isin(lab, labels)]
    p = p[np.isfinite(p).all(axis=1)]
    return p[:: len(p) // cap + 1] if len(p) > cap else p


def _touching(regs: list[_Region], seed: _Region, lab: np.ndarray, pw: np.ndarray, center: np.ndarray,
              cfg: DepthSegmenterConfig) -> list[int]:
    """Labels of the seed region and of the regions that touch it (transitively) in 3D."""
    from scipy.spatial import cKDTree

    chosen = [seed.label]
    pool = [r for r in regs if r.label != seed.label
            and np.linalg.norm(r.centroid - center) < cfg.link * cfg.merge_factor]
    tree = cKDTree(_region_points(lab, pw, chosen))
    changed = True
    while changed and pool:
        changed = False
        for r in list(pool):
            q = _region_points(lab, pw, [r.label], cap=1500)
            if not len(q):
                pool.remove(r)
                continue
            d, _ = tree.query(q, distance_upper_bound=cfg.touch)
            if np.isfinite(d).mean() >= 0.02 or np.isfinite(d).sum() >= 5:
                chosen.append(r.label)
                pool.remove(r)
                tree = cKDTree(_region_points(lab, pw, chosen))
                changed = True
    return chosen


def _from_other_views(lab, edges, depth, pw, grow_ok, others: list[np.ndarray], center: np.ndarray,
                      cfg: DepthSegmenterConfig) -> np.ndarray | None:
    """This view's object pixels from the other views' object points (or None)."""
    import cv2
    from scipy import ndimage
    from scipy.spatial import cKDTree

    if not others:
        return None
    ref = np.concatenate(others)
    if len(ref) < 20:
        return None
    tree = cKDTree(ref)
    with np.errstate(invalid="ignore"):
        near = grow_ok & (np.linalg.norm(pw - center.astype(np.float32), axis=2) < cfg.max_extent / 2)
    ys, xs = np.nonzero(near)
    if len(ys) == 0:
        return None
    d, _ = tree.query(pw[ys, xs], distance_upper_bound=cfg.cross_view_tolerance)
    m = np.zeros(lab.shape, bool)
    m[ys[np.isfinite(d)], xs[np.isfinite(d)]] = True
    h, w = m.shape
    if m.sum() < max(20, int(cfg.min_area * h * w)):
        return None
    m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
    n, cc, st, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    big = 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA])) if n > 1 else 0
    keep = (st[:, cv2.CC_STAT_AREA] >= 0.2 * st[big, cv2.CC_STAT_AREA])
    keep[0] = False
    m = keep[cc]
    return ndimage.binary_fill_holes(m)


def _align_to_rgb(m: np.ndarray, rgb: np.ndarray, cfg: DepthSegmenterConfig) -> tuple[np.ndarray, tuple[int, int]]:
    """Shift a depth mask onto the rgb outline it belongs to.

    Real CCM depth, registered to rgb by the device, can sit 10-30 px (at 1280 wide) off the
    rgb outline of a held object (the id12 box); the simulated offset is under 3 px. The
    shift (within ``align_max`` of the width) that puts the mask's outline on the strongest
    rgb edges is taken when it beats no shift clearly (``align_gain``), else none.
    """
    import cv2

    h, w = m.shape
    r = int(round(cfg.align_max * w))
    if r < 2:
        return m, (0, 0)
    ring = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)).astype(bool)
    ys, xs = np.nonzero(ring)
    if len(ys) < 20:
        return m, (0, 0)
    # The edge map is needed only within the search range of the outline: filter that crop
    # (with the filters' reach as margin, so the values are those of the whole image).
    sigma = max(1.0, cfg.align_min * w / 3)
    pad = r + int(np.ceil(4 * sigma + 4)) + 6
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    gray = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    gc = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3))
    # Spread the edges over the few pixels the depth outline may be off anyway (the stereo
    # ramps), so that only a larger offset can win over no shift.
    g = np.zeros((h, w), np.float32)
    g[y0:y1, x0:x1] = cv2.GaussianBlur(gc, (0, 0), sigma)
    if len(ys) > 3000:
        ys, xs = ys[:: len(ys) // 3000 + 1], xs[:: len(xs) // 3000 + 1]

    def score(dx: int, dy: int) -> float:
        u, v = xs + dx, ys + dy
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return float(g[v[ok], u[ok]].mean()) if ok.mean() > 0.9 else 0.0

    best, best_s = (0, 0), score(0, 0)
    base = best_s
    step = max(1, r // 8)
    for dy in range(-r, r + 1, step):
        for dx in range(-r, r + 1, step):
            sc = score(dx, dy)
            if sc > best_s:
                best, best_s = (dx, dy), sc
    cx, cy = best
    for dy in range(cy - step, cy + step + 1):
        for dx in range(cx - step, cx + step + 1):
            if abs(dx) <= r and abs(dy) <= r:
                sc = score(dx, dy)
                if sc > best_s:
                    best, best_s = (dx, dy), sc
    if best == (0, 0) or best_s < cfg.align_gain * base or max(abs(best[0]), abs(best[1])) <= cfg.align_min * w:
        return m, (0, 0)
    M = np.float32([[1, 0, best[0]], [0, 1, best[1]]])
    out = cv2.warpAffine(m.astype(np.uint8), M, (w, h), flags=cv2.INTER_NEAREST).astype(bool)
    return out, best


def _rgb_refine(m: np.ndarray, fr: ViewFrame, hand: np.ndarray, cfg: DepthSegmenterConfig) -> np.ndarray:
    """Snap a depth mask to the rgb outline (GrabCut in a box around it).

    Real and simulated depth outlines sit a few pixels off the rgb ones (the stereo window's
    ramps, the depth-to-rgb registration): the mask's core is kept as certain foreground, the
    band of ``refine_band`` pixels either side of its outline is left to the colour models, and
    the hand (skin reaching out of the outline) is certain background.
    """
    import cv2

    h, w = m.shape
    band = max(1, int(round(cfg.refine_band * w / 1280)))
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    fg = cv2.erode(m.astype(np.uint8), k).astype(bool)
    near = cv2.dilate(m.astype(np.uint8), k).astype(bool)
    if fg.sum() < 20:
        return m
    ys, xs = np.nonzero(near)
    pad = 3 * band + 4
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    gc = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
    sub = (slice(y0, y1), slice(x0, x1))
    gc[near[sub]] = cv2.GC_PR_BGD
    gc[m[sub]] = cv2.GC_PR_FGD
    gc[fg[sub]] = cv2.GC_FGD
    gc[hand[sub] & ~fg[sub]] = cv2.GC_BGD
    img = np.ascontiguousarray(fr.rgb[sub][..., ::-1])
    ch, cw = gc.shape
    # GrabCut's cost grows with the box: a large one (a close view at full resolution) is
    # solved at a lower resolution, its certain core and background kept at full.
    f = min(1.0, float(np.sqrt(cfg.refine_max_px / max(1, ch * cw))))
    if f < 1.0:
        size = (max(8, int(round(cw * f))), max(8, int(round(ch * f))))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        gc_s = cv2.resize(gc, size, interpolation=cv2.INTER_NEAREST)
    else:
        gc_s = gc
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut seeds its colour models by k-means from OpenCV's global random state, which every
    # earlier call advances: without a fixed seed a recording's mask would depend on what the
    # process computed before it (a cached re-run and a fresh one would disagree).
    cv2.setRNGSeed(0)
    try:
        cv2.grabCut(img, gc_s, None, bgd, fgd, cfg.refine_iterations, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return m
    res = ((gc_s == cv2.GC_FGD) | (gc_s == cv2.GC_PR_FGD)).astype(np.uint8)
    if f < 1.0:
        res = cv2.resize(res, (cw, ch), interpolation=cv2.INTER_NEAREST)
    res = res.astype(bool)
    out = np.zeros_like(m)
    out[sub] = (res & near[sub] & ~(hand[sub] & ~fg[sub])) | fg[sub]
    # Keep the piece(s) that hold the certain core.
    n, cc = cv2.connectedComponents(out.astype(np.uint8), connectivity=4)
    if n > 2:
        keep = np.zeros(n, bool)
        keep[np.unique(cc[fg & out])] = True
        keep[0] = False
        out = keep[cc]
    return out


def _working_frame(fr: ViewFrame, width: int) -> tuple[ViewFrame, int]:
    """The view on a grid about ``width`` px wide (every ``f``-th pixel) and the factor ``f``.

    The depth is subsampled, not averaged: an average would mix the object with the background
    at every outline (flying points) and spread invalid pixels. The camera matrix is scaled for
    that grid (working pixel ``i`` is full pixel ``f i``; ``Intrinsics.scaled`` centres its
    pixels for an area average instead). The rgb is area-averaged (the skin test on one pixel
    in four would be noisier); its half-pixel offset is far below the snapping done later at
    full resolution.
    """
    import cv2

    h, w = fr.shape
    f = max(1, int(w // width)) if width > 0 else 1
    if f == 1:
        return fr, 1
    hs, ws = h // f, w // f
    intr = fr.camera.intrinsics
    K = np.diag([1.0 / f, 1.0 / f, 1.0]) @ intr.K
    cam = fr.camera.with_intrinsics(Intrinsics(K=K, width=ws, height=hs, dist=intr.dist))
    depth = np.ascontiguousarray(np.asarray(fr.depth, np.float32)[: hs * f : f, : ws * f : f])
    rgb = cv2.resize(np.ascontiguousarray(fr.rgb[: hs * f, : ws * f]), (ws, hs), interpolation=cv2.INTER_AREA)
    return ViewFrame(fr.view, cam, rgb, depth), f


def _working_grid(fw: ViewFrame, f: int, cloud: ViewCloud | None) -> np.ndarray | None:
    """(hs, ws, 3) world points of the working grid scattered from a view's cloud, or None when
    the cloud does not cover it (another stride, camera frame): then it is back-projected."""
    if cloud is None or cloud.frame != "world" or not len(cloud):
        return None
    hs, ws = fw.shape
    px = cloud.pixels
    on = (px[:, 0] % f == 0) & (px[:, 1] % f == 0)
    u, v = px[on, 0] // f, px[on, 1] // f
    inb = (u < ws) & (v < hs)
    if inb.sum() <= 0.5 * np.isfinite(fw.depth).sum():
        return None
    pw = np.full((hs, ws, 3), np.nan, np.float32)
    pw[v[inb], u[inb]] = cloud.points[on][inb]
    return pw


def _to_full(m: np.ndarray, f: int, shape: tuple[int, int], *, smooth: bool = True) -> np.ndarray:
    """A working-grid mask at full resolution (working pixel ``i`` is full pixel ``f i``)."""
    import cv2

    if f == 1:
        return m
    h, w = shape
    M = np.float32([[f, 0, 0], [0, f, 0]])
    flags = cv2.INTER_LINEAR if smooth else cv2.INTER_NEAREST
    up = cv2.warpAffine(m.astype(np.float32 if smooth else np.uint8), M, (w, h), flags=flags,
                        borderMode=cv2.BORDER_REPLICATE)
    return up >= 0.5 if smooth else up.astype(bool)


def _outline(m: np.ndarray, fr: ViewFrame, depth: np.ndarray, pw: np.ndarray,
             cfg: DepthSegmenterConfig, *, snap: bool = True) -> tuple:
    """The object's outline from its depth region: the region's convex hull, less the hand.

    Container outlines are nearly convex in the image (boxes, cups, glasses), and what the
    depth region misses inside its hull is (a) texture the skin test took for the hand, (b)
    mixed or dropped pixels at creases and rims, (c) for glass, the pixels where the depth
    passed through to the background or was lost. The hull is kept less: the skin blobs that
    reach out of it (the hand: fingers on the container join the palm and the arm outside the
    outline, whereas skin-coloured print lies within it), and, on an opaque container, the
    pixels whose depth lies well behind the object's (the background seen through a handle).
    A region is taken for glass when most of its hull has no depth or depth behind it.

    Returns ``(mask, note, depth_mask)`` (:func:`_snap_to_rgb`); with ``snap=False`` (the
    caller snaps at another resolution) ``(mask, hand, glass)`` before step 5, with
    ``hand=None`` when the region is too small or without depth to shape (not to be snapped).
    """
    import cv2

    if not cfg.convex_outline or m.sum() < 20:
        return (m, "", None) if snap else (m, None, False)
    pts = cv2.findNonZero(m.astype(np.uint8))
    hull = np.zeros(m.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(pts), 1)
    hull = hull.astype(bool)
    skin = skin_mask(fr.rgb) if cfg.use_skin else np.zeros(m.shape, bool)
    blobs = skin
    if cfg.hand_reach > 0 and cfg.finger_gap > 0 and skin.any():
        # The skin test finds a hand in pieces (shaded fingers, the gaps between them): join
        # pieces closer than ``finger_gap`` at the object's depth, so that a fingertip on the
        # outline counts with the palm it belongs to, beyond the outline.
        zm = np.nanmedian(depth[m]) if np.isfinite(depth[m]).any() else np.nan
        g = int(round(cfg.finger_gap * fr.camera.K[0, 0] / zm)) if np.isfinite(zm) and zm > 0 else 0
        g = min(max(g, 1), 15)
        blobs = cv2.morphologyEx(skin.astype(np.uint8), cv2.MORPH_CLOSE,
                                 cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1, 2 * g + 1))).astype(bool)
    n, cc, st, _ = cv2.connectedComponentsWithStats(blobs.astype(np.uint8), connectivity=8)
    hand = np.zeros(m.shape, bool)
    if n > 1:
        # Print lies within the outline; the fingers reach its edge (and the palm beyond).
        k = 2 * cfg.print_margin + 1
        core = cv2.erode(hull.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        inside = np.bincount(cc[core], minlength=n)
        frac = inside / np.maximum(st[:, cv2.CC_STAT_AREA], 1)
        is_hand = frac < cfg.print_inside
        if cfg.hand_reach > 0:
            r = max(1, int(round(cfg.hand_reach * m.shape[1] / 640)))
            near = cv2.dilate(hull.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
            out_far = np.bincount(cc[~near], minlength=n)
            reaches = out_far >= np.maximum(3, 0.05 * st[:, cv2.CC_STAT_AREA])
            # A blob that does not reach out is still the hand when it differs little in colour
            # from what surrounds it inside the outline: the skin test finds fingers in pieces,
            # and the rest of each finger (shaded skin) is around the piece. Print differs from
            # the container around it.
            if cfg.hand_contrast > 0:
                labc = cv2.cvtColor(np.ascontiguousarray(fr.rgb), cv2.COLOR_RGB2LAB).astype(np.float64)
                grown = cv2.dilate(cc.astype(np.float32), np.ones((5, 5), np.uint8)).astype(np.int64)
                ring = (cc == 0) & (grown > 0) & hull
                flat = cc.ravel()
                area = np.maximum(st[:, cv2.CC_STAT_AREA], 1)
                nr = np.maximum(np.bincount(grown[ring], minlength=n), 1)
                d2 = np.zeros(n)
                for ch in (1, 2):
                    mb = np.bincount(flat, weights=labc[..., ch].ravel(), minlength=n) / area
                    mr = np.bincount(grown[ring], weights=labc[..., ch][ring], minlength=n) / nr
                    d2 += (mb - mr) ** 2
                alike = (np.sqrt(d2) < cfg.hand_contrast) & (np.bincount(grown[ring], minlength=n) >= 3)
                reaches |= alike
            is_hand &= reaches
        is_hand[0] = False
        hand = is_hand[cc] & skin
    zin = depth[m & np.isfinite(depth)]
    if len(zin) < 10:
        return (m, "", None) if snap else (m, None, False)
    zref = np.percentile(zin, 90)
    with np.errstate(invalid="ignore"):
        behind = np.isfinite(depth) & (depth > zref + cfg.behind)
    see_through = float(((behind | ~np.isfinite(depth)) & hull).sum()) / max(1, int(hull.sum()))
    glass = see_through >= cfg.glass_share
    out = hull & ~hand
    if not glass:
        out &= ~behind
    # Keep the hull only where it adds a fringe, not a second object: a hull that more than
    # doubles the region means the region is two pieces far apart.
    if out.sum() > cfg.max_hull_growth * m.sum():
        out = m & ~hand
    if not snap:
        return out, hand, glass
    return _snap_to_rgb(out, fr, hand, glass, cfg)


def _snap_to_rgb(out: np.ndarray, fr: ViewFrame, hand: np.ndarray, glass: bool,
                 cfg: DepthSegmenterConfig) -> tuple[np.ndarray, str, np.ndarray | None]:
    """Step 5: shift the outline onto the rgb edges when that clearly helps, then GrabCut."""
    shift = (0, 0)
    on_depth = out
    if cfg.align_max > 0 and not glass:
        out, shift = _align_to_rgb(out, fr.rgb, cfg)
        if shift != (0, 0):
            out &= ~hand
    if cfg.rgb_refine and (cfg.refine_glass or not glass):
        out = _rgb_refine(out, fr, hand, cfg)
    if shift != (0, 0):
        return out, f"shifted by {shift[0]:+d}, {shift[1]:+d} px onto the rgb outline", on_depth
    return out, ("glass-like: the outline is the hull of the rims and holes" if glass else ""), None


def segment_depth(
    frames: Mapping[str, ViewFrame],
    plane: Plane,
    *,
    config: DepthSegmenterConfig = DepthSegmenterConfig(),
    clouds: Mapping[str, ViewCloud] | None = None,
    world_points: Mapping[str, np.ndarray] | None = None,
    transparent: TransparentConfig | None = TransparentConfig(),
) -> dict[str, MaskResult]:
    """The held container from registered depth, the table plane and skin colour.

    Parameters
    ----------
    frames : mapping view -> ViewFrame
        Views without extrinsics or without depth get a failed result with the reason.
    plane : Plane
        The table plane (:func:`recon.clouds.fit_table_plane`).
    config : DepthSegmenterConfig
    clouds : mapping view -> ViewCloud or None
        The views' clouds the caller already has (world frame): used for the wall planes, and,
        when made at stride 1 or 2, scattered into the dense world points instead of
        back-projecting the depth again.
    world_points : mapping view -> (h, w, 3) float or None
        Dense world points per view (:func:`world_grid`), NaN without depth; take precedence.
    transparent : recon.transparent.TransparentConfig or None
        The see-through stage run on these results (:func:`recon.transparent.apply_transparent`:
        a patch of non-shadow depth holes all posed views agree on replaces the masks of a glass);
        None skips it.

    Returns
    -------
    dict view -> MaskResult
    """
    out = _segment_opaque(frames, plane, config=config, clouds=clouds, world_points=world_points)
    if transparent is None or not transparent.enabled:
        return out
    return apply_transparent(frames, plane, out, config=transparent)


def _segment_opaque(
    frames: Mapping[str, ViewFrame],
    plane: Plane,
    *,
    config: DepthSegmenterConfig,
    clouds: Mapping[str, ViewCloud] | None,
    world_points: Mapping[str, np.ndarray] | None,
) -> dict[str, MaskResult]:
    """Steps 1-5 of the module's ``depth`` segmenter; the arguments are :func:`segment_depth`'s."""
    out: dict[str, MaskResult] = {}
    per_view: dict[str, tuple] = {}
    for name, fr in frames.items():
        if fr.camera is None:
            out[name] = _failed(name, "view has no extrinsics (register it first)")
            continue
        if fr.depth is None:
            out[name] = _failed(name, "view has no depth")
            continue
        if not np.isfinite(fr.depth).any():
            out[name] = _failed(name, "depth is all invalid")
            continue
        per_view[name] = None
    posed = {n: frames[n] for n in per_view}
    # Several views rule out a piece of wall by their agreement; a single view cannot, so it
    # removes the large planes instead (they cost ~1 s and, on synthetic sets, slice through
    # containers held near a wall).
    n_walls = config.wall_planes if len(posed) > 1 else max(config.wall_planes, config.single_view_wall_planes)
    walls = (_background_planes(posed, dataclasses.replace(config, wall_planes=n_walls), clouds)
             if posed and n_walls > 0 else [])
    # Steps 1-4 on the working grid (``work_width``), step 5 on the full-resolution rgb.
    work: dict[str, tuple[ViewFrame, int]] = {}
    for name in posed:
        fw, f = _working_frame(frames[name], config.work_width)
        work[name] = (fw, f)
        grid = None
        if world_points is not None and world_points.get(name) is not None:
            hs, ws = fw.shape
            grid = np.asarray(world_points[name], np.float32)[: hs * f : f, : ws * f : f]
        elif clouds is not None and clouds.get(name) is not None:
            grid = world_grid(fw, clouds[name]) if f == 1 else _working_grid(fw, f, clouds[name])
        per_view[name] = _regions(fw, plane, config, walls, grid)

    def outline(name: str, m: np.ndarray, depth: np.ndarray, pw: np.ndarray) -> tuple:
        fw, f = work[name]
        if f == 1:
            return _outline(m, frames[name], depth, pw, config)
        m, hand, glass = _outline(m, fw, depth, pw, config, snap=False)
        full = frames[name].shape
        if hand is None:
            return _to_full(m, f, full), "", None
        return _snap_to_rgb(_to_full(m, f, full), frames[name], _to_full(hand, f, full, smooth=False),
                            glass, config)

    cands = [r for regs, *_ in per_view.values() for r in regs]
    if not cands:
        for name in per_view:
            out[name] = _failed(name, "no object-sized region above the table in any view "
                                      "(a transparent container lets the depth through)")
        return out
    C = np.array([r.centroid for r in cands])
    views = np.array([r.view for r in cands])
    dist = np.linalg.norm(C[:, None] - C[None], axis=2)
    best, best_key = 0, (-1, -1.0)
    for i, r in enumerate(cands):
        near = dist[i] < config.link
        support = len(set(views[near]) - {r.view})
        key = (support, float(sum(cands[j].score for j in np.flatnonzero(near))))
        if key > best_key:
            best, best_key = i, key
    sel = dist[best] < config.link
    center = np.mean(C[sel], axis=0)
    # Per view, the agreed object's own region (the one of the winning cluster nearest the
    # centre), then the pieces that touch it in 3D (a container cut by a label, a handle or the
    # fingers). Pieces that are merely near (the forearm, 5-15 cm away beyond the hand that the
    # skin test cut out) stay out.
    primary: dict[str, list[_Region]] = {}
    for i in np.flatnonzero(sel):
        r = cands[i]
        cur = primary.get(r.view)
        # The view's largest piece of the cluster (score: area, border, skin contact): a small
        # piece near the centre is more often the hand's cuff or a finger than the container.
        if cur is None or r.score > cur[0].score:
            primary[r.view] = [r]
    ref_pts = {}
    for name, regs_etc in per_view.items():
        if name in primary:
            lab, pw = regs_etc[1], regs_etc[4]
            ref_pts[name] = _region_points(lab, pw, [primary[name][0].label])
    for name, (regs, lab, edges, depth, pw, grow_ok) in per_view.items():
        if name in primary:
            m = _finish_mask(lab, _touching(regs, primary[name][0], lab, pw, center, config),
                             edges, depth, pw, grow_ok)
            m, why, dm = outline(name, m, depth, pw)
            out[name] = MaskResult(name, "rgb", m, "ok", reason=why, score=float(best_key[0]), depth_mask=dm)
            continue
        # No region of this view joined the agreed object (it merged with the torso or a
        # wall, or fell apart): take this view's pixels whose points lie on the surfaces the
        # other views found, within the calibration's error.
        others = [p for n, p in ref_pts.items() if n != name]
        m = _from_other_views(lab, edges, depth, pw, grow_ok, others, center, config)
        if m is None:
            out[name] = _failed(name, "no region near the object the other views agree on "
                                      f"(at {np.round(center, 3).tolist()} m)")
            continue
        m, why, dm = outline(name, m, depth, pw)
        out[name] = MaskResult(name, "rgb", m, "ok", reason="from the other views' points" + (f"; {why}" if why else ""),
                               score=float(best_key[0]), depth_mask=dm)
    ok = {n: r.mask for n, r in out.items() if r.status == "ok"}
    if config.hull_clean and len(ok) >= 3:
        # What one view took along (the forearm, a piece of the chest) the others rule out:
        # keep of each mask only what the visual hull of all masks re-projects onto, with a
        # few pixels of slack for calibration error.
        import cv2

        cams = {n: frames[n].camera for n in ok}
        half = config.hull_half_size
        try:
            hull = visual_hull(ok, cams, voxel=config.hull_voxel, bounds=(center - half, center + half),
                               tolerance=config.hull_tolerance)
        except ValueError:
            hull = None
        if hull is not None and len(hull.centers):
            k = 2 * config.hull_tolerance + 1
            for n in ok:
                keep = cv2.dilate(hull.cleaned[n].astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
                cleaned = ok[n] & keep
                if cleaned.sum() >= 0.3 * ok[n].sum():
                    out[n] = MaskResult(n, "rgb", cleaned, "ok", reason="cleaned by the visual hull of "
                                        f"{len(ok)} views (kept {cleaned.sum() / max(1, ok[n].sum()):.0%})",
                                        score=out[n].score)
    return out


# ---------------------------------------------------------------------------------------------
# maskrcnn


class MaskRCNNWeightsError(FileNotFoundError):
    """No Mask R-CNN weights: nothing can be downloaded here, so they must be on disk."""


def _maskrcnn_model(weights: str | Path | None | Literal["random"]):
    import torch
    import torchvision

    model = torchvision.models.detection.maskrcnn_resnet50_fpn(weights=None, weights_backbone=None,
                                                               num_classes=91)
    if weights == "random":
        return model.eval()
    if weights is None:
        try:
            from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

            fname = Path(MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url).name
        except Exception:  # pragma: no cover - depends on the torchvision version
            fname = "maskrcnn_resnet50_fpn_coco-bf2d0c1e.pth"
        path = Path(torch.hub.get_dir()) / "checkpoints" / fname
        if not path.is_file():
            raise MaskRCNNWeightsError(
                f"Mask R-CNN COCO weights not found at {path} (torchvision's cache) and no weights "
                "file given; nothing can be downloaded here: copy the file there or name it "
                "(--maskrcnn-weights FILE)"
            )
    else:
        path = Path(weights)
        if not path.is_file():
            raise MaskRCNNWeightsError(f"Mask R-CNN weights file not found: {path}")
    # weights_only: a weights file must not be able to run code when loaded.
    state = torch.load(path, map_location="cpu", weights_only=True)
    model.load_state_dict(state)
    return model.eval()


def segment_maskrcnn(
    frames: Mapping[str, ViewFrame],
    *,
    weights: str | Path | None | Literal["random"] = None,
    min_score: float = 0.5,
    classes: Mapping[int, str] = COCO_CONTAINER_CLASSES,
) -> dict[str, MaskResult]:
    """torchvision's Mask R-CNN (COCO), the best detection of a container class per view.

    Parameters
    ----------
    weights : path, None or "random"
        A state-dict file; ``None``: torchvision's cache; ``"random"``: random initialisation
        (only to exercise the code path).
    min_score : float
    classes : mapping COCO id -> name

    Raises
    ------
    MaskRCNNWeightsError
        When no weights file can be found.
    """
    import torch

    model = _maskrcnn_model(weights)
    out = {}
    for name, fr in frames.items():
        img = torch.from_numpy(np.ascontiguousarray(fr.rgb)).permute(2, 0, 1).float() / 255.0
        with torch.no_grad():
            det = model([img])[0]
        labels = det["labels"].numpy()
        scores = det["scores"].numpy()
        ok = np.isin(labels, list(classes)) & (scores >= min_score)
        if not ok.any():
            out[name] = _failed(name, f"no {'/'.join(classes.values())} detection with score >= {min_score}")
            continue
        i = int(np.flatnonzero(ok)[np.argmax(scores[ok])])
        m = det["masks"][i, 0].numpy() > 0.5
        out[name] = MaskResult(name, "rgb", m, "ok", reason=f"class {classes[int(labels[i])]}",
                               score=float(scores[i]))
    return out


# ---------------------------------------------------------------------------------------------
# one interface


def segment_container(
    frames: Mapping[str, ViewFrame],
    *,
    method: MaskMethod = "depth",
    plane: Plane | None = None,
    given: Mapping[str, np.ndarray | None] | None = None,
    depth_config: DepthSegmenterConfig = DepthSegmenterConfig(),
    maskrcnn_weights: str | Path | None = None,
    clouds: Mapping[str, ViewCloud] | None = None,
    world_points: Mapping[str, np.ndarray] | None = None,
) -> dict[str, MaskResult]:
    """Container masks of every view by the named method.

    Parameters
    ----------
    frames : mapping view -> ViewFrame
    method : {"given", "depth", "maskrcnn"}
    plane : Plane or None
        The table plane (needed by ``depth``; without it every view fails with the reason).
    given : mapping view -> array, for ``given``.
    depth_config : DepthSegmenterConfig
    maskrcnn_weights : path or None
    clouds, world_points : mappings or None
        For ``depth``: what the caller has already back-projected (see :func:`segment_depth`).

    Returns
    -------
    dict view -> MaskResult
        One entry per view of ``frames``.
    """
    if method == "given":
        return segment_given(frames, given or {})
    if method == "depth":
        if plane is None:
            return {n: _failed(n, "no table plane: the depth segmenter needs one") for n in frames}
        return segment_depth(frames, plane, config=depth_config, clouds=clouds, world_points=world_points)
    if method == "maskrcnn":
        return segment_maskrcnn(frames, weights=maskrcnn_weights)
    raise ValueError(f"unknown mask method {method!r} (choose from {METHODS})")


# ---------------------------------------------------------------------------------------------
# visual hull and container points


@dataclass(frozen=True)
class HullResult:
    """A voxel visual hull of the posed views' masks and each mask's agreement with it.

    Attributes
    ----------
    centers : (n, 3) float
        Occupied voxel centres, world, m.
    voxel : float
    agreement : dict view -> float
        IoU of each view's mask with the hull's re-projection.
    inconsistent : tuple[str, ...]
        Views whose mask disagrees (agreement below the threshold).
    cleaned : dict view -> (h, w) bool
        The hull's re-projection into each view: a cleaned mask.
    """

    centers: np.ndarray
    voxel: float
    agreement: dict[str, float] = field(default_factory=dict)
    inconsistent: tuple[str, ...] = ()
    cleaned: dict[str, np.ndarray] = field(default_factory=dict)


def _project_voxels(cam: Camera, centers: np.ndarray, voxel: float, shape: tuple[int, int]) -> np.ndarray:
    import cv2

    uv, z = cam.project(centers)
    h, w = shape
    m = np.zeros((h, w), np.uint8)
    ok = (z > 0) & np.isfinite(uv).all(axis=1)
    if not ok.any():
        return m.astype(bool)
    r = np.maximum(1, np.ceil(0.6 * voxel * cam.K[0, 0] / z[ok])).astype(int)
    ui = np.rint(uv[ok, 0]).astype(int)
    vi = np.rint(uv[ok, 1]).astype(int)
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    m[vi[inside], ui[inside]] = 1
    k = int(np.median(r)) * 2 + 1
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((k, k), np.uint8))
    return m.astype(bool)


def visual_hull(
    masks: Mapping[str, np.ndarray],
    cameras: Mapping[str, Camera],
    *,
    voxel: float = 0.005,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    min_agreement: float = 0.6,
    tolerance: int = 0,
) -> HullResult:
    """Carve the masks of posed views into a voxel hull and check each mask against it.

    A voxel stays when every view that sees it projects it inside its mask (views that do not
    see it do not vote). A mask whose IoU with the hull's re-projection is below
    ``min_agreement`` is flagged: it contains something the other views rule out, or misses
    what they agree on.

    Parameters
    ----------
    masks : mapping view -> (h, w) bool
    cameras : mapping view -> Camera (rgb imager)
    voxel : float
        Hull resolution, m.
    bounds : ((3,), (3,)) or None
        World box to carve; default: the intersection of the masks' viewing cones, sampled
        coarsely first.
    min_agreement : float
    tolerance : int
        Dilate masks by this many pixels before carving (absorbs calibration error).
    """
    import cv2

    names = [n for n in masks if n in cameras]
    if len(names) < 2:
        raise ValueError("a visual hull needs masks of at least two posed views")
    mk = {}
    for n in names:
        m = np.asarray(masks[n], bool)
        if tolerance > 0:
            m = cv2.dilate(m.astype(np.uint8), np.ones((2 * tolerance + 1,) * 2, np.uint8)).astype(bool)
        mk[n] = m

    def carve(centers: np.ndarray) -> np.ndarray:
        keep = np.ones(len(centers), bool)
        for n in names:
            cam = cameras[n]
            uv, z = cam.project(centers)
            h, w = mk[n].shape
            with np.errstate(invalid="ignore"):
                ui = np.rint(uv[:, 0])
                vi = np.rint(uv[:, 1])
                seen = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            inside = np.zeros(len(centers), bool)
            inside[seen] = mk[n][vi[seen].astype(int), ui[seen].astype(int)]
            keep &= inside | ~seen
        return keep

    if bounds is None:
        lo, hi = np.array([-1.5, -1.5, -0.5]), np.array([1.5, 1.5, 1.5])
        coarse = 0.04
        g = np.stack(np.meshgrid(*[np.arange(lo[i], hi[i], coarse) for i in range(3)], indexing="ij"), -1).reshape(-1, 3)
        # The coarse pass must not lose thin objects: carve with masks dilated by the coarse
        # voxel's footprint instead, i.e. keep a voxel when any of its corners survives.
        keep = np.zeros(len(g), bool)
        for off in np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).T.reshape(-1, 3):
            keep |= carve(g + off * coarse)
        keep &= np.array([True])
        seen_by_all = np.ones(len(g), bool)
        for n in names:
            uv, z = cameras[n].project(g)
            seen_by_all &= (z > 0) & cameras[n].in_image(uv)
        keep &= seen_by_all
        if not keep.any():
            return HullResult(np.zeros((0, 3)), voxel, {n: 0.0 for n in names}, tuple(names), {})
        lo = g[keep].min(axis=0) - coarse
        hi = g[keep].max(axis=0) + coarse
    else:
        lo, hi = (np.asarray(b, float) for b in bounds)
    axes = [np.arange(lo[i], hi[i] + voxel / 2, voxel) for i in range(3)]
    if np.prod([len(a) for a in axes]) > 3e7:
        raise ValueError(f"hull box {lo}..{hi} too large for voxel {voxel} m")
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    centers = g[carve(g)]
    agreement, cleaned = {}, {}
    for n in names:
        proj = _project_voxels(cameras[n], centers, voxel, mk[n].shape)
        cleaned[n] = proj
        agreement[n] = mask_iou(proj, np.asarray(masks[n], bool))
    bad = tuple(n for n in names if agreement[n] < min_agreement)
    return HullResult(centers, voxel, agreement, bad, cleaned)


def container_points(
    clouds: Mapping[str, ViewCloud],
    masks: Mapping[str, MaskResult | np.ndarray],
    *,
    erode: int = 2,
    drop_skin: bool = True,
    voxel: float = 0.0,
    outliers: bool = True,
    frames: Mapping[str, ViewFrame] | None = None,
    min_confidence: float = 0.0,
    carve_tolerance: float = 0.015,
    carve_dilate: int = 2,
    align: bool = True,
    align_sigma: tuple[float, float] = (0.003, 0.005),
    align_min_density: float = 0.5,
    smooth: float = 0.0,
) -> ContainerPoints:
    """The points of each view's cloud whose pixel lies inside that view's container mask.

    Parameters
    ----------
    clouds : mapping view -> ViewCloud (world frame, with ``pixels``)
        The per-view clouds the caller already has (:func:`recon.clouds.view_cloud`): nothing
        is back-projected here.
    masks : mapping view -> MaskResult or (h, w) bool
    erode : int
        Erode masks by this many pixels first: boundary pixels mix container and background.
    drop_skin : bool
        Drop skin-coloured points (the hand on the container).
    voxel : float
        Voxel down-sampling (m); 0 keeps every point.
    outliers : bool
        Statistical outlier removal (Open3D, 20 neighbours, 2 sigma).
    frames : mapping view -> ViewFrame or None
        With the posed views' frames, each point is checked against the other views (space
        carving with their depth): a point that another view sees outside its (dilated) mask,
        with that view's depth there not in front of the point (so nothing hides it), is
        dropped: the hand and forearm a mask took along, the background seen through glass,
        mixed pixels that float off the outline.
    min_confidence : float
        Drop points whose cloud confidence is below this (near depth edges, dark or saturated
        IR, far range; see :class:`recon.clouds.CloudConfig`).
    carve_tolerance : float
        Another view's depth may lie this far (m) in front of a point before it counts as
        hiding it (depth noise and calibration error).
    carve_dilate : int
        Masks are dilated by this many pixels for the check (calibration error).
    align : bool
        Translate each view's points so that the views agree where they see the same surface
        (:func:`recon.pointfusion.align_views`): takes off the part of each view's calibration
        error, depth scale error and smooth depth error that is common to its container
        points; the mean of the views' errors stays. On the synthetic dev sets it brings the
        opaque containers' points 0.3-1.7 mm nearer the true surface; the point estimators'
        capacity scores move by -0.03 to +0.05 (README, "Container points").
    align_sigma : (float, float)
        Each view's expected error (m) at range z: ``hypot(a, b z^2)`` (calibration, depth).
    align_min_density : float
        Only views whose points cover at least this share of their eroded mask's pixels take
        part (a transparent container's depth is lost in patches: with the `_gt` masks of sets
        502 / 511 its views cover 0.32-0.34 in the median, 0.55 at the 95th percentile; an
        opaque one's 0.71-0.74).
    smooth : float
        Radius (m) of a local plane projection of the fused points
        (:func:`recon.pointfusion.project_to_surface`; 0: none): averages the views' noise
        along the surface normal only, so the outline does not shrink.
    """
    import cv2

    names = [n for n in clouds if n in masks]
    mk: dict[str, np.ndarray] = {}
    for n in names:
        m = masks[n]
        if isinstance(m, MaskResult):
            if m.status != "ok" or m.mask is None:
                continue
            m = m.mask if m.depth_mask is None else m.depth_mask
        mk[n] = np.asarray(m, bool)
    carve = {}
    if frames is not None and carve_tolerance > 0:
        for n, m in mk.items():
            fr = frames.get(n)
            if fr is None or fr.camera is None or fr.depth is None:
                continue
            k = 2 * carve_dilate + 1
            carve[n] = (fr.camera, cv2.dilate(m.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool),
                        np.asarray(fr.depth, np.float32))
    pts, nrm, vid, conf = [], [], [], []
    density = np.zeros(len(names))
    for i, n in enumerate(names):
        if n not in mk:
            continue
        m = mk[n]
        if erode > 0:
            m = cv2.erode(m.astype(np.uint8), np.ones((2 * erode + 1,) * 2, np.uint8)).astype(bool)
        c = clouds[n]
        if c.frame != "world" or len(c) == 0:
            continue
        px = c.pixels
        inb = (px[:, 1] < m.shape[0]) & (px[:, 0] < m.shape[1])
        keep = np.zeros(len(c), bool)
        keep[inb] = m[px[inb, 1], px[inb, 0]]
        if min_confidence > 0:
            keep &= c.confidence >= min_confidence
        if drop_skin and keep.any():
            col = c.colors[keep][None]
            keep[np.flatnonzero(keep)[skin_mask(col)[0]]] = False
        idx = np.flatnonzero(keep)
        for o, (cam, dm, dep) in carve.items():
            if o == n or not len(idx):
                continue
            uv, z = cam.project(c.points[idx])
            h, w = dm.shape
            with np.errstate(invalid="ignore"):
                ui = np.rint(uv[:, 0])
                vi = np.rint(uv[:, 1])
                seen = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            ui = np.where(seen, ui, 0).astype(np.int64)
            vi = np.where(seen, vi, 0).astype(np.int64)
            other = dep[vi, ui]
            with np.errstate(invalid="ignore"):
                exposed = seen & np.isfinite(other) & (other >= z - carve_tolerance)
            bad = exposed & ~dm[vi, ui]
            idx = idx[~bad]
        keep = np.zeros(len(c), bool)
        keep[idx] = True
        pts.append(c.points[keep])
        nrm.append(c.normals[keep] if c.normals is not None else np.zeros((keep.sum(), 3)))
        vid.append(np.full(int(keep.sum()), i))
        conf.append(c.confidence[keep])
        if align:
            # The cloud's pixel step, to count the mask's pixels on the same grid.
            st = int(np.gcd.reduce(np.r_[px[:500, 0], px[:500, 1]])) if len(px) else 1
            density[i] = keep.sum() / max(1, int(m[:: max(st, 1), :: max(st, 1)].sum()))
    if not pts:
        return ContainerPoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int), np.zeros(0), tuple(names))
    P, N, V, Cf = (np.concatenate(a) for a in (pts, nrm, vid, conf))
    from .pointfusion import align_views, project_to_surface, remove_outliers, voxel_downsample

    if align and len(P):
        # Each view's expected error at the points: the calibration's (a few mm) and the
        # depth's, which grows with the range (scale error with z, the smooth disparity error
        # with z^2), so where the views disagree the truth is taken nearer the nearer views.
        rng = np.ones(len(names))
        for i, n in enumerate(names):
            sel = V == i
            if sel.any():
                rng[i] = float(np.median(np.linalg.norm(P[sel] - clouds[n].origin, axis=1)))
        sigma = np.hypot(align_sigma[0], align_sigma[1] * rng ** 2)
        # A view whose depth covers little of its mask sees glass: rims and the background
        # through it, which would be matched to the other views' rims. It stays where it is.
        dense = density[V] >= align_min_density
        if dense.any():
            sub = align_views(P[dense], V[dense], view_sigma=sigma)
            P = P.copy()
            P[dense] = sub.apply(P[dense], V[dense])
    if voxel > 0 and len(P):
        P, N, V, Cf = voxel_downsample(P, voxel, normals=N, view=V, confidence=Cf)
    if outliers and len(P) > 30:
        keep = remove_outliers(P, method="statistical")
        P, N, V, Cf = P[keep], N[keep], V[keep], Cf[keep]
    if smooth > 0 and len(P):
        P = project_to_surface(P, radius=smooth, weights=Cf)
    return ContainerPoints(P, N, V.astype(int), Cf, tuple(names))
