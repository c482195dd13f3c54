"""Sensor models of a RealSense D435-like camera: stereo depth noise, IR dot projector, noise,
depth registration.

Depth (active stereo between ir1 and ir2, measured in the ir1 frame):

- Disparity ``d = f B / z`` (f: ir1 focal length in pixels, B: baseline) is measured with a
  sub-pixel error of standard deviation ``subpixel``; to first order the depth error is
  ``sigma_z = z**2 * subpixel / (f * B)`` (:func:`depth_noise_std`), e.g. 1.9 mm at 1 m for
  f = 639 px, B = 50 mm, subpixel = 0.06.
- On top of it (:class:`SensorState`, drawn per view and recording): a smooth random disparity
  error (``depth_lowfreq``: blobs of several mm that grow with z**2, as the real CCM table shows)
  and a depth scale error (``depth_scale_error``: D435s are off by up to 1-2 %).
- Depths are quantised to ``depth_unit`` (1 mm, uint16, 0 = invalid) like CCM's PNGs.
- Invalid: closer than ``min_depth`` or beyond ``max_depth``, holes (``dropout`` starts one,
  ``hole_growth`` grows it), stereo occlusion (the point is hidden from ir2; decided by the
  renderer), depth seen through a transparent surface (with probability ``through_dropout``).
- Depth edges: ramps of mixed pixels ``edge_ramp`` px wide (optionally with invalid runs,
  ``edge_ramp_invalid``), invalid where ir2 or the rgb imager cannot see, and no isolated
  (flying) pixels, as in the real CCM depth; the clean
  sensor (:meth:`SensorConfig.ideal`) instead gives a pixel on the far side of an edge an
  in-between depth (``flying``) or none (``edge_invalid``).
- Registration (``SensorConfig.depth_registration``): CCM's depth is aligned to the rgb imager,
  like librealsense's ``rs2::align(RS2_STREAM_COLOR)``: :func:`align_depth` back-projects each
  valid ir1 pixel at its (quantised, noisy) depth, projects it into the rgb imager and keeps,
  per rgb pixel, the nearest surface and on it the point projected closest to the pixel centre
  (so the noise keeps its ir1 statistics); rgb pixels nothing lands on (the occlusion shadow
  beside a nearer object, which ir1 cannot see) report 0. The result is z in the rgb frame,
  re-quantised to 1 mm. The realistic sensor registers to an rgb imager whose principal point
  is off by ``registration_offset`` px (the device's own ir1-to-rgb calibration error).

Images: white noise, coarse noise (``*_noise_coarse``, correlated over ``noise_cell`` px: what
survives the mp4 encoder), vignetting, and the projector's dot lattice in IR.

Noise is drawn from a :class:`NoisePool`: one block of random numbers read at random offsets
(drawn from each recording's own generator), so that a frame's noise costs a slice, not a
fresh draw. Each frame's noise is
white; two frames' noise fields are shifted copies of each other at worst.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np

from calib.camera import Camera

__all__ = [
    "SensorConfig",
    "SensorState",
    "draw_sensor_state",
    "align_depth",
    "NoisePool",
    "depth_noise_std",
    "depth_from_range",
    "projector_dots",
]


@dataclass(frozen=True)
class SensorConfig:
    """Sensor parameters of one D435-like view (all imagers).

    The defaults are fitted to the real CCM id12 frames (``bench/sim_vs_real.py``; the table
    in the README): correlated depth error, per-camera depth scale error, ramps of mixed pixels
    with invalid runs at depth edges, a depth-to-rgb registration offset, the projector's dot
    lattice, vignetting and noise that survives the mp4 encoder. :meth:`ideal` is the clean
    sensor of earlier versions (white noise, 1-pixel edge effects, exact registration), for
    tests that need exact answers. Pixel sizes are at the full 1280x720 resolution and scale
    with the image (with the IR focal length).
    Every random draw comes from the view's generator (seeded by the recording).
    """

    baseline: float = 0.050
    """Stereo baseline between ir1 and ir2, m."""
    subpixel: float = 0.028
    """Standard deviation of the (white, per pixel) disparity error, pixels. Fitted to the id12
    table's pixel noise where a 9 x 9 window lies wholly on it (0.97 mm high-pass std at
    1.3-1.5 m; 0.018, fitted when the statistic also read the ramps at the table's outline,
    gave 0.86)."""
    depth_unit: float = 0.001
    """Depth quantisation step, m (CCM: 1 mm)."""
    min_depth: float = 0.28
    """Closest valid depth, m (the D435's minimum range at 1280x720)."""
    max_depth: float = 10.0
    """Farthest valid depth, m."""
    dropout: float = 0.0001
    """Probability that a valid pixel starts a hole (reports no depth). Fitted to the holes of
    the id12 table in the rgb-registered depth (32 per megapixel, 1 px), where many one-pixel
    holes of ir1 are filled by a neighbouring ir1 pixel."""
    hole_growth: float = 0.02
    """Probability that each 4-neighbour of a hole's first pixel joins it."""
    edge_jump: float = 0.04
    """Relative depth step between neighbours that makes a depth edge."""
    flying: float = 0.0
    """Probability that a pixel on the far side of a depth edge takes an in-between depth (an
    isolated flying pixel; the real D435 makes ramps instead: ``edge_ramp``)."""
    edge_invalid: float = 0.0
    """Probability that a pixel on the far side of a depth edge reports no depth (the clean
    sensor's model). The realistic sensor's edges lose depth where ir2 or the rgb imager cannot
    see (stereo occlusion, the registration's shadow), which alone gives the invalid share near
    the id12 depth edges; random pixels along steps smaller than 10 cm read as holes of the
    table, which the real one hardly has."""
    edge_ramp: float = 4.0
    """Half-width r (px) of the ramp of mixed pixels across depth edges: each valid pixel
    within r of a surface more than ``edge_jump`` nearer or farther takes the mean disparity
    of the valid pixels of its (2 r + 1)^2 window, as the stereo matcher's window does (0:
    steps)."""
    edge_ramp_invalid: float = 0.0
    """Share of the ramp that reports no depth, in runs (4 px cells) along the edge (0: none;
    in the synthetic frames of the id12 rig such runs, inside the ramp and apart from the edge,
    are holes of 5-20 px that the real table does not show)."""
    lone_jump: float = 0.045
    """A valid pixel whose four neighbours all differ from it by more than this (m) reports no
    depth, before and after registration (the D435's filters: the real CCM depth has no flying
    pixels, even on steep diagonal ramps); 0: kept. Applied with ``edge_ramp`` > 0."""
    depth_lowfreq: float = 0.22
    """Standard deviation (disparity px) of a smooth random disparity error per view and
    recording: blobs of a few mm that grow with the square of the range (13 mm at 1.4 m, of which a
    plane fitted to a table absorbs half)."""
    depth_lowfreq_size: float = 28.0
    """Correlation length of that error, px."""
    depth_scale_error: float = 0.008
    """Standard deviation of the per-camera relative depth scale error (clipped to +-2 %)."""
    registration_offset: tuple[float, float] = (0.0, 0.8)
    """Range (px) of the length of the depth-to-rgb registration error per view (random
    direction): the depth lands that far from where the rgb sees the same point."""
    rim_cos: float = 0.3
    """A transparent surface seen at |cos(incidence)| below this (grazing) returns its depth."""
    through_dropout: float = 0.5
    """Probability that depth seen through a transparent surface is invalid."""
    through_cell: float = 6.0
    """Size (px) of the patches in which depth through glass is lost together (0 or 1: each
    pixel on its own)."""
    stereo_occlusion: bool = True
    """Invalidate depth where the point is hidden from ir2."""
    rgb_noise: float = 1.0
    """Standard deviation of white rgb noise, 8-bit levels."""
    ir_noise: float = 2.5
    """Standard deviation of white IR noise, 8-bit levels."""
    rgb_noise_coarse: float = 7.0
    """Standard deviation of rgb noise correlated over ``noise_cell`` px and equal in the three
    colours (what of a real sensor's noise survives the video encoder: luma noise; the mp4
    encoder removes white noise)."""
    rgb_noise_chroma: float = 1.5
    """Standard deviation of the part of that coarse noise that differs between the colours."""
    ir_noise_coarse: float = 4.0
    """The same for IR."""
    noise_cell: float = 4.0
    """Cell size (px) of the coarse noise, bilinearly interpolated."""
    rgb_vignetting: float = 0.75
    """Relative fall-off of the rgb image at its corners (quadratic in the radius)."""
    ir_vignetting: float = 0.8
    """The same for IR (the real CCM IR images are dark in the corners: their 1st percentile
    is 22 DN; 0.65 gave 31)."""
    exposure: float = 1.0
    """Scale of the rgb image's linear intensity before gamma."""
    ir_gain: float = 2.4
    """Scale of the IR images."""
    projector_power: float = 0.33
    """Irradiance of a projector dot at 1 m on a surface facing it, relative to full scale."""
    ir_ambient: float = 0.55
    """Ambient IR illumination relative to full scale."""
    dot_pattern: Literal["lattice", "random"] = "lattice"
    """The projector's dots: a dense, nearly regular lattice of soft dots (as the real CCM IR
    shows) or the sparse pseudo-random sharp dots of earlier versions."""
    depth_registration: Literal["rgb", "ir1"] = "rgb"
    """Imager whose pixel grid the depth is on (CCM depth is aligned to the colour imager)."""

    def __post_init__(self) -> None:
        for name in ("baseline", "subpixel", "depth_unit", "min_depth", "max_depth", "noise_cell",
                     "depth_lowfreq_size"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SensorConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("dropout", "flying", "edge_invalid", "through_dropout", "hole_growth", "edge_ramp_invalid",
                     "rgb_vignetting", "ir_vignetting"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"SensorConfig.{name} must be a probability, got {getattr(self, name)}")
        for name in ("edge_ramp", "lone_jump", "through_cell", "depth_lowfreq", "depth_scale_error", "rgb_noise", "ir_noise",
                     "rgb_noise_coarse", "rgb_noise_chroma", "ir_noise_coarse"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SensorConfig.{name} must be >= 0, got {getattr(self, name)}")
        lo, hi = self.registration_offset
        if not 0 <= lo <= hi:
            raise ValueError(f"SensorConfig.registration_offset must be a range 0 <= lo <= hi, got {lo, hi}")
        if self.flying + self.edge_invalid > 1:
            raise ValueError("SensorConfig.flying + edge_invalid must not exceed 1")
        if self.depth_registration not in ("rgb", "ir1"):
            raise ValueError(f"SensorConfig.depth_registration must be 'rgb' or 'ir1', "
                             f"got {self.depth_registration!r}")
        if self.dot_pattern not in ("lattice", "random"):
            raise ValueError(f"SensorConfig.dot_pattern must be 'lattice' or 'random', got {self.dot_pattern!r}")

    @classmethod
    def ideal(cls, **changes) -> "SensorConfig":
        """The clean sensor: white disparity noise, iid dropouts, one-pixel flying pixels and
        dropouts at depth edges, exact calibration within the device, no vignetting, white
        image noise, sparse random projector dots (the defaults of earlier versions);
        ``changes`` override fields."""
        base = dict(subpixel=0.06, dropout=0.002, hole_growth=0.0, flying=0.5, edge_invalid=0.25, edge_ramp=0.0,
                    edge_ramp_invalid=0.0, lone_jump=0.0, through_cell=0.0, depth_lowfreq=0.0, depth_scale_error=0.0, registration_offset=(0.0, 0.0),
                    rgb_noise_coarse=0.0, ir_noise_coarse=0.0, rgb_vignetting=0.0, ir_vignetting=0.0,
                    rgb_noise=2.0, ir_gain=1.0, projector_power=2.0,
                    ir_ambient=0.75, dot_pattern="random")
        base.update(changes)
        return cls(**base)


@dataclass(frozen=True, eq=False)
class SensorState:
    """What one view's sensor drew for one recording (fixed over its frames).

    Attributes
    ----------
    depth_scale : float
        Measured depth / true depth (1 + the relative scale error).
    registration_offset : (2,) float
        (du, dv), px of the rendered image: the depth registered to rgb pixel (u, v) is the
        depth of what rgb sees at (u - du, v - dv).
    lowfreq : (h, w) float32 or None
        The smooth disparity error of the depth imager, px.
    px_scale : float
        Depth imager focal length / 640 px: how the config's pixel sizes scale.
    """

    depth_scale: float = 1.0
    registration_offset: tuple[float, float] = (0.0, 0.0)
    lowfreq: np.ndarray | None = None
    px_scale: float = 1.0

    def record(self) -> dict:
        """The drawn values for the ground truth (JSON-ready)."""
        lf = self.lowfreq
        return {"depth_scale": self.depth_scale,
                "depth_to_rgb_offset_px": [float(x) for x in self.registration_offset],
                "lowfreq_disparity_std_px": 0.0 if lf is None else float(lf.std()),
                "px_scale": self.px_scale}


def draw_sensor_state(config: SensorConfig, rng: np.random.Generator, shape: tuple[int, int], *,
                      focal: float = 640.0) -> SensorState:
    """Draw one view's per-recording sensor errors; ``shape`` (h, w) and ``focal`` (px) of the
    depth imager: pixel sizes scale with ``focal / 640`` (the D435's IR focal length at
    1280x720), so that a crop keeps them and a scaled image scales them."""
    import cv2

    h, w = shape
    px = focal / 640.0
    scale = 1.0 + float(np.clip(rng.normal() * config.depth_scale_error, -0.02, 0.02))
    lo, hi = config.registration_offset
    length, angle = float(rng.uniform(lo, hi)) * px, float(rng.uniform(0, 2 * np.pi))
    offset = (length * np.cos(angle), length * np.sin(angle))
    lowfreq = None
    if config.depth_lowfreq > 0:
        cell = max(config.depth_lowfreq_size * px, 2.0)
        gh, gw = int(np.ceil(h / cell)) + 3, int(np.ceil(w / cell)) + 3
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        big = cv2.resize(grid, (int(round(gw * cell)), int(round(gh * cell))), interpolation=cv2.INTER_CUBIC)
        oy, ox = int(cell), int(cell)
        lowfreq = np.ascontiguousarray(big[oy : oy + h, ox : ox + w])
        lowfreq *= np.float32(config.depth_lowfreq / max(float(lowfreq.std()), 1e-6))
    return SensorState(depth_scale=scale, registration_offset=offset, lowfreq=lowfreq, px_scale=px)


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
    state: SensorState | None = None,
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
    state : SensorState, optional
        The view's drawn errors (scale, smooth disparity error); none when omitted.

    Returns
    -------
    depth : (h, w) uint16
        Depth in units of ``config.depth_unit`` (mm); 0 = invalid.
    """
    import cv2

    from . import _kernels

    state = SensorState() if state is None else state
    z = np.asarray(z, dtype=np.float32)
    h, w = z.shape
    inv = np.zeros((h, w), bool) if invalid is None else np.asarray(invalid, bool)
    zz = _kernels.valid_depth(z, inv, np.float32(config.min_depth), np.float32(config.max_depth))
    # Far side of depth edges: the nearest 4-neighbour much closer than the pixel itself.
    cross = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.uint8)
    nb = cv2.erode(zz, cross, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    f32 = np.float32
    fb = f32(focal * config.baseline)
    r = int(round(config.edge_ramp * state.px_scale))
    if r > 0:
        # The matcher's window straddles the edge: on the far side, within r of a nearer
        # surface, a pixel reports the window's mean disparity (a ramp); runs of it none.
        k = 2 * r + 1
        square = np.ones((k, k), np.uint8)
        disp, far = _kernels.disparity_of(zz, fb)
        # Nearest (largest disparity) and farthest valid surface within the window.
        d_max = cv2.dilate(disp, square, borderType=cv2.BORDER_CONSTANT, borderValue=0)
        d_min = cv2.erode(far, square, borderType=cv2.BORDER_CONSTANT, borderValue=1e9)
        cell = max(int(round(4 * state.px_scale)), 1)
        cw, ch = w // cell + 1, h // cell + 1
        zz = _kernels.edge_ramp(zz, disp, d_max, d_min, r, f32(1 - config.edge_jump), fb,
                                pool.uniform(cw * ch), cw, cell, f32(config.edge_ramp_invalid),
                                f32(config.lone_jump if config.lone_jump > 0 else np.inf))
    edges = _kernels.depth_edges(zz, nb, f32(1 - config.edge_jump))
    u_edge = pool.uniform(edges.size)
    a_edge = pool.uniform(edges.size)
    lowfreq = np.zeros(0, np.float32) if state.lowfreq is None else state.lowfreq.reshape(-1)
    return _kernels.depth_counts(zz, nb, edges, u_edge, a_edge, f32(config.flying), f32(config.edge_invalid),
                                 fb, f32(config.subpixel), pool.normal(h * w),
                                 pool.uniform(h * w), f32(config.dropout), f32(config.depth_unit), lowfreq,
                                 f32(config.hole_growth), fb * f32(state.depth_scale))


_ALIGN_RAYS: dict = {}


def _aligned_rays(src: Camera, dst: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Per ``src`` pixel (row-major), the ``dst``-frame point at src depth z is ``z * a + b``.

    Returns ``a`` (3, h * w) float32 (the pixel's ray scaled to unit src z, rotated into dst's
    frame) and ``b`` (3,) float32 (src's centre in dst's frame). Cached: the calibrations repeat
    from recording to recording.
    """
    R = dst.R @ src.R.T
    b = dst.R @ src.center + dst.t
    key = (src.K.tobytes(), src.dist.tobytes(), src.width, src.height, R.tobytes(), b.tobytes())
    hit = _ALIGN_RAYS.get(key)
    if hit is not None:
        return hit
    if src.intrinsics.has_distortion:
        v, u = np.mgrid[0 : src.height, 0 : src.width]
        xy = src.intrinsics.pixels_to_normalised(np.column_stack([u.ravel(), v.ravel()]))
        a = np.ascontiguousarray(R[:, :2] @ xy.T + R[:, 2:3], dtype=np.float32)
    else:  # x depends on the column and y on the row (plus skew): sums of broadcast vectors
        K = src.K
        yr = (np.arange(src.height) - K[1, 2]) / K[1, 1]
        xc = (np.arange(src.width) - K[0, 2]) / K[0, 0]
        xr = -K[0, 1] / K[0, 0] * yr  # skew's share of x, per row
        a = np.empty((3, src.height, src.width), np.float32)
        for k in range(3):
            a[k] = (R[k, 0] * xc)[None, :].astype(np.float32)
            a[k] += (R[k, 0] * xr + R[k, 1] * yr + R[k, 2])[:, None].astype(np.float32)
        a = a.reshape(3, -1)
    out = (a, b.astype(np.float32))
    if len(_ALIGN_RAYS) >= 8:
        _ALIGN_RAYS.clear()
    _ALIGN_RAYS[key] = out
    return out


def align_depth(depth: np.ndarray, src: Camera, dst: Camera, *, depth_unit: float = 0.001,
                same_surface: float = 0.04) -> np.ndarray:
    """Register a depth image to another imager's pixel grid (librealsense's ``rs2::align``).

    Each valid ``src`` pixel is back-projected at its depth (pixel centre, ``src`` intrinsics),
    moved into ``dst``'s frame and projected. Every ``dst`` pixel takes the nearest surface among
    the points whose projection lies within one pixel of its centre in both directions (the
    points of the 2 x 2 cells around it): those within ``same_surface`` (relative) of the nearest
    point's depth are one surface, and of them the point projected closest to the pixel centre
    gives its depth. So a nearer object hides what lies behind it, the ``dst`` pixels no point
    reaches stay invalid (occlusion shadows, beyond ``src``'s field of view), and on one surface
    each pixel gets one point's depth: the noise keeps the ``src`` statistics (a plain minimum
    over overlapping footprints would bias it towards the camera and shrink it). As long as
    neighbouring ``src`` pixels land less than 2 ``dst`` pixels apart (D435 ir1 to rgb: 1.44) the
    2 x 2 cells always hold a point of a continuous surface: no pinholes.

    Two differences from librealsense's ``align``: it writes the minimum depth over overlapping
    footprints of 2-3 pixels (biased towards the camera, see above), and it writes the source
    imager's z unchanged; here z is recomputed in ``dst``'s frame (on the real CCM calibrations,
    with rgb rotated 0.5-0.7 degrees from ir1, the two differ by up to 4-10 mm at 1 m at the
    corners of the rgb image).

    Parameters
    ----------
    depth : (h, w) uint16
        Depth of ``src`` (z in its frame) in units of ``depth_unit``; 0 = invalid.
    src, dst : Camera
        The imager the depth was measured by and the one to register to (e.g. ir1 and rgb).
    depth_unit : float
        m per count, in and out.
    same_surface : float
        Relative depth difference within which two points count as one surface.

    Returns
    -------
    aligned : (dst.height, dst.width) uint16
        z in ``dst``'s frame, re-quantised to ``depth_unit``; 0 = invalid.
    """
    depth = np.asarray(depth)
    if depth.shape != (src.height, src.width):
        raise ValueError(f"depth of shape {depth.shape} does not match the {src.width}x{src.height} "
                         f"source imager")
    from . import _kernels

    a, b = _aligned_rays(src, dst)
    flat = np.ascontiguousarray(depth.reshape(-1))
    w, h = dst.width, dst.height
    # A point projected at (u, v) lies within one pixel (in x and in y) of the centres of pixels
    # floor(u) and floor(u) + 1 (centres at integer coordinates), likewise in v: it goes to
    # cell (floor u, floor v), whose z-buffer keeps the nearest point (two points share a cell
    # only where one hides the other) and its offset in the cell. Pixel (x, y) then chooses among
    # cells (x - 1..x, y - 1..y).
    f32 = np.float32
    if dst.intrinsics.has_distortion:  # normalised coordinates (an identity K), then distorted
        Z, x, y = _kernels.align_project_pinhole(flat, a, b, f32(depth_unit), f32(1), f32(0), f32(0), f32(1), f32(0))
        uv = dst.intrinsics.normalised_to_pixels(np.column_stack([x, y])).astype(np.float32)
        u, v = np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1])
    else:
        K = dst.K.astype(np.float32)
        Z, u, v = _kernels.align_project_pinhole(flat, a, b, f32(depth_unit), K[0, 0], K[0, 1], K[0, 2], K[1, 1],
                                                 K[1, 2])
    zbuf, sub = _kernels.align_splat(Z, u, v, w, h)
    return _kernels.align_resolve(zbuf, sub, w, h, np.float32(1 + same_surface), np.float32(1 / depth_unit))


@lru_cache(maxsize=2)
def _dot_table(pattern: str = "random") -> tuple[np.ndarray, float, float, float]:
    """The projector's fixed dot pattern on a grid of normalised coordinates: ``"random"``,
    sparse jittered dots (0.03 apart, about 19 px at f = 640), or ``"lattice"``, a dense
    staggered lattice (0.021 apart, 13 px) with little jitter, as the real CCM IR shows."""
    import cv2

    res = 0.001  # grid step in normalised projector coordinates (tan of the angle)
    x0, y0 = -1.1, -0.8  # covers about 95 x 77 degrees
    w, h = int(2.2 / res), int(1.6 / res)
    rng = np.random.default_rng(435)  # a device's pattern is fixed: a fixed seed
    if pattern == "lattice":
        spacing, jitter, lo = 0.021, 0.06, 0.75
    else:
        spacing, jitter, lo = 0.03, 0.45, 0.6
    gx, gy = np.meshgrid(np.arange(x0, -x0, spacing), np.arange(y0, -y0, spacing))
    if pattern == "lattice":
        gx = gx + (np.arange(gx.shape[0])[:, None] % 2) * spacing / 2  # staggered rows
    px = gx.ravel() + rng.uniform(-jitter, jitter, gx.size) * spacing
    py = gy.ravel() + rng.uniform(-jitter, jitter, gy.size) * spacing
    img = np.zeros((h, w), np.float32)
    ix = np.clip(np.rint((px - x0) / res).astype(int), 0, w - 1)
    iy = np.clip(np.rint((py - y0) / res).astype(int), 0, h - 1)
    img[iy, ix] = rng.uniform(lo, 1.0, ix.size)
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
    from . import _kernels

    img, x0, y0, res = _dot_table()
    with np.errstate(invalid="ignore"):
        x = np.ascontiguousarray(x, np.float32).reshape(-1)
        y = np.ascontiguousarray(y, np.float32).reshape(-1)
    return _kernels.projector_dots(img, np.float32(x0), np.float32(y0), np.float32(1 / res), x, y)
