"""Sound I/O, features, filling classifiers and synthesis."""

from .io import Audio, AudioFileError, mix_down, read_audio, write_audio
from .synthesis import (
    ContainerAcoustics,
    SyntheticClip,
    air_column_frequency,
    ccm_container_acoustics,
    ccm_filling_combinations,
    fill_height,
    random_container_acoustics,
    synthesize_ccm_like_set,
    synthesize_clip,
    synthesize_labelled_clip,
)

__all__ = [
    "Audio",
    "AudioFileError",
    "ContainerAcoustics",
    "SyntheticClip",
    "air_column_frequency",
    "ccm_container_acoustics",
    "ccm_filling_combinations",
    "fill_height",
    "mix_down",
    "random_container_acoustics",
    "read_audio",
    "synthesize_ccm_like_set",
    "synthesize_clip",
    "synthesize_labelled_clip",
    "write_audio",
]
