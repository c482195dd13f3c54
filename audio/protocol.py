"""The seed's evaluation protocol: 3-fold cross-validation by container, weighted F1, confusions.

Folds hold out one cup, one glass and one box of the CCM training containers each: validation
containers {3, 6, 9}, {2, 5, 8}, {1, 4, 7}. Scores are the official weighted F1 (scikit-learn
``f1_score(average="weighted")``) per fold and their mean. Every model is refitted from scratch
on each fold's six training containers; nothing is tuned on a validation fold (a model's own
hyper-parameter search, if any, runs inside its training containers).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np

from .classifiers import LEVEL_NAMES, TYPE_NAMES, FillingClassifier, FillingPrediction, take

__all__ = [
    "CCM_FOLDS",
    "CVResult",
    "weighted_f1",
    "fold_masks",
    "cross_validate",
    "score_predictions",
    "save_confusion_matrix",
    "format_cv_table",
]

CCM_FOLDS: tuple[tuple[int, ...], ...] = ((3, 6, 9), (2, 5, 8), (1, 4, 7))
"""Validation containers of the seed's three folds."""


def weighted_f1(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """The official score of the type and level tasks: support-weighted mean of per-class F1."""
    from sklearn.metrics import f1_score

    return float(f1_score(np.asarray(y_true), np.asarray(y_pred), average="weighted"))


def fold_masks(container_ids: np.ndarray, folds: Sequence[Sequence[int]] = CCM_FOLDS) -> list[np.ndarray]:
    """(n,) boolean validation mask of each fold.

    Raises
    ------
    ValueError
        If a fold's containers are absent from ``container_ids`` (nothing to validate on) or a
        fold would train on nothing.
    """
    cid = np.asarray(container_ids)
    masks = []
    for k, fold in enumerate(folds):
        m = np.isin(cid, list(fold))
        if not m.any():
            raise ValueError(f"fold {k + 1} (containers {tuple(fold)}): no clip of these containers")
        if m.all():
            raise ValueError(f"fold {k + 1} (containers {tuple(fold)}): no training clip left")
        masks.append(m)
    return masks


@dataclass(frozen=True)
class CVResult:
    """Out-of-fold predictions of one model (or ensemble) and their scores.

    Parameters
    ----------
    name : str
    prediction : FillingPrediction
        (n, ...) out-of-fold probabilities: clip i predicted by the model of the fold holding it out.
    fold : (n,) int
        The fold of each clip (index into the folds), -1 for clips in no validation fold.
    type_f1, level_f1 : tuple of float
        Weighted F1 per fold.
    seconds : float
        Featurising and fitting all folds (members' sum for an ensemble).
    chosen : list of dict
        Per fold, the hyper-parameters the model chose inside its training containers (if any).
    """

    name: str
    prediction: FillingPrediction
    fold: np.ndarray
    type_f1: tuple[float, ...]
    level_f1: tuple[float, ...]
    seconds: float = 0.0
    chosen: tuple[dict, ...] = ()

    @property
    def type_mean(self) -> float:
        return float(np.mean(self.type_f1))

    @property
    def level_mean(self) -> float:
        return float(np.mean(self.level_f1))


def score_predictions(
    name: str,
    prediction: FillingPrediction,
    filling_type: np.ndarray,
    filling_level: np.ndarray,
    container_ids: np.ndarray,
    *,
    folds: Sequence[Sequence[int]] = CCM_FOLDS,
    seconds: float = 0.0,
    chosen: tuple[dict, ...] = (),
) -> CVResult:
    """Weighted F1 per fold of out-of-fold probabilities (e.g. an ensemble of CV results)."""
    masks = fold_masks(container_ids, folds)
    ft, fl = np.asarray(filling_type), np.asarray(filling_level)
    fold = np.full(len(ft), -1)
    for k, m in enumerate(masks):
        fold[m] = k
    t_pred, l_pred = prediction.filling_type, prediction.filling_level
    return CVResult(
        name=name, prediction=prediction, fold=fold,
        type_f1=tuple(weighted_f1(ft[m], t_pred[m]) for m in masks),
        level_f1=tuple(weighted_f1(fl[m], l_pred[m]) for m in masks),
        seconds=seconds, chosen=chosen,
    )


def cross_validate(
    make_model: Callable[[], FillingClassifier],
    features: Any,
    filling_type: np.ndarray,
    filling_level: np.ndarray,
    container_ids: np.ndarray,
    *,
    folds: Sequence[Sequence[int]] = CCM_FOLDS,
    name: str | None = None,
    featurize_seconds: float = 0.0,
    progress: bool = False,
    scenario: np.ndarray | None = None,
) -> CVResult:
    """Refit a fresh model on each fold's training containers and predict its held-out ones.

    Parameters
    ----------
    make_model : callable
        Returns an unfitted classifier (same config, same seeds, every fold).
    features : array or list
        ``model.featurize(items)`` of all n clips, computed once.
    filling_type, filling_level, container_ids : (n,) int
    featurize_seconds : float
        Added to the reported time.
    scenario : (n,) int, optional
        CCM scenario of each clip (-1 unknown), passed to the models' training (an auxiliary
        target of the GRU); never to prediction.
    progress : bool
        A tqdm bar over folds (stderr).

    Returns
    -------
    CVResult
    """
    ft, fl = np.asarray(filling_type, int), np.asarray(filling_level, int)
    cid = np.asarray(container_ids)
    masks = fold_masks(cid, folds)
    n = len(ft)
    type_p, level_p = np.full((n, len(TYPE_NAMES)), np.nan), np.full((n, len(LEVEL_NAMES)), np.nan)
    t0 = time.perf_counter()
    chosen = []
    model_name = name
    iterator = list(enumerate(masks))
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"CV {name or ''}".strip(), unit="fold", leave=False)
    for _, val in iterator:
        tr = np.nonzero(~val)[0]
        va = np.nonzero(val)[0]
        model = make_model()
        model_name = model_name or model.name
        model.fit_features(take(features, tr), ft[tr], fl[tr], cid[tr],
                           scenario=None if scenario is None else np.asarray(scenario)[tr])
        pred = model.predict_features(take(features, va))
        type_p[va], level_p[va] = pred.type_proba, pred.level_proba
        chosen.append(dict(getattr(model, "chosen_", {}) or {}))
    # clips in no validation fold keep NaN rows: give them uniform rows so argmax is defined
    outside = np.isnan(type_p[:, 0])
    type_p[outside], level_p[outside] = 1.0 / len(TYPE_NAMES), 1.0 / len(LEVEL_NAMES)
    return score_predictions(model_name, FillingPrediction(type_p, level_p), ft, fl, cid, folds=folds,
                             seconds=featurize_seconds + time.perf_counter() - t0, chosen=tuple(chosen))


