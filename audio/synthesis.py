"""Synthetic CCM-like recordings: 8-channel audio of pouring, shaking and handling, exact labels.

The real CCM audio cannot be downloaded here, so the filling classifiers train and are measured on
these clips. Each cue that separates the labels comes from a physical model, and everything else
(pour rate, durations, loudness, positions, room) is drawn at random:

- Water poured: Minnaert bubbles (``f = 3.29 / a``, damping ``0.043 f + 0.0014 f**1.5``, a rising
  chirp as they near the surface) and jet splash noise, under the quarter-wave resonance of the air
  column above the liquid, ``f = c / (4 (L + 0.62 r))``, which rises as the liquid does and stops
  at the frequency of the level. The jet drums on the bare bottom until a pool forms.
- Rice and pasta poured: granular impacts (rice: thousands of small, bright, short ones a second;
  pasta: tens of louder, lower, ringing ones), at a rate set by the volume flow, ringing the
  container's walls until the pile covers the bottom, softer as the pile rises (shorter fall),
  coloured by the (more damped) air column above the pile.
- Shaken (scenario 2): bursts of impacts at each stroke of a 2-4 Hz shake; the number of grains is
  the content, the impact speed comes from the free travel ``(1 - fill) H`` and the spread of
  arrival times from the depth of the bed; closed boxes ring at the half-wave mode of the free air.
  Water is sloshed instead (splashes and a few large bubbles under the level's air column).
- Empty: handling only (grip rubbing, taps, footsteps), under the empty cavity's resonance.
- Every clip: handling noise, footsteps now and then, room noise (pink to brown, partly coherent
  across the array), mains hum, a short reverb, per-mic gains, and the inter-mic delays of a
  15 cm radius circular 8-mic array for sources at a distance (fractional delays, frequency
  domain). Loudness is normalised to a random level and pour rates vary by person and container,
  so neither loudness nor duration alone gives the label away.

CCM codes: filling type 0 none, 1 pasta, 2 rice, 3 water; level 0 (0 %), 1 (50 %), 2 (90 %);
scenario 0 pour into a container on the table, 1 pour into a held container, 2 shake (granular),
slosh (water) or handle (none). SI units throughout (m, s, m^3, Hz).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.fft
from scipy import signal

from .io import Audio

__all__ = [
    "SPEED_OF_SOUND",
    "END_CORRECTION",
    "MIC_ARRAY_RADIUS",
    "LEVEL_FRACTIONS",
    "ContainerAcoustics",
    "SyntheticClip",
    "ccm_container_acoustics",
    "random_container_acoustics",
    "ccm_filling_combinations",
    "fill_height",
    "air_column_frequency",
    "cavity_resonance",
    "minnaert_frequency",
    "bubble_damping",
    "mic_array_positions",
    "propagation_delays",
    "fractional_delay",
    "synthesize_clip",
    "synthesize_labelled_clip",
    "synthesize_ccm_like_set",
]

SPEED_OF_SOUND = 343.0
"""m/s, air at about 20 C."""
END_CORRECTION = 0.62
"""Open-end correction of a flanged-ish tube, in units of its radius."""
MIC_ARRAY_RADIUS = 0.15
"""m, radius of the CCM circular 8-microphone array."""
LEVEL_FRACTIONS = {0: 0.0, 1: 0.5, 2: 0.9}
"""CCM filling-level code to the filled fraction of the container's volume."""

_GRAVITY = 9.81
_BLOCK = 256  # samples per control block: the rate at which time-varying physics is updated
_MINNAERT = 3.29  # Hz m


# --------------------------------------------------------------------------------------------
# Containers


