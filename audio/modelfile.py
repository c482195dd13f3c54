"""Audio model files: the header every file carries, and readers that cannot run code.

Model folders come from elsewhere (the shipped one, a colleague's, a download), so nothing in
them is unpickled:

- scikit-learn members are skops files (``.skops``): a zip of a JSON schema and ``.npy`` arrays
  that skops rebuilds node by node. Before anything is built, every type the schema names is
  checked against :data:`SKOPS_TYPES`, the exact types fillmass's own members hold, and every
  node loader against :data:`SKOPS_LOADERS` (no functions, methods or reduce calls); skops then
  loads with ``trusted=`` that same list.
- torch members are safetensors files (``.safetensors``): raw tensors, and the header (config,
  label maps) as JSON in the file's metadata; the weights go into nets this package builds.

Every file carries the same header: ``format`` (:data:`FORMAT`), ``format_version``
(:data:`FORMAT_VERSION`), ``kind``, ``name`` and the ``labels`` maps. Format 1 stored members as
joblib and torch pickles (``.joblib``, ``.pt``); such files, and any other pickle, are refused
without being opened: a pickle can run code as it loads.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .labels import label_maps

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "ModelFileError",
    "SKOPS_TYPES",
    "SKOPS_LOADERS",
    "PICKLE_SUFFIXES",
    "RECREATE_HINT",
    "check_header",
    "refuse_pickle",
    "sniff_pickle",
    "write_skops",
    "read_skops",
    "write_safetensors",
    "read_safetensors",
]

FORMAT = "fillmass-audio-model"
"""Tag stored in every model file and ``ensemble.json``."""
FORMAT_VERSION = 2
"""2: skops and safetensors members. 1 (refused): joblib and torch pickles."""

PICKLE_SUFFIXES = (".joblib", ".pt", ".pth", ".pkl", ".pickle", ".bin", ".ckpt")
"""Suffixes of pickle-based files (format 1 members among them): refused unopened."""

RECREATE_HINT = (
    "re-create the model with `fillmass audio train ROOT --out DIR`, or convert a model folder "
    "you made yourself and trust with `python bench/convert_audio_model_v1.py OLD NEW`"
)
"""How to get a format-2 model from a refused file."""

SKOPS_TYPES: tuple[str, ...] = (
    # containers and values of the payload dict
    "builtins.dict",
    "builtins.list",
    "builtins.tuple",
    "builtins.str",  # skops stores every JSON value (str, int, float) as a str node
    # fitted arrays and the numpy scalars sklearn keeps (n_features_in_, ...)
    "numpy.ndarray",
    "numpy.float64",
    "numpy.int64",
    # the estimators of audio.classifiers.VectorClassifier
    "sklearn.ensemble._forest.RandomForestClassifier",
    "sklearn.ensemble._forest.ExtraTreesClassifier",
    "sklearn.tree._classes.DecisionTreeClassifier",
    "sklearn.tree._classes.ExtraTreeClassifier",
    "sklearn.tree._tree.Tree",
    "sklearn.pipeline.Pipeline",
    "sklearn.preprocessing._data.StandardScaler",
    "sklearn.linear_model._logistic.LogisticRegression",
)
"""Every type a fillmass skops file may name, listed from the files the vector models write
(random forest, extra trees and logistic regression; separate and joint targets)."""

SKOPS_LOADERS = frozenset({"DictNode", "ListNode", "TupleNode", "JsonNode", "TypeNode", "NdArrayNode",
                           "ObjectNode", "TreeNode"})
"""skops node kinds those files use; others (functions, methods, reduce, ...) are refused."""


class ModelFileError(ValueError):
    """A model file is missing, corrupt, of another kind, of an incompatible version, or unsafe."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def check_header(header: Any, path: Path, kind: str | None = None) -> None:
    """Check a model file's header: fillmass format, this version, the expected kind, these labels.

    Raises
    ------
    ModelFileError
    """
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ModelFileError(path, "not a fillmass audio model file")
    if header.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(path, f"model format version {header.get('format_version')}, expected "
                                   f"{FORMAT_VERSION}: {RECREATE_HINT}")
    if kind is not None and header.get("kind") != kind:
        raise ModelFileError(path, f"holds a {header.get('kind')!r} model, expected {kind!r}")
    if header.get("labels") != label_maps():
        raise ModelFileError(path, f"label maps {header.get('labels')} differ from this version's {label_maps()}")


