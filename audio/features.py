"""Audio features: the 136-d pyAudioAnalysis clip descriptor and log-mel frames, vectorised numpy.

The classical descriptor (as the seed used it, through pyAudioAnalysis):

- short-term frames of 50 ms, no overlap, no window; per frame 34 features: zero-crossing rate,
  energy, entropy of energy (10 sub-blocks), spectral centroid, spread, entropy (10 sub-bands),
  flux, rolloff (90 %), 13 MFCCs, 12 chroma and the chroma's std; plus their 34 first
  differences (0 for the first frame): 68;
- mid-term windows of 1 s (20 frames, step 20): mean and std of each of the 68: 136;
- the clip descriptor is the mean of the mid-term vectors over the clip.

Two flavours share everything but the frequency axis and the chroma:

``"pyaudioanalysis"`` reproduces pyAudioAnalysis 0.3 exactly, quirks included: its spectral bin
``k`` (of ``N = window // 2`` kept) is labelled ``(k + 1) fs / (2 N)`` for centroid, spread and
chroma but ``k fs / N`` for the MFCC filter bank, whereas it really is ``k fs / window``; its
chroma keeps one bin per semitone index (the last one written) and divides it by a count that
belongs to another bin. Use it to match features computed by pyAudioAnalysis.

``"fillmass"`` (default) labels bin ``k`` with its true frequency ``k fs / window`` everywhere and
sums the power of all bins of each pitch class (bins from 27.5 Hz up) over the total power, so a
pure tone's chroma is one-hot at its pitch class and its centroid is its frequency.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
import scipy.fft

from .io import Audio

__all__ = [
    "FeatureConfig",
    "FeatureError",
    "SHORT_TERM_NAMES",
    "CLIP_FEATURE_NAMES",
    "short_term_features",
    "mid_term_features",
    "clip_features",
    "audio_clip_features",
    "MelConfig",
    "mel_filter_bank",
    "log_mel_spectrogram",
    "audio_log_mel",
]

_EPS = float(np.finfo(np.float64).eps)  # pyAudioAnalysis' eps (sys.float_info.epsilon)
_CHROMA_REF = 27.50  # Hz, A0: pyAudioAnalysis' chroma reference
_PITCH_CLASSES = ("A", "A#", "B", "C", "C#", "D", "D#", "E", "F", "F#", "G", "G#")

_BASE_NAMES = (
    ["zcr", "energy", "energy_entropy", "spectral_centroid", "spectral_spread", "spectral_entropy",
     "spectral_flux", "spectral_rolloff"]
    + [f"mfcc_{i}" for i in range(1, 14)]
    + [f"chroma_{i}" for i in range(1, 13)]
    + ["chroma_std"]
)
SHORT_TERM_NAMES: tuple[str, ...] = tuple(_BASE_NAMES + [f"delta {n}" for n in _BASE_NAMES])
"""The 68 short-term features, in pyAudioAnalysis' order."""
CLIP_FEATURE_NAMES: tuple[str, ...] = tuple(
    [f"{n}_mean" for n in SHORT_TERM_NAMES] + [f"{n}_std" for n in SHORT_TERM_NAMES]
)
"""The 136 clip features: the mid-term means of the 68, then their mid-term stds."""


class FeatureError(ValueError):
    """A clip cannot be featurised (too short, silent). ``source`` names the clip when known."""

    def __init__(self, reason: str, source: str | None = None):
        self.reason = reason
        self.source = source
        super().__init__(f"{source}: {reason}" if source else reason)


@dataclass(frozen=True)
class FeatureConfig:
    """How the 136-d clip descriptor is computed (defaults: the seed's pyAudioAnalysis settings)."""

    frame: float = 0.050
    """Short-term frame length, s."""
    step: float = 0.050
    """Short-term frame step, s (no overlap by default)."""
    mid_window: float = 1.0
    """Mid-term window, s."""
    mid_step: float = 1.0
    """Mid-term step, s."""
    flavour: Literal["fillmass", "pyaudioanalysis"] = "fillmass"
    """Frequency axis and chroma: true bin frequencies, or pyAudioAnalysis' (see module docs)."""
    channels: Literal["mix", "each"] = "mix"
    """Mix the channels down first (136-d), or describe each channel (channels x 136, concatenated)."""
    min_duration: float = 0.2
    """s; shorter clips are refused (pyAudioAnalysis skips clips under 0.2 s)."""

    def window_samples(self, rate: int) -> tuple[int, int]:
        """Frame and step in samples at ``rate`` (rounded, as pyAudioAnalysis' callers do)."""
        return int(round(self.frame * rate)), int(round(self.step * rate))


# --------------------------------------------------------------------------------------------
# Spectral helpers, cached per (rate, window, flavour)