def save_confusion_matrix(
    y_true: np.ndarray,
    y_pred: np.ndarray,
    labels: Sequence[str],
    path: str | Path,
    *,
    title: str = "",
    normalize: Literal["true", "none"] = "none",
) -> Path:
    """Write a confusion-matrix PNG (rows: truth, columns: prediction, counts in the cells)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.metrics import confusion_matrix

    cm = confusion_matrix(np.asarray(y_true), np.asarray(y_pred), labels=list(range(len(labels))))
    shown = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1) if normalize == "true" else cm
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(1.2 + 0.9 * len(labels), 1.0 + 0.8 * len(labels)), dpi=100)
    ax.imshow(shown, cmap="Blues", vmin=0)
    ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    vmax = shown.max() if shown.size else 1
    for i in range(cm.shape[0]):
        for j in range(cm.shape[1]):
            ax.text(j, i, str(cm[i, j]), ha="center", va="center",
                    color="white" if shown[i, j] > 0.6 * vmax else "black")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def format_cv_table(results: Sequence[CVResult], *, markdown: bool = True) -> str:
    """One row per model: weighted F1 per fold and mean, type then level, and the time."""
    if not results:
        return ""
    n_folds = len(results[0].type_f1)
    head = (["model"] + [f"type f{k + 1}" for k in range(n_folds)] + ["type mean"]
            + [f"level f{k + 1}" for k in range(n_folds)] + ["level mean", "time s"])
    rows = []
    for r in results:
        rows.append([r.name] + [f"{v:.3f}" for v in r.type_f1] + [f"**{r.type_mean:.3f}**" if markdown else f"{r.type_mean:.3f}"]
                    + [f"{v:.3f}" for v in r.level_f1] + [f"**{r.level_mean:.3f}**" if markdown else f"{r.level_mean:.3f}"]
                    + [f"{r.seconds:.1f}"])
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in rows]
        return "\n".join(lines)
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    fmt = lambda row: "  ".join(x.ljust(w) for x, w in zip(row, widths))  # noqa: E731
    return "\n".join([fmt(head)] + [fmt(r) for r in rows])