@dataclass(frozen=True)
class ContainerAcoustics:
    """The cavity of a container, as the sound sees it: a frustum (cups, glasses) or a prism (boxes).

    Parameters
    ----------
    height : float
        m, inner height of the cavity.
    radius_top : float
        m, inner radius at the rim (boxes: radius of the circle with the area of the section).
    radius_bottom : float
        m, inner radius at the bottom (boxes: equal to ``radius_top``).
    kind : {"cup", "glass", "box"}
    capacity : float
        m^3, volume of the cavity.
    """

    height: float
    radius_top: float
    radius_bottom: float
    kind: Literal["cup", "glass", "box"]
    capacity: float

    def __post_init__(self) -> None:
        if self.kind not in ("cup", "glass", "box"):
            raise ValueError(f"kind must be 'cup', 'glass' or 'box', got {self.kind!r}")
        for name in ("height", "radius_top", "radius_bottom", "capacity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


# Official CCM annotation (ccm_train_annotation.csv) of containers 1..9: kind, width at the top,
# width at the bottom, height, depth (mm; -1 for round containers) and capacity (mL). Outer
# dimensions; the cavities below are derived from them by _cavity_from_annotation.
_CCM_ANNOTATION: dict[int, tuple[str, float, float, float, float, float]] = {
    1: ("cup", 98.0, 61.0, 119.0, -1.0, 520.0),  # red cup
    2: ("cup", 69.0, 42.0, 72.0, -1.0, 185.0),  # small white cup
    3: ("cup", 69.0, 39.0, 85.0, -1.0, 202.0),  # small transparent cup
    4: ("glass", 88.0, 56.0, 91.0, -1.0, 296.0),  # green glass
    5: ("glass", 81.0, 67.0, 136.0, -1.0, 363.0),  # wine glass (stemmed)
    6: ("glass", 49.0, 59.0, 175.0, -1.0, 128.0),  # champagne flute (stemmed)
    7: ("box", 193.0, 193.0, 241.0, 69.0, 3209.397),  # cereal box
    8: ("box", 135.0, 135.0, 164.0, 56.0, 1239.84),  # biscuit box
    9: ("box", 80.0, 80.0, 131.0, 45.0, 471.6),  # tea box
}
_STEMMED = {5, 6}
_STEM_TAPER = 0.6  # bowl radius at its bottom / at its rim, for stemmed glasses


def _frustum_volume(height: float, r_top: float, r_bottom: float) -> float:
    return math.pi * height / 3.0 * (r_top**2 + r_top * r_bottom + r_bottom**2)


def _cavity_from_annotation(container_id: int) -> ContainerAcoustics:
    kind, w_top, w_bottom, height, depth, capacity_ml = _CCM_ANNOTATION[container_id]
    capacity = capacity_ml * 1e-6
    if kind == "box":
        # The boxes' annotated capacity is exactly width x depth x height.
        r = math.sqrt(w_top * 1e-3 * depth * 1e-3 / math.pi)
        return ContainerAcoustics(height * 1e-3, r, r, "box", capacity)
    r_top = w_top / 2e3
    # For stemmed glasses the annotated bottom width is the foot: the bowl tapers instead.
    r_bottom = r_top * _STEM_TAPER if container_id in _STEMMED else w_bottom / 2e3
    # Cavity height from the capacity (walls and base are thick; stems are not cavity). When that
    # comes out taller than the container, keep the height and widen the radii to hold it.
    h = capacity / _frustum_volume(1.0, r_top, r_bottom)
    h_max = height * 1e-3
    if h > h_max:
        s = math.sqrt(capacity / _frustum_volume(h_max, r_top, r_bottom))
        h, r_top, r_bottom = h_max, r_top * s, r_bottom * s
    return ContainerAcoustics(h, r_top, r_bottom, kind, capacity)


def ccm_container_acoustics(container_id: int) -> ContainerAcoustics:
    """The cavity of CCM training container 1..9 (cups 1-3, glasses 4-6, boxes 7-9).

    Derived from the official annotation (outer widths, height, depth, capacity): round
    containers are frustums whose height makes the annotated capacity (capped at the outer height,
    radii widened to fit); the stemmed glasses 5 and 6 get a bowl that tapers to 0.6 of the rim
    radius (their annotated bottom width is the foot); boxes are prisms with the equivalent radius
    ``sqrt(width depth / pi)``.

    Raises
    ------
    ValueError
        For an id outside 1..9.
    """
    if container_id not in _CCM_ANNOTATION:
        raise ValueError(f"CCM training containers are 1..9, got container id {container_id}")
    return _cavity_from_annotation(container_id)


def random_container_acoustics(
    rng: np.random.Generator, *, kind: Literal["cup", "glass", "box"] | None = None
) -> ContainerAcoustics:
    """A random household container of the CCM kinds, sized like CCM's (about 0.1 to 3.5 L).

    Parameters
    ----------
    rng : numpy Generator
    kind : {"cup", "glass", "box"}, optional
        Drawn uniformly when None.
    """
    if kind is None:
        kind = ("cup", "glass", "box")[int(rng.integers(3))]
    if kind == "cup":
        h, r_top = rng.uniform(0.06, 0.13), rng.uniform(0.03, 0.05)
        r_bottom = r_top * rng.uniform(0.55, 0.9)
    elif kind == "glass":
        h, r_top = rng.uniform(0.07, 0.15), rng.uniform(0.022, 0.045)
        r_bottom = r_top * rng.uniform(0.5, 1.0)
    elif kind == "box":
        width, depth, h = rng.uniform(0.06, 0.2), rng.uniform(0.035, 0.08), rng.uniform(0.1, 0.26)
        r_top = r_bottom = math.sqrt(width * depth / math.pi)
    else:
        raise ValueError(f"kind must be 'cup', 'glass', 'box' or None, got {kind!r}")
    return ContainerAcoustics(h, r_top, r_bottom, kind, _frustum_volume(h, r_top, r_bottom))


def ccm_filling_combinations(kind: Literal["cup", "glass", "box"]) -> tuple[tuple[int, int], ...]:
    """The (filling type, filling level) pairs CCM records for a container kind.

    Empty only at level 0; pasta, rice and water at 50 % and 90 %; no water in boxes.
    """
    if kind not in ("cup", "glass", "box"):
        raise ValueError(f"kind must be 'cup', 'glass' or 'box', got {kind!r}")
    types = (1, 2) if kind == "box" else (1, 2, 3)
    return ((0, 0),) + tuple((t, lv) for t in types for lv in (1, 2))


# --------------------------------------------------------------------------------------------
# Closed forms


def fill_height(container: ContainerAcoustics, fraction: float | np.ndarray) -> float | np.ndarray:
    """Height of contents that fill ``fraction`` of the cavity's volume.

    Parameters
    ----------
    container : ContainerAcoustics
    fraction : float or (k,) float
        In [0, 1], of the volume.

    Returns
    -------
    height : float or (k,) float
        m above the bottom of the cavity.
    """
    f = np.clip(np.asarray(fraction, dtype=float), 0.0, 1.0)
    r0, r1, h = container.radius_bottom, container.radius_top, container.height
    if abs(r1 - r0) < 1e-9 * max(r0, r1):
        out = f * h
    else:
        # V(z) of a frustum is pi / (3 k) (r(z)^3 - r0^3) with r(z) = r0 + k z: invert for r(z).
        r = np.cbrt(r0**3 + f * (r1**3 - r0**3))
        out = (r - r0) / (r1 - r0) * h
    return float(out) if np.ndim(out) == 0 else out


def air_column_frequency(
    air_height: float | np.ndarray, radius: float, *, speed_of_sound: float = SPEED_OF_SOUND
) -> float | np.ndarray:
    """Quarter-wave resonance of the air above a liquid: ``c / (4 (L + 0.62 r))``.

    Parameters
    ----------
    air_height : float or (k,) float
        m, L, from the liquid surface to the rim.
    radius : float
        m, radius of the opening (end correction).

    Returns
    -------
    frequency : float or (k,) float
        Hz.
    """
    out = speed_of_sound / (4.0 * (np.asarray(air_height, dtype=float) + END_CORRECTION * radius))
    return float(out) if np.ndim(out) == 0 else out


def cavity_resonance(
    container: ContainerAcoustics,
    fraction: float | np.ndarray,
    *,
    closed: bool = False,
    speed_of_sound: float = SPEED_OF_SOUND,
) -> float | np.ndarray:
    """Fundamental of the air space above contents filling ``fraction`` of the volume.

    Open (``closed=False``): the quarter-wave air column with the end correction of the rim.
    Closed (a shut box): the half-wave mode ``c / (2 L)`` between contents and lid.

    Returns
    -------
    frequency : float or (k,) float
        Hz.
    """
    air = container.height - np.asarray(fill_height(container, fraction))
    if closed:
        out = speed_of_sound / (2.0 * np.maximum(air, 1e-3))
        return float(out) if np.ndim(out) == 0 else out
    return air_column_frequency(air, container.radius_top, speed_of_sound=speed_of_sound)


def minnaert_frequency(radius: float | np.ndarray) -> float | np.ndarray:
    """Resonance of an air bubble of radius ``a`` m in water: ``3.29 / a`` Hz."""
    return _MINNAERT / np.asarray(radius, dtype=float) if np.ndim(radius) else _MINNAERT / radius


def bubble_damping(frequency: float | np.ndarray) -> float | np.ndarray:
    """Decay rate (1/s) of a bubble ringing at ``frequency`` Hz: ``0.043 f + 0.0014 f**1.5``."""
    f = np.asarray(frequency, dtype=float)
    out = 0.043 * f + 0.0014 * f**1.5
    return float(out) if np.ndim(out) == 0 else out


# --------------------------------------------------------------------------------------------
# Microphone array


def mic_array_positions(channels: int = 8, *, radius: float = MIC_ARRAY_RADIUS) -> np.ndarray:
    """Microphones evenly spaced on a horizontal circle around the origin.

    Returns
    -------
    positions : (channels, 3) float
        m; mic k at angle ``2 pi k / channels`` from +x, z = 0.
    """
    if channels < 1:
        raise ValueError(f"channels must be >= 1, got {channels}")
    a = 2.0 * np.pi * np.arange(channels) / channels
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(channels)], axis=1)


def propagation_delays(
    source: np.ndarray, mics: np.ndarray, *, speed_of_sound: float = SPEED_OF_SOUND
) -> np.ndarray:
    """Travel time from a point source to each microphone.

    Parameters
    ----------
    source : (3,) float
        m.
    mics : (m, 3) float
        m.

    Returns
    -------
    delays : (m,) float
        s.
    """
    d = np.linalg.norm(np.asarray(mics, float) - np.asarray(source, float)[None, :], axis=1)
    return d / speed_of_sound