@lru_cache(maxsize=16)
def _bin_frequencies(rate: int, window: int, flavour: str) -> np.ndarray:
    n = window // 2
    if flavour == "pyaudioanalysis":
        return (np.arange(1, n + 1)) * (rate / (2.0 * n))
    return np.arange(n) * (rate / window)


@lru_cache(maxsize=16)
def _mfcc_filter_bank(rate: int, window: int, flavour: str) -> np.ndarray:
    """(40, N) pyAudioAnalysis' 13 linear + 27 log triangular filters (Slaney-style heights)."""
    n = window // 2
    lowfreq, linc, logsc, n_lin, n_log = 133.33, 200 / 3, 1.0711703, 13, 27
    total = n_lin + n_log
    edges = np.zeros(total + 2)
    edges[:n_lin] = lowfreq + np.arange(n_lin) * linc
    edges[n_lin:] = edges[n_lin - 1] * logsc ** np.arange(1, n_log + 3)
    heights = 2.0 / (edges[2:] - edges[:-2])
    # pyAudioAnalysis maps frequency f to bin f * N / fs (as if bins were fs / N apart)
    scale = n / rate if flavour == "pyaudioanalysis" else window / rate
    nfreqs = np.arange(n) / scale
    fbank = np.zeros((total, n))
    for i in range(total):
        lo, c, hi = edges[i], edges[i + 1], edges[i + 2]
        lid = np.arange(np.floor(lo * scale) + 1, np.floor(c * scale) + 1, dtype=int)
        rid = np.arange(np.floor(c * scale) + 1, np.floor(hi * scale) + 1, dtype=int)
        lid, rid = lid[lid < n], rid[rid < n]
        fbank[i, lid] = heights[i] / (c - lo) * (nfreqs[lid] - lo)
        fbank[i, rid] = heights[i] / (hi - c) * (hi - nfreqs[rid])
    return fbank


@lru_cache(maxsize=16)
def _chroma_matrix(rate: int, window: int, flavour: str) -> np.ndarray:
    """(N, 12): spectral power to the 12 chroma (before dividing by the total power)."""
    n = window // 2
    freqs = _bin_frequencies(rate, window, flavour)
    m = np.zeros((n, 12))
    if flavour == "fillmass":
        ok = freqs >= _CHROMA_REF
        pitch = np.round(12.0 * np.log2(freqs[ok] / _CHROMA_REF)).astype(int)
        m[np.nonzero(ok)[0], pitch % 12] = 1.0
        return m
    # pyAudioAnalysis: C = zeros(N); C[num_chroma] = spec (negative indices wrap, the last write
    # wins); C /= nfpc[num_chroma]; chroma = C zero-padded to a multiple of 12, folded mod 12.
    num_chroma = np.round(12.0 * np.log2(freqs / _CHROMA_REF)).astype(int)
    if num_chroma.max() >= n:
        raise ValueError(f"pyaudioanalysis chroma needs a longer frame (window {window} samples)")
    counts = np.zeros(n)
    for u in np.unique(num_chroma):
        idx = np.nonzero(num_chroma == u)[0]
        counts[idx] = len(idx)
    target = np.mod(num_chroma, n)
    last_source = {int(t): k for k, t in enumerate(target)}  # dict keeps the last k per t
    for t, k in last_source.items():
        m[k, t % 12] += 1.0 / counts[target[t]]
    return m


def _frames(x: np.ndarray, window: int, step: int) -> np.ndarray:
    """(n_frames, window) view of the complete frames of ``x`` (pyAudioAnalysis drops the tail)."""
    n_frames = 1 + (len(x) - window) // step
    return np.lib.stride_tricks.sliding_window_view(x, window)[::step][:n_frames]


def _block_entropy(x: np.ndarray, blocks: int = 10) -> np.ndarray:
    """Entropy (bits) of the energy shares of ``blocks`` consecutive sub-blocks of each row."""
    sub = x.shape[1] // blocks
    e_total = np.sum(x**2, axis=1, keepdims=True)
    e = np.sum(x[:, : sub * blocks].reshape(len(x), blocks, sub) ** 2, axis=2) / (e_total + _EPS)
    return -np.sum(e * np.log2(e + _EPS), axis=1)


