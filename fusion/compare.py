"""Every capacity estimator on every recording (``fillmass fit``), and how each scores against
the annotation (``fillmass compare``): tables, CSVs and plots.

Per recording (:func:`fit_recording`) the observation is built once
(:func:`fusion.pipeline.capacity_observation`: frames, masks, container points, table plane) and
every estimator asked runs on it (:func:`recon.capacity.estimate_capacity`); an estimator that
cannot estimate keeps its status and reason and gives -1, and a recording that cannot be read is
reported and skipped, its row -1, nothing of another recording used in its place.

The comparison (:func:`compare_estimates`) scores each estimator with the CORSMAL capacity score
(:func:`fusion.scores.score_type1`: mean of ``exp(-|est - gt| / gt)``, a failure scores 0),
overall and per container kind. The kind only groups the rows of the tables; it is read from
the annotation side (:func:`container_kinds`), never given to an estimator.

Units: SI inside (m^3, m, s); the CSVs and tables are in mL and mm, as the CORSMAL files.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .atomic import write_atomic
from .scores import score_type1

__all__ = [
    "CCM_KINDS",
    "RecordingFit",
    "FitReport",
    "EstimatorScore",
    "Comparison",
    "estimate_summary",
    "fit_recording",
    "fit_root",
    "fit_rows",
    "fit_columns",
    "write_fit_csv",
    "container_kinds",
    "compare_estimates",
    "format_comparison_table",
    "format_comparison_markdown",
    "write_comparison",
    "plot_scores",
    "plot_estimates",
    "write_results_comparison",
]

CCM_KINDS: dict[int, str] = {1: "cup", 2: "cup", 3: "cup", 4: "glass", 5: "stemmed", 6: "stemmed",
                             7: "box", 8: "box", 9: "box"}
"""Kind of the real CCM training containers 1..9 (red cup, small white cup, small transparent
cup; green glass; wine glass, champagne flute; cereal, biscuit and tea boxes)."""

_SUBMISSION_DIMENSIONS = (("Width at the top", "width_top"), ("Width at the bottom", "width_bottom"),
                          ("Height", "height"))


@dataclass
class RecordingFit:
    """Every estimator's result on one recording.

    Attributes
    ----------
    id : str
    estimates : dict[str, dict]
        Per estimator, in the order asked: ``capacity`` (m^3), ``width_top``, ``width_bottom``,
        ``height`` (m), ``uncertainty`` (m^3), ``status`` ("ok" | "failed"), ``reason``,
        ``seconds`` (the estimator's own time), as :func:`estimate_summary` (and the pipeline's
        ``RecordingResult.capacity``) hold them.
    error : str or None
        Why the recording was skipped (then ``estimates`` is empty).
    notes : list[str]
        Views or frames the observation could not use, and why.
    seconds : float
        Wall time of the recording: reading, masks, points and every estimator.
    """

    id: str
    estimates: dict[str, dict] = field(default_factory=dict)
    error: str | None = None
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class FitReport:
    """What :func:`fit_root` did: every recording's fit (bad ones with ``error``), in id order."""

    root: Path
    estimators: tuple[str, ...]
    fits: list[RecordingFit]
    seconds: float

    @property
    def bad(self) -> dict[str, str]:
        return {f.id: f.error for f in self.fits if f.error is not None}


def estimate_summary(est) -> dict:
    """A ``recon.capacity.CapacityEstimate`` as a JSON-able dict (SI units)."""
    return {"estimator": est.estimator, "capacity": float(est.capacity), "width_top": float(est.width_top),
            "width_bottom": float(est.width_bottom), "height": float(est.height),
            "uncertainty": float(est.uncertainty), "status": est.status, "reason": est.reason,
            "seconds": float(est.seconds)}


def _failed_estimates(estimators: Sequence[str], reason: str) -> dict[str, dict]:
    return {n: {"estimator": n, "capacity": -1.0, "width_top": -1.0, "width_bottom": -1.0, "height": -1.0,
                "uncertainty": float("nan"), "status": "failed", "reason": reason, "seconds": float("nan")}
            for n in estimators}


