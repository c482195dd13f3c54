"""Container capacity from geometry: every estimator, and ``auto``, over the frames of a recording.

Conventions
-----------
- Input is arrays only (no recording, no file): a :class:`CapacityObservation` holds, per
  frame, the rgb cameras of the views with extrinsics, the container masks, and optionally the
  container points (world m), their normals and the table plane (unit normal ``n`` and offset
  ``d`` with ``n . x = d`` on the table) found from the data.
- Volumes in cubic metres, lengths in metres. An estimate that could not be made has
  ``capacity = -1.0`` (and -1 dimensions), ``status="failed"`` and a reason; no estimator falls
  back to a prior or a training mean.
- What "capacity" means follows the CCM annotation: for cups and glasses it is the inner cavity
  (the outer shape less the wall and the bottom, a stemmed glass's bowl only); for boxes the
  annotation gives the **outer** volume ``w x d x h``, so ``box_capacity="outer"`` (the default)
  reports that. ``box_capacity="cavity"`` gives the inner cuboid instead (what the synthetic
  generator's ground truth holds).
- Walls cannot be seen; they come from :data:`DEFAULT_WALLS` per kind (overridable).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from calib.camera import Camera

from .fit_points import PointFit, fit_box_points, fit_revolution_points, fit_round_points
from .fit_points import section_test
from .fit_silhouettes import (MaskField, SilhouetteFit, fit_silhouettes, initial_guess, revolution_from_fit,
                              silhouette_iou)
from .lode import lode
from .primitives import Box, Primitive, Revolution

__all__ = [
    "FrameObservation",
    "CapacityObservation",
    "CapacityEstimate",
    "ESTIMATORS",
    "DEFAULT_WALLS",
    "PLAUSIBLE_CAPACITY",
    "estimate_capacity",
    "primitive_capacity",
]

ESTIMATORS = (
    "lode",
    "lode_slices",
    "cylinder_points",
    "frustum_points",
    "box_points",
    "revolution_points",
    "cylinder_silhouettes",
    "frustum_silhouettes",
    "box_silhouettes",
    "revolution_silhouettes",
    "auto",
)
"""Names accepted by :func:`estimate_capacity`."""

ContainerKind = Literal["cup", "glass", "stemmed", "box", "round"]

DEFAULT_WALLS: Mapping[str, tuple[float, float]] = {
    "cup": (0.0015, 0.006),
    "glass": (0.0028, 0.012),
    "stemmed": (0.0018, 0.005),
    "round": (0.0015, 0.006),
    "box": (0.0005, 0.0005),
}
"""(wall, bottom) thickness in metres per kind. ``round`` is a cup-or-glass whose kind is not
known (taken as a cup: thin walls; transparency does not tell a glass from a clear plastic cup,
so nothing here guesses it; pass ``CapacityObservation(kind=...)`` when a classifier knows); a box's is its cardboard (used only with ``box_capacity="cavity"``,
and as the lid). Chosen from typical containers (the CCM training cups 0.5-1.5 mm walls, glasses
~3 mm walls and 1-2 cm bottoms), not fitted to any test set."""


@dataclass(frozen=True, eq=False)
class FrameObservation:
    """One frame of one recording, as arrays.

    Attributes
    ----------
    cameras : dict[str, Camera]
        rgb imager of each view with extrinsics, by view name.
    masks : dict[str, (h, w) bool]
        Container mask per view (views without a mask are skipped).
    points : (n, 3) float or None
        Container points, world m (depth through glass is not the container: leave it out).
    normals : (n, 3) float or None
    table : ((3,) float, float) or None
        Table plane ``(normal, offset)``; its normal is the axis prior.
    """

    cameras: Mapping[str, Camera]
    masks: Mapping[str, np.ndarray]
    points: np.ndarray | None = None
    normals: np.ndarray | None = None
    table: tuple[np.ndarray, float] | None = None
    point_stride: int = 1
    """The points were back-projected from every ``point_stride``-th pixel in both directions
    (one point per ``point_stride**2`` mask pixels at most)."""


@dataclass(frozen=True, eq=False)
class CapacityObservation:
    """What the estimators see of one recording: one or more frames.

    Attributes
    ----------
    frames : tuple of FrameObservation
    kind : {"cup", "glass", "stemmed", "box", "round"} or None
        The container's kind when something else knows it (a classifier); else inferred from
        the fits (box or round, stemmed when a stem shows, "round" walls otherwise).
    transparent : bool or None
        Known transparency: a transparent container's points are not used (depth passes
        through it).
    """

    frames: tuple[FrameObservation, ...]
    kind: ContainerKind | None = None
    transparent: bool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "frames", tuple(self.frames))

    @classmethod
    def single(cls, cameras: Mapping[str, Camera], masks: Mapping[str, np.ndarray], *,
               points: np.ndarray | None = None, normals: np.ndarray | None = None,
               table: tuple[np.ndarray, float] | None = None, **kw) -> "CapacityObservation":
        """One-frame observation."""
        return cls((FrameObservation(cameras, masks, points, normals, table),), **kw)


@dataclass(frozen=True, eq=False)
class CapacityEstimate:
    """One estimator's result for one recording.

    Attributes
    ----------
    estimator : str
    capacity : float
        m^3 (the CCM convention, see the module notes); -1.0 when not estimated.
    width_top, width_bottom, height : float
        m; -1.0 when not estimated.
    uncertainty : float
        Spread over the frames kept (1.4826 x median absolute deviation, m^3); with one frame,
        for the silhouette estimators, ``1.5 (1 - IoU) x capacity`` from that frame's misfit (a
        volume's error grows with the unexplained fraction of its silhouettes); nan otherwise.
    status : {"ok", "failed"}
    reason : str
        Why it failed; for an estimate that is ok, what it left out and why (views whose masks
        disagree, frames that fit poorly or failed, transparency), "" when nothing.
    primitive : Primitive or None
        The fit of the frame whose capacity is nearest the median.
    seconds : float
        Wall time of this estimator. Estimators of one call share their per-frame work (the
        masks' distance fields, the LoDE scan, the frustum and box fits): the first that needs a
        fit pays for it.
    kind : str
        The kind whose walls were used ("" when failed).
    frames_used : int
    """

    estimator: str
    capacity: float = -1.0
    width_top: float = -1.0
    width_bottom: float = -1.0
    height: float = -1.0
    uncertainty: float = float("nan")
    status: Literal["ok", "failed"] = "failed"
    reason: str = ""
    primitive: Primitive | None = None
    seconds: float = 0.0
    kind: str = ""
    frames_used: int = 0


def primitive_capacity(prim: Primitive, kind: ContainerKind, *, walls: Mapping[str, tuple[float, float]] = DEFAULT_WALLS,
                       box_capacity: Literal["outer", "cavity"] = "outer") -> float:
    """Capacity (m^3) of a fitted outer shape under the CCM convention for ``kind``."""
    if isinstance(prim, Box):
        if box_capacity == "outer":
            return prim.outer_volume
        w, b = walls["box"]
        return prim.capacity(wall=w, bottom=b, lid=w)
    wall, bottom = walls[kind if kind != "box" else "round"]
    return prim.capacity(wall=wall, bottom=bottom)


def _kind_of(prim: Primitive, obs: CapacityObservation) -> ContainerKind:
    if isinstance(prim, Box):
        return "box"
    if obs.kind in ("cup", "glass", "stemmed", "round"):
        return obs.kind
    if isinstance(prim, Revolution) and prim.stem_height > 0:
        return "stemmed"
    return "round"


def _views(frame: FrameObservation) -> tuple[list[str], list[Camera], list[np.ndarray]]:
    names = [v for v in sorted(frame.cameras) if v in frame.masks and frame.masks[v] is not None]
    return names, [frame.cameras[v] for v in names], [np.asarray(frame.masks[v], bool) for v in names]


def _up(frame: FrameObservation) -> np.ndarray | None:
    if frame.table is None:
        return None
    n = np.asarray(frame.table[0], float)
    n = n / np.linalg.norm(n)
    return n if n[2] >= 0 else -n


def _points(frame: FrameObservation, obs: CapacityObservation):
    if frame.points is None or obs.transparent:
        return None, None
    p = np.asarray(frame.points, float).reshape(-1, 3)
    return p, (None if frame.normals is None else np.asarray(frame.normals, float).reshape(-1, 3))


class _Frame:
    """One frame's views, prepared masks and fits, shared by every estimator of one call.

    The silhouette estimators and ``auto`` fit the same frustum (and ``auto`` the same box and
    profile): each fit is made once per frame and view set, and each mask's distance field once.
    """

    def __init__(self, frame: FrameObservation, previous: "_Frame | None" = None):
        self.frame = frame
        self.previous = previous
        self.warm = False
        self.area_ratio: dict[str, float] = {}
        """Each view's mask area over its median over the frames (three frames or more)."""
        names, cams, masks = _views(frame)
        keep = [i for i, m in enumerate(masks) if np.count_nonzero(m) >= 20]
        self.names = [names[i] for i in keep]
        self.cams = [cams[i] for i in keep]
        self.masks = [masks[i] for i in keep]
        self.n_views_given = len(names)
        self.up = _up(frame)
        self._fields: list[MaskField] | None = None
        self._fits: dict[tuple, SilhouetteFit] = {}
        self._start: tuple | None = None

    def start(self):
        """(frustum start or None, its IoU per view), once per frame.

        With :data:`WARM_START` set, the previous frame's frustum when it explained its masks
        well and still overlaps these (its refit then gets fewer iterations); else (the default)
        LoDE's (:func:`recon.fit_silhouettes.initial_guess`).
        """
        if self._start is None:
            if len(self.cams) < 2:
                self._start = (None, np.zeros(len(self.cams)))
                return self._start
            warm = self._warm_start()
            if warm is not None:
                self._start, self.warm = warm, True
            else:
                self._start = initial_guess(self.cams, self.masks, self.up)
        return self._start

    def _warm_start(self):
        prev = self.previous
        if WARM_START is None or prev is None or prev.names != self.names or prev._start is None:
            return None
        fit = prev._fits.get(("frustum", tuple(range(len(prev.cams))), ""))
        if fit is None or fit.status != "ok" or float(np.mean(fit.iou)) < WARM_START[0]:
            return None
        iou = silhouette_iou(fit.primitive, self.cams, self.masks)
        if float(np.median(iou)) < WARM_START[1]:
            return None
        return fit.primitive, iou

    @property
    def fields(self) -> list[MaskField]:
        if self._fields is None:
            self._fields = [MaskField.from_mask(m) for m in self.masks]
        return self._fields

    def subset(self, views: tuple[int, ...]):
        return ([self.cams[i] for i in views], [self.masks[i] for i in views],
                [self.fields[i] for i in views])

    def fit(self, kind: str, views: tuple[int, ...] | None = None, *, init: Primitive | None = None,
            tag: str = "", points: np.ndarray | None = None, **options) -> SilhouetteFit:
        """Silhouette fit of ``kind`` on ``views`` (indices; all by default), memoised by ``tag``."""
        views = tuple(range(len(self.cams))) if views is None else tuple(views)
        key = (kind, views, tag)
        if key not in self._fits:
            if len(views) < 2:
                self._fits[key] = SilhouetteFit(kind, None, "failed",
                                                f"need masks in two views, have {len(views)} non-empty (>= 20 px)")
            else:
                if init is None and len(views) == len(self.cams):
                    init = self.start()[0]
                    if init is None:
                        self._fits[key] = SilhouetteFit(kind, None, "failed",
                                                        "no start: LoDE found no circle inside the masks")
                        return self._fits[key]
                cams, masks, fields = self.subset(views)
                opts = {"box_starts": BOX_STARTS, **({"max_nfev": WARM_NFEV} if self.warm else {}), **options}
                self._fits[key] = fit_silhouettes(cams, masks, kind=kind, up=self.up, init=init, fields=fields,
                                                  points=points, loss=SILHOUETTE_LOSS, **opts)
        return self._fits[key]

    def memo(self, key, make):
        """Any other per-frame result (LoDE, point fits), computed once."""
        if key not in self._fits:
            self._fits[key] = make()
        return self._fits[key]

    def revolution(self, views: tuple[int, ...], around: SilhouetteFit) -> SilhouetteFit:
        # Keyed by the fit it is built about (the memo keeps that fit alive, so ids stay unique).
        key = ("revolution-from", tuple(views), id(around))
        if key not in self._fits:
            cams, masks, fields = self.subset(views)
            self._fits[key] = revolution_from_fit(cams, masks, around, fields=fields)
        return self._fits[key]


@dataclass
class _FrameResult:
    primitive: Primitive | None
    capacity: float
    reason: str = ""
    width_top: float = -1.0
    width_bottom: float = -1.0
    height: float = -1.0
    kind: str = ""
    quality: float = float("nan")
    """Mean IoU of the fit with the masks it kept (silhouette estimators)."""
    notes: tuple[str, ...] = ()


def _from_primitive(prim: Primitive, obs, walls, box_capacity, *, kind: str | None = None,
                    quality: float = float("nan"), notes: tuple[str, ...] = ()) -> _FrameResult:
    kind = kind or _kind_of(prim, obs)
    return _FrameResult(prim, primitive_capacity(prim, kind, walls=walls, box_capacity=box_capacity),
                        width_top=prim.width_top, width_bottom=prim.width_bottom, height=prim.height,
                        kind=kind, quality=quality, notes=notes)


def _lode_frame(fd: "_Frame", obs, slices: bool) -> _FrameResult:
    # One scan gives both capacities: lode and lode_slices share it.
    res = fd.memo(("lode",), lambda: _lode_once(fd.frame))
    if isinstance(res, str):
        return _FrameResult(None, -1.0, res)
    cap = res.slice_volume if slices else res.capacity
    return _FrameResult(None, cap, width_top=res.width, width_bottom=res.width, height=res.height,
                        kind="round")


def _lode_once(frame):
    """LoDE's result on the frame, or why it could not run."""
    names, cams, masks = _views(frame)
    # LoDE uses two views; take views 1 and 2 when they have masks (as the official code).
    pick = [i for i, n in enumerate(names) if n in ("c1", "c2")]
    if len(pick) < 2:
        pick = list(np.argsort([-m.sum() for m in masks])[:2])
    if len(pick) < 2:
        return f"LoDE needs two views with masks, have {len(names)}"
    cams2, masks2 = [cams[i] for i in pick], [masks[i] for i in pick]
    if any(not m.any() for m in masks2):
        return f"empty mask in {[names[i] for i in pick]}"
    res = lode(cams2, masks2)
    return res if res.status == "ok" else res.reason


def _points_frame(fd: "_Frame", obs, shape: str, walls, box_capacity) -> _FrameResult:
    frame = fd.frame
    pts, nrm = _points(frame, obs)
    if pts is None:
        return _FrameResult(None, -1.0, "no container points (none given, or transparent)")
    up = _up(frame)
    fit: PointFit
    if shape == "box":
        fit = fit_box_points(pts, up=up)
    elif shape == "revolution":
        base = fd.memo(("points", "frustum"), lambda: fit_round_points(pts, nrm, kind="frustum", up=up))
        if base.status != "ok":
            return _FrameResult(None, -1.0, base.reason)
        fit = fit_revolution_points(pts, base.primitive)
    else:
        fit = fd.memo(("points", shape), lambda: fit_round_points(pts, nrm, kind=shape, up=up))
    if fit.status != "ok":
        return _FrameResult(None, -1.0, fit.reason)
    return _from_primitive(fit.primitive, obs, walls, box_capacity)


def _silhouettes_frame(fd: _Frame, obs, shape: str, walls, box_capacity) -> _FrameResult:
    if shape == "revolution":
        fr = fd.fit("frustum")
        fit = fd.revolution(tuple(range(len(fd.cams))), fr) if fr.status == "ok" else fr
    elif shape == "cylinder":
        # Started from the frustum fit: a few iterations from there instead of a fit from LoDE.
        fr = fd.fit("frustum")
        fit = fd.fit("cylinder", init=fr.primitive, tag="from-frustum", max_nfev=WARM_NFEV) if fr.status == "ok" else fr
    elif shape == "box":
        # Started as auto's box (the same fit, made once).
        fr = fd.fit("frustum")
        fit = _box_fit(fd, obs, tuple(range(len(fd.cams))), fr) if fr.status == "ok" else fr
    else:
        fit = fd.fit(shape)
    if fit.status != "ok":
        return _FrameResult(None, -1.0, fit.reason)
    return _from_primitive(fit.primitive, obs, walls, box_capacity, quality=float(np.mean(fit.iou)))


def _penalised(f: SilhouetteFit) -> float:
    # Misfit is 1 - mean IoU over the views (global, unlike the robust pixel residuals, which
    # forgive what they take for occlusion); 5 % more allowed per extra parameter beyond a
    # cylinder's 7.
    return (1.0 - float(np.mean(f.iou))) * (1 + PARAM_PENALTY * (f.n_params - 7))


PARAM_PENALTY = 0.05
"""The misfit's complexity penalty per parameter beyond a cylinder's 7 (see :func:`_penalised`).
0.1 called fewer round containers boxes on dev sets 501 / 502 (depth masks of 21:37 UTC; 3 of
30 and one failed, instead of 9, transparent ones the points cannot decide) but lowered ``auto`` from 0.768 /
0.751 to 0.762 / 0.745: the round fits of those masks were no nearer the truth."""


FAMILY_DEPTH = 0.65
"""A frame's depth points decide ``auto``'s family (box or round) when they number at least this
fraction of its masks' (eroded) pixels: an opaque surface (through glass the depth is the
background, lost in patches). On dev sets 501/502 (depth masks of 21:37 UTC) the opaque
containers read 0.66-0.96, the transparent 0.11-0.61."""
FAMILY_VOTE = 0.15
"""``auto`` takes the family the points vote for (:meth:`recon.fit_points.SectionTest.vote`,
summed over the frames, when most frames are opaque) when the sum's magnitude is at least this
(the points 14 % closer to one surface than to the other), else the silhouettes decide. On dev
sets 501/502 (depth masks of 21:37 UTC, 53 opaque frames) the boxes' sums were +0.9 to +3.0,
the opaque round containers' -0.2 to -2.6, two cups' -0.11 and +0.05 (left to the silhouettes)."""
MASK_GROWTH: tuple[float, float] | None = None
"""With three frames or more, a view whose mask is more than the first number times (or less
than the second) its median area over the frames is dropped from that frame's ``auto`` fit
(three views or more). Off: (1.6, 0.55) lowered ``auto`` on dev sets 501 / 502 (depth masks of
21:37 UTC) from 0.768 / 0.751 to 0.764 / 0.733."""
WARM_START: tuple[float, float] | None = None
"""When set, a frame's fits start from the previous frame's (frustum, and ``auto``'s box) when
those explained their masks with a mean IoU of at least the first number and the frustum
overlaps this frame's masks with a median IoU of at least the second; else (and by default) from
LoDE. Off: (0.6, 0.5) lowered ``auto`` on dev sets 501 / 502 (depth masks of 22:45 UTC) from
0.767 / 0.801 to 0.760 / 0.784 for no CPU time measurably saved (frames started from one another
are no longer independent, and the median over them no longer rejects one frame's error)."""
POINT_BOX_STARTS = 1
"""Box starts refined when the points give the yaw (it and a quarter turn on, the one with the
lower starting cost refined: on dev set 502 both converged to the same box)."""
WARM_NFEV = 10
"""Residual evaluations per least-squares run in a frame started warm (every silhouette fit of
that frame; 20 otherwise), and for the cylinder started from the frustum. Fits run to this cap
(they rarely meet the tolerances first): 20 instead gave ``auto`` 0.766 / 0.759 on dev sets
501 / 502 (depth masks of 21:37 UTC; 0.768 / 0.751 with 10) for 35 % more CPU time."""

OUTLIER_START = (0.2, 0.4)
"""Before fitting, a view whose mask overlaps the LoDE start (placed by the other views) with
an IoU below the first number, while the views' median is at least the second, is dropped."""

BOX_STARTS = 2
"""Box fits refine this many of their six yaw starts (see ``fit_silhouettes(box_starts=)``).
One instead of two saves ~0.1 s a frame but lowered ``auto`` on boxes from 0.497 to 0.419 (dev
sets 501 + 502, depth masks, frame 0, 18 boxes)."""

SILHOUETTE_LOSS = "soft_l1"
"""The robust loss of every silhouette fit here (:func:`recon.fit_silhouettes.fit_silhouettes`)."""

OUTLIER_VIEW = (0.25, 0.6)
"""A view is dropped from a frame's ``auto`` fit (three or more views) when its IoU with the
fitted frustum is below the other views' median by more than the first number and below the
second: its mask shows something else (the forearm, the person, another object) or misses most
of the container. Chosen on dev sets 501/502 (depth masks)."""


TRANSPARENT_DEPTH = 0.87
"""A frame's container is taken for transparent when its points number fewer than this fraction
of the pixels of its masks eroded by 2 px (what :func:`recon.masks.container_points` keeps: one
point per valid depth pixel, less the hand's): depth through glass is lost in patches. On dev
sets 501/502 (depth masks, median over 3 frames) the transparent containers read 0.62-0.95 and
0.71-0.88, the opaque ones 0.83-0.97 and 0.92-0.96. It needs points one per sampled pixel (no
voxel down-sampling; :attr:`FrameObservation.point_stride` says how the pixels were sampled)."""
TRANSPARENT_KIND: str | None = None
"""The walls ``auto`` would give a transparent round container that shows no stem; None keeps
the ``round`` (cup) walls. Transparency does not tell a glass from a clear plastic cup: on dev
sets 501/502 half the transparent round containers are cups (the synthetic generator, like
CCM's container 3, has clear cups), so glass walls for them would move as many estimates away
as towards the truth."""
USE_POINTS = False
"""Whether ``auto`` adds an opaque container's depth points to its silhouette objective
(:func:`recon.fit_silhouettes.fit_silhouettes` ``points=``). Off: on dev set 501 with depth masks
(24 recordings, frames 0-2) the points lowered ``auto`` from 0.453 to 0.430 (cups 0.530 -> 0.489,
glasses 0.410 -> 0.264: the masks' points include the hand, the forearm and depth through glass
the valid-depth test misses; boxes 0.438 -> 0.455) and cost 50 % more time."""


def _valid_depth_fraction(fd: "_Frame", pts: np.ndarray) -> float:
    import cv2

    kernel = np.ones((5, 5), np.uint8)
    area = sum(int(np.count_nonzero(cv2.erode(m.astype(np.uint8), kernel))) for m in fd.masks)
    return len(pts) * int(fd.frame.point_stride) ** 2 / max(area, 1)


@dataclass
class _AutoFrame:
    """``auto``'s fits of one frame: the views kept, the round and box candidates."""

    views: tuple[int, ...] = ()
    round: SilhouetteFit | None = None
    box: SilhouetteFit | None = None
    frustum: SilhouetteFit | None = None
    reason: str = ""
    notes: tuple[str, ...] = ()
    transparent: bool | None = None
    vote: float = 0.0
    """The depth points' vote for the family: > 0 box, < 0 round, 0 none or undecided."""
    opaque: bool = False
    """Depth on at least :data:`FAMILY_DEPTH` of the masks."""
    points: np.ndarray | None = None
    """The points the fits use (None: silhouettes only)."""


def _auto_fits(fd: _Frame, obs) -> _AutoFrame:
    """The frame's frustum on all views, then without a view that disagrees with the others; the
    box on the kept views, started from the frustum; a profile of revolution when it shows a stem
    or explains the silhouettes clearly better than the frustum."""
    views = tuple(range(len(fd.cams)))
    if len(views) < 2:
        return _AutoFrame(reason=f"need masks in two views, have {len(views)} non-empty (>= 20 px)")
    notes: list[str] = []
    start, iou0 = fd.start()
    if start is None:
        return _AutoFrame(reason="no start: LoDE found no circle inside the masks")
    if len(views) >= 3:
        # A mask the start (placed by the other views) hardly overlaps shows something else.
        med = float(np.median(iou0))
        bad = [i for i in np.argsort(iou0) if iou0[i] < OUTLIER_START[0] and med >= OUTLIER_START[1]]
        bad = bad[: len(views) - 2]
        if bad:
            views = tuple(i for i in views if i not in bad)
            notes += [f"view {fd.names[i]} dropped (start IoU {iou0[i]:.2f} vs {med:.2f})" for i in bad]
    if len(views) >= 3 and MASK_GROWTH is not None:
        # A view's mask much larger (or smaller) than the same view's in the other frames took
        # something along (the forearm, the person behind) or lost the container: the container
        # does not change size, and it moves little between frames.
        grown = [i for i in views if fd.area_ratio.get(fd.names[i], 1.0) > MASK_GROWTH[0]
                 or fd.area_ratio.get(fd.names[i], 1.0) < MASK_GROWTH[1]]
        grown = sorted(grown, key=lambda i: -abs(np.log(fd.area_ratio[fd.names[i]])))[: len(views) - 2]
        if grown:
            views = tuple(i for i in views if i not in grown)
            notes += [f"view {fd.names[i]} dropped (mask {fd.area_ratio[fd.names[i]]:.2f} x its median over "
                      "the frames)" for i in grown]
    fr = fd.fit("frustum", views, init=start if len(views) < len(fd.cams) else None)
    if fr.status != "ok":
        return _AutoFrame(reason=fr.reason)
    if len(views) >= 3:
        iou = np.asarray(fr.iou)
        j = int(np.argmin(iou))
        others = np.delete(iou, j)
        if iou[j] < np.median(others) - OUTLIER_VIEW[0] and iou[j] < OUTLIER_VIEW[1]:
            kept = tuple(i for i in views if i != j)
            again = fd.fit("frustum", kept, init=fr.primitive, tag="refit")
            if again.status == "ok":
                notes.append(f"view {fd.names[j]} dropped (IoU {iou[j]:.2f} vs {np.median(others):.2f})")
                views, fr = kept, again
    pts, _ = _points(fd.frame, obs)
    transparent = obs.transparent
    vote, yaws, opaque = _section(fd, obs, fr)
    if pts is not None:
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        valid = _valid_depth_fraction(fd, pts)
        if transparent is None:
            transparent = valid < TRANSPARENT_DEPTH
        if transparent:
            notes.append(f"transparent (depth on {valid:.0%} of the masks): silhouettes only")
            pts = None
    if not USE_POINTS:
        pts = None
    if pts is not None and len(pts) < 30:
        pts = None
    if pts is not None:
        again = fd.fit("frustum", views, init=fr.primitive, tag="points", points=pts)
        if again.status == "ok":
            fr = again
    return _AutoFrame(views=views, round=fr, frustum=fr, notes=tuple(notes), transparent=transparent, vote=vote,
                      opaque=opaque, points=pts)


def _section(fd: _Frame, obs, fr: SilhouetteFit) -> tuple[float, tuple[float, float] | None, bool]:
    """(the points' family vote, the box yaws they show or None, opaque) about a frustum fit.

    Only where the depth covers most of the masks (:data:`FAMILY_DEPTH`: an opaque surface,
    whose shape the points show); once per frame and fit.
    """
    def make():
        pts, _ = _points(fd.frame, obs)
        if pts is None or fr.status != "ok":
            return 0.0, None, False
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if _valid_depth_fraction(fd, pts) < FAMILY_DEPTH:
            return 0.0, None, False
        sec = section_test(pts, fr.primitive)
        if sec.status != "ok":
            return 0.0, None, True
        vote = sec.vote(0.5 * max(fr.primitive.width_top, fr.primitive.width_bottom))
        return (vote if obs.kind is None else 0.0), (sec.yaw, sec.yaw + np.pi / 2), True

    return fd.memo(("section", id(fr)), make)


def _box_fit(fd: _Frame, obs, views: tuple[int, ...], fr: SilhouetteFit,
             pts: np.ndarray | None = None) -> SilhouetteFit:
    """The frame's box on ``views``: from the previous frame's box when that fitted well, else
    from the frustum at the yaw the depth points show (and a quarter turn on), else at six yaws."""
    more = "+points" if pts is not None else ""
    warm = _previous_box(fd, views)
    if warm is not None:
        return fd.fit("box", views, init=warm, tag="warm" + more, points=pts)
    _, yaws, _ = _section(fd, obs, fr)
    if yaws is not None:
        return fd.fit("box", views, init=fr.primitive, tag="points-yaw" + more, points=pts, box_yaws=yaws,
                      box_starts=POINT_BOX_STARTS)
    return fd.fit("box", views, init=fr.primitive, tag="from-frustum" + more, points=pts)


def _family_fits(fd: _Frame, obs, out: _AutoFrame, need: tuple[str, ...]) -> None:
    """The box (:func:`_box_fit`) and the profile of revolution of a frame, those of the
    families in ``need`` only."""
    views, fr, pts = out.views, out.frustum, out.points
    if "box" in need:
        bx = _box_fit(fd, obs, views, fr, pts)
        if bx.status == "ok":
            out.box = bx
    if "round" in need:
        rev = fd.revolution(views, fr)
        if rev.status == "ok":
            stem = isinstance(rev.primitive, Revolution) and rev.primitive.stem_height > 0
            if stem or rev.iou.mean() > fr.iou.mean() + 0.02:
                out.round = rev


def _previous_box(fd: _Frame, views: tuple[int, ...]) -> Primitive | None:
    """The previous frame's box (``auto``'s, on the same views) when it explained its masks well."""
    prev = fd.previous
    if prev is None or not fd.warm or prev.names != fd.names:
        return None
    for key, fit in prev._fits.items():
        if (key[0] == "box" and key[1] == views and isinstance(fit, SilhouetteFit) and fit.status == "ok"
                and float(np.mean(fit.iou)) >= WARM_START[0]):
            return fit.primitive
    return None


def _auto(frames: list[_Frame], obs, walls, box_capacity) -> list[_FrameResult]:
    """Per-frame results of ``auto``, its family (box or round) chosen over all frames at once."""
    fits = []
    for fd in frames:
        try:
            fits.append(_auto_fits(fd, obs))
        except (ValueError, np.linalg.LinAlgError) as e:  # a degenerate frame, reported
            fits.append(_AutoFrame(reason=f"{type(e).__name__}: {e}"))
    # One family for the recording: the container does not change between frames, a per-frame
    # choice flips where one frame's masks are poor.
    have = [f for f in fits if f.frustum is not None]
    # The points speak for the family only when most frames' depth covers the masks (an opaque
    # container): a frame of a glass whose depth happens to cover its masks shows the background.
    opaque = [f for f in fits if f.opaque]
    votes = float(sum(f.vote for f in have)) if len(opaque) * 2 > len(fits) else 0.0
    why = ""
    family: str | None = None
    if obs.kind == "box":
        family = "box"
    elif obs.kind is not None:
        family = "round"
    elif have and abs(votes) >= FAMILY_VOTE:
        # The depth points of an opaque container show its surface: flat faces at right angles
        # or a surface of revolution (recon.fit_points.section_test); that decides, not how
        # well a shape explains masks that may hold a forearm.
        family = "box" if votes > 0 else "round"
        why = f"family {family} from the depth points (vote {votes:+.2f})"
    # Only the family chosen is fitted further (the other's fits would cost a third of the time).
    need = (family,) if family is not None else ("box", "round")
    for fd, f in zip(frames, fits):
        if f.frustum is None:
            continue
        try:
            _family_fits(fd, obs, f, need)
        except (ValueError, np.linalg.LinAlgError) as e:  # a degenerate fit, reported
            f.notes = f.notes + (f"{'/'.join(need)} fit failed: {type(e).__name__}: {e}",)
    both = [f for f in fits if f.round is not None and f.box is not None]
    if family is None and both:
        # Voted by the frames whose masks the fits explain about as well as the best frame's
        # (a frame whose masks took the forearm must not pick the shape).
        q = np.array([max(np.mean(f.box.iou), np.mean(f.round.iou)) for f in both])
        good = [f for f, qi in zip(both, q) if qi >= q.max() - QUALITY_MARGIN]
        # Round's misfit is its better shape's: a profile's many parameters must not hand a
        # stemmed glass to the box.
        d = [_penalised(f.box) - min(_penalised(f.round), _penalised(f.frustum)) for f in good]
        family = "box" if float(np.sum(d)) < 0 else "round"
        why = f"family {family} from the silhouettes (misfit box - round {float(np.sum(d)):+.3f}; points {votes:+.2f})"
    elif family is None:
        family = "round" if any(f.round is not None for f in fits) else "box"
    # Transparency is the recording's: most frames' depth passes through the container.
    seen = [f.transparent for f in fits if f.transparent is not None]
    clear = bool(seen) and sum(seen) > len(seen) / 2
    # A stem, too, is the recording's: a profile that shows one in fewer than half the frames is
    # a notch of the masks (a hand, a cut), and those frames keep their frustum.
    stems = [f for f in fits if f.round is not None and isinstance(f.round.primitive, Revolution)
             and f.round.primitive.stem_height > 0]
    n_round = sum(f.round is not None for f in fits)
    keep_stems = len(stems) * 2 > n_round
    out = []
    for f in fits:
        if family == "round" and any(f is g for g in stems) and not keep_stems and f.frustum is not None:
            f.round = f.frustum
            f.notes = f.notes + ("a stem in fewer than half the frames: the frustum kept",)
        fit = f.box if family == "box" else f.round
        if fit is None:
            other = f.round if family == "box" else f.box
            fit = other  # the other family's fit stands in only when this frame has no other
        if fit is None:
            out.append(_FrameResult(None, -1.0, f.reason or "no fit"))
            continue
        kind = None
        if TRANSPARENT_KIND and clear and obs.kind is None and _kind_of(fit.primitive, obs) == "round":
            kind = TRANSPARENT_KIND
        r = _from_primitive(fit.primitive, obs, walls, box_capacity, kind=kind,
                            quality=float(np.mean(fit.iou)), notes=((why,) if why else ()) + f.notes)
        if _implausible(r) and fit is not f.frustum and f.frustum is not None and family == "round":
            # The profile of this frame's masks is not a container (a stem cut by a notch, a
            # collapsed slice): the frustum fitted to the same masks stands, and says so.
            alt = _from_primitive(f.frustum.primitive, obs, walls, box_capacity, kind=kind,
                                  quality=float(np.mean(f.frustum.iou)),
                                  notes=f.notes + (f"profile {_implausible(r)}: the frustum kept",))
            if not _implausible(alt):
                r = alt
        out.append(r)
    return out


PLAUSIBLE_CAPACITY = (5e-6, 6e-3)
"""Capacities (m^3) a container held and handed over in one hand can have: 5 mL to 6 L (a full
6 L container weighs ~6 kg; CCM's span is 128 mL to 3.2 L). A fit outside is a failed fit (a
wall thicker than the fitted radius, a collapsed silhouette, masks that hold the person behind:
on dev set 501 one glass's masks gave 17-18 L in every frame), reported as such and left out of
the median; no value is put in its place."""
PLAUSIBLE_SIZE = (0.01, 0.45)
"""Heights and widths (m) a hand-held container can have."""


def _implausible(r: _FrameResult) -> str:
    """Why a frame's fit cannot be a hand-held container, or "" when it can."""
    lo, hi = PLAUSIBLE_CAPACITY
    if not lo <= r.capacity <= hi:
        return f"implausible fit: capacity {r.capacity * 1e6:.3g} mL outside [{lo * 1e6:g}, {hi * 1e6:g}] mL"
    lo, hi = PLAUSIBLE_SIZE
    for what, v in (("height", r.height), ("width at the top", r.width_top), ("width at the bottom", r.width_bottom)):
        if v > 0 and not lo <= v <= hi:
            return f"implausible fit: {what} {v * 1e3:.3g} mm outside [{lo * 1e3:g}, {hi * 1e3:g}] mm"
    return ""


QUALITY_MARGIN = 0.1
"""Frames whose silhouette fit's mean IoU is more than this below the best frame's are left out
of the median (a frame whose masks took the forearm or lost half the container); chosen on dev
sets 501/502 (depth masks)."""


def _combine(name: str, results: list[_FrameResult], seconds: float) -> CapacityEstimate:
    for r in results:
        if not r.reason and (why := _implausible(r)):  # a fit that ran, checked
            r.capacity, r.reason = -1.0, why
    ok = [r for r in results if r.capacity > 0]
    if not ok:
        reasons = sorted({r.reason for r in results if r.reason}) or ["no frame gave an estimate"]
        return CapacityEstimate(name, status="failed", reason="; ".join(reasons), seconds=seconds)
    q = np.array([r.quality for r in ok])
    notes = []
    if np.isfinite(q).all() and len(ok) > 1:
        good = q >= q.max() - QUALITY_MARGIN
        if not good.all():
            notes.append(f"{int((~good).sum())} of {len(ok)} frames left out (IoU {q.min():.2f} vs best {q.max():.2f})")
        ok = [r for r, g in zip(ok, good) if g]
    caps = np.array([r.capacity for r in ok])
    med = float(np.median(caps))
    pick = ok[int(np.argmin(np.abs(caps - med)))]
    if len(ok) > 1:
        spread = float(1.4826 * np.median(np.abs(caps - med)))
    elif np.isfinite(pick.quality):
        # One frame: the silhouette misfit as a relative uncertainty (a volume's error grows
        # with the unexplained fraction of its silhouettes).
        spread = float(med * 1.5 * (1.0 - pick.quality))
        notes.append("uncertainty from one frame's misfit")
    else:
        spread = float("nan")
    for r in ok:
        notes.extend(r.notes)
    failed = [r.reason for r in results if r.capacity <= 0 and r.reason]
    if failed:
        notes.append(f"{len(failed)} frame(s) failed: " + "; ".join(sorted(set(failed))))
    return CapacityEstimate(
        name, capacity=med,
        width_top=float(np.median([r.width_top for r in ok])),
        width_bottom=float(np.median([r.width_bottom for r in ok])),
        height=float(np.median([r.height for r in ok])),
        uncertainty=spread, status="ok", reason="; ".join(dict.fromkeys(notes)), primitive=pick.primitive,
        seconds=seconds, kind=pick.kind, frames_used=len(ok),
    )


def estimate_capacity(
    observation: CapacityObservation,
    *,
    estimators: Sequence[str] = ("auto",),
    walls: Mapping[str, tuple[float, float]] | None = None,
    box_capacity: Literal["outer", "cavity"] = "outer",
) -> dict[str, CapacityEstimate]:
    """Run capacity estimators on an observation.

    Parameters
    ----------
    observation : CapacityObservation
    estimators : sequence of str
        Names from :data:`ESTIMATORS`.
    walls : mapping, optional
        (wall, bottom) per kind, overriding :data:`DEFAULT_WALLS` entry by entry.
    box_capacity : {"outer", "cavity"}
        What a box's capacity is: the CCM annotation's outer volume (default) or the cavity.

    Returns
    -------
    dict[str, CapacityEstimate]
        One entry per estimator, in the order asked. Each frame is fitted on its own and the
        median over frames kept, with its spread as the uncertainty; a frame that fails (empty
        masks, too few views, no points) is skipped, and an estimator with no frame left fails
        with the frames' reasons. The silhouette estimators leave out frames whose fit explains
        their masks clearly worse than the best frame's (:data:`QUALITY_MARGIN`).

    Notes
    -----
    ``auto``, per frame: the LoDE start is placed by the pair of views that agrees best with all
    the masks, and a view its start hardly overlaps (:data:`OUTLIER_START`) or the fitted
    frustum explains far worse than the others (:data:`OUTLIER_VIEW`) is dropped (three views or
    more; the reason says which); a frustum, a box (started from it) and a profile of revolution
    (about the frustum's axis: kept when it shows a stem or fits clearly better) are fitted.
    Over frames: one family, box or round, for the recording: where most frames are opaque
    (depth on :data:`FAMILY_DEPTH` of the masks) the depth points' cross-section decides
    (:func:`recon.fit_points.section_test`: flat faces at right angles, or a surface of
    revolution; :data:`FAMILY_VOTE`), else the complexity-penalised silhouette misfit summed over
    the well-explained frames; only the chosen family is fitted further when the points
    decided. Then the median of the frames' capacities. A box starts at the yaw the points show
    (else at six yaws); later frames can start from the previous frame's frustum and box
    (:data:`WARM_START`, off by default; :data:`WARM_NFEV`). A fit outside :data:`PLAUSIBLE_CAPACITY` or
    :data:`PLAUSIBLE_SIZE` fails and is left out, with the reason.
    Transparency is read from the data (:data:`TRANSPARENT_DEPTH`): a transparent container's
    points are not used.
    """
    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown:
        raise ValueError(f"unknown estimator(s) {unknown}; choose from {ESTIMATORS}")
    w = dict(DEFAULT_WALLS)
    if walls:
        w.update(walls)
    out: dict[str, CapacityEstimate] = {}
    frames: list[_Frame] = []
    for f in observation.frames:
        frames.append(_Frame(f, frames[-1] if frames else None))
    if len(frames) >= 3:
        areas: dict[str, list[float]] = {}
        for fd in frames:
            for v, m in zip(fd.names, fd.masks):
                areas.setdefault(v, []).append(float(np.count_nonzero(m)))
        for fd in frames:
            fd.area_ratio = {v: float(np.count_nonzero(m)) / max(float(np.median(areas[v])), 1.0)
                             for v, m in zip(fd.names, fd.masks) if len(areas[v]) >= 3}
    for name in estimators:
        t0 = time.perf_counter()
        if not observation.frames:
            out[name] = CapacityEstimate(name, status="failed", reason="no frames")
            continue
        if name == "auto":
            results = _auto(frames, observation, w, box_capacity)
            out[name] = _combine(name, results, time.perf_counter() - t0)
            continue
        results = []
        for frame, fd in zip(observation.frames, frames):
            try:
                if name in ("lode", "lode_slices"):
                    r = _lode_frame(fd, observation, name == "lode_slices")
                elif name.endswith("_points"):
                    r = _points_frame(fd, observation, name[: -len("_points")], w, box_capacity)
                else:
                    r = _silhouettes_frame(fd, observation, name[: -len("_silhouettes")], w, box_capacity)
            except (ValueError, np.linalg.LinAlgError) as e:  # a degenerate frame, reported
                r = _FrameResult(None, -1.0, f"{type(e).__name__}: {e}")
            results.append(r)
        out[name] = _combine(name, results, time.perf_counter() - t0)
    return out
