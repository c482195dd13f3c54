"""Sound I/O: multi-channel WAV files to and from float arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Audio", "AudioFileError", "read_audio", "write_audio", "mix_down", "MAX_AUDIO_SECONDS"]


class AudioFileError(ValueError):
    """An audio file is missing, unreadable, empty or silent.

    Attributes
    ----------
    path : Path
    """

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class Audio:
    """A clip.

    Parameters
    ----------
    samples : (n, c) float32
        In [-1, 1].
    rate : int
        Samples per second.
    """

    samples: np.ndarray
    rate: int

    def __post_init__(self) -> None:
        s = np.asarray(self.samples, dtype=np.float32)
        if s.ndim == 1:
            s = s[:, None]
        if s.ndim != 2:
            raise ValueError(f"samples must be (n, channels), got shape {s.shape}")
        object.__setattr__(self, "samples", s)
        if self.rate <= 0:
            raise ValueError(f"rate must be positive, got {self.rate}")

    @property
    def channels(self) -> int:
        return self.samples.shape[1]

    @property
    def duration(self) -> float:
        """Seconds."""
        return self.samples.shape[0] / self.rate

    def mono(self) -> np.ndarray:
        """(n,) float32 mix-down (mean over channels)."""
        return mix_down(self.samples)


def mix_down(samples: np.ndarray) -> np.ndarray:
    """Mean over channels: ``(n, c)`` or ``(n,)`` to ``(n,)`` float32."""
    s = np.asarray(samples, dtype=np.float32)
    if s.ndim == 1:
        return s
    # A matrix-vector product: numpy's mean along short rows is ~10x slower (8 channels).
    return s @ np.full(s.shape[1], 1 / s.shape[1], np.float32)


MAX_AUDIO_SECONDS = 180.0
"""Longest clip :func:`read_audio` reads (CCM recordings last 10-60 s): a longer file is refused
from its header, before its samples are decoded (10 minutes of 8-channel audio are 850 MB as
float32)."""

MAX_AUDIO_SAMPLES = int(MAX_AUDIO_SECONDS * 96_000 * 8)
"""Most samples (frames x channels) :func:`read_audio` decodes, whatever the rate."""


def read_audio(path: str | Path, *, max_seconds: float = MAX_AUDIO_SECONDS) -> Audio:
    """Read a sound file (WAV, FLAC, ... anything libsndfile reads).

    Raises
    ------
    AudioFileError
        If the file is missing, unreadable, holds no samples, lasts longer than ``max_seconds``
        (checked in its header, nothing decoded) or holds non-finite samples.
    """
    import soundfile as sf

    path = Path(path)
    if not path.is_file():
        raise AudioFileError(path, "file not found")
    try:
        info = sf.info(str(path))
    except Exception as e:  # libsndfile raises its own error types and RuntimeError
        raise AudioFileError(path, f"not a readable sound file ({e})") from e
    if info.samplerate > 0 and info.frames > 0:
        seconds = info.frames / info.samplerate
        if seconds > max_seconds or info.frames * max(info.channels, 1) > MAX_AUDIO_SAMPLES:
            raise AudioFileError(path, f"lasts {seconds:.0f} s ({info.channels} channels, {info.samplerate} Hz), "
                                       f"more than the {max_seconds:.0f} s a recording here may last: refused, not read")
    try:
        data, rate = sf.read(str(path), dtype="float32", always_2d=True)
    except Exception as e:  # libsndfile raises its own error types and RuntimeError
        raise AudioFileError(path, f"not a readable sound file ({e})") from e
    if data.shape[0] == 0:
        raise AudioFileError(path, "holds no samples")
    if not np.isfinite(data).all():
        raise AudioFileError(path, f"holds {int((~np.isfinite(data)).sum())} non-finite samples (NaN or inf)")
    return Audio(samples=data, rate=int(rate))


def write_audio(path: str | Path, audio: Audio, *, subtype: str = "PCM_16") -> None:
    """Write a clip as WAV (16-bit PCM by default, as CCM). Samples are clipped to [-1, 1]."""
    import soundfile as sf

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sf.write(str(path), np.clip(audio.samples, -1.0, 1.0), audio.rate, subtype=subtype)