def short_term_features(
    signal: np.ndarray,
    rate: int,
    *,
    config: FeatureConfig = FeatureConfig(),
) -> np.ndarray:
    """The 68 short-term features of every complete frame of a mono signal.

    Parameters
    ----------
    signal : (n,) float
        Any scale: the signal is DC-removed and peak-normalised first (as pyAudioAnalysis does).
    rate : int
        Samples per second.

    Returns
    -------
    features : (n_frames, 68) float64
        Columns named by :data:`SHORT_TERM_NAMES`.

    Raises
    ------
    FeatureError
        If the signal is shorter than one frame.
    """
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be 1-d (mix the channels down first), got shape {x.shape}")
    window, step = config.window_samples(rate)
    if window < 20 or step < 1:
        raise ValueError(f"frame of {window} samples and step of {step} are too short")
    if len(x) < window:
        raise FeatureError(f"{len(x)} samples, shorter than one {window}-sample frame")
    x = x - x.mean()
    x = x / (np.abs(x).max() + 1e-10)
    fr = _frames(x, window, step)
    n = window // 2
    mag = np.abs(scipy.fft.rfft(fr, axis=1))[:, :n] / n
    power = mag**2
    freqs = _bin_frequencies(rate, window, config.flavour)
    nyq = rate / 2.0

    zcr = np.sum(np.abs(np.diff(np.sign(fr), axis=1)), axis=1) / 2 / (window - 1.0)
    energy = np.sum(fr**2, axis=1) / window
    energy_entropy = _block_entropy(fr)

    peak = mag.max(axis=1, keepdims=True)
    xt = mag / np.where(peak == 0, _EPS, peak)
    den = xt.sum(axis=1) + _EPS
    centroid = (xt @ freqs) / den
    spread = np.sqrt(np.sum((freqs[None, :] - centroid[:, None]) ** 2 * xt, axis=1) / den)

    spectral_entropy = _block_entropy(mag)
    share = mag / np.sum(mag + _EPS, axis=1, keepdims=True)  # sum(mag + eps) as pyAudioAnalysis
    prev = np.concatenate([share[:1], share[:-1]])
    flux = np.sum((share - prev) ** 2, axis=1)

    cum = np.cumsum(power, axis=1) + _EPS
    above = cum > 0.90 * power.sum(axis=1, keepdims=True)
    rolloff = np.where(above.any(axis=1), np.argmax(above, axis=1), 0) / float(n)

    mspec = np.log10(mag @ _mfcc_filter_bank(rate, window, config.flavour).T + _EPS)
    mfcc = scipy.fft.dct(mspec, type=2, norm="ortho", axis=1)[:, :13]

    total = power.sum(axis=1, keepdims=True)
    chroma = (power @ _chroma_matrix(rate, window, config.flavour)) / np.where(total == 0, _EPS, total)
    chroma_std = chroma.std(axis=1)

    base = np.column_stack([zcr, energy, energy_entropy, centroid / nyq, spread / nyq, spectral_entropy,
                            flux, rolloff, mfcc, chroma, chroma_std])
    delta = np.vstack([np.zeros((1, base.shape[1])), np.diff(base, axis=0)])
    return np.hstack([base, delta])


def mid_term_features(short: np.ndarray, *, frames_per_window: int, frames_per_step: int) -> np.ndarray:
    """Mean and std of the short-term features over mid-term windows (pyAudioAnalysis).

    Parameters
    ----------
    short : (n_frames, d) float
    frames_per_window, frames_per_step : int
        Windows start every ``frames_per_step`` frames while frames remain; the last ones are cut
        at the end of the clip (a 1-frame window has std 0).

    Returns
    -------
    mid : (n_windows, 2 d) float64
        Means, then stds.
    """
    n, d = short.shape
    starts = np.arange(0, n, frames_per_step)
    idx = starts[:, None] + np.arange(frames_per_window)[None, :]
    valid = idx < n
    win = np.where(valid[:, :, None], short[np.minimum(idx, n - 1)], np.nan)
    mean = np.nanmean(win, axis=1)
    var = np.nanmean((win - mean[:, None, :]) ** 2, axis=1)
    return np.nan_to_num(np.hstack([mean, np.sqrt(var)]))


def clip_features(signal: np.ndarray, rate: int, *, config: FeatureConfig = FeatureConfig(),
                  source: str | None = None) -> np.ndarray:
    """The 136-d clip descriptor of a mono signal: mid-term vectors averaged over the clip.

    Parameters
    ----------
    signal : (n,) float
    rate : int
        Samples per second.
    source : str, optional
        Names the clip in errors.

    Returns
    -------
    features : (136,) float64
        Named by :data:`CLIP_FEATURE_NAMES`.

    Raises
    ------
    FeatureError
        If the clip is shorter than ``config.min_duration`` or silent.
    """
    x = np.asarray(signal, dtype=np.float64)
    if len(x) < config.min_duration * rate:
        raise FeatureError(f"clip of {len(x) / rate:.3f} s is shorter than {config.min_duration} s", source)
    if not np.any(x != x[0]):
        raise FeatureError("clip is silent (constant samples)", source)
    window, step = config.window_samples(rate)
    short = short_term_features(x, rate, config=config)
    per_window = int(round((round(config.mid_window * rate) - (window - step)) / step))
    per_step = int(round(round(config.mid_step * rate) / step))
    mid = mid_term_features(short, frames_per_window=max(per_window, 1), frames_per_step=max(per_step, 1))
    return mid.mean(axis=0)