def fit_recording(root: str | Path, rid: str, *, estimators: Sequence[str], masks: str = "depth",
                  mask_dir: Path | None = None, frames: Sequence[int] = (0,),
                  box_capacity: Literal["outer", "cavity"] = "outer") -> RecordingFit:
    """Run ``estimators`` on one recording, opened afresh (never raises for bad input).

    Parameters
    ----------
    root : Path
        CCM root.
    rid : str
        Recording id.
    estimators : sequence of str
        Names of ``recon.capacity.ESTIMATORS``.
    masks : {"depth", "given", "maskrcnn"}
    mask_dir : Path, optional
        For ``masks="given"``: ``<mask_dir>/<id>/masks/<view>_rgb_visible_NNNN.png``.
    frames : sequence of int
        Frames fitted (each alone, the median kept by the estimators).
    box_capacity : {"outer", "cavity"}
        A box's capacity: the CCM annotation's outer volume or the cavity (the synthetic truth).

    Returns
    -------
    RecordingFit
        ``error`` set when the recording could not be read (``estimates`` then empty); when no
        frame gave a container mask, every estimator is "failed" with that reason.
    """
    from recon.capacity import estimate_capacity

    from .ccm import RecordingError, open_recording
    from .pipeline import capacity_observation

    t0 = time.perf_counter()
    try:
        rec = open_recording(root, rid)
        obs, notes = capacity_observation(rec, frames=tuple(frames), masks=masks, mask_dir=mask_dir)
    except RecordingError as e:
        return RecordingFit(rid, error=str(e), seconds=time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001 - the masks or points broke, not the recording: every estimator says why
        return RecordingFit(rid, _failed_estimates(estimators, f"observation failed: {type(e).__name__}: {e}"),
                            seconds=time.perf_counter() - t0)
    if not obs.frames:
        # not a bad recording: the masks found nothing; each estimator says so
        reason = "no frame with a container mask" + (f" ({'; '.join(notes)})" if notes else "")
        return RecordingFit(rid, _failed_estimates(estimators, reason), notes=notes, seconds=time.perf_counter() - t0)
    out: dict[str, dict] = {}
    for name in estimators:  # one at a time: an estimator that raises fails alone
        try:
            out[name] = estimate_summary(estimate_capacity(obs, estimators=(name,), box_capacity=box_capacity)[name])
        except Exception as e:  # noqa: BLE001
            out.update(_failed_estimates((name,), f"estimator raised {type(e).__name__}: {e}"))
    return RecordingFit(rid, out, notes=notes, seconds=time.perf_counter() - t0)


def fit_root(root: str | Path, *, estimators: Sequence[str], ids: Sequence[str] | None = None,
             masks: str = "depth", mask_dir: Path | None = None, frames: Sequence[int] = (0,),
             box_capacity: Literal["outer", "cavity"] = "outer", progress: bool = True,
             log: Callable[[str], None] | None = None) -> FitReport:
    """:func:`fit_recording` on every recording of a root (or those of ``ids``).

    Raises
    ------
    fusion.ccm.RecordingError
        ``root`` is not a CCM root (naming it), or an id of ``ids`` is not in it.
    ValueError
        An unknown estimator, a bad frame index, ``masks="given"`` without a readable ``mask_dir``.
    """
    from tqdm import tqdm

    from recon.capacity import ESTIMATORS

    from .ccm import RecordingError, list_recordings

    # tqdm.write keeps the progress bar intact below the message
    log = log or (lambda s: tqdm.write(s, file=sys.stderr))
    t0 = time.perf_counter()
    root = Path(root)
    unknown = [e for e in estimators if e not in ESTIMATORS]
    if unknown or not estimators:
        raise ValueError(f"unknown estimator(s) {unknown}; choose from {', '.join(ESTIMATORS)}")
    if not frames or any(k < 0 for k in frames):
        raise ValueError(f"frames must be indices >= 0, got {tuple(frames)}")
    if masks == "given":
        if mask_dir is None:
            raise ValueError("--masks given needs --masks-dir DIR")
        if not Path(mask_dir).is_dir():
            raise ValueError(f"{mask_dir}: masks folder not found")
    listing = list_recordings(root)
    found = {r.id: r for r in listing.recordings}
    errors = {e.recording: e for e in listing.errors}
    if ids:
        wanted = []
        for i in ids:
            rid = f"{int(i):06d}" if str(i).isdigit() and listing.layout == "ccm2021" else str(i)
            if rid not in found and rid not in errors:
                raise RecordingError(rid, root, "no such recording")
            wanted.append(rid)
        wanted = list(dict.fromkeys(wanted))  # an id given twice is fitted once
    else:
        wanted = sorted([*found, *errors], key=_id_order)
    fits: list[RecordingFit] = []
    bar = tqdm(total=len(wanted), desc="fit", unit="rec", file=sys.stderr, disable=not progress, dynamic_ncols=True)
    try:
        for rid in wanted:
            if rid in errors:
                fit = RecordingFit(rid, error=str(errors[rid]))
            else:
                fit = fit_recording(root, rid, estimators=estimators, masks=masks, mask_dir=mask_dir,
                                    frames=frames, box_capacity=box_capacity)
            if fit.error is not None:
                log(f"skipped: {fit.error}" if fit.error.startswith(f"recording {rid}")
                    else f"skipped: recording {rid}: {fit.error}")
            fits.append(fit)
            bar.update(1)
    finally:
        bar.close()
    return FitReport(root, tuple(estimators), fits, time.perf_counter() - t0)


def _id_order(rid: str):
    return (0, int(rid), "") if rid.isdigit() else (1, 0, rid)


# --------------------------------------------------------------------------------------------
# The predictions CSV


def fit_columns(estimators: Sequence[str]) -> list[str]:
    """Columns of the ``fillmass fit`` CSV: the CORSMAL submission's capacity and dimension
    columns (filled by the first estimator that succeeded, named in ``Capacity estimator``),
    then per estimator its capacity (mL), status and reason."""
    cols = ["Configuration ID", "Container capacity", "Width at the top", "Width at the bottom", "Height",
            "Capacity estimator"]
    for n in estimators:
        cols += [f"{n} capacity", f"{n} status", f"{n} reason"]
    return cols


def _ml(v: float) -> float:
    return v * 1e6 if v > 0 else -1.0


def _mm(v: float) -> float:
    return v * 1e3 if v > 0 else -1.0


def fit_rows(fits: Sequence[RecordingFit], estimators: Sequence[str]) -> list[dict[str, object]]:
    """One row per recording (see :func:`fit_columns`); -1 where not estimated."""
    rows = []
    for f in fits:
        row: dict[str, object] = {c: -1 for c in fit_columns(estimators)}
        row["Configuration ID"] = int(f.id) if f.id.isdigit() else f.id
        row["Capacity estimator"] = ""
        chosen = next((n for n in estimators if (e := f.estimates.get(n)) and e["status"] == "ok"
                       and e["capacity"] > 0), None)
        if chosen is not None:
            e = f.estimates[chosen]
            row["Container capacity"] = _ml(e["capacity"])
            for col, key in _SUBMISSION_DIMENSIONS:
                row[col] = _mm(e[key])
            row["Capacity estimator"] = chosen
        for n in estimators:
            e = f.estimates.get(n)
            if f.error is not None:
                row[f"{n} status"], row[f"{n} reason"] = "skipped", f.error
            elif e is None:
                row[f"{n} status"], row[f"{n} reason"] = "failed", "not run"
            else:
                ok = e["status"] == "ok" and e["capacity"] > 0
                row[f"{n} capacity"] = _ml(e["capacity"]) if ok else -1
                row[f"{n} status"], row[f"{n} reason"] = e["status"], e["reason"]
        rows.append(row)
    return rows


def _cell(v: object) -> str:
    if isinstance(v, float):
        return "-1" if v == -1 or not math.isfinite(v) else f"{v:.3f}"
    return str(v)


def write_fit_csv(path: str | Path, fits: Sequence[RecordingFit], estimators: Sequence[str]) -> Path:
    """Write the ``fillmass fit`` CSV atomically."""
    cols = fit_columns(estimators)
    rows = fit_rows(fits, estimators)

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow([_cell(r[c]) for c in cols])

    return write_atomic(path, write)


# --------------------------------------------------------------------------------------------
# Kinds and scores


def container_kinds(annotation: Mapping[str, Mapping[str, float | int]], *, gt_dir: Path | None = None
                    ) -> dict[str, str]:
    """The container kind of each annotated recording, for grouping the scores only.

    In order: the synthetic ground truth ``gt_dir/<id>/scene.json`` (``container.kind``: cup,
    glass, stemmed, box) when there is one; the CCM container id 1..9 (:data:`CCM_KINDS`); a
    ``depth`` given (the annotation gives it for boxes only): box; else "unknown".

    Parameters
    ----------
    annotation : dict
        :func:`fusion.ccm.read_annotations` output (keys: ids without padding).
    gt_dir : Path, optional
        A synthetic set's ``_gt`` folder.

    Returns
    -------
    dict[str, str]
        By annotation key.
    """
    kinds: dict[str, str] = {}
    for key, row in annotation.items():
        kind = None
        if gt_dir is not None:
            scene = Path(gt_dir) / f"{int(key):06d}" / "scene.json"
            if scene.is_file():
                try:
                    kind = json.loads(scene.read_text())["container"]["kind"]
                except (OSError, ValueError, KeyError, TypeError):
                    kind = None  # an unreadable scene only loses the grouping
        if kind is None:
            cid = row.get("container id", -1)
            if isinstance(cid, (int, float)) and float(cid).is_integer() and int(cid) in CCM_KINDS:
                kind = CCM_KINDS[int(cid)]
            elif float(row.get("depth", -1)) > 0:
                kind = "box"
            else:
                kind = "unknown"
        kinds[key] = str(kind)
    return kinds


@dataclass(frozen=True)
class EstimatorScore:
    """One estimator on one group of recordings.

    Attributes
    ----------
    estimator, group : str
        ``group`` is "all" or a container kind.
    n : int
        Annotated recordings in the group.
    score : float
        CORSMAL capacity score, mean of ``exp(-|est - gt| / gt)``, a failure scoring 0.
    median_abs_rel_error, median_rel_error : float
        Of ``(est - gt) / gt`` over the estimates that succeeded (nan if none).
    failures : int
    seconds : float
        Mean seconds per recording of the estimator itself (nan when unknown).
    """

    estimator: str
    group: str
    n: int
    score: float
    median_abs_rel_error: float
    median_rel_error: float
    failures: int
    seconds: float


@dataclass
class Comparison:
    """Scores per estimator and group, and the points of the estimate-vs-truth plot.

    Attributes
    ----------
    estimators : tuple[str, ...]
    groups : tuple[str, ...]
        "all", then the kinds in alphabetical order.
    scores : dict[(estimator, group), EstimatorScore]
    points : dict[str, list[(id, kind, truth_ml, estimate_ml)]]
        Per estimator; ``estimate_ml`` -1 where it failed.
    notes : list[str]
    """

    estimators: tuple[str, ...]
    groups: tuple[str, ...]
    scores: dict[tuple[str, str], EstimatorScore]
    points: dict[str, list[tuple[str, str, float, float]]]
    notes: list[str] = field(default_factory=list)


def compare_estimates(estimates: Mapping[str, Mapping[str, Mapping]], annotation: Mapping[str, Mapping],
                      kinds: Mapping[str, str] | None = None, *, estimators: Sequence[str] | None = None) -> Comparison:
    """Score every estimator against the annotated capacity.

    Parameters
    ----------
    estimates : dict id -> dict estimator -> summary
        Summaries as :func:`estimate_summary` (``capacity`` in m^3, ``status``, ``seconds``);
        ids may be zero-padded. An annotated recording without estimates (skipped) counts as a
        failure of every estimator.
    annotation : dict
        :func:`fusion.ccm.read_annotations` output (``container capacity`` in mL; a recording
        annotated -1 is left out and noted).
    kinds : dict, optional
        Annotation key -> kind (:func:`container_kinds`); default: every one "unknown".
    estimators : sequence of str, optional
        Default: those found in ``estimates``, in order of first appearance.

    Returns
    -------
    Comparison
    """
    by_key = {str(int(k)) if str(k).isdigit() else str(k): v for k, v in estimates.items()}
    if estimators is None:
        seen: dict[str, None] = {}
        for per in by_key.values():
            seen.update(dict.fromkeys(per))
        estimators = tuple(seen)
    kinds = dict(kinds or {})
    notes: list[str] = []
    keys = sorted(annotation, key=_id_order)
    unknown_gt = [k for k in keys if not float(annotation[k].get("container capacity", -1)) > 0]
    if unknown_gt:
        notes.append(f"{len(unknown_gt)} recording(s) without an annotated capacity left out")
    keys = [k for k in keys if k not in unknown_gt]
    missing = [k for k in keys if k not in by_key]
    if missing:
        notes.append(f"{len(missing)} annotated recording(s) not estimated (skipped or absent), scored as failures: "
                     + ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else ""))
    extra = [k for k in by_key if k not in annotation]
    if extra:
        notes.append(f"{len(extra)} recording(s) not in the annotation: not scored")
    groups = ("all", *sorted({kinds.get(k, "unknown") for k in keys}))
    truth = {k: float(annotation[k]["container capacity"]) for k in keys}
    scores: dict[tuple[str, str], EstimatorScore] = {}
    points: dict[str, list[tuple[str, str, float, float]]] = {}
    for name in estimators:
        est_ml, secs = {}, {}
        for k in keys:
            e = by_key.get(k, {}).get(name)
            ok = e is not None and e.get("status") == "ok" and float(e.get("capacity", -1)) > 0
            est_ml[k] = float(e["capacity"]) * 1e6 if ok else -1.0
            s = float(e.get("seconds", float("nan"))) if e is not None else float("nan")
            secs[k] = s if k in by_key else float("nan")
        points[name] = [(k, kinds.get(k, "unknown"), truth[k], est_ml[k]) for k in keys]
        for g in groups:
            sel = [k for k in keys if g == "all" or kinds.get(k, "unknown") == g]
            gt = np.array([truth[k] for k in sel])
            est = np.array([est_ml[k] for k in sel])
            ok = est > -1
            rel = (est[ok] - gt[ok]) / gt[ok]
            sec = np.array([secs[k] for k in sel])
            sec = sec[np.isfinite(sec)]
            scores[(name, g)] = EstimatorScore(
                name, g, len(sel), score_type1(gt, est) if len(sel) else float("nan"),
                float(np.median(np.abs(rel))) if len(rel) else float("nan"),
                float(np.median(rel)) if len(rel) else float("nan"),
                int((~ok).sum()), float(np.mean(sec)) if len(sec) else float("nan"))
    return Comparison(tuple(estimators), groups, scores, points, notes)


