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
from .fit_silhouettes import SilhouetteFit, fit_silhouettes, revolution_from_fit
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
        Spread over frames (1.4826 x median absolute deviation, m^3); nan with one frame.
    status : {"ok", "failed"}
    reason : str
    primitive : Primitive or None
        The fit of the frame whose capacity is nearest the median.
    seconds : float
        Wall time of this estimator.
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


@dataclass
class _FrameResult:
    primitive: Primitive | None
    capacity: float
    reason: str = ""
    width_top: float = -1.0
    width_bottom: float = -1.0
    height: float = -1.0
    kind: str = ""


def _from_primitive(prim: Primitive, obs, walls, box_capacity) -> _FrameResult:
    kind = _kind_of(prim, obs)
    return _FrameResult(prim, primitive_capacity(prim, kind, walls=walls, box_capacity=box_capacity),
                        width_top=prim.width_top, width_bottom=prim.width_bottom, height=prim.height,
                        kind=kind)


def _lode_frame(frame, obs, slices: bool) -> _FrameResult:
    names, cams, masks = _views(frame)
    # LoDE uses two views; take views 1 and 2 when they have masks (as the official code).
    pick = [i for i, n in enumerate(names) if n in ("c1", "c2")]
    if len(pick) < 2:
        pick = list(np.argsort([-m.sum() for m in masks])[:2])
    if len(pick) < 2:
        return _FrameResult(None, -1.0, f"LoDE needs two views with masks, have {len(names)}")
    cams2, masks2 = [cams[i] for i in pick], [masks[i] for i in pick]
    if any(not m.any() for m in masks2):
        return _FrameResult(None, -1.0, f"empty mask in {[names[i] for i in pick]}")
    res = lode(cams2, masks2)
    if res.status != "ok":
        return _FrameResult(None, -1.0, res.reason)
    cap = res.slice_volume if slices else res.capacity
    return _FrameResult(None, cap, width_top=res.width, width_bottom=res.width, height=res.height,
                        kind="round")


def _points_frame(frame, obs, shape: str, walls, box_capacity) -> _FrameResult:
    pts, nrm = _points(frame, obs)
    if pts is None:
        return _FrameResult(None, -1.0, "no container points (none given, or transparent)")
    up = _up(frame)
    fit: PointFit
    if shape == "box":
        fit = fit_box_points(pts, up=up)
    elif shape == "revolution":
        base = fit_round_points(pts, nrm, kind="frustum", up=up)
        if base.status != "ok":
            return _FrameResult(None, -1.0, base.reason)
        fit = fit_revolution_points(pts, base.primitive)
    else:
        fit = fit_round_points(pts, nrm, kind=shape, up=up)
    if fit.status != "ok":
        return _FrameResult(None, -1.0, fit.reason)
    return _from_primitive(fit.primitive, obs, walls, box_capacity)


def _silhouette_fit(frame, obs, shape: str) -> tuple[SilhouetteFit, list[Camera], list[np.ndarray]]:
    names, cams, masks = _views(frame)
    return fit_silhouettes(cams, masks, kind=shape, up=_up(frame)), cams, masks


def _silhouettes_frame(frame, obs, shape: str, walls, box_capacity) -> _FrameResult:
    fit, _, _ = _silhouette_fit(frame, obs, shape)
    if fit.status != "ok":
        return _FrameResult(None, -1.0, fit.reason)
    return _from_primitive(fit.primitive, obs, walls, box_capacity)


