"""Ensembles: the mean of the members' class probabilities (as the seed), made consistent.

A model folder (what ``fillmass audio train`` writes) holds one file per member (``.skops``
for the scikit-learn models, ``.safetensors`` for the nets: formats that cannot run code, see
:mod:`audio.modelfile`) and ``ensemble.json``::

    {"format": "fillmass-audio-model", "format_version": 2, "kind": "ensemble",
     "input": "audio" | "embedding", "consistency": "project" | "none",
     "members": [{"name": ..., "file": ...}, ...], "training": {...}}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, Sequence

import numpy as np

from .classifiers import FillingPrediction, consistent_probabilities
from .modelfile import (
    FORMAT,
    FORMAT_VERSION,
    PICKLE_SUFFIXES,
    RECREATE_HINT,
    ModelFileError,
    refuse_pickle,
    sniff_pickle,
)

__all__ = [
    "load_model",
    "combine_predictions",
    "Ensemble",
    "load_ensemble",
    "ENSEMBLE_FILE",
    "MEMBER_NAMES",
    "DEFAULT_MEMBERS",
    "build_member",
    "build_members",
]

ENSEMBLE_FILE = "ensemble.json"

Consistency = Literal["project", "none"]


def load_model(path: str | Path):
    """Read one member file written by a classifier's ``save``, by its suffix.

    ``.skops``: :meth:`audio.classifiers.VectorClassifier.load`; ``.safetensors``:
    :func:`audio.nets.load_net`. Pickle-based files (``.joblib``, ``.pt``, ...: format 1, or
    not fillmass's) are refused without being opened.

    Raises
    ------
    ModelFileError
        If the file is missing, corrupt, unsafe, not a fillmass audio model, or of another version.
    """
    path = Path(path)
    if path.suffix.lower() in PICKLE_SUFFIXES:
        refuse_pickle(path)
    if not path.is_file():
        raise ModelFileError(path, "model file not found")
    sniff_pickle(path)  # a pickle under a new-format name
    if path.suffix == ".skops":
        from .classifiers import VectorClassifier

        return VectorClassifier.load(path)
    if path.suffix == ".safetensors":
        from .nets import load_net

        return load_net(path)
    raise ModelFileError(path, f"unknown model file type {path.suffix!r} (expected .skops or .safetensors)")


def combine_predictions(preds: Sequence[FillingPrediction], *, consistency: Consistency = "project") -> FillingPrediction:
    """Average members' probabilities; ``"project"`` then makes type none <=> level empty.

    See :func:`audio.classifiers.consistent_probabilities` for the projection.
    """
    if not preds:
        raise ValueError("no member predictions to combine")
    out = FillingPrediction(np.mean([p.type_proba for p in preds], axis=0),
                            np.mean([p.level_proba for p in preds], axis=0))
    return consistent_probabilities(out) if consistency == "project" else out


class Ensemble:
    """Members that read the same input kind, averaged.

    Parameters
    ----------
    members : list of classifiers
        Fitted; all with the same ``input`` ("audio" or "embedding").
    consistency : {"project", "none"}
    """

    def __init__(self, members: Sequence, *, consistency: Consistency = "project", training: dict | None = None):
        if not members:
            raise ValueError("an ensemble needs at least one member")
        inputs = {m.input for m in members}
        if len(inputs) != 1:
            raise ValueError(f"members read different inputs {sorted(inputs)}")
        self.members = list(members)
        self.input: str = inputs.pop()
        self.consistency = consistency
        self.training = dict(training or {})
        self.name = "ensemble(" + "+".join(m.name for m in self.members) + ")"

    def predict(self, items: Sequence, *, sources: Sequence[str] | None = None) -> FillingPrediction:
        """Probabilities of each item (Audio clips or (T, 128) embeddings)."""
        return combine_predictions([m.predict(items, sources=sources) for m in self.members],
                                   consistency=self.consistency)

    def predict_members(self, items: Sequence, *, sources: Sequence[str] | None = None) -> dict[str, FillingPrediction]:
        """Each member's own probabilities, by member name."""
        return {m.name: m.predict(items, sources=sources) for m in self.members}

    def save(self, folder: str | Path) -> Path:
        """Write each member (``<name>.skops`` / ``.safetensors``) and ``ensemble.json`` into ``folder``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        entries = []
        for m in self.members:
            file = f"{m.name}{m.FILE_SUFFIX}"
            m.save(folder / file)
            entries.append({"name": m.name, "file": file})
        meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": "ensemble", "input": self.input,
                "consistency": self.consistency, "members": entries, "training": self.training}
        (folder / ENSEMBLE_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        return folder


def load_ensemble(folder: str | Path) -> Ensemble:
    """Read a model folder written by :meth:`Ensemble.save`.

    Raises
    ------
    ModelFileError
        Naming the file: a missing folder or ``ensemble.json``, bad JSON, a wrong format, or a
        member file that is missing or corrupt.
    """
    folder = Path(folder)
    meta_path = folder / ENSEMBLE_FILE
    if not folder.is_dir():
        raise ModelFileError(folder, "model folder not found")
    if not meta_path.is_file():
        raise ModelFileError(meta_path, "not found: not a model folder written by `fillmass audio train`")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelFileError(meta_path, f"not valid JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("kind") != "ensemble":
        raise ModelFileError(meta_path, "not a fillmass audio ensemble description")
    if meta.get("format_version") != FORMAT_VERSION:
        old = ""
        if meta.get("format_version") == 1:
            old = " (its members are joblib and torch pickles, which can run code: not loaded)"
        raise ModelFileError(meta_path, f"format version {meta.get('format_version')}, expected {FORMAT_VERSION}{old}; "
                                        f"{RECREATE_HINT}")
    try:
        members = [load_model(folder / e["file"]) for e in meta["members"]]
        return Ensemble(members, consistency=meta.get("consistency", "project"), training=meta.get("training"))
    except (KeyError, TypeError) as e:
        raise ModelFileError(meta_path, f"malformed member list ({e})") from e
    except ValueError as e:
        if isinstance(e, ModelFileError):
            raise
        raise ModelFileError(meta_path, str(e)) from e


# --------------------------------------------------------------------------------------------
# The members `fillmass audio train` builds

MEMBER_NAMES = ("rf", "et", "logreg", "gru", "cnn")
"""Short names of the member kinds: random forest, extra trees, logistic regression (vectors:
the 136-d features of audio, pooled statistics of embeddings), the embedding GRU, the log-mel CNN."""

DEFAULT_MEMBERS: dict[str, tuple[str, ...]] = {
    "audio": ("rf", "cnn"),
    "embedding": ("gru", "gru", "rf", "et", "logreg"),
}
"""Members trained by default for each input kind. The GRU, the only sequence model and the best
at the level, is listed twice (two seeds): it carries 2/5 of the embedding ensemble's vote."""


def build_member(name: str, *, input: Literal["audio", "embedding"], seed: int = 0,
                 epochs: int | None = None, grid: tuple[float, ...] = (), threads: int = 2):
    """A fresh, unfitted member by short name (see :data:`MEMBER_NAMES`), with fixed seeds.

    ``epochs`` overrides the nets' epochs; ``grid`` the vector models' tuning grid (trees or C).

    Raises
    ------
    ValueError
        For an unknown name or one that cannot read ``input`` (the GRU needs embeddings, the
        CNN audio).
    """
    from .classifiers import VectorClassifier, VectorModelConfig
    from .nets import CNNConfig, EmbeddingGRU, GRUConfig, MelCNN

    vector = {"rf": "random_forest", "et": "extra_trees", "logreg": "logistic"}
    if name in vector:
        cfg = VectorModelConfig(estimator=vector[name], input=input, seed=seed, n_jobs=threads,
                                grid=tuple(float(g) if name == "logreg" else int(g) for g in grid))
        return VectorClassifier(cfg, name=f"{name}-{input}")
    over = {} if epochs is None else {"epochs": int(epochs)}
    if name == "gru":
        if input != "embedding":
            raise ValueError("the GRU reads (T, 128) embeddings, not audio")
        return EmbeddingGRU(GRUConfig(seeds=(seed,), threads=threads, **over), name="gru")
    if name == "cnn":
        if input != "audio":
            raise ValueError("the CNN reads audio, not embeddings")
        return MelCNN(CNNConfig(seeds=(seed,), threads=threads, **over), name="cnn")
    raise ValueError(f"unknown model {name!r}; choose from {', '.join(MEMBER_NAMES)}")


def build_members(names: Sequence[str], *, input: Literal["audio", "embedding"], seed: int = 0,
                  epochs: int | None = None, grid: tuple[float, ...] = (), threads: int = 2) -> list:
    """:func:`build_member` for each name; the k-th repeat of a name (k = 1, 2, ...) is a second
    member seeded ``seed + 100 k`` and named ``<name>-<k + 1>``."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        k = seen.get(n, 0)
        seen[n] = k + 1
        m = build_member(n, input=input, seed=seed + 100 * k, epochs=epochs, grid=grid, threads=threads)
        if k:
            m.name = f"{m.name}-{k + 1}"
        out.append(m)
    return out