def _delay_spectra(freqs: np.ndarray, delays: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """(m, bins) complex64: ``gain e^{-i 2 pi f tau}``, a fractional delay exact at every frequency.

    ``freqs`` must be an rfft grid (evenly spaced from 0). The phase is exact at every 512th bin and
    stepped in between by products with one exact 512-bin ramp (float32 error ~1e-5): seven times
    faster than a sine and a cosine per bin.
    """
    k = 512
    bins = len(freqs)
    tau = np.asarray(delays, dtype=float)[:, None]
    df = freqs[1] - freqs[0] if bins > 1 else 0.0
    base = np.exp(-2j * np.pi * tau * freqs[None, ::k]) * np.asarray(gains, float)[:, None]
    base = base.astype(np.complex64)
    ramp = np.exp(-2j * np.pi * tau * (df * np.arange(k))[None, :]).astype(np.complex64)
    out = np.empty((tau.shape[0], base.shape[1], k), dtype=np.complex64)
    np.multiply(base[:, :, None], ramp[:, None, :], out=out)
    return out.reshape(tau.shape[0], -1)[:, :bins]


def fractional_delay(x: np.ndarray, delays: np.ndarray, rate: int) -> np.ndarray:
    """Delay one signal by several (fractional) amounts, in the frequency domain.

    Parameters
    ----------
    x : (n,) float
    delays : (m,) float
        s, >= 0; each output is ``x(t - delay)``, zero before it.
    rate : int
        Samples per second.

    Returns
    -------
    y : (n, m) float32
    """
    x = np.asarray(x, dtype=np.float32)
    delays = np.asarray(delays, dtype=float)
    if np.any(delays < 0):
        raise ValueError(f"delays must be >= 0 s, got min {delays.min()}")
    n = x.shape[0]
    nfft = scipy.fft.next_fast_len(n + int(math.ceil(delays.max() * rate)) + 64, real=True)
    spec = scipy.fft.rfft(x, nfft)
    freqs = np.fft.rfftfreq(nfft, 1.0 / rate)
    y = scipy.fft.irfft(spec[None, :] * _delay_spectra(freqs, delays, np.ones(len(delays))), nfft)
    return np.ascontiguousarray(y[:, :n].T, dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Signal building blocks (all mono, float32, length n)


def _log_uniform(rng: np.random.Generator, lo: float, hi: float, size=None):
    return np.exp(rng.uniform(math.log(lo), math.log(hi), size))


def _smooth_noise(rng: np.random.Generator, times: np.ndarray, corner: float) -> np.ndarray:
    """Zero-mean, unit-std noise varying on a time scale of ``1 / corner`` s, at ``times``."""
    t0, t1 = float(times[0]), float(times[-1])
    knots = np.arange(t0 - 1.0 / corner, t1 + 2.0 / corner, 1.0 / corner)
    v = rng.standard_normal(len(knots))
    return np.interp(times, knots, v)


def _expand(blocks: np.ndarray, n: int) -> np.ndarray:
    """Per-block control values to per-sample, linearly interpolated between block centres."""
    centres = (np.arange(len(blocks)) + 0.5) * _BLOCK
    return np.interp(np.arange(n, dtype=np.float32), centres, blocks).astype(np.float32)


def _bandpass(x: np.ndarray, rate: int, lo: float, hi: float, order: int = 2) -> np.ndarray:
    hi = min(hi, 0.45 * rate)
    lo = min(lo, 0.5 * hi)
    sos = signal.butter(order, [lo, hi], btype="bandpass", fs=rate, output="sos")
    return signal.sosfilt(sos, x).astype(np.float32)


def _noise(rng: np.random.Generator, n: int, rate: int, lo: float, hi: float) -> np.ndarray:
    """(n,) float32 Gaussian noise band-passed to lo..hi Hz."""
    return _bandpass(rng.standard_normal(n, dtype=np.float32), rate, lo, hi)


def _poisson_onsets(rng: np.random.Generator, rate_per_s: np.ndarray, sr: int) -> np.ndarray:
    """Onset times (s) of an inhomogeneous Poisson process with a per-block rate (1/s)."""
    dt = _BLOCK / sr
    counts = rng.poisson(np.maximum(rate_per_s, 0.0) * dt)
    starts = np.repeat(np.arange(len(counts)) * dt, counts)
    return starts + rng.uniform(0.0, dt, starts.shape)


def _impulses(n: int, onsets: np.ndarray, amps: np.ndarray, rate: int) -> np.ndarray:
    idx = np.round(np.asarray(onsets) * rate).astype(np.int64)
    keep = (idx >= 0) & (idx < n)
    return np.bincount(idx[keep], weights=np.asarray(amps)[keep], minlength=n).astype(np.float32)


def _biquad_blocks(x: np.ndarray, b: np.ndarray, a: np.ndarray, *, ring: float) -> np.ndarray:
    """Filter with coefficients that change per block: ``b``, ``a`` (blocks, 3).

    Runs of equal coefficients are filtered in one call; the state carries across changes, which
    is smooth for the slowly moving resonances modelled here. Only the span from the first
    non-zero input to ``ring`` samples past the last is filtered (the rest stays zero).
    """
    n = x.shape[0]
    y = np.zeros(n, dtype=np.float32)
    nz = x != 0
    if not nz.any():
        return y
    first = int(np.argmax(nz)) // _BLOCK
    last = min(n, n - int(np.argmax(nz[::-1])) + int(ring))
    b, a = b[first:], a[first:]
    change = np.flatnonzero(np.any(b[1:] != b[:-1], axis=1) | np.any(a[1:] != a[:-1], axis=1)) + 1
    edges = np.concatenate([[0], change, [b.shape[0]]]) + first
    zi = np.zeros(2)
    for s, e in zip(edges[:-1], edges[1:]):
        lo, hi = s * _BLOCK, min(e * _BLOCK, last)
        if lo >= hi:
            break
        y[lo:hi], zi = signal.lfilter(b[s - first], a[s - first], x[lo:hi], zi=zi)
    return y


def _quantise_log(v: np.ndarray, step: float) -> np.ndarray:
    """Round to a log grid (relative ``step``) so that slowly moving parameters form runs."""
    return np.exp(np.round(np.log(v) / step) * step)


def _ring_coefficients(freq: np.ndarray, tau: np.ndarray, rate: int):
    """Two-pole resonator whose unit impulse rings as ``exp(-t / tau) sin(2 pi f t)``."""
    w = 2.0 * np.pi * np.asarray(freq, float) / rate
    r = np.exp(-1.0 / (np.asarray(tau, float) * rate))
    b = np.stack([np.sin(w), np.zeros_like(w), np.zeros_like(w)], axis=-1)
    a = np.stack([np.ones_like(w), -2.0 * r * np.cos(w), r * r], axis=-1)
    return b, a


def _ring(x: np.ndarray, freq, tau, rate: int) -> np.ndarray:
    """Drive a (per-block varying or fixed) decaying-sinusoid resonator with ``x``."""
    nb = -(-x.shape[0] // _BLOCK)
    freq = np.broadcast_to(np.asarray(freq, float), (nb,))
    tau = _quantise_log(np.broadcast_to(np.asarray(tau, float), (nb,)), 0.05)
    if freq.max() >= 0.48 * rate:
        return np.zeros_like(x)
    b, a = _ring_coefficients(freq, tau, rate)
    return _biquad_blocks(x, b, a, ring=8.0 * tau.max() * rate)


def _cavity(
    x: np.ndarray, f0: np.ndarray, rate: int, *, q: float, gain_db: float, closed: bool
) -> np.ndarray:
    """Colour ``x`` by the air cavity: unit-gain band-pass resonances at its modes, added on top.

    Parameters
    ----------
    f0 : (blocks,) float
        Hz, fundamental per block (it moves as the container fills).
    closed : bool
        Modes 1, 2, 3 x f0 (closed both ends) instead of the odd 1, 3, 5 x f0 (quarter-wave).
    """
    y = x.copy()
    g = 10.0 ** (gain_db / 20.0)
    # 1 % steps: a sixth of the narrowest resonance's bandwidth.
    f0 = _quantise_log(np.asarray(f0, float), 0.01)
    for i, k in enumerate((1, 2, 3) if closed else (1, 3, 5)):
        f = k * f0
        if f.max() >= 0.45 * rate:
            continue
        w = 2.0 * np.pi * f / rate
        alpha = np.sin(w) / (2.0 * q * k**0.5)  # higher modes a little broader (wall losses)
        a0 = 1.0 + alpha
        b = np.stack([alpha / a0, np.zeros_like(w), -alpha / a0], axis=-1)
        a = np.stack([np.ones_like(w), -2.0 * np.cos(w) / a0, (1.0 - alpha) / a0], axis=-1)
        ring = 8.0 * q * k**-0.5 / (np.pi * f.min()) * rate  # 8 time constants
        y += (g * 0.3**i) * _biquad_blocks(x, b, a, ring=ring)
    return y


def _bubbles(
    n: int, onsets: np.ndarray, f0: np.ndarray, amps: np.ndarray, xi: np.ndarray, rate: int
) -> np.ndarray:
    """Sum of Minnaert bubbles: ``A exp(-d t) sin(2 pi f0 (t + xi d t^2 / 2))``, each from its onset.

    Ragged vectorisation: every bubble keeps samples until its envelope is below exp(-5).
    """
    if len(onsets) == 0:
        return np.zeros(n, dtype=np.float32)
    d = np.asarray(bubble_damping(f0), dtype=np.float64)
    lens = np.minimum(np.ceil(5.0 / d * rate), 0.2 * rate).astype(np.int64)
    start = np.round(onsets * rate).astype(np.int64)
    which = np.repeat(np.arange(len(lens)), lens)
    local = np.arange(lens.sum(), dtype=np.int64) - np.repeat(np.cumsum(lens) - lens, lens)
    t = (local / rate).astype(np.float32)
    dd = d.astype(np.float32)[which]
    chirp = 0.5 * xi.astype(np.float32)[which] * dd
    phase = (2.0 * np.pi) * f0.astype(np.float32)[which] * (t + chirp * t * t)
    val = amps.astype(np.float32)[which] * np.exp(-dd * t) * np.sin(phase)
    idx = start[which] + local
    keep = idx < n
    return np.bincount(idx[keep], weights=val[keep], minlength=n).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Materials and containers as sound sources


@dataclass(frozen=True)
class _Granular:
    grain_volume: float  # m^3 of bulk (with voids) per piece
    pour_hits: float  # audible impacts per piece poured (bounces included)
    shake_hits: float  # audible impacts per piece per shake stroke
    band: tuple[float, float]  # Hz, range of the pieces' impact ringing
    tau: tuple[float, float]  # s, ring time of an impact, at the low and high end of the band
    amplitude: float  # ringing of one piece hitting at 1 m/s
    mass: float  # kg per piece: the impulse it gives the walls
    click: float  # weight of the broadband contact click
    max_per_stroke: int
    bands: int  # modal bands across `band`, about one per resonance bandwidth
    centre: float  # Hz, most common ringing frequency (log-normal spread of 0.45 in ln f)


# Rice: ~0.02 g grains (0.025 mL of bulk at 0.82 g/mL), bright, barely ringing. Pasta (penne):
# ~1 g pieces (3 mL of bulk at 0.34 g/mL), stiff hollow tubes that ring in the low kHz.
_RICE = _Granular(2.5e-8, 1.5, 0.08, (2000.0, 12000.0), (6e-4, 1.2e-4), 1.0, 2e-5, 0.6, 3000, 12, 5000.0)
_PASTA = _Granular(3.2e-6, 3.0, 1.0, (600.0, 4500.0), (6e-3, 1.4e-3), 9.0, 1.1e-3, 0.35, 1500, 26, 1700.0)
_WALL_PER_MOMENTUM = 3.0  # wall drive per kg m/s of impulse, relative to the pieces' ringing
_MATERIALS = {1: _PASTA, 2: _RICE}


def _granular_impacts(
    n: int, onsets: np.ndarray, amps: np.ndarray, mat: _Granular, rate: int, rng: np.random.Generator
) -> np.ndarray:
    """Sum of impacts: each piece rings at its own frequency (a bank of log-spaced modal bands).

    Impulse trains per band through two-pole resonators: the sum of every impact's decaying
    sinusoid, at the cost of one filter per band over the span of the impacts.
    """
    out = np.zeros(n, dtype=np.float32)
    lo, hi = mat.band[0], min(mat.band[1], 0.42 * rate)
    centres = np.geomspace(lo, hi, mat.bands) * rng.uniform(0.97, 1.03, mat.bands)
    taus = np.geomspace(mat.tau[0], mat.tau[1], mat.bands)
    # Pieces ring around the material's centre frequency; each radiates about the same energy
    # whatever its frequency (amplitude ~ 1 / sqrt(ring time)).
    p = np.exp(-0.5 * (np.log(centres / mat.centre) / 0.45) ** 2)
    band = rng.choice(mat.bands, size=len(onsets), p=p / p.sum())
    amps = np.asarray(amps, float) * np.sqrt(taus.min() / taus)[band]
    idx = np.round(onsets * rate).astype(np.int64)
    keep = (idx >= 0) & (idx < n)
    idx, amps, band = idx[keep], amps[keep], band[keep]
    if len(idx) == 0:
        return out
    i0 = int(idx.min())
    i1 = min(n, int(idx.max()) + int(8.0 * taus.max() * rate) + 2)
    local = idx - i0
    span = np.zeros(i1 - i0)
    for k in range(mat.bands):
        sel = band == k
        if sel.any():
            train = np.bincount(local[sel], weights=amps[sel], minlength=i1 - i0)
            b, a = _ring_coefficients(centres[k], taus[k], rate)
            span += signal.lfilter(b, a, train)
    # The contact itself: a short broadband click, flat (the impulse) plus a high-passed edge (its
    # first difference); the flat part is what the stream feeds the air column with.
    contact = np.bincount(local, weights=amps, minlength=i1 - i0)
    span += mat.click * (0.5 * contact + np.diff(contact, prepend=0.0))
    out[i0:i1] = span
    return out


@dataclass(frozen=True)
class _Walls:
    freqs: tuple[float, float]  # Hz, two lowest wall modes
    tau: float  # s, ring time of the empty, free-standing container


def _walls(container: ContainerAcoustics, rng: np.random.Generator) -> _Walls:
    # Wall modes scale as 1 / radius; material sets the constant and the damping: ceramic/plastic
    # cups ring a little, glass long, cardboard thuds.
    k, ratio, tau = {"cup": (55.0, 2.6, 0.025), "glass": (120.0, 2.3, 0.15), "box": (18.0, 1.9, 0.008)}[
        container.kind
    ]
    f = k / container.radius_top * rng.uniform(0.85, 1.15)
    return _Walls((f, f * ratio * rng.uniform(0.95, 1.05)), tau * rng.uniform(0.7, 1.3))


# --------------------------------------------------------------------------------------------
# The recording: a timeline and the sources


@dataclass(frozen=True)
class _Plan:
    duration: float  # s, whole clip
    start: float  # s, the action (pour, shake, handling) starts
    stop: float  # s, and stops
    scenario: int


def _plan(
    rng: np.random.Generator,
    filling_type: int,
    fraction: float,
    container: ContainerAcoustics,
    scenario: int,
    duration: float | None,
    duration_range: tuple[float, float] | None,
) -> _Plan:
    lead, tail = rng.uniform(0.5, 3.0), rng.uniform(1.0, 4.0)
    if filling_type == 0:
        act = _log_uniform(rng, 1.5, 12.0) if scenario < 2 else rng.uniform(2.0, 8.0)
    elif scenario < 2:
        # Time this person would take to fill the container to the brim; bigger containers are
        # poured faster, but not in proportion.
        full_time = _log_uniform(rng, 3.0, 18.0) * (container.capacity / 5e-4) ** 0.2
        act = fraction * full_time
    else:
        act = rng.uniform(2.0, 8.0)
    natural = lead + act + tail
    if duration is not None:
        target = float(duration)
    elif duration_range is not None:
        target = float(np.clip(natural, *duration_range))
    else:
        target = natural
    if target < 1.5:
        raise ValueError(f"duration must be at least 1.5 s, got {target}")
    if target > natural:
        extra = target - natural
        share = rng.uniform(0.2, 0.8)
        lead, tail = lead + share * extra, tail + (1.0 - share) * extra
    elif target < natural:
        # Shorten the idle parts first, then the action (a faster pour, a shorter shake).
        idle, idle_min = lead + tail, 0.8
        if target - act >= idle_min:
            s = (target - act) / idle
            lead, tail = lead * s, tail * s
        else:
            lead, tail = 0.3, 0.5
            act = target - idle_min
    return _Plan(duration=target, start=lead, stop=lead + act, scenario=scenario)


class _Scene:
    """Accumulates the mono signals at the container and at the person."""

    def __init__(self, plan: _Plan, container: ContainerAcoustics, rate: int, rng: np.random.Generator):
        self.plan, self.container, self.rate, self.rng = plan, container, rate, rng
        self.n = int(round(plan.duration * rate))
        self.nb = -(-self.n // _BLOCK)
        self.tb = (np.arange(self.nb) + 0.5) * _BLOCK / rate  # s, block centres
        self.cavity_in = np.zeros(self.n, dtype=np.float32)  # sound made inside the cavity
        self.wall_in = np.zeros(self.n, dtype=np.float32)  # forces on the container's walls
        self.outside = np.zeros(self.n, dtype=np.float32)  # at the container, not coloured by it
        self.person = np.zeros(self.n, dtype=np.float32)  # footsteps
        self.fill = np.zeros(self.nb)  # volume fraction per block
        self.held = np.zeros(self.nb, dtype=bool)
        self.closed = False
        self.fill_offset: np.ndarray | None = None  # m added to the air column per block (slosh)
        self.cavity_q, self.cavity_gain_db = 8.0, 12.0
        self.walls = _walls(container, rng)

    def active(self) -> np.ndarray:
        return (self.tb >= self.plan.start) & (self.tb < self.plan.stop)

    def pour_profile(self, fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """Fill fraction per block (0 -> ``fraction`` over the pour) and the flow (1/s of volume)."""
        p, tb, rng = self.plan, self.tb, self.rng
        length = p.stop - p.start
        ramp_in, ramp_out = min(0.3, 0.2 * length), min(0.4, 0.25 * length)
        u_in = np.clip((tb - p.start) / ramp_in, 0, 1)
        u_out = np.clip((p.stop - tb) / ramp_out, 0, 1)
        env = (0.5 - 0.5 * np.cos(np.pi * u_in)) * (0.5 - 0.5 * np.cos(np.pi * u_out))
        # The hand is not steady: the flow wanders by ~25 % at 0.5-3 Hz.
        wobble = 1.0 + 0.25 * _smooth_noise(rng, tb, rng.uniform(0.5, 3.0))
        flow = env * np.clip(wobble, 0.3, None) * self.active()
        cum = np.cumsum(flow)
        fill = fraction * cum / cum[-1]
        flow_rate = fraction * flow / (cum[-1] * _BLOCK / self.rate)  # d(fill)/dt
        return fill, flow_rate

    def fall_speed(self, surface: np.ndarray, drop: float) -> np.ndarray:
        """m/s at which a stream released ``drop`` m above the rim hits a surface at ``surface`` m."""
        return np.sqrt(2.0 * _GRAVITY * (drop + self.container.height - surface))


def _water_pour(sc: _Scene, fraction: float) -> None:
    rng, rate, c = sc.rng, sc.rate, sc.container
    fill, flow = sc.pour_profile(fraction)
    sc.fill = fill
    level = np.asarray(fill_height(c, fill))
    pool = np.clip(level / 0.004, 0.0, 1.0) ** 2  # a pool forms over the first few mm
    speed = sc.fall_speed(level, rng.uniform(0.03, 0.15))
    speed_rel = speed / speed.max()
    q_rel = flow / max(flow[sc.active()].mean(), 1e-9)
    volume_flow = flow * c.capacity  # m^3/s
    # Jet splash: broadband noise, strongest while the jet drums on the bare bottom.
    env = np.sqrt(q_rel) * speed_rel * (1.0 + 2.0 * (1.0 - pool)) * (volume_flow > 0)
    noise = _noise(rng, sc.n, rate, rng.uniform(150, 400), rng.uniform(6e3, 12e3))
    splash = 0.03 * noise * _expand(env, sc.n)
    # Bubbles entrained by the plunging jet, ~ flow; a few keep rising after the pour stops. In a
    # continuous stream they are a sparkle on the entrainment noise, not the bulk of the sound.
    per_s = rng.uniform(60.0, 250.0) * (np.mean(volume_flow[sc.active()]) / 5e-5) ** 0.3
    after = np.where(sc.tb >= sc.plan.stop, np.exp(-(sc.tb - sc.plan.stop) / 0.3), 0.0)
    bubble_rate = per_s * (q_rel * pool + 0.4 * after)
    onsets = _poisson_onsets(rng, bubble_rate, rate)
    k = len(onsets)
    # Radii from a power law a^-3 on [0.4, 5] mm: many small, few large.
    p1 = 1.0 - 3.0
    a_lo, a_hi = 0.4e-3, 5e-3
    radius = (a_lo**p1 + rng.uniform(0, 1, k) * (a_hi**p1 - a_lo**p1)) ** (1.0 / p1)
    f0 = _MINNAERT / radius
    blk = np.minimum((onsets * rate / _BLOCK).astype(int), sc.nb - 1)
    amps = 0.03 * (radius / 1e-3) * rng.lognormal(0.0, 0.35, k) * speed_rel[blk]
    ok = f0 < 0.45 * rate
    bubbles = _bubbles(sc.n, onsets[ok], f0[ok], amps[ok], rng.uniform(0.05, 0.2, k)[ok], rate)
    sc.cavity_in += splash + bubbles
    sc.wall_in += 0.5 * splash * _expand(1.0 - pool, sc.n)
    # The sources sit at the closed end of the air column and the liquid surface reflects well:
    # a sharp, strong resonance.
    sc.cavity_q, sc.cavity_gain_db = rng.uniform(8.0, 16.0), rng.uniform(16.0, 24.0)


def _granular_pour(sc: _Scene, fraction: float, mat: _Granular) -> None:
    rng, rate, c = sc.rng, sc.rate, sc.container
    fill, flow = sc.pour_profile(fraction)
    sc.fill = fill
    pile = np.asarray(fill_height(c, fill))
    bare = np.exp(-pile / 0.006)  # fraction of impacts that land on the bare bottom
    speed = sc.fall_speed(pile, rng.uniform(0.03, 0.15))
    impacts_per_s = flow * c.capacity / mat.grain_volume * mat.pour_hits
    onsets = _poisson_onsets(rng, impacts_per_s, rate)
    blk = np.minimum((onsets * rate / _BLOCK).astype(int), sc.nb - 1)
    strength = speed[blk] * rng.lognormal(0.0, 0.5, len(onsets))
    sc.cavity_in += _granular_impacts(sc.n, onsets, 0.004 * mat.amplitude * strength, mat, rate, rng)
    # Each piece gives the walls its momentum: fully on the bare bottom, through the pile far less.
    wall = _WALL_PER_MOMENTUM * mat.mass * strength * (0.15 + 0.85 * bare[blk])
    sc.wall_in += _impulses(sc.n, onsets, wall, rate)
    # A porous pile absorbs: a weaker, broader resonance than over a liquid.
    sc.cavity_q, sc.cavity_gain_db = rng.uniform(4.0, 8.0), rng.uniform(8.0, 14.0)


def _strokes(sc: _Scene, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Times (s) and intensities (0..1] of the strokes of a shake at lo..hi cycles per second."""
    rng, p = sc.rng, sc.plan
    rate = rng.uniform(lo, hi)
    half = 0.5 / rate
    t = np.arange(p.start, p.stop, half)
    t = t + rng.normal(0.0, 0.06 * half, t.shape)
    u = np.clip(np.minimum(t - p.start, p.stop - t) / 0.4, 0.0, 1.0)
    return t, (0.3 + 0.7 * u) * rng.uniform(0.6, 1.0, t.shape)


def _granular_shake(sc: _Scene, fraction: float, mat: _Granular) -> None:
    rng, rate, c = sc.rng, sc.rate, sc.container
    sc.fill[:] = fraction
    sc.held[:] = True
    sc.closed = c.kind == "box"  # CCM boxes are shut when shaken; cups stay open
    times, intensity = _strokes(sc, 2.0, 4.0)
    accel = rng.uniform(15.0, 40.0)  # m/s^2, how hard this person shakes
    free = (1.0 - fraction) * c.height  # the bed travels this far before it hits
    bed = fill_height(c, fraction)
    v = math.sqrt(2.0 * accel * max(free, 2e-3))
    # s: the bed's layers arrive one after another (half the bed's depth at the impact speed).
    spread = 0.5 * bed / v + 0.004
    per_stroke = min(fraction * c.capacity / mat.grain_volume * mat.shake_hits, mat.max_per_stroke)
    counts = rng.poisson(per_stroke * intensity)
    stroke = np.repeat(np.arange(len(times)), counts)
    onsets = times[stroke] + rng.gamma(3.0, spread / 3.0, len(stroke))
    strength = v * intensity[stroke] * rng.lognormal(0.0, 0.5, len(stroke))
    sc.cavity_in += _granular_impacts(sc.n, onsets, 0.004 * mat.amplitude * strength, mat, rate, rng)
    sc.wall_in += _impulses(sc.n, onsets, _WALL_PER_MOMENTUM * mat.mass * strength, rate)  # hits on the walls
    sc.cavity_q, sc.cavity_gain_db = rng.uniform(4.0, 8.0), rng.uniform(8.0, 14.0)
    _grip_pulses(sc, times, intensity)


def _water_slosh(sc: _Scene, fraction: float) -> None:
    rng, rate, c = sc.rng, sc.rate, sc.container
    sc.held[:] = True
    times, intensity = _strokes(sc, 0.8, 2.0)
    # The tilting surface wobbles the air column's length a little.
    wob = 0.02 * c.height * np.sin(2 * np.pi * rng.uniform(0.8, 2.0) * sc.tb) * sc.active()
    sc.fill[:] = fraction
    sc.fill_offset = wob
    env = _stroke_envelope(sc, times, intensity, int(rng.uniform(0.12, 0.3) * rate))
    noise = _noise(rng, sc.n, rate, 150.0, rng.uniform(2500, 5000))
    sc.cavity_in += 0.02 * math.sqrt(1.0 - fraction + 0.1) * noise * env
    k = rng.poisson(2.0 * len(times))
    onsets = times[rng.integers(0, len(times), k)] + rng.uniform(0.0, 0.2, k) if len(times) else np.zeros(0)
    radius = rng.uniform(1.5e-3, 6e-3, len(onsets))
    sc.cavity_in += _bubbles(
        sc.n, onsets, _MINNAERT / radius, 0.05 * radius / 1e-3 * rng.lognormal(0, 0.4, len(onsets)),
        rng.uniform(0.05, 0.2, len(onsets)), rate,
    )
    sc.cavity_q, sc.cavity_gain_db = rng.uniform(8.0, 16.0), rng.uniform(16.0, 24.0)
    _grip_pulses(sc, times, intensity)


def _stroke_envelope(sc: _Scene, times: np.ndarray, intensity: np.ndarray, width: int) -> np.ndarray:
    """(n,) float32: a Hann pulse of ``width`` samples and height ``intensity`` at each stroke."""
    env = np.zeros(sc.n, dtype=np.float32)
    win = np.hanning(width).astype(np.float32)
    for t, g in zip(times, intensity):
        i = int(t * sc.rate)
        seg = env[i : i + width]
        seg += g * win[: len(seg)]
    return env


def _grip_pulses(sc: _Scene, times: np.ndarray, intensity: np.ndarray) -> None:
    """Friction of the grip at each stroke of a shake."""
    rng, rate = sc.rng, sc.rate
    env = _stroke_envelope(sc, times, intensity, int(rng.uniform(0.05, 0.15) * rate))
    level = 0.004 * rng.lognormal(0.0, 0.5)
    noise = _noise(rng, sc.n, rate, rng.uniform(200, 600), rng.uniform(3e3, 8e3))
    sc.outside += level * noise * env


def _handling(sc: _Scene, filling_type: int) -> None:
    """Taps, grip rubbing and footsteps: in every clip, so their presence tells nothing."""
    rng, rate, p = sc.rng, sc.rate, sc.plan
    # Taps: lifting the container off the table after a pour on it (s0), picking it up before a
    # pour into the held container or a shake (s1, s2), and a few stray knocks.
    taps: list[tuple[float, bool]] = []
    if p.scenario == 0:
        taps.append((p.stop + rng.uniform(0.2, max(0.3, p.duration - p.stop - 0.1)), True))
    else:
        taps.append((max(0.05, p.start - rng.uniform(0.1, 1.0)), True))
        sc.held |= sc.tb >= taps[-1][0]
    for _ in range(rng.poisson(0.9)):
        taps.append((rng.uniform(0.0, p.duration), False))
    tap_times = np.array([t for t, _ in taps])
    table = np.array([on for _, on in taps])
    # Stray knocks (a ring, a fingernail) are softer than setting the container down.
    tap_amps = 0.05 * rng.lognormal(0.0, 0.6, len(taps)) * np.where(table, 1.0, 0.4)
    sc.wall_in += _impulses(sc.n, tap_times, tap_amps, rate)
    if table.any():
        thump = _impulses(sc.n, tap_times[table], tap_amps[table] * rng.uniform(0.5, 2.0), rate)
        sc.outside += _ring(thump, rng.uniform(70.0, 200.0), rng.uniform(0.015, 0.04), rate)
    # Grip rubbing: a few segments, mostly when the container is picked up or handed over.
    env = np.zeros(sc.nb)
    for _ in range(1 + rng.poisson(2.0)):
        centre = rng.choice([p.start, p.stop, rng.uniform(0.0, p.duration)])
        centre += rng.normal(0.0, 0.5)
        half = rng.uniform(0.15, 0.8)
        u = np.clip(1.0 - np.abs(sc.tb - centre) / half, 0.0, 1.0)
        env += rng.lognormal(0.0, 0.5) * u**2
    if p.scenario == 1 or (filling_type == 0 and p.scenario == 0):
        # Holding the container while pouring into it, or handling the empty one meanwhile.
        env += 0.3 * rng.uniform(0.2, 1.0) * sc.active()
    noise = _noise(rng, sc.n, rate, rng.uniform(200, 700), rng.uniform(3e3, 9e3))
    sc.outside += 0.004 * rng.lognormal(0.0, 0.5) * noise * _expand(env, sc.n)
    # Footsteps of the person walking up or away, now and then.
    if rng.uniform() < 0.5:
        k = int(rng.integers(2, 7))
        period = rng.uniform(0.45, 0.65)
        t0 = rng.uniform(0.0, max(0.1, p.duration - k * period))
        t = t0 + period * np.arange(k) + rng.normal(0.0, 0.02, k)
        a = 0.01 * rng.lognormal(0.0, 0.4) * rng.uniform(0.6, 1.0, k)
        steps = _impulses(sc.n, t, a, rate)
        thud = _ring(steps, rng.uniform(45.0, 120.0), rng.uniform(0.02, 0.04), rate)
        scuff = _noise(rng, sc.n, rate, 800.0, 5000.0)
        scuff_env = _ring(steps, 12.0, 0.02, rate)  # a ~40 ms shuffle riding on each step
        sc.person += thud + 0.05 * scuff * np.abs(scuff_env)


def _container_signal(sc: _Scene) -> np.ndarray:
    """The sound leaving the container: walls and cavity modes driven by what happened in it."""
    c, rate = sc.container, sc.rate
    wetted = np.asarray(fill_height(c, sc.fill)) / c.height
    # Contents against the walls and hands on them both damp the wall modes.
    tau = sc.walls.tau / (1.0 + 4.0 * wetted) / np.where(sc.held, 1.8, 1.2)
    walls = _ring(sc.wall_in, sc.walls.freqs[0], tau, rate)
    walls += 0.5 * _ring(sc.wall_in, sc.walls.freqs[1], 0.6 * tau, rate)
    f0 = np.asarray(cavity_resonance(c, sc.fill, closed=sc.closed))
    if sc.fill_offset is not None:
        air = c.height - np.asarray(fill_height(c, sc.fill)) + sc.fill_offset
        f0 = np.asarray(air_column_frequency(air, c.radius_top))
    coloured = _cavity(
        sc.cavity_in + walls, f0, rate, q=sc.cavity_q, gain_db=sc.cavity_gain_db, closed=sc.closed
    )
    return coloured + sc.outside


def _room_to_array(
    sources: list[tuple[np.ndarray, np.ndarray]],
    mics: np.ndarray,
    rate: int,
    rng: np.random.Generator,
    *,
    background_rms: float,
) -> np.ndarray:
    """Render point sources, reverb and background noise at the microphones.

    Everything is summed in one spectrum per mic: fractional propagation delays and 1/r gains per
    source, two decorrelated exponential reverb tails mixed differently at each mic, room noise
    that is coherent across the array at low frequencies and independent above.

    Returns
    -------
    samples : (n, m) float32
    """
    n = sources[0][0].shape[0]
    m = mics.shape[0]
    rt60 = rng.uniform(0.15, 0.5)
    ir_len = int(rt60 * rate)
    nfft = scipy.fft.next_fast_len(n + ir_len + int(0.01 * rate), real=True)
    freqs = np.fft.rfftfreq(nfft, 1.0 / rate)
    bins = len(freqs)
    spec = np.zeros((m, bins), dtype=np.complex64)
    mono = np.zeros(bins, dtype=np.complex64)  # the sources without delays, for the diffuse reverb
    for x, pos in sources:
        if not x.any():
            continue
        delays = propagation_delays(pos, mics)
        dist = delays * SPEED_OF_SOUND
        # Relative to the array centre, plus 2 ms so that every delay is causal.
        delays = delays - np.linalg.norm(pos) / SPEED_OF_SOUND + 0.002
        x_spec = scipy.fft.rfft(x.astype(np.float32), nfft)
        mono += x_spec
        d = _delay_spectra(freqs, delays, np.linalg.norm(pos) / dist)
        d *= x_spec
        spec += d
    # Reverb: exponentially decaying noise (-60 dB at rt60), a few ms after the direct sound; two
    # tails mixed differently at each mic so that the mics' reverb is partly decorrelated.
    t = np.arange(ir_len) / rate
    tails = rng.standard_normal((2, ir_len)).astype(np.float32) * np.exp(-6.91 * t / rt60).astype(np.float32)
    tails[:, : int(0.004 * rate)] = 0.0
    drr = 10.0 ** (-rng.uniform(6.0, 16.0) / 20.0)  # direct-to-reverberant ratio
    tails *= np.float32(drr / np.sqrt((tails[0] ** 2).sum()))
    theta = rng.uniform(0.0, 0.5 * np.pi, m)
    diffuse = scipy.fft.rfft(tails, nfft, axis=1)  # (2, bins): the two tails applied to the sources
    diffuse *= mono[None, :]
    # Room noise: spectrum ~ f^(-beta/2) (pink to brown), coherent below a few hundred Hz, over the
    # microphones' own white floor (as in the real CCM clips: flat from ~1 to 8 kHz).
    beta = rng.uniform(1.0, 2.2)
    shape = (np.maximum(freqs, 20.0) / 1000.0) ** (-beta / 2.0) + rng.uniform(0.3, 1.0)
    shape[0] = 0.0
    shape *= background_rms * nfft / np.sqrt(4.0 * np.sum(shape**2))  # Parseval, E|z|^2 = 2
    rho = np.exp(-freqs / rng.uniform(200.0, 600.0))
    # White spectra: uniform real and imaginary parts of unit variance (each time sample sums many
    # bins, so the noise is Gaussian all the same, at a fifth of the cost of normals). Each mic
    # reads one long draw from its own random offset: bins i.i.d., so the mics' noises are
    # uncorrelated, for the cost of one row.
    white = rng.random(4 * bins, dtype=np.float32)
    white -= 0.5
    white *= np.float32(math.sqrt(12.0))
    white = white.view(np.complex64)
    offsets = rng.integers(0, bins, m + 1)
    own = (shape * np.sqrt(1.0 - rho**2)).astype(np.float32)
    for i in range(m):
        spec[i] += white[offsets[i] : offsets[i] + bins] * own
    coherent = white[offsets[m] : offsets[m] + bins] * (shape * rho).astype(np.float32)
    # Per mic: direct + cos/sin mix of the two tails + the coherent noise, as one matrix product.
    weights = np.stack([np.cos(theta), np.sin(theta), np.ones(m)], axis=1).astype(np.complex64)
    spec += weights @ np.concatenate([diffuse, coherent[None, :]], axis=0)
    y = scipy.fft.irfft(spec, nfft, axis=1)[:, :n]
    # Mains hum (50 Hz and harmonics), electrical: the same in every channel.
    phase = np.float32(2.0 * np.pi * 50.0 / rate) * np.arange(n, dtype=np.float32)
    hum_level = background_rms * 10.0 ** (rng.uniform(-30.0, -6.0) / 20.0)
    hum = np.zeros(n, dtype=np.float32)
    for k, g in zip((1, 2, 3, 4), rng.uniform(0.1, 1.0, 4) * np.array([1.0, 0.6, 0.5, 0.3])):
        if 50.0 * k < 0.45 * rate:
            hum += np.float32(hum_level * g) * np.sin(k * phase + np.float32(rng.uniform(0, 2 * np.pi)))
    y += hum[None, :]
    out = np.empty((n, m), dtype=np.float32)
    gains = (10.0 ** (rng.normal(0.0, 0.75, m) / 20.0)).astype(np.float32)  # the mics' own sensitivities
    np.multiply(y.T, gains[None, :], out=out)
    return out


def _check_labels(
    filling_type: int, filling_level: int, container: ContainerAcoustics, scenario: int | None
) -> None:
    if filling_type not in (0, 1, 2, 3):
        raise ValueError(f"filling_type must be 0 none, 1 pasta, 2 rice or 3 water, got {filling_type}")
    if filling_level not in LEVEL_FRACTIONS:
        raise ValueError(f"filling_level must be 0 (0 %), 1 (50 %) or 2 (90 %), got {filling_level}")
    if (filling_type == 0) != (filling_level == 0):
        raise ValueError(
            f"CCM has level 0 only with type 0 (none) and types 1-3 only at levels 1-2; "
            f"got type {filling_type}, level {filling_level}"
        )
    if filling_type == 3 and container.kind == "box":
        raise ValueError("CCM has no water in boxes (filling_type 3 with a box container)")
    if scenario is not None and scenario not in (0, 1, 2):
        raise ValueError(f"scenario must be 0, 1, 2 or None, got {scenario}")


def _synthesize(
    *,
    filling_type: int,
    filling_level: int,
    container: ContainerAcoustics,
    rng: np.random.Generator,
    scenario: int | None,
    rate: int,
    channels: int,
    duration: float | None,
    duration_range: tuple[float, float] | None,
) -> tuple[Audio, _Plan]:
    _check_labels(filling_type, filling_level, container, scenario)
    if scenario is None:
        scenario = int(rng.integers(3))
    fraction = LEVEL_FRACTIONS[filling_level]
    plan = _plan(rng, filling_type, fraction, container, scenario, duration, duration_range)
    sc = _Scene(plan, container, rate, rng)
    if filling_type == 3:
        (_water_pour if scenario < 2 else _water_slosh)(sc, fraction)
    elif filling_type in _MATERIALS:
        if scenario < 2:
            _granular_pour(sc, fraction, _MATERIALS[filling_type])
        else:
            _granular_shake(sc, fraction, _MATERIALS[filling_type])
    else:
        sc.cavity_q, sc.cavity_gain_db = rng.uniform(6.0, 12.0), rng.uniform(10.0, 16.0)
        sc.closed = scenario == 2 and container.kind == "box"
        if scenario == 2:
            sc.held[:] = True
            _grip_pulses(sc, *_strokes(sc, 2.0, 4.0))
    _handling(sc, filling_type)
    here = _container_signal(sc)
    # Geometry: the array on the table, the container 0.5-1.2 m away (on the table or held up),
    # the person's feet on the floor behind it.
    az = rng.uniform(0.0, 2.0 * np.pi)
    dist = rng.uniform(0.5, 1.2)
    height = rng.uniform(0.0, 0.05) if scenario == 0 else rng.uniform(0.1, 0.4)
    pos = np.array([dist * np.cos(az), dist * np.sin(az), height])
    az_p = az + rng.normal(0.0, 0.3)
    feet = np.array([(dist + 0.4) * np.cos(az_p), (dist + 0.4) * np.sin(az_p), -0.75])
    ref = float(np.sqrt(np.mean(here**2)))
    background = max(ref, 1e-6) * 10.0 ** (-rng.uniform(8.0, 30.0) / 20.0)
    mics = mic_array_positions(channels)
    y = _room_to_array([(here, pos), (sc.person, feet)], mics, rate, rng, background_rms=background)
    # Random loudness: recording gain and distance are not labels.
    target = 10.0 ** (rng.uniform(-55.0, -35.0) / 20.0)
    y *= target / max(float(np.sqrt(np.mean(y.mean(axis=1) ** 2))), 1e-12)
    peak = float(np.abs(y).max())
    if peak > 0.95:
        y *= 0.95 / peak
    return Audio(samples=y, rate=rate), plan


def synthesize_clip(
    *,
    filling_type: int,
    filling_level: int,
    container: ContainerAcoustics,
    rng: np.random.Generator,
    scenario: int | None = None,
    rate: int = 44100,
    channels: int = 8,
    duration: float | None = None,
) -> Audio:
    """One synthetic CCM-like recording of a container with a known filling.

    Parameters
    ----------
    filling_type : int
        0 none, 1 pasta, 2 rice, 3 water (CCM codes).
    filling_level : int
        0 (0 %), 1 (50 %), 2 (90 %); level 0 only with type 0 and types 1-3 only at 1-2 (CCM).
    container : ContainerAcoustics
        No water in boxes (CCM).
    rng : numpy Generator
        Everything that is not a label is drawn from it: same state, same clip.
    scenario : int, optional
        0 pour into the container on the table, 1 pour into the held container, 2 shake
        (granular), slosh (water) or handle and shake (empty). Drawn when None.
    rate : int
        Samples per second.
    channels : int
        Microphones on the 15 cm circle.
    duration : float, optional
        s, at least 1.5. When None the clip lasts as long as its action needs plus a random lead and
        tail (pours: the filled volume over a random pour rate), about 3-25 s. When given, the idle
        parts and then the action are fitted to it (a faster pour).

    Returns
    -------
    audio : Audio
        ``samples`` (n, channels) float32 at a random loudness (-55 to -35 dBFS for the mix).

    Raises
    ------
    ValueError
        For a combination CCM does not have, or a duration under 1.5 s.
    """
    return synthesize_labelled_clip(
        filling_type=filling_type,
        filling_level=filling_level,
        container=container,
        rng=rng,
        scenario=scenario,
        rate=rate,
        channels=channels,
        duration=duration,
    ).audio


@dataclass(frozen=True)
class SyntheticClip:
    """A synthetic recording and its exact labels (CCM codes).

    Parameters
    ----------
    audio : Audio
    filling_type, filling_level : int
    container_id : int
        CCM container 1..9, 0 for another container.
    scenario : int
    action : (start, stop) float, optional
        s, when the pour, shake or handling happens in the clip.
    """

    audio: Audio
    filling_type: int
    filling_level: int
    container_id: int
    scenario: int
    action: tuple[float, float] | None = None


def synthesize_labelled_clip(
    *,
    filling_type: int,
    filling_level: int,
    container: ContainerAcoustics,
    rng: np.random.Generator,
    scenario: int | None = None,
    container_id: int = 0,
    rate: int = 44100,
    channels: int = 8,
    duration: float | None = None,
    duration_range: tuple[float, float] | None = None,
) -> SyntheticClip:
    """:func:`synthesize_clip` with its ground truth: scenario drawn and the action's time span.

    ``duration_range`` (s), when given and ``duration`` is None, clamps the natural duration
    into it (fitting the action as ``duration`` does).
    """
    audio, plan = _synthesize(
        filling_type=filling_type,
        filling_level=filling_level,
        container=container,
        rng=rng,
        scenario=scenario,
        rate=rate,
        channels=channels,
        duration=duration,
        duration_range=duration_range,
    )
    action = (plan.start, plan.stop)
    return SyntheticClip(audio, filling_type, filling_level, container_id, plan.scenario, action)


def synthesize_ccm_like_set(
    *,
    seed: int,
    recordings_per_container: int = 24,
    container_ids: Iterable[int] = range(1, 10),
    duration_range: tuple[float, float] | None = (5.0, 20.0),
) -> list[SyntheticClip]:
    """A labelled set shaped like the CCM training set, deterministic for a seed.

    Each container (CCM 1..9, :func:`ccm_container_acoustics`, so that cross-validation can hold
    out containers) gets the CCM combinations of its kind (:func:`ccm_filling_combinations`: cups
    and glasses 7, boxes 5) in turn, as evenly as ``recordings_per_container`` allows, and the
    scenarios 0, 1, 2 in turn: 7 and 5 are prime to 3, so every 21 (15) recordings hold each
    (combination, scenario) pair once. Clip ``i`` of container ``c`` draws from its own stream
    ``SeedSequence([seed, c, i])``, so a clip does not depend on what else is made.

    Parameters
    ----------
    duration_range : (lo, hi) s, optional
        Each clip keeps the duration its action needs, clamped into this range (a pour too long
        for it is made faster). None: unclamped (about 3-25 s).
    """
    clips = []
    for cid in container_ids:
        container = ccm_container_acoustics(cid)
        combos = ccm_filling_combinations(container.kind)
        for i in range(recordings_per_container):
            filling_type, filling_level = combos[(i + cid) % len(combos)]
            clips.append(
                synthesize_labelled_clip(
                    filling_type=filling_type,
                    filling_level=filling_level,
                    container=container,
                    rng=np.random.default_rng(np.random.SeedSequence([seed, cid, i])),
                    scenario=i % 3,
                    container_id=cid,
                    duration_range=duration_range,
                )
            )
    return clips