# --------------------------------------------------------------------------------------------
# Reports


def _f(v: float, fmt: str = ".3f") -> str:
    return "-" if not math.isfinite(v) else format(v, fmt)


def format_comparison_table(comp: Comparison) -> str:
    """The main table, markdown: one row per estimator (score overall and per kind, median
    relative errors, failures, seconds), the best score in bold."""
    if not comp.estimators:
        return "(no estimator)"
    kinds = [g for g in comp.groups if g != "all"]
    first = comp.estimators[0]
    head = (["estimator", f"score (n={comp.scores[(first, 'all')].n})"]
            + [f"{k} (n={comp.scores[(first, k)].n})" for k in kinds]
            + ["median abs. rel. err.", "median rel. err.", "failures", "s / recording"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    best = max(comp.scores[(n, "all")].score for n in comp.estimators)
    for name in comp.estimators:
        a = comp.scores[(name, "all")]
        score = _f(a.score)
        if a.score == best and best > 0 and len(comp.estimators) > 1:
            score = f"**{score}**"
        cells = [name, score] + [_f(comp.scores[(name, k)].score) for k in kinds]
        cells += [_f(a.median_abs_rel_error), _f(a.median_rel_error, "+.3f"), f"{a.failures} of {a.n}",
                  _f(a.seconds, ".2f")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


_SCORE_NOTE = ("CORSMAL capacity score: mean of exp(-|est - gt| / gt) over the annotated recordings, a failure "
               "(-1) scoring 0; relative errors (est - gt) / gt over the estimates that succeeded; seconds: the "
               "estimator's own time per recording (masks and points not included).")


def format_comparison_markdown(comp: Comparison, *, title: str | None = None, about: Sequence[str] = ()) -> str:
    """The comparison as a markdown document: :func:`format_comparison_table`, then one row per
    estimator and kind, then the notes."""
    kinds = [g for g in comp.groups if g != "all"]
    lines = [f"# {title}" if title else "# Capacity estimators compared", ""]
    lines += [*about, ""] if about else []
    lines += [_SCORE_NOTE, "", format_comparison_table(comp)]
    if kinds and comp.estimators:
        lines += ["", "Per kind:", "", "| estimator | kind | n | score | median abs. rel. err. | median rel. err. | "
                  "failures | s / recording |", "|---|---|---|---|---|---|---|---|"]
        for name in comp.estimators:
            for k in kinds:
                s = comp.scores[(name, k)]
                lines.append(f"| {name} | {k} | {s.n} | {_f(s.score)} | {_f(s.median_abs_rel_error)} | "
                             f"{_f(s.median_rel_error, '+.3f')} | {s.failures} | {_f(s.seconds, '.2f')} |")
    if comp.notes:
        lines += [""] + [f"Note: {n}" for n in comp.notes]
    return "\n".join(lines) + "\n"


def _comparison_csv(path: Path, comp: Comparison) -> Path:
    cols = ["estimator", "group", "n", "score", "median_abs_rel_error", "median_rel_error", "failures",
            "seconds_per_recording"]

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(cols)
            for name in comp.estimators:
                for g in comp.groups:
                    s = comp.scores[(name, g)]
                    w.writerow([name, g, s.n, _f(s.score, ".6f"), _f(s.median_abs_rel_error, ".6f"),
                                _f(s.median_rel_error, ".6f"), s.failures, _f(s.seconds, ".4f")])

    return write_atomic(path, write)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only: never a display
    import matplotlib.pyplot as plt

    return plt


def plot_scores(path: str | Path, comp: Comparison, *, title: str = "") -> Path:
    """Bar chart of each estimator's overall score (PNG, atomically)."""
    plt = _pyplot()
    names = list(comp.estimators)
    vals = [comp.scores[(n, "all")].score for n in names]
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(names) + 2), 4.0), dpi=100)
    try:
        bars = ax.bar(range(len(names)), vals, color="#4c72b0")
        for b, v in zip(bars, vals):
            ax.text(b.get_x() + b.get_width() / 2, v + 0.01, _f(v), ha="center", va="bottom", fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
        ax.set_ylim(0, 1.08)
        ax.set_ylabel("CORSMAL capacity score")
        n = comp.scores[(names[0], "all")].n if names else 0
        ax.set_title(title or f"capacity score per estimator ({n} recordings)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


_MARKERS = {"box": "s", "cup": "o", "glass": "^", "stemmed": "v", "unknown": "x"}
_COLOURS = {"box": "#dd8452", "cup": "#4c72b0", "glass": "#55a868", "stemmed": "#8172b3", "unknown": "#937860"}


def plot_estimates(path: str | Path, comp: Comparison, *, title: str = "") -> Path:
    """Estimate against truth (mL, log axes), one panel per estimator, one marker per kind, the
    identity line; failures drawn at the bottom edge, hollow and red (PNG, atomically)."""
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    names = list(comp.estimators)
    ncol = min(4, max(1, len(names)))
    nrow = math.ceil(len(names) / ncol) if names else 1
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 3.1 * nrow + 0.5), dpi=100, squeeze=False)
    try:
        allv = [v for n in names for (_, _, g, e) in comp.points[n] for v in (g, e) if v > 0]
        lo, hi = (min(allv) / 1.5, max(allv) * 1.5) if allv else (1.0, 1e4)
        kinds = sorted({k for n in names for (_, k, _, _) in comp.points[n]})
        subs = (1.0, 2.0, 5.0) if math.log10(hi / lo) < 2.5 else (1.0,)  # labels that do not collide
        for i, ax in enumerate(axes.flat):
            if i >= len(names):
                ax.axis("off")
                continue
            n = names[i]
            ax.plot([lo, hi], [lo, hi], color="0.5", lw=1, zorder=1)
            for k in kinds:
                pts = [(g, e) for (_, kk, g, e) in comp.points[n] if kk == k]
                ok = [(g, e) for g, e in pts if e > 0]
                bad = [g for g, e in pts if e <= 0]
                m, c = _MARKERS.get(k, "D"), _COLOURS.get(k, "0.3")
                if ok:
                    ax.scatter(*zip(*ok), marker=m, s=22, color=c, zorder=2)
                if bad:
                    ax.scatter(bad, [lo * 1.08] * len(bad), marker=m, s=26, facecolors="none", edgecolors="red",
                               zorder=3)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
            for axis in (ax.xaxis, ax.yaxis):
                axis.set_major_locator(LogLocator(base=10, subs=subs, numticks=12))
                axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                axis.set_minor_formatter(NullFormatter())  # matplotlib's minor labels overlap here
            ax.set_title(f"{n} ({_f(comp.scores[(n, 'all')].score)})", fontsize=9)
            ax.tick_params(labelsize=7)
            if i % ncol == 0:
                ax.set_ylabel("estimate (mL)", fontsize=8)
            if i // ncol == nrow - 1 or i + ncol >= len(names):
                ax.set_xlabel("annotated (mL)", fontsize=8)
        handles = [Line2D([], [], ls="", marker=_MARKERS.get(k, "D"), color=_COLOURS.get(k, "0.3"), label=k)
                   for k in kinds]
        handles.append(Line2D([], [], ls="", marker="o", markerfacecolor="none", markeredgecolor="red",
                              label="failed (-1)"))
        fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
        fig.suptitle(title or "capacity: estimate vs annotation, one panel per estimator (score)", fontsize=10)
        fig.tight_layout(rect=(0, 0.5 / (3.1 * nrow + 0.5), 1, 1))
        return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def write_comparison(folder: str | Path, comp: Comparison, *, title: str | None = None,
                     about: Sequence[str] = ()) -> dict[str, Path]:
    """``comparison.md``, ``comparison.csv``, ``comparison_scores.png`` and
    ``comparison_estimates.png`` in ``folder`` (each written atomically).

    Returns
    -------
    dict[str, Path]
        ``markdown``, ``csv``, ``scores_png``, ``estimates_png``.
    """
    folder = Path(folder)
    md = format_comparison_markdown(comp, title=title, about=about)
    md += ("\n![capacity score per estimator](comparison_scores.png)\n\n"
           "![estimate vs annotation](comparison_estimates.png)\n")
    out = {"markdown": write_atomic(folder / "comparison.md", lambda tmp: tmp.write_text(md)),
           "csv": _comparison_csv(folder / "comparison.csv", comp)}
    if comp.estimators:
        out["scores_png"] = plot_scores(folder / "comparison_scores.png", comp)
        out["estimates_png"] = plot_estimates(folder / "comparison_estimates.png", comp)
    return out


