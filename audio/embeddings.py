"""Folders of precomputed VGGish embeddings (``.npy``, ``(T, 128)`` float32), named as in CCM.

The layout of the seed's embeddings: ``ROOT/<container id>/<name>_audio_vggish.npy``, with
``<name> = s{scenario}_fi{type}_fu{level}_b{background}_l{light}`` for labelled recordings and a
number (``0000``) for test ones. Any depth of sub-folders works; a sub-folder whose name is an
integer (the root's own name included) gives the container id of the files below it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .classifiers import EmbeddingError, check_embedding

__all__ = [
    "EmbeddingClip",
    "EmbeddingFolder",
    "parse_ccm_name",
    "read_embedding",
    "list_embedding_files",
    "read_embedding_folder",
]

_NAME = re.compile(r"s(?P<scenario>\d+)_fi(?P<type>\d+)_fu(?P<level>\d+)_b(?P<background>\d+)_l(?P<light>\d+)")


def parse_ccm_name(name: str) -> dict[str, int] | None:
    """Labels in a CCM 2020 file name, ``s{s}_fi{type}_fu{level}_b{b}_l{l}``, or None.

    Returns
    -------
    labels : dict or None
        ``scenario``, ``filling type``, ``filling level``, ``background``, ``illumination``.

    Raises
    ------
    ValueError
        If the name carries codes CCM does not have (type > 3, level > 2, or none with a level).
    """
    m = _NAME.search(Path(name).name)
    if m is None:
        return None
    labels = {"scenario": int(m["scenario"]), "filling type": int(m["type"]), "filling level": int(m["level"]),
              "background": int(m["background"]), "illumination": int(m["light"])}
    t, lv = labels["filling type"], labels["filling level"]
    if t > 3 or lv > 2 or (t == 0) != (lv == 0):
        raise ValueError(f"{name}: (type {t}, level {lv}) is not a CCM combination")
    return labels


def read_embedding(path: str | Path, *, dim: int = 128) -> np.ndarray:
    """Read one ``(T, dim)`` embedding file.

    Raises
    ------
    EmbeddingError
        Naming the file, if it is unreadable, not 2-d, empty (T = 0) or of another width.
    """
    path = Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise EmbeddingError("file not found", str(path)) from None
    except Exception as e:  # numpy raises ValueError/OSError/UnpicklingError on bad files
        raise EmbeddingError(f"not a readable .npy array ({type(e).__name__}: {e})", str(path)) from e
    return check_embedding(a, dim=dim, source=str(path))


def _natural_key(p: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(p))]


def list_embedding_files(root: str | Path) -> list[Path]:
    """``.npy`` files under ``root`` (any depth), in natural order (``2/`` before ``10/``).

    Raises
    ------
    EmbeddingError
        If ``root`` is not a folder or holds no ``.npy`` file.
    """
    root = Path(root)
    if not root.is_dir():
        raise EmbeddingError("not a folder", str(root))
    files = sorted((p for p in root.rglob("*.npy") if p.is_file()), key=lambda p: _natural_key(p.relative_to(root)))
    if not files:
        raise EmbeddingError("holds no .npy embedding files", str(root))
    return files


@dataclass(frozen=True)
class EmbeddingClip:
    """One recording's embedding sequence and what its path says about it.

    Parameters
    ----------
    path : Path
    relative : str
        Path relative to the folder's root (POSIX), the clip's id in predictions.
    embedding : (T, 128) float32
    container_id : int or None
        From the nearest integer-named parent folder.
    filling_type, filling_level, scenario : int or None
        From a CCM-style file name, None for unlabelled (test) files.
    """

    path: Path
    relative: str
    embedding: np.ndarray
    container_id: int | None
    filling_type: int | None
    filling_level: int | None
    scenario: int | None

    @property
    def labelled(self) -> bool:
        return self.filling_type is not None


@dataclass(frozen=True)
class EmbeddingFolder:
    """The readable clips of a folder and the files that could not be read (reported, skipped)."""

    root: Path
    clips: list[EmbeddingClip]
    errors: list[EmbeddingError] = field(default_factory=list)

    def labelled(self) -> list[EmbeddingClip]:
        return [c for c in self.clips if c.labelled]


def _container_from_parts(root: Path, rel: Path) -> int | None:
    """The nearest integer-named folder above the file, the root's own name included."""
    for part in reversed((root.resolve().name,) + rel.parent.parts):
        if part.isdigit():
            return int(part)
    return None


def read_embedding_folder(root: str | Path, *, dim: int = 128) -> EmbeddingFolder:
    """Read every ``.npy`` under ``root``; bad files are collected in ``errors``, not raised.

    Raises
    ------
    EmbeddingError
        If ``root`` is not a folder or holds no ``.npy`` file at all.
    """
    root = Path(root)
    clips, errors = [], []
    for path in list_embedding_files(root):
        rel = path.relative_to(root)
        try:
            labels = parse_ccm_name(path.stem)
            emb = read_embedding(path, dim=dim)
        except EmbeddingError as e:
            errors.append(e)
            continue
        except ValueError as e:
            errors.append(EmbeddingError(str(e).split(": ", 1)[-1], str(path)))
            continue
        clips.append(EmbeddingClip(
            path=path, relative=rel.as_posix(), embedding=emb, container_id=_container_from_parts(root, rel),
            filling_type=None if labels is None else labels["filling type"],
            filling_level=None if labels is None else labels["filling level"],
            scenario=None if labels is None else labels["scenario"],
        ))
    return EmbeddingFolder(root=root, clips=clips, errors=errors)
