"""Sound I/O: multi-channel WAV files to and from float arrays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Audio", "AudioFileError", "read_audio", "write_audio", "mix_down"]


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


def read_audio(path: str | Path) -> Audio:
    """Read a sound file (WAV, FLAC, ... anything libsndfile reads).

    Raises
    ------
    AudioFileError
        If the file is missing, unreadable or holds no samples.
    """
    import soundfile as sf

    path = Path(path)
    if not path.is_file():
        raise AudioFileError(path, "file not found")
    try:
        data, rate = sf.read(str(path), dtype="float32", always_2d=True)
    except Exception as e:  # libsndfile raises its own error types and RuntimeError
        raise AudioFileError(path, f"not a readable sound file ({e})") from e
    if data.shape[0] == 0:
        raise AudioFileError(path, "holds no samples")
    return Audio(samples=data, rate=int(rate))


def write_audio(path: str | Path, audio: Audio, *, subtype: str = "PCM_16") -> None:
    """Write a clip as WAV (16-bit PCM by default, as CCM). Samples are clipped to [-1, 1]."""
    import soundfile as sf

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sf.write(str(path), np.clip(audio.samples, -1.0, 1.0), audio.rate, subtype=subtype)
