"""LoDE (Xompero et al.), the published CORSMAL baseline, faithful and vectorised.

Conventions
-----------
- Cameras are :class:`calib.Camera` of the rgb imagers, world-to-camera ``x = R X + t``; LoDE
  projects with ``K [R | t]`` and no distortion, as the official code does (CCM has none).
- World heights are absolute: the scan runs over world ``z`` in ``[-0.10, 0.40]`` m whatever the
  table height (the real CCM calibration's ``z = 0`` is the board, not the table top).
- Masks are ``(h, w)`` arrays, non-zero inside.

The algorithm (github.com/CORSMAL/LoDE, ``libs/_3d/projection.py``): the moment centroid of
each mask's largest contour is triangulated from the two views (only its ``x, y`` are used); at
each of 500 heights a circle of 19 points (0 to 359 degrees in 18 steps) about that vertical line
is projected into both views for 145 radii from 75 mm down to 2.5 mm, and the first radius whose
projected points (truncated to integer pixels) all fall inside both masks is kept. Width is twice
the largest radius, height the span of the heights where a radius fitted; the seed's capacity
(Iashin et al. 2020) is ``pi mean(r)^2 h`` over those heights. Here the slice sum
``sum(pi r^2 dz)`` is given too. Differences from the official code, all on inputs where it
crashes or misbehaves: projected points outside the image count as outside the mask (the
official indexing wraps negative pixels round and raises on the others), and a scan in which no
height fits returns ``status="failed"`` instead of raising.

The official loop costs ~13.5 s a recording; this one evaluates all heights, radii and points
point by point but for all candidate circles at once, dropping a circle at its first point
outside a mask (~0.02 s), with the same result.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from calib.camera import Camera
from calib.triangulation import triangulate_points

__all__ = [
    "LodeConfig", "LodeResult", "mask_centroid", "lode_centroid", "lode_scan", "lode", "circle_fits",
]


@dataclass(frozen=True)
class LodeConfig:
    """The scan of the official code (its defaults)."""

    height_min: float = -0.10
    """Lowest world height, m."""
    height_max: float = 0.40
    """Highest world height, m."""
    n_heights: int = 500
    """Heights, ``int((0.40 + 0.10) / 0.001)`` as in the official code."""
    radius_max: float = 0.075
    """Largest radius tried, m."""
    radius_min: float = 0.0025
    """Smallest radius tried, m."""
    n_radii: int = 145
    """Radii, ``int((0.15 - 0.005) / 0.001)`` as in the official code."""
    angle_max_deg: float = 359.0
    """Last angle of the circle, degrees (the official ``linspace(0, 359, 19)``)."""
    n_angles: int = 19
    """Points per circle."""

    def heights(self) -> np.ndarray:
        return np.linspace(self.height_min, self.height_max, num=self.n_heights)

    def radii(self) -> np.ndarray:
        return np.linspace(self.radius_max, self.radius_min, num=self.n_radii)

    def angles(self) -> np.ndarray:
        return np.radians(np.linspace(0.0, self.angle_max_deg, num=self.n_angles))


@dataclass(frozen=True, eq=False)
class LodeResult:
    """What LoDE measured.

    Attributes
    ----------
    status : {"ok", "failed"}
    reason : str
        Why it failed ("" when ok).
    width : float
        2 x the largest fitted radius, m (-1 when failed).
    height : float
        Span of the heights where a radius fitted, m (-1 when failed).
    capacity : float
        The seed's ``pi mean(r)^2 h``, m^3 (-1 when failed).
    slice_volume : float
        ``sum(pi r^2 dz)`` over the fitted heights, m^3 (-1 when failed).
    centroid : (3,) float
        The triangulated centroid, world m (NaN when it could not be found).
    heights : (n_heights,) float
        Scanned world heights, m.
    radii : (n_heights,) float
        Radius kept at each height, m (the smallest radius where none fitted).
    converged : (n_heights,) bool
        Whether a radius fitted at that height.
    """

    status: Literal["ok", "failed"]
    reason: str
    width: float
    height: float
    capacity: float
    slice_volume: float
    centroid: np.ndarray
    heights: np.ndarray
    radii: np.ndarray
    converged: np.ndarray

    @property
    def z_bottom(self) -> float:
        """Lowest fitted world height, m (NaN when none)."""
        return float(self.heights[self.converged][0]) if self.converged.any() else float("nan")

    @property
    def z_top(self) -> float:
        """Highest fitted world height, m (NaN when none)."""
        return float(self.heights[self.converged][-1]) if self.converged.any() else float("nan")


def _failed(reason: str, centroid=None, config: LodeConfig | None = None) -> LodeResult:
    cfg = config or LodeConfig()
    h = cfg.heights()
    c = np.full(3, np.nan) if centroid is None else np.asarray(centroid, float)
    return LodeResult("failed", reason, -1.0, -1.0, -1.0, -1.0, c, h,
                      np.full(h.shape, cfg.radius_min), np.zeros(h.shape, bool))


def mask_centroid(mask: np.ndarray) -> np.ndarray | None:
    """Moment centroid ``(u, v)`` of the largest outer contour of a mask (None if empty).

    Parameters
    ----------
    mask : (h, w) array
        Non-zero inside.

    Returns
    -------
    centroid : (2,) float or None
        Pixels; None when the mask has no contour of non-zero area.
    """
    import cv2

    m = (np.asarray(mask) != 0).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_TREE, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    largest = max(contours, key=cv2.contourArea)
    M = cv2.moments(largest)
    if M["m00"] == 0:
        return None
    return np.array([M["m10"] / M["m00"], M["m01"] / M["m00"]])


def lode_centroid(cameras: Sequence[Camera], masks: Sequence[np.ndarray]) -> np.ndarray | None:
    """World centroid triangulated (linear DLT, as ``cv2.triangulatePoints``) from mask centroids.

    Returns
    -------
    centroid : (3,) float or None
        None when a mask is empty or the triangulation fails.
    """
    uv = []
    for m in masks:
        c = mask_centroid(m)
        if c is None:
            return None
        uv.append(c)
    res = triangulate_points(list(cameras), np.array(uv)[:, None, :], refine=False)
    p = res.points[0]
    return p if np.all(np.isfinite(p)) else None


def circle_fits(cameras: Sequence[Camera], masks: Sequence[np.ndarray], centers: np.ndarray,
                radii: np.ndarray, angles: np.ndarray, *, e1: np.ndarray = np.array([1.0, 0, 0]),
                e2: np.ndarray = np.array([0, 1.0, 0])) -> np.ndarray:
    """Which circles project inside every mask, point by point as LoDE tests them.

    Parameters
    ----------
    cameras : sequence of Camera
    masks : sequence of (h, w) bool
    centers : (H, 3) float
        Circle centres, world m.
    radii : (R,) float
        m.
    angles : (A,) float
        Radians; point ``a`` of a circle is ``center + r (cos a e1 + sin a e2)``.
    e1, e2 : (3,) float
        Orthonormal directions spanning the circles' plane (LoDE: world x and y).

    Returns
    -------
    fits : (H, R) bool
        True where every point falls (truncated to integer pixels) inside every mask.

    Exact and cheap: each (centre, radius) is tested point by point, view by view, and dropped at
    its first point outside a mask, so most of the 1.4 M projections of a LoDE scan are never made.
    """
    # x_cam = R (c + r (cos a e1 + sin a e2)) + t separates into a per-centre part and a
    # per-(radius, angle) part.
    prep = []
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    for cam, m in zip(cameras, masks):
        R, t, K = cam.R, cam.t, cam.K
        base = centers @ R.T + t
        ring = np.cos(angles)[:, None] * (R @ e1) + np.sin(angles)[:, None] * (R @ e2)  # (A, 3)
        prep.append((base, ring, K, np.asarray(m, bool).ravel(), m.shape))
    hi, ri = (a.ravel() for a in np.meshgrid(np.arange(len(centers)), np.arange(len(radii)),
                                             indexing="ij"))
    for k in range(len(angles)):
        for base, ring, K, flat_mask, (h, w) in prep:
            if hi.size == 0:
                break
            xc = base[hi] + radii[ri][:, None] * ring[k]
            z = xc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                # cv2.projectPoints ignores the skew, and so does LoDE.
                u = K[0, 0] * (xc[:, 0] / z) + K[0, 2]
                v = K[1, 1] * (xc[:, 1] / z) + K[1, 2]
            ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
            # The official code truncates towards zero (numpy astype(int)).
            ui = np.trunc(np.where(ok, u, -1.0))
            vi = np.trunc(np.where(ok, v, -1.0))
            ok &= (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
            idx = np.where(ok, vi * w + ui, 0).astype(np.int64)
            ok &= flat_mask[idx]
            hi, ri = hi[ok], ri[ok]
    out = np.zeros((len(centers), len(radii)), bool)
    out[hi, ri] = True
    return out


def lode_scan(cameras: Sequence[Camera], masks: Sequence[np.ndarray], centroid: np.ndarray, *,
              config: LodeConfig = LodeConfig()) -> LodeResult:
    """The LoDE scan about the vertical line through ``centroid`` (vectorised).

    Parameters
    ----------
    cameras : sequence of Camera
        Two (or more) rgb cameras with extrinsics.
    masks : sequence of (h, w) array
        The container's mask in each camera, non-zero inside.
    centroid : (3,) float
        World point; only ``x, y`` are used.
    config : LodeConfig

    Returns
    -------
    LodeResult
    """
    cameras, masks = list(cameras), [np.asarray(m) != 0 for m in masks]
    if len(cameras) != len(masks) or len(cameras) < 2:
        raise ValueError(f"need two or more cameras and as many masks, got {len(cameras)}, {len(masks)}")
    heights, radii, angles = config.heights(), config.radii(), config.angles()
    c = np.asarray(centroid, dtype=np.float64).ravel()
    for cam, m in zip(cameras, masks):
        if m.shape != (cam.height, cam.width):
            raise ValueError(f"mask shape {m.shape} does not match the camera's {(cam.height, cam.width)}")
    centers = np.column_stack([np.full_like(heights, c[0]), np.full_like(heights, c[1]), heights])
    fits = circle_fits(cameras, masks, centers, radii, angles)
    converged = fits.any(axis=1)
    first = np.argmax(fits, axis=1)
    est = np.where(converged, radii[first], radii[-1])
    if not converged.any():
        return _failed("no circle fits inside all masks at any height", c, config)
    z = heights[converged]
    r = est[converged]
    height = float(z[-1] - z[0])
    dz = (config.height_max - config.height_min) / (config.n_heights - 1)
    return LodeResult(
        status="ok",
        reason="",
        width=float(2 * est.max()),
        height=height,
        capacity=float(np.pi * np.mean(r) ** 2 * height),
        slice_volume=float(np.sum(np.pi * r**2) * dz),
        centroid=c,
        heights=heights,
        radii=est,
        converged=converged,
    )


def lode(cameras: Sequence[Camera], masks: Sequence[np.ndarray], *,
         config: LodeConfig = LodeConfig()) -> LodeResult:
    """LoDE on two (or more) views: centroid triangulation, then :func:`lode_scan`.

    Returns ``status="failed"`` with the reason on empty masks or a failed triangulation.
    """
    cameras, masks = list(cameras), list(masks)
    if len(cameras) < 2 or len(cameras) != len(masks):
        return _failed(f"LoDE needs two views with masks, got {len(cameras)} camera(s), "
                       f"{len(masks)} mask(s)", config=config)
    for i, m in enumerate(masks):
        if m is None or not np.any(m):
            return _failed(f"mask {i} is empty", config=config)
    c = lode_centroid(cameras, masks)
    if c is None:
        return _failed("centroid triangulation failed", config=config)
    return lode_scan(cameras, masks, c, config=config)