def _auto_frame(frame, obs, walls, box_capacity) -> _FrameResult:
    """Box or round by silhouette fit quality (1 - IoU) with a complexity penalty; a profile of
    revolution when it shows a stem or explains the silhouettes clearly better than the frustum."""
    fr, cams, masks = _silhouette_fit(frame, obs, "frustum")
    if fr.status != "ok":
        return _FrameResult(None, -1.0, fr.reason)
    candidates: list[SilhouetteFit] = [fr]
    if obs.kind in (None, "box"):
        bx = fit_silhouettes(cams, masks, kind="box", up=_up(frame), init=fr.primitive)
        if bx.status == "ok":
            candidates.append(bx)

    def penalised(f: SilhouetteFit) -> float:
        # Misfit is 1 - mean IoU over the views (global, unlike the robust pixel residuals,
        # which forgive what they take for occlusion); 5 % more allowed per extra parameter
        # beyond a cylinder's 7.
        return (1.0 - float(np.mean(f.iou))) * (1 + 0.05 * (f.n_params - 7))

    best = min(candidates, key=penalised)
    if obs.kind == "box":
        best = candidates[-1] if isinstance(candidates[-1].primitive, Box) else best
    if not isinstance(best.primitive, Box):
        rev = revolution_from_fit(cams, masks, fr)
        if rev.status == "ok":
            stem = isinstance(rev.primitive, Revolution) and rev.primitive.stem_height > 0
            if stem or rev.iou.mean() > fr.iou.mean() + 0.02:
                best = rev
    return _from_primitive(best.primitive, obs, walls, box_capacity)


PLAUSIBLE_CAPACITY = (5e-6, 2e-2)
"""Capacities (m^3) a hand-held container can have: 5 mL to 20 L (CCM's span 128 mL to 3.2 L).
A fit outside is a failed fit (a wall thicker than the fitted radius, a collapsed silhouette),
reported as such; no value is put in its place."""
PLAUSIBLE_SIZE = (0.01, 0.6)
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


def _combine(name: str, results: list[_FrameResult], seconds: float) -> CapacityEstimate:
    for r in results:
        if not r.reason and (why := _implausible(r)):  # a fit that ran, checked
            r.capacity, r.reason = -1.0, why
    ok = [r for r in results if r.capacity > 0]
    if not ok:
        reasons = sorted({r.reason for r in results if r.reason}) or ["no frame gave an estimate"]
        return CapacityEstimate(name, status="failed", reason="; ".join(reasons), seconds=seconds)
    caps = np.array([r.capacity for r in ok])
    med = float(np.median(caps))
    pick = ok[int(np.argmin(np.abs(caps - med)))]
    spread = float(1.4826 * np.median(np.abs(caps - med))) if len(ok) > 1 else float("nan")
    return CapacityEstimate(
        name, capacity=med,
        width_top=float(np.median([r.width_top for r in ok])),
        width_bottom=float(np.median([r.width_bottom for r in ok])),
        height=float(np.median([r.height for r in ok])),
        uncertainty=spread, status="ok", reason="", primitive=pick.primitive, seconds=seconds,
        kind=pick.kind, frames_used=len(ok),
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
        with the frames' reasons.
    """
    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown:
        raise ValueError(f"unknown estimator(s) {unknown}; choose from {ESTIMATORS}")
    w = dict(DEFAULT_WALLS)
    if walls:
        w.update(walls)
    out: dict[str, CapacityEstimate] = {}
    for name in estimators:
        t0 = time.perf_counter()
        results = []
        if not observation.frames:
            out[name] = CapacityEstimate(name, status="failed", reason="no frames")
            continue
        for frame in observation.frames:
            try:
                if name in ("lode", "lode_slices"):
                    r = _lode_frame(frame, observation, name == "lode_slices")
                elif name.endswith("_points"):
                    r = _points_frame(frame, observation, name[: -len("_points")], w, box_capacity)
                elif name.endswith("_silhouettes"):
                    r = _silhouettes_frame(frame, observation, name[: -len("_silhouettes")], w, box_capacity)
                else:
                    r = _auto_frame(frame, observation, w, box_capacity)
            except (ValueError, np.linalg.LinAlgError) as e:  # a degenerate frame, reported
                r = _FrameResult(None, -1.0, f"{type(e).__name__}: {e}")
            results.append(r)
        out[name] = _combine(name, results, time.perf_counter() - t0)
    return out