def refuse_pickle(path: Path, *, torch: bool | None = None) -> None:
    """Raise the refusal of a pickle-based model file (format 1 or foreign), which is never opened."""
    if torch is None:
        torch = path.suffix in (".pt", ".pth", ".bin", ".ckpt")
    what = "a torch pickle" if torch else "a joblib/pickle file"
    raise ModelFileError(path, f"{what} (model format 1 or not fillmass's): pickles can run code when "
                               f"loaded, so it is not loaded; {RECREATE_HINT}")


def sniff_pickle(path: Path) -> None:
    """Refuse a file whose bytes are a pickle (protocol 2-5) or a torch zip, whatever its name.

    Reads the first bytes and, for a zip, its member names; unpickles nothing.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise ModelFileError(path, f"cannot read ({e.strerror or e})") from e
    if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        refuse_pickle(path, torch=False)
    if head == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            return
        if any(n.endswith("data.pkl") for n in names):
            refuse_pickle(path, torch=True)


# --------------------------------------------------------------------------------------------
# skops


def write_skops(path: Path, payload: dict) -> Path:
    """Write ``payload`` (header fields and fitted estimators) as a skops file."""
    import skops.io

    skops.io.dump(payload, path, compression=zipfile.ZIP_DEFLATED)
    return path


def _skops_names(node: Any, types: set[str], loaders: set[str]) -> None:
    """Collect the types and loaders a skops schema names, at any depth."""
    if isinstance(node, dict):
        if "__loader__" in node:
            loaders.add(str(node["__loader__"]))
            if "__class__" in node:
                types.add(f"{node.get('__module__')}.{node['__class__']}")
        for v in node.values():
            _skops_names(v, types, loaders)
    elif isinstance(node, list):
        for v in node:
            _skops_names(v, types, loaders)


def read_skops(path: Path, *, kind: str | None = None) -> dict:
    """Read a skops model file after checking every type and node in it; check its header.

    Raises
    ------
    ModelFileError
        If it is not a skops file, names a type outside :data:`SKOPS_TYPES` (nothing is
        built then), or its header is not a fillmass one.
    """
    try:
        with zipfile.ZipFile(path) as z:
            schema = json.loads(z.read("schema.json"))
    except (zipfile.BadZipFile, KeyError, OSError, ValueError) as e:
        raise ModelFileError(path, f"not a readable skops file ({type(e).__name__}: {e})") from e
    types: set[str] = set()
    loaders: set[str] = set()
    _skops_names(schema, types, loaders)
    refused = sorted(types - set(SKOPS_TYPES)) + sorted(f"loader {n}" for n in loaders - SKOPS_LOADERS)
    if refused:
        raise ModelFileError(path, f"refused: the skops file names {', '.join(refused)}, which fillmass "
                                   f"model files never hold; not loaded")
    import skops.io

    try:
        payload = skops.io.load(path, trusted=list(SKOPS_TYPES))
    except Exception as e:  # skops raises many types on inconsistent input
        raise ModelFileError(path, f"not a readable skops file ({type(e).__name__}: {e})") from e
    check_header(payload, path, kind)
    return payload


# --------------------------------------------------------------------------------------------
# safetensors

_META_KEY = "fillmass"


def write_safetensors(path: Path, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays and a JSON header (stored as the file's metadata) as a safetensors file."""
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path),
              metadata={_META_KEY: json.dumps(header)})
    return path


def read_safetensors(path: Path, *, kind: str | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Read a safetensors model file: its checked header, then its arrays.

    Raises
    ------
    ModelFileError
        If it is not a safetensors file or has no fillmass header of this version.
    """
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
            if _META_KEY not in meta:
                raise ModelFileError(path, "not a fillmass audio model file (a safetensors file without its header)")
            try:
                header = json.loads(meta[_META_KEY])
            except ValueError as e:
                raise ModelFileError(path, f"header is not valid JSON ({e})") from e
            check_header(header, path, kind)
            arrays = {k: f.get_tensor(k) for k in f.keys()}
    except ModelFileError:
        raise
    except Exception as e:  # safetensors raises its own error types on corrupt input
        raise ModelFileError(path, f"not a readable safetensors file ({type(e).__name__}: {e})") from e
    return header, arrays
