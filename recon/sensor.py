"""Sensor models of a RealSense D435-like camera: stereo depth noise, IR dot projector, noise.

Depth (active stereo between ir1 and ir2, reported in the ir1 frame):

- Disparity ``d = f B / z`` (f: ir1 focal length in pixels, B: baseline) is measured with a
  sub-pixel error of standard deviation ``subpixel``; to first order the depth error is
  ``sigma_z = z**2 * subpixel / (f * B)`` (:func:`depth_noise_std`), e.g. 1.9 mm at 1 m for
  f = 639 px, B = 50 mm, subpixel = 0.06.
- Depths are quantised to ``depth_unit`` (1 mm, uint16, 0 = invalid) like CCM's PNGs.
- Invalid: closer than ``min_depth`` or beyond ``max_depth``, random dropouts, stereo occlusion
  (the point is hidden from ir2; decided by the renderer), depth seen through a transparent
  surface (with probability ``through_dropout``).
- Flying pixels: a pixel on the far side of a depth edge takes an in-between depth (or none).

Noise is drawn from a :class:`NoisePool`: one block of random numbers per recording read at
random offsets, so that a frame's noise costs a slice, not a fresh draw. Each frame's noise is
white; two frames' noise fields are shifted copies of each other at worst.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = [
    "SensorConfig",
    "NoisePool",
    "depth_noise_std",
    "depth_from_range",
    "projector_dots",
]


@dataclass(frozen=True)
class SensorConfig:
    """Sensor parameters of one D435-like view (all imagers)."""

    baseline: float = 0.050
    """Stereo baseline between ir1 and ir2, m."""
    subpixel: float = 0.06
    """Standard deviation of the disparity error, pixels."""
    depth_unit: float = 0.001
    """Depth quantisation step, m (CCM: 1 mm)."""
    min_depth: float = 0.28
    """Closest valid depth, m (the D435's minimum range at 1280x720)."""
    max_depth: float = 10.0
    """Farthest valid depth, m."""
    dropout: float = 0.002
    """Probability that a valid pixel randomly reports no depth."""
    edge_jump: float = 0.04
    """Relative depth step between neighbours that makes a depth edge."""
    flying: float = 0.5
    """Probability that a pixel on the far side of a depth edge takes an in-between depth."""
    edge_invalid: float = 0.25
    """Probability that a pixel on the far side of a depth edge reports no depth."""
    rim_cos: float = 0.3
    """A transparent surface seen at |cos(incidence)| below this (grazing) returns its depth."""
    through_dropout: float = 0.5
    """Probability that depth seen through a transparent surface is invalid."""
    stereo_occlusion: bool = True
    """Invalidate depth where the point is hidden from ir2."""
    rgb_noise: float = 2.0
    """Standard deviation of rgb noise, 8-bit levels."""
    ir_noise: float = 2.5
    """Standard deviation of IR noise, 8-bit levels."""
    exposure: float = 1.0
    """Scale of the rgb image's linear intensity before gamma."""
    ir_gain: float = 1.0
    """Scale of the IR images."""
    projector_power: float = 2.0
    """Irradiance of a projector dot at 1 m on a surface facing it, relative to full scale."""
    ir_ambient: float = 0.75
    """Ambient IR illumination relative to full scale."""

    def __post_init__(self) -> None:
        for name in ("baseline", "subpixel", "depth_unit", "min_depth", "max_depth"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SensorConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("dropout", "flying", "edge_invalid", "through_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"SensorConfig.{name} must be a probability, got {getattr(self, name)}")
        if self.flying + self.edge_invalid > 1:
            raise ValueError("SensorConfig.flying + edge_invalid must not exceed 1")


def depth_noise_std(z: np.ndarray | float, *, focal: float, baseline: float, subpixel: float):
    """First-order depth noise of active stereo, m: ``z**2 * subpixel / (focal * baseline)``.

    Parameters
    ----------
    z : float or (n,) float
        Depth, m.
    focal : float
        Focal length of the depth imager, pixels.
    baseline : float
        m.
    subpixel : float
        Disparity noise, pixels.
    """
    return np.asarray(z, dtype=np.float64) ** 2 * subpixel / (focal * baseline)


class NoisePool:
    """A block of standard normal and uniform numbers read at random offsets.

    Parameters
    ----------
    rng : numpy Generator
    size : int
        Numbers of each kind; a request may not exceed it.
    """

    def __init__(self, rng: np.random.Generator, size: int):
        self.rng = rng
        self.size = int(size)
        self._normal = rng.standard_normal(self.size, dtype=np.float32)
        self._uniform = rng.random(self.size, dtype=np.float32)
        self._int8: dict[float, np.ndarray] = {}

    def fork(self, rng: np.random.Generator) -> "NoisePool":
        """A pool that shares these numbers but draws its offsets from ``rng``."""
        other = object.__new__(NoisePool)
        other.rng, other.size = rng, self.size
        other._normal, other._uniform, other._int8 = self._normal, self._uniform, self._int8
        return other

    def _offset(self, n: int) -> int:
        if n > self.size:
            raise ValueError(f"noise pool of {self.size} cannot serve {n} numbers")
        return int(self.rng.integers(0, self.size - n + 1))

    def normal(self, n: int) -> np.ndarray:
        """(n,) float32 standard normal (a read-only view)."""
        o = self._offset(n)
        return self._normal[o : o + n]

    def uniform(self, n: int) -> np.ndarray:
        """(n,) float32 uniform in [0, 1) (a read-only view)."""
        o = self._offset(n)
        return self._uniform[o : o + n]

    def int_normal(self, n: int, sigma: float) -> np.ndarray:
        """(n,) int16 normal noise of standard deviation ``sigma`` rounded to integers."""
        if sigma not in self._int8:
            self._int8[sigma] = np.clip(np.rint(self._normal * sigma), -127, 127).astype(np.int16)
        o = self._offset(n)
        return self._int8[sigma][o : o + n]


def depth_from_range(
    z: np.ndarray,
    *,
    focal: float,
    config: SensorConfig,
    pool: NoisePool,
    invalid: np.ndarray | None = None,
) -> np.ndarray:
    """The D435-like depth image of exact depths.

    Parameters
    ----------
    z : (h, w) float
        Exact depth (z in the ir1 frame), m; inf or NaN where nothing was hit.
    focal : float
        ir1 focal length, pixels (disparity = focal * baseline / z).
    config : SensorConfig
    pool : NoisePool
    invalid : (h, w) bool, optional
        Pixels the caller already knows report no depth (stereo occlusion, through glass).

    Returns
    -------
    depth : (h, w) uint16
        Depth in units of ``config.depth_unit`` (mm); 0 = invalid.
    """
    z = np.asarray(z, dtype=np.float32)
    h, w = z.shape
    n = h * w
    ok = np.isfinite(z) & (z >= config.min_depth) & (z <= config.max_depth)
    if invalid is not None:
        ok &= ~invalid
    zz = np.where(ok, z, np.float32(np.inf))

    # Far side of depth edges: the nearest 4-neighbour much closer than the pixel itself.
    import cv2

    cross = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.uint8)
    nb = cv2.erode(zz, cross, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    edge = ok & (nb < zz * np.float32(1 - config.edge_jump))
    zz = zz.ravel()
    ok = ok.ravel()
    ei = np.flatnonzero(edge.ravel())
    if ei.size:
        u = pool.uniform(ei.size)
        fly = u < config.flying
        bad = (u >= config.flying) & (u < config.flying + config.edge_invalid)
        a = pool.uniform(ei.size)
        near = nb.ravel()[ei]
        zz[ei[fly]] = near[fly] + a[fly] * (zz[ei[fly]] - near[fly])
        ok[ei[bad]] = False

    fb = np.float32(focal * config.baseline)
    disparity = fb / zz + np.float32(config.subpixel) * pool.normal(n)
    ok &= disparity > 0
    ok &= pool.uniform(n) >= config.dropout
    with np.errstate(divide="ignore", invalid="ignore"):
        counts = np.rint(fb / disparity / np.float32(config.depth_unit))
    counts = np.where(ok, np.clip(counts, 1, 65535), 0)
    return counts.astype(np.uint16).reshape(h, w)


@lru_cache(maxsize=1)
def _dot_table() -> tuple[np.ndarray, float, float, float]:
    """The projector's fixed pseudo-random dot pattern on a grid of normalised coordinates."""
    import cv2

    res = 0.001  # grid step in normalised projector coordinates (tan of the angle)
    x0, y0 = -1.1, -0.8  # covers about 95 x 77 degrees
    w, h = int(2.2 / res), int(1.6 / res)
    rng = np.random.default_rng(435)  # a device's pattern is fixed: a fixed seed
    spacing = 0.03
    gx, gy = np.meshgrid(np.arange(x0, -x0, spacing), np.arange(y0, -y0, spacing))
    px = gx.ravel() + rng.uniform(-0.45, 0.45, gx.size) * spacing
    py = gy.ravel() + rng.uniform(-0.45, 0.45, gy.size) * spacing
    img = np.zeros((h, w), np.float32)
    ix = np.clip(np.rint((px - x0) / res).astype(int), 0, w - 1)
    iy = np.clip(np.rint((py - y0) / res).astype(int), 0, h - 1)
    img[iy, ix] = rng.uniform(0.6, 1.0, ix.size)
    sigma = 2.0  # grid steps: 0.002 rad, 1.3 pixels at f = 640
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    img /= img.max()
    return img, x0, y0, res


def projector_dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Relative irradiance of the dot projector towards normalised directions.

    Parameters
    ----------
    x, y : (n,) float
        ``x / z`` and ``y / z`` in the projector frame (z forward); NaN is outside.

    Returns
    -------
    dots : (n,) float32
        In [0, 1]; 0 outside the projector's field of view.
    """
    img, x0, y0, res = _dot_table()
    h, w = img.shape
    with np.errstate(invalid="ignore"):
        fx = (np.asarray(x, np.float32) - np.float32(x0)) * np.float32(1 / res) + np.float32(0.5)
        fy = (np.asarray(y, np.float32) - np.float32(y0)) * np.float32(1 / res) + np.float32(0.5)
        inside = (fx >= 0) & (fx < w) & (fy >= 0) & (fy < h)
        fx[~inside] = 0
        fy[~inside] = 0
    flat = fy.astype(np.int32) * np.int32(w) + fx.astype(np.int32)
    out = img.reshape(-1)[flat]
    out[~inside] = 0
    return out