def audio_clip_features(audio: Audio, *, config: FeatureConfig = FeatureConfig(),
                        source: str | None = None) -> np.ndarray:
    """:func:`clip_features` of a (multi-channel) clip.

    Returns
    -------
    features : (136,) or (channels * 136,) float64
        Of the mix-down (``config.channels == "mix"``) or of each channel, concatenated.
    """
    if config.channels == "mix":
        return clip_features(audio.mono(), audio.rate, config=config, source=source)
    return np.concatenate([
        clip_features(audio.samples[:, c], audio.rate, config=config,
                      source=f"{source or 'clip'} channel {c}")
        for c in range(audio.channels)
    ])


# --------------------------------------------------------------------------------------------
# Log-mel frames (inputs of the compact CNN)


@dataclass(frozen=True)
class MelConfig:
    """Log-mel spectrogram frames."""

    rate: int = 16000
    """Hz; clips are resampled to it first (polyphase)."""
    frame: float = 0.064
    """s, Hann window."""
    hop: float = 0.032
    """s."""
    n_mels: int = 64
    """Mel bands (HTK mel scale, area-normalised triangles)."""
    fmin: float = 50.0
    """Hz."""
    fmax: float = 8000.0
    """Hz (at most rate / 2)."""


@lru_cache(maxsize=8)
def mel_filter_bank(rate: int, n_fft: int, n_mels: int, fmin: float, fmax: float) -> np.ndarray:
    """Triangular mel filters on the HTK mel scale ``2595 log10(1 + f / 700)``.

    Returns
    -------
    bank : (n_mels, n_fft // 2 + 1) float64
        Each row's triangle peaks at 1 on its centre frequency.
    """
    if not 0 <= fmin < fmax <= rate / 2:
        raise ValueError(f"need 0 <= fmin < fmax <= rate / 2, got {fmin}, {fmax}, {rate}")
    mel = lambda f: 2595.0 * np.log10(1.0 + f / 700.0)  # noqa: E731
    hz = lambda m: 700.0 * (10.0 ** (m / 2595.0) - 1.0)  # noqa: E731
    edges = hz(np.linspace(mel(fmin), mel(fmax), n_mels + 2))
    f = np.arange(n_fft // 2 + 1) * rate / n_fft
    lo, c, hi = edges[:-2, None], edges[1:-1, None], edges[2:, None]
    return np.maximum(0.0, np.minimum((f - lo) / (c - lo), (hi - f) / (hi - c)))


def log_mel_spectrogram(signal: np.ndarray, rate: int, *, config: MelConfig = MelConfig()) -> np.ndarray:
    """Log-mel frames of a mono signal, resampled to ``config.rate`` and peak-normalised.

    Parameters
    ----------
    signal : (n,) float
    rate : int
        Samples per second of ``signal``.

    Returns
    -------
    frames : (T, n_mels) float32
        ``log(mel power + 1e-6)``; T = 1 + (n' - frame) // hop for the resampled length n'.

    Raises
    ------
    FeatureError
        If the signal is shorter than one frame or silent.
    """
    from math import gcd

    from scipy.signal import resample_poly

    x = np.asarray(signal, dtype=np.float64)
    if rate != config.rate:
        g = gcd(int(rate), int(config.rate))
        x = resample_poly(x, config.rate // g, int(rate) // g)
    peak = np.abs(x - x.mean()).max() if len(x) else 0.0
    if peak == 0:
        raise FeatureError("clip is silent (constant samples)")
    x = (x - x.mean()) / peak
    n_fft = int(round(config.frame * config.rate))
    hop = int(round(config.hop * config.rate))
    if len(x) < n_fft:
        raise FeatureError(f"clip of {len(x) / config.rate:.3f} s is shorter than one {config.frame} s frame")
    fr = _frames(x, n_fft, hop) * np.hanning(n_fft + 2)[1:-1]
    power = np.abs(scipy.fft.rfft(fr, axis=1)) ** 2
    bank = mel_filter_bank(config.rate, n_fft, config.n_mels, config.fmin, min(config.fmax, config.rate / 2))
    return np.log(power @ bank.T + 1e-6).astype(np.float32)


def audio_log_mel(audio: Audio, *, config: MelConfig = MelConfig(), source: str | None = None) -> np.ndarray:
    """:func:`log_mel_spectrogram` of a clip's mix-down; errors name ``source``."""
    try:
        return log_mel_spectrogram(audio.mono(), audio.rate, config=config)
    except FeatureError as e:
        raise FeatureError(e.reason, source) from None