def write_results_comparison(folder: str | Path, results: Mapping, annotation: Mapping[str, Mapping] | None, *,
                             estimators: Sequence[str], gt_dir: Path | None = None, about: Sequence[str] = (),
                             title: str | None = None) -> tuple[Comparison | None, dict[str, Path]]:
    """The comparison of results the pipeline already computed (its ``RecordingResult.capacity``
    holds every estimator's summary), so nothing runs twice: ``estimates.csv`` always, and with
    an annotation the files of :func:`write_comparison`.

    Parameters
    ----------
    folder : Path
    results : dict id -> fusion.pipeline.RecordingResult
        A recording with ``error`` set is skipped (a failure of every estimator in the scores).
    annotation : dict or None
        :func:`fusion.ccm.read_annotations` output.
    estimators : sequence of str
    gt_dir : Path, optional
        A synthetic set's ``_gt``, for the kinds (:func:`container_kinds`).

    Returns
    -------
    comparison : Comparison or None
        None without an annotation.
    paths : dict[str, Path]
        ``estimates_csv`` and, with an annotation, those of :func:`write_comparison`.
    """
    folder = Path(folder)
    fits = []
    for rid, r in sorted(results.items(), key=lambda kv: _id_order(kv[0])):
        est = dict(r.capacity) if r.error is None else {}
        if r.error is None and not est:  # the observation failed before any estimator ran
            est = _failed_estimates(estimators, r.tasks.get("capacity", {}).get("reason", "not run"))
        fits.append(RecordingFit(rid, est, error=r.error, seconds=r.seconds))
    paths = {"estimates_csv": write_fit_csv(folder / "estimates.csv", fits, estimators)}
    if not annotation:
        return None, paths
    comp = compare_estimates({f.id: f.estimates for f in fits if f.error is None}, annotation,
                             container_kinds(annotation, gt_dir=gt_dir), estimators=estimators)
    paths.update(write_comparison(folder, comp, title=title, about=about))
    return comp, paths
