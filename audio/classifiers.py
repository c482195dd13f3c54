"""Filling type and level classifiers: labels, predictions, the sklearn models, model files.

Every classifier answers with class probabilities for both tasks, ``type_proba (n, 4)`` (none,
pasta, rice, water) and ``level_proba (n, 3)`` (empty, half-full, full), whatever it learns:

- ``targets="separate"``: one model for the type (4 classes) and one for the level (3);
- ``targets="joint"``: one model for the 7 combinations CCM has (none-empty and each filling
  half-full or full), marginalised to type and level, so that type none <=> level empty holds.

A classifier is used in two steps so that cross-validation featurises each clip once:
``featurize(items)`` (deterministic, per clip) then ``fit_features`` / ``predict_features``;
``fit`` and ``predict`` chain them. Items are :class:`audio.io.Audio` clips (``input="audio"``)
or ``(T, 128)`` embedding sequences (``input="embedding"``).

Model files hold one model each, with its configuration and label maps, in formats that cannot
run code (:mod:`audio.modelfile`): the sklearn models here are skops files (``.skops``, checked
against the scikit-learn version that wrote them), the torch nets of :mod:`audio.nets`
safetensors files. :func:`audio.ensemble.load_model` reads either and fails with
:class:`ModelFileError`, naming the file, on a wrong, corrupt, old (pickle) or unsafe one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, Sequence

import numpy as np

from .features import FeatureConfig, audio_clip_features
from .io import Audio
from .labels import JOINT_CLASSES, LEVEL_NAMES, TYPE_NAMES, label_maps
from .modelfile import FORMAT, FORMAT_VERSION, ModelFileError, read_skops, write_skops

__all__ = [
    "TYPE_NAMES",
    "LEVEL_NAMES",
    "JOINT_CLASSES",
    "FORMAT",
    "FillingPrediction",
    "FillingClassifier",
    "ModelFileError",
    "EmbeddingError",
    "joint_labels",
    "joint_to_type_level",
    "consistent_probabilities",
    "check_embedding",
    "pool_embedding",
    "VectorModelConfig",
    "VectorClassifier",
    "PackedForest",
]

_JOINT_INDEX = {p: i for i, p in enumerate(JOINT_CLASSES)}
# (7, 4) and (7, 3) 0/1 matrices that marginalise joint probabilities
_J2T = np.array([[float(t == k) for k in range(4)] for t, _ in JOINT_CLASSES])
_J2L = np.array([[float(lv == k) for k in range(3)] for _, lv in JOINT_CLASSES])


class EmbeddingError(ValueError):
    """An embedding sequence is empty or not ``(T, d)``; ``source`` names its file when known."""

    def __init__(self, reason: str, source: str | None = None):
        self.reason = reason
        self.source = source
        super().__init__(f"{source}: {reason}" if source else reason)


@dataclass(frozen=True)
class FillingPrediction:
    """Class probabilities of n clips, and optionally the decided labels.

    Parameters
    ----------
    type_proba : (n, 4) float
        Over :data:`TYPE_NAMES`; rows sum to 1.
    level_proba : (n, 3) float
        Over :data:`LEVEL_NAMES`; rows sum to 1.
    decisions : ((n,) int, (n,) int), optional
        Type and level codes decided by a rule (see :func:`consistent_probabilities`); by
        default each task's most probable class.
    """

    type_proba: np.ndarray
    level_proba: np.ndarray
    decisions: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def filling_type(self) -> np.ndarray:
        """(n,) int type codes."""
        return self.decisions[0] if self.decisions is not None else np.argmax(self.type_proba, axis=1)

    @property
    def filling_level(self) -> np.ndarray:
        """(n,) int level codes."""
        return self.decisions[1] if self.decisions is not None else np.argmax(self.level_proba, axis=1)

    def __len__(self) -> int:
        return len(self.type_proba)

    def take(self, index) -> "FillingPrediction":
        d = None if self.decisions is None else (self.decisions[0][index], self.decisions[1][index])
        return FillingPrediction(self.type_proba[index], self.level_proba[index], d)


def joint_labels(filling_type: np.ndarray, filling_level: np.ndarray) -> np.ndarray:
    """(n,) joint class of each (type, level) pair, index into :data:`JOINT_CLASSES`.

    Raises
    ------
    ValueError
        For a pair CCM does not have (type none with a level, or a filling that is empty).
    """
    out = []
    for t, lv in zip(np.asarray(filling_type).tolist(), np.asarray(filling_level).tolist()):
        if (t, lv) not in _JOINT_INDEX:
            raise ValueError(f"(type {t}, level {lv}) is not a CCM combination (none <=> empty)")
        out.append(_JOINT_INDEX[(t, lv)])
    return np.asarray(out, dtype=int)


def joint_to_type_level(joint_proba: np.ndarray) -> FillingPrediction:
    """Marginalise ``(n, 7)`` joint probabilities to type ``(n, 4)`` and level ``(n, 3)``."""
    p = np.asarray(joint_proba, dtype=float)
    return FillingPrediction(p @ _J2T, p @ _J2L)


def consistent_probabilities(pred: FillingPrediction) -> FillingPrediction:
    """Project independent type and level probabilities onto the CCM combinations and decide.

    The joint is taken as the product ``P(type) P(level)`` restricted to :data:`JOINT_CLASSES`
    (so none goes with empty only), renormalised, and marginalised again, so that
    ``P(none) = P(empty)``. Decisions, type first: the most probable type; level empty if that
    is none, else the more probable of half-full and full. Type none <=> level empty always.
    (Where both inputs are certain of incompatible classes, their average is projected instead.)
    """
    pt, pl = np.asarray(pred.type_proba, float), np.asarray(pred.level_proba, float)
    joint = np.stack([pt[:, t] * pl[:, lv] for t, lv in JOINT_CLASSES], axis=1)
    s = joint.sum(axis=1, keepdims=True)
    bad = s[:, 0] <= 1e-300
    if bad.any():  # e.g. P(none) = 1 and P(empty) = 0: fall back to the sum of the experts
        alt = np.stack([pt[:, t] + pl[:, lv] for t, lv in JOINT_CLASSES], axis=1)
        joint[bad], s[bad] = alt[bad], alt[bad].sum(axis=1, keepdims=True)
    out = joint_to_type_level(joint / s)
    ft = np.argmax(out.type_proba, axis=1)
    fl = np.where(ft == 0, 0, 1 + np.argmax(out.level_proba[:, 1:], axis=1))
    return FillingPrediction(out.type_proba, out.level_proba, (ft, fl))


class FillingClassifier(Protocol):
    """What :mod:`audio.protocol` and :mod:`audio.ensemble` need of a classifier."""

    name: str
    input: Literal["audio", "embedding"]

    def featurize(self, items: Sequence, *, sources: Sequence[str] | None = None) -> Any: ...

    def fit_features(self, features: Any, filling_type: np.ndarray, filling_level: np.ndarray,
                     groups: np.ndarray | None = None, *,
                     scenario: np.ndarray | None = None) -> "FillingClassifier": ...

    def predict_features(self, features: Any) -> FillingPrediction: ...

    def save(self, path: str | Path) -> Path: ...


def take(features: Any, index: np.ndarray) -> Any:
    """Rows ``index`` of an array or items of a list (features of a subset of clips)."""
    if isinstance(features, np.ndarray):
        return features[index]
    return [features[i] for i in np.asarray(index).tolist()]


# --------------------------------------------------------------------------------------------
# Embedding sequences


def check_embedding(embedding: np.ndarray, *, dim: int | None = 128, source: str | None = None) -> np.ndarray:
    """Validate a ``(T, d)`` embedding sequence; return it as float32.

    Raises
    ------
    EmbeddingError
        If it is not 2-d, has no frames (T = 0), the wrong width or non-finite values.
    """
    a = np.asarray(embedding)
    if a.ndim == 1 and dim is not None and a.shape[0] == dim:
        a = a[None, :]  # one frame stored flat
    if a.ndim != 2:
        raise EmbeddingError(f"expected a (T, {dim or 'd'}) array, got shape {a.shape}", source)
    if a.shape[0] == 0:
        raise EmbeddingError("empty embedding (T = 0 frames): the clip is shorter than one frame", source)
    if dim is not None and a.shape[1] != dim:
        raise EmbeddingError(f"expected {dim} values per frame, got {a.shape[1]}", source)
    a = a.astype(np.float32, copy=False)
    if not np.all(np.isfinite(a)):
        raise EmbeddingError("embedding has non-finite values", source)
    return a


def pool_embedding(embedding: np.ndarray) -> np.ndarray:
    """Fixed-length summary of a ``(T, d)`` sequence: mean, std, max, slope over T, and log T.

    The slope is the least-squares trend of each dimension over the clip's normalised time
    (-1 to 1; 0 when T = 1): pours change their sound as the container fills.

    Returns
    -------
    pooled : (4 d + 1,) float64
    """
    a = np.asarray(embedding, dtype=np.float64)
    t_len = len(a)
    if t_len > 1:
        t = np.linspace(-1.0, 1.0, t_len)
        slope = (t[:, None] * (a - a.mean(axis=0))).sum(axis=0) / (t**2).sum()
    else:
        slope = np.zeros(a.shape[1])
    return np.concatenate([a.mean(axis=0), a.std(axis=0), a.max(axis=0), slope, [np.log(t_len)]])


# --------------------------------------------------------------------------------------------
# sklearn models on fixed-length vectors


_DEFAULT_GRIDS = {
    "random_forest": (50, 100, 200, 400),
    "extra_trees": (50, 100, 200, 400),
    "logistic": (0.001, 0.003, 0.01, 0.03, 0.1),
}


@dataclass(frozen=True)
class VectorModelConfig:
    """A scikit-learn classifier on one vector per clip, its one hyper-parameter tuned by CV."""

    estimator: Literal["random_forest", "extra_trees", "logistic"] = "random_forest"
    """Random forest, extremely randomised trees, or L2 logistic regression on standardised inputs."""
    input: Literal["audio", "embedding"] = "audio"
    """136-d classical features of the clip, or pooled statistics of its (T, 128) embeddings."""
    targets: Literal["separate", "joint"] = "separate"
    """One model per task, or one 7-class model of the CCM (type, level) pairs."""
    grid: tuple[float, ...] = ()
    """Values tried for the tuned hyper-parameter (trees, or the inverse regularisation C);
    empty: the default grid. The best is chosen by cross-validation by container inside the
    training set (nested within the caller's folds)."""
    inner_folds: int = 3
    """Folds of that inner cross-validation (grouped by container)."""
    features: FeatureConfig = FeatureConfig()
    """Classical feature settings (``input="audio"``)."""
    seed: int = 0
    """Random state of the estimators."""
    n_jobs: int = 2
    """Processes for the forests."""

    def resolved_grid(self) -> tuple[float, ...]:
        return tuple(self.grid) or _DEFAULT_GRIDS[self.estimator]


class PackedForest:
    """A fitted scikit-learn forest's trees as padded arrays, walked for all trees at once.

    ``predict_proba`` equals the forest's own (the mean of its trees' leaf class fractions) but
    costs one numpy step per tree level instead of a Python call per tree: about 1 ms instead of
    tens of ms for one clip and a few hundred trees.

    Parameters
    ----------
    forest : RandomForestClassifier or ExtraTreesClassifier
        Fitted, one output.
    """

    def __init__(self, forest):
        trees = [e.tree_ for e in forest.estimators_]
        n_nodes = max(t.node_count for t in trees)
        n_trees, n_classes = len(trees), len(forest.classes_)
        self.left = np.full((n_trees, n_nodes), -1, dtype=np.int64)
        self.right = np.full((n_trees, n_nodes), -1, dtype=np.int64)
        self.feature = np.zeros((n_trees, n_nodes), dtype=np.int64)
        self.threshold = np.zeros((n_trees, n_nodes))
        self.value = np.zeros((n_trees, n_nodes, n_classes))
        for i, t in enumerate(trees):
            k = t.node_count
            self.left[i, :k], self.right[i, :k] = t.children_left, t.children_right
            self.feature[i, :k] = np.maximum(t.feature, 0)  # leaves hold -2
            self.threshold[i, :k] = t.threshold
            v = t.value[:, 0, :]
            self.value[i, :k] = v / np.maximum(v.sum(axis=1, keepdims=True), 1e-300)
        self.depth = max(t.max_depth for t in trees)
        self.classes_ = forest.classes_

    def tree_probas(self, x: np.ndarray) -> np.ndarray:
        """(m, n_trees, n_classes) each tree's class fractions for each row of ``x`` (m, d)."""
        # the trees compare float32 inputs with float64 thresholds, as scikit-learn does
        x = np.asarray(x, dtype=np.float32).astype(np.float64)
        m, n_trees = len(x), len(self.left)
        trees = np.arange(n_trees)[None, :]
        rows = np.arange(m)[:, None]
        node = np.zeros((m, n_trees), dtype=np.int64)
        for _ in range(self.depth):
            left = self.left[trees, node]
            go_left = x[rows, self.feature[trees, node]] <= self.threshold[trees, node]
            node = np.where(left < 0, node, np.where(go_left, left, self.right[trees, node]))
        return self.value[trees, node]

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """(m, n_classes) mean over trees, columns in ``classes_`` order."""
        return self.tree_probas(x).mean(axis=1)


def _weighted_f1(y_true, y_pred) -> float:
    from sklearn.metrics import f1_score

    return float(f1_score(y_true, y_pred, average="weighted"))


def _config_to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _vector_config_from_dict(d: dict) -> VectorModelConfig:
    d = dict(d)
    d["features"] = FeatureConfig(**d.get("features", {}))
    d["grid"] = tuple(d.get("grid", ()))
    return VectorModelConfig(**d)


class VectorClassifier:
    """Random forest / extra trees / logistic regression on a vector per clip (see module docs).

    Parameters
    ----------
    config : VectorModelConfig
    name : str, optional
        Shown in tables and file names; default ``"{estimator}-{input}"``.
    """

    FILE_SUFFIX = ".skops"

    def __init__(self, config: VectorModelConfig = VectorModelConfig(), *, name: str | None = None):
        self.config = config
        self.name = name or f"{config.estimator.replace('_', '-')}-{config.input}"
        self.input = config.input
        self.models_: dict[str, Any] = {}
        self._packed: dict[int, PackedForest] = {}  # by id of the fitted forest, built on first use
        self.chosen_: dict[str, float] = {}
        self.inner_scores_: dict[str, dict[float, float]] = {}

    # ---- features
    def featurize(self, items: Sequence, *, sources: Sequence[str] | None = None) -> np.ndarray:
        """(n, d) vectors: 136-d classical features of Audio clips, or pooled embeddings."""
        sources = list(sources) if sources is not None else [None] * len(items)
        if self.input == "audio":
            rows = []
            for item, src in zip(items, sources):
                if not isinstance(item, Audio):
                    raise TypeError(f"{src or 'item'}: expected an Audio clip, got {type(item).__name__}")
                rows.append(audio_clip_features(item, config=self.config.features, source=src))
            return np.asarray(rows, dtype=np.float64)
        return np.asarray([pool_embedding(check_embedding(e, source=s)) for e, s in zip(items, sources)])

    # ---- estimators
    def _make(self, value: float):
        cfg = self.config
        if cfg.estimator == "logistic":
            from sklearn.linear_model import LogisticRegression
            from sklearn.pipeline import make_pipeline
            from sklearn.preprocessing import StandardScaler

            return make_pipeline(StandardScaler(), LogisticRegression(C=float(value), max_iter=5000))
        from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier

        cls = RandomForestClassifier if cfg.estimator == "random_forest" else ExtraTreesClassifier
        return cls(n_estimators=int(value), random_state=cfg.seed, n_jobs=cfg.n_jobs)

    def _proba_full(self, model, x: np.ndarray, n_classes: int) -> np.ndarray:
        """(n, n_classes) probabilities, columns for classes absent from training set to 0."""
        if hasattr(model, "estimators_") and not hasattr(model, "steps"):  # a forest
            packed = self._packed.get(id(model))
            if packed is None:
                packed = self._packed[id(model)] = PackedForest(model)
            p = packed.predict_proba(x)
        else:
            p = model.predict_proba(x)
        out = np.zeros((len(x), n_classes))
        out[:, model.classes_.astype(int)] = p
        return out

    def _prefix_probas(self, forest, x: np.ndarray, n_classes: int, sizes) -> dict[int, np.ndarray]:
        """Probabilities of the forests made of the first k trees, for each k in ``sizes``.

        A forest's first k trees are a forest of k trees (same seed, same bootstrap draws), so
        one fit of the largest serves the whole grid.
        """
        cum = np.cumsum(PackedForest(forest).tree_probas(x), axis=1)
        out = {}
        for k in sorted(int(v) for v in sizes):
            p = np.zeros((len(x), n_classes))
            p[:, forest.classes_.astype(int)] = cum[:, k - 1] / k
            out[k] = p
        return out

    def _tune(self, x: np.ndarray, y: np.ndarray, groups: np.ndarray | None, n_classes: int) -> tuple[float, dict]:
        grid = self.config.resolved_grid()
        n_groups = 0 if groups is None else len(np.unique(groups))
        if len(grid) == 1 or n_groups < 2:
            return grid[0], {}
        from sklearn.model_selection import GroupKFold

        k = min(self.config.inner_folds, n_groups)
        scores = {v: [] for v in grid}
        forest = self.config.estimator != "logistic"
        for tr, va in GroupKFold(n_splits=k).split(x, y, groups):
            if forest:  # fit the largest forest once, score its prefixes
                m = self._make(max(grid)).fit(x[tr], y[tr])
                probas = self._prefix_probas(m, x[va], n_classes, grid)
                for v in grid:
                    scores[v].append(_weighted_f1(y[va], probas[int(v)].argmax(1)))
            else:
                for v in grid:
                    m = self._make(v).fit(x[tr], y[tr])
                    scores[v].append(_weighted_f1(y[va], self._proba_full(m, x[va], n_classes).argmax(1)))
        mean = {v: float(np.mean(s)) for v, s in scores.items()}
        best = max(grid, key=lambda v: (round(mean[v], 12), -grid.index(v)))  # ties: the first
        return best, mean

    def fit_features(self, features: np.ndarray, filling_type: np.ndarray, filling_level: np.ndarray,
                     groups: np.ndarray | None = None, *, scenario: np.ndarray | None = None) -> "VectorClassifier":
        """Fit on ``(n, d)`` features; ``groups`` (container ids) drive the inner tuning CV.

        ``scenario`` is accepted for a common interface and not used.
        """
        x = np.asarray(features, dtype=np.float64)
        ft, fl = np.asarray(filling_type, int), np.asarray(filling_level, int)
        if self.config.targets == "joint":
            tasks = {"joint": (joint_labels(ft, fl), len(JOINT_CLASSES))}
        else:
            tasks = {"type": (ft, len(TYPE_NAMES)), "level": (fl, len(LEVEL_NAMES))}
        self.models_, self.chosen_, self.inner_scores_, self._packed = {}, {}, {}, {}
        for task, (y, n_classes) in tasks.items():
            best, scores = self._tune(x, y, None if groups is None else np.asarray(groups), n_classes)
            self.chosen_[task], self.inner_scores_[task] = best, scores
            self.models_[task] = self._make(best).fit(x, y)
        return self

    def predict_features(self, features: np.ndarray) -> FillingPrediction:
        if not self.models_:
            raise RuntimeError(f"{self.name}: not fitted")
        x = np.asarray(features, dtype=np.float64)
        if "joint" in self.models_:
            return joint_to_type_level(self._proba_full(self.models_["joint"], x, len(JOINT_CLASSES)))
        return FillingPrediction(self._proba_full(self.models_["type"], x, len(TYPE_NAMES)),
                                 self._proba_full(self.models_["level"], x, len(LEVEL_NAMES)))

    def fit(self, items: Sequence, filling_type, filling_level, groups=None, *, sources=None,
            scenario=None) -> "VectorClassifier":
        return self.fit_features(self.featurize(items, sources=sources), filling_type, filling_level, groups)

    def predict(self, items: Sequence, *, sources=None) -> FillingPrediction:
        return self.predict_features(self.featurize(items, sources=sources))

    # ---- files
    def save(self, path: str | Path) -> Path:
        """Write one skops file (config, label maps, chosen hyper-parameters, estimators)."""
        import sklearn

        if not self.models_:
            raise RuntimeError(f"{self.name}: not fitted")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_skops(path, {
            "format": FORMAT, "format_version": FORMAT_VERSION, "kind": "vector", "name": self.name,
            "sklearn_version": sklearn.__version__, "config": _config_to_dict(self.config),
            "labels": label_maps(), "chosen": self.chosen_, "models": self.models_,
        })

    @classmethod
    def load(cls, path: str | Path) -> "VectorClassifier":
        """Read a file written by :meth:`save`.

        Raises
        ------
        ModelFileError
            If it is missing, not a skops file, names a type fillmass files never hold, or is
            of another format version or scikit-learn version.
        """
        import sklearn

        path = Path(path)
        if not path.is_file():
            raise ModelFileError(path, "model file not found")
        payload = read_skops(path, kind="vector")
        if payload.get("sklearn_version") != sklearn.__version__:
            raise ModelFileError(path, f"written by scikit-learn {payload.get('sklearn_version')}, "
                                       f"this is {sklearn.__version__}: retrain the model")
        try:
            m = cls(_vector_config_from_dict(payload["config"]), name=payload["name"])
            m.models_, m.chosen_ = dict(payload["models"]), dict(payload["chosen"])
        except (KeyError, TypeError, ValueError) as e:
            raise ModelFileError(path, f"inconsistent model file ({type(e).__name__}: {e})") from e
        return m
