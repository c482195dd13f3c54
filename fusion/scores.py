"""The CORSMAL challenge scores, and the submission CSV they read.

The definitions follow the official evaluation (``CORSMALChallengeEvalToolkit/evaluate.py``, see
``../shared/reference/NOTES.md``):

- ``s1`` filling level, ``s2`` filling type, ``s11`` the joint 7-class type-and-level label:
  weighted F1 (``sklearn.metrics.f1_score(average="weighted")`` over the labels as text);
- ``s3`` capacity, ``s7`` container mass: mean of ``exp(-|est - gt| / gt)``;
- ``s4``-``s6`` width at the top, at the bottom, height: mean of ``1 - |est - gt| / gt`` where
  ``|est - gt| < gt``, else 0 (1 where both are 0);
- ``s8`` filling mass: ``eps = 0`` if ``gt = est = 0``, ``est`` if ``gt = 0 != est``, else
  ``|est - gt| / gt``; mean of ``exp(-eps)``. As the official script, the estimated mass is
  *recomputed* from the submission's level and capacity and the **annotated** density (so the
  type does not enter it), the annotation's own shortfall is added back (the official adds a
  fixed offset per set, 0.047505 for train: here it is computed from the annotation, which gives
  that number on the train annotation), and the score is scaled by the share of the three tasks
  (type, level, capacity) the submission attempted;
- ``s12`` the container-dimensions score ``s3 / 2 + (s4 + s5 + s6) / 6``, and the overall
  challenge score ``(s1 + s2 + s3 + (s4 + s5 + s6) / 3 + s7 + s8) / 8`` without the simulator's
  ``s9``, ``s10`` (they are evaluated by the organisers; 0 here).

In every mean an estimate of -1 (any value <= -1: "not estimated") scores 0, and a column that is
-1 everywhere scores 0. Besides, ``filling_mass_submitted`` scores the submission's own
``Filling mass`` column against the annotated mass with the ``s8`` formula (no offset, no
scaling): that is the mass this project estimates, with the estimated type's density.

Where this module departs from the script, on inputs the script does not handle: rows are
matched by ``Configuration ID`` (the script matches by position and stops when the counts
differ), a recording missing from the submission counts as not estimated in every task, rows of
ids absent from the annotation are ignored (and reported), a row whose annotation is unknown
(-1) is left out of that task's mean, a capacity or container mass of ``gt = est = 0`` scores 1
(the script divides 0 by 0), and a task left -1 everywhere scores 0 in ``s8`` (the script
substitutes its random baseline file, which exists only for the real sets).

Units: the CSV is in the official units (mL, g, mm, probabilities, codes; the execution time in
ms, as the official submission form); nothing else in fillmass reads them.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import write_atomic

__all__ = [
    "SUBMISSION_COLUMNS",
    "SubmissionError",
    "read_submission",
    "write_submission",
    "format_submission_row",
    "weighted_f1",
    "score_type1",
    "score_type2",
    "score_type3",
    "joint_type_level",
    "filling_mass_offset",
    "ScoreReport",
    "score_submission",
    "format_score_table",
    "SCORE_NAMES",
    "write_score_json",
]

SUBMISSION_COLUMNS: tuple[str, ...] = (
    "Configuration ID", "Container capacity", "Container mass", "Filling mass",
    "None", "Pasta", "Rice", "Water", "Filling type",
    "Empty", "Half-full", "Full", "Filling level",
    "Width at the top", "Width at the bottom", "Height",
    "Object safety", "Distance", "Angle difference", "Execution time",
)
"""The official submission columns, in the official order."""

_PROBA = ("None", "Pasta", "Rice", "Water", "Empty", "Half-full", "Full", "Object safety")
_CODES = {"Filling type": (0, 1, 2, 3), "Filling level": (0, 1, 2)}
# what each column holds, for the CSV text: decimals
_DECIMALS = {"Container capacity": 3, "Container mass": 3, "Filling mass": 3, "Width at the top": 2,
             "Width at the bottom": 2, "Height": 2, "Distance": 2, "Angle difference": 2, "Execution time": 1,
             **{c: 4 for c in _PROBA}}

SCORE_NAMES: dict[str, str] = {
    "s1": "filling level (weighted F1)",
    "s2": "filling type (weighted F1)",
    "s3": "container capacity",
    "s4": "width at the top",
    "s5": "width at the bottom",
    "s6": "height",
    "s7": "container mass",
    "s8": "filling mass (official: estimated level x capacity x annotated density)",
    "s11": "joint type and level (7-class weighted F1)",
    "s12": "container dimensions (s3/2 + (s4+s5+s6)/6)",
    "overall": "challenge score without the simulator's s9, s10",
    "filling_mass_submitted": "filling mass (the submission's own column)",
}


class SubmissionError(ValueError):
    """A submission CSV is unreadable or breaks the official format; the message names the file."""


# --------------------------------------------------------------------------------------------
# The CSV


def format_submission_row(row: Mapping[str, float | int]) -> list[str]:
    """The text cells of one row, in :data:`SUBMISSION_COLUMNS` order (-1 where absent)."""
    cells = []
    for c in SUBMISSION_COLUMNS:
        v = row.get(c, -1)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            v = -1
        if c == "Configuration ID" or c in _CODES:
            cells.append(str(int(v)))
        elif v == -1:
            cells.append("-1")
        else:
            cells.append(f"{float(v):.{_DECIMALS[c]}f}")
    return cells


def write_submission(path: str | Path, rows: Iterable[Mapping[str, float | int]]) -> Path:
    """Write a submission CSV atomically (a temporary file beside it, then renamed over it).

    Rows are written sorted by ``Configuration ID`` (the official script matches rows with the
    annotation by position).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ordered = sorted(rows, key=lambda r: int(r["Configuration ID"]))
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(SUBMISSION_COLUMNS)
            for r in ordered:
                w.writerow(format_submission_row(r))

    return write_atomic(path, write)


def read_submission(path: str | Path) -> dict[str, dict[str, float]]:
    """Read and check a submission CSV: rows keyed by ``Configuration ID`` (as text, no padding).

    Checks what the official script relies on: all 20 columns present, numbers everywhere,
    quantities -1 or >= 0, probabilities -1 or in [0, 1], type codes -1..3, level codes -1..2
    (50 and 90 are read as 1 and 2, as the script does), one row per id.

    Raises
    ------
    SubmissionError
        Naming the file, the line and the column.
    """
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [c for c in SUBMISSION_COLUMNS if c not in header]
            if missing:
                raise SubmissionError(f"{path}: missing column(s) {missing}")
            rows: dict[str, dict[str, float]] = {}
            for line, raw in enumerate(reader, start=2):
                raw = {k.strip(): v for k, v in raw.items() if k is not None}
                row: dict[str, float] = {}
                for c in SUBMISSION_COLUMNS:
                    text = (raw.get(c) or "").strip()
                    try:
                        v = float(text)
                    except ValueError:
                        raise SubmissionError(f"{path}: line {line}, column {c!r}: not a number ({text!r})") from None
                    if not math.isfinite(v):
                        raise SubmissionError(f"{path}: line {line}, column {c!r}: not finite ({text!r})")
                    row[c] = v
                rid = row["Configuration ID"]
                if rid < 0 or not rid.is_integer():
                    raise SubmissionError(f"{path}: line {line}: Configuration ID must be an integer >= 0")
                if row["Filling level"] in (50.0, 90.0):
                    row["Filling level"] = 1.0 if row["Filling level"] == 50.0 else 2.0
                for c, codes in _CODES.items():
                    if row[c] != -1 and row[c] not in codes:
                        raise SubmissionError(f"{path}: line {line}, column {c!r}: {row[c]:g} is not -1 or one of {codes}")
                for c in SUBMISSION_COLUMNS[1:]:
                    v = row[c]
                    if c in _CODES:
                        continue
                    if v != -1 and v < 0:
                        raise SubmissionError(f"{path}: line {line}, column {c!r}: {v:g} (must be -1 or >= 0)")
                    if c in _PROBA and v > 1:
                        raise SubmissionError(f"{path}: line {line}, column {c!r}: probability {v:g} > 1")
                key = str(int(rid))
                if key in rows:
                    raise SubmissionError(f"{path}: line {line}: Configuration ID {key} appears twice")
                rows[key] = row
            return rows
    except OSError as e:
        raise SubmissionError(f"{path}: cannot read submission ({e.strerror or e})") from e
    except csv.Error as e:
        raise SubmissionError(f"{path}: not a CSV file ({e})") from e
    except UnicodeDecodeError as e:
        raise SubmissionError(f"{path}: not a text CSV file ({e.reason})") from e


# --------------------------------------------------------------------------------------------
# Score functions on arrays (an estimate <= -1 is "not estimated")


def weighted_f1(gt, est) -> float:
    """Weighted F1 of labels; 0 if every estimate is -1 (as the official script)."""
    from sklearn.metrics import f1_score

    gt, est = np.asarray(gt), np.asarray(est)
    if len(gt) != len(est):
        raise ValueError(f"{len(gt)} annotations but {len(est)} estimates")
    if len(gt) == 0 or np.all(est == -1):
        return 0.0
    as_text = lambda a: np.array([str(int(v)) for v in a])  # noqa: E731 - labels compared as text, as the script
    return float(f1_score(as_text(gt), as_text(est), average="weighted"))


def _arrays(gt, est) -> tuple[np.ndarray, np.ndarray]:
    gt, est = np.asarray(gt, float), np.asarray(est, float)
    if gt.shape != est.shape:
        raise ValueError(f"{gt.shape} annotations but {est.shape} estimates")
    return gt, est


def score_type1(gt, est) -> float:
    """Capacity and container mass: mean of ``exp(-|est - gt| / gt)``, -1 scores 0."""
    gt, est = _arrays(gt, est)
    if len(gt) == 0 or np.all(est <= -1):
        return 0.0
    ok = est > -1
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(est - gt) / gt
    rel[(gt == 0) & (est == 0)] = 0.0
    rel[(gt == 0) & (est != 0)] = np.inf
    return float(np.sum(np.exp(-rel) * ok) / len(gt))


def score_type2(gt, est) -> float:
    """Dimensions: mean of ``1 - |est - gt| / gt`` where ``|est - gt| < gt``, else 0; -1 scores 0."""
    gt, est = _arrays(gt, est)
    if len(gt) == 0 or np.all(est <= -1):
        return 0.0
    ok = est > -1
    err = np.abs(est - gt)
    s = np.zeros(len(gt))
    inside = err < gt
    s[inside] = 1.0 - err[inside] / gt[inside]
    s[(est == 0) & (gt == 0)] = 1.0
    return float(np.sum(s * ok) / len(gt))


def score_type3(gt, est) -> float:
    """Filling mass: ``eps = 0`` (gt = est = 0), ``est`` (gt = 0 != est), else ``|est - gt| / gt``;
    mean of ``exp(-eps)``, -1 scores 0."""
    gt, est = _arrays(gt, est)
    if len(gt) == 0 or np.all(est <= -1):
        return 0.0
    ok = est > -1
    eps = np.where(gt == 0, np.where(est == 0, 0.0, np.abs(est)), 0.0)
    nz = gt != 0
    eps[nz] = np.abs(est[nz] - gt[nz]) / gt[nz]
    return float(np.sum(np.exp(-eps) * ok) / len(gt))


_JOINT = {(0, 0): 0, (1, 1): 1, (1, 2): 2, (2, 1): 3, (2, 2): 4, (3, 1): 5, (3, 2): 6}


def joint_type_level(filling_type, filling_level) -> np.ndarray:
    """(n,) int joint codes 0..6 of (type, level) as the official script numbers them; -1 for an
    unknown code or an impossible pair (none with a level, a filling with level empty)."""
    t, lv = np.asarray(filling_type).astype(int), np.asarray(filling_level).astype(int)
    return np.array([_JOINT.get((a, b), -1) for a, b in zip(t, lv)], int)


def filling_mass_offset(capacity_ml, level, density_g_ml, filling_mass_g) -> float:
    """What the annotation itself misses of a perfect ``s8``: 1 - score of the masses recomputed
    from the annotated level, capacity and density against the annotated (weighed) masses."""
    frac = np.array([0.0, 0.5, 0.9])[np.asarray(level, int)]
    recomputed = frac * np.asarray(capacity_ml, float) * np.asarray(density_g_ml, float)
    return 1.0 - score_type3(filling_mass_g, recomputed)


# --------------------------------------------------------------------------------------------
# A submission against an annotation


@dataclass(frozen=True)
class ScoreReport:
    """Scores of a submission (fractions in [0, 1]) and what was matched.

    Attributes
    ----------
    scores : dict[str, float]
        By key of :data:`SCORE_NAMES`.
    n : int
        Annotated recordings scored.
    missing : list[str]
        Annotated ids without a submission row (not estimated in every task).
    extra : list[str]
        Submission ids not in the annotation (ignored).
    notes : list[str]
    """

    scores: dict[str, float]
    n: int
    missing: list[str] = field(default_factory=list)
    extra: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"scores": self.scores, "names": {k: SCORE_NAMES[k] for k in self.scores}, "n": self.n,
                "missing": self.missing, "extra": self.extra, "notes": self.notes}


def score_submission(submission: Mapping[str, Mapping[str, float]],
                     annotation: Mapping[str, Mapping[str, float | int]]) -> ScoreReport:
    """Every score of :data:`SCORE_NAMES` (see the module docs for the definitions).

    Parameters
    ----------
    submission : dict
        :func:`read_submission` output.
    annotation : dict
        :func:`fusion.ccm.read_annotations` output (official annotation columns, mL, g, mm,
        g/mL).
    """
    ids = sorted(annotation, key=int)
    if not ids:
        raise ValueError("the annotation has no rows")
    missing = [i for i in ids if i not in submission]
    extra = sorted((i for i in submission if i not in annotation), key=int)
    none = {c: -1.0 for c in SUBMISSION_COLUMNS}
    est = {c: np.array([float(submission.get(i, none)[c]) for i in ids]) for c in SUBMISSION_COLUMNS}

    def gt(col: str) -> np.ndarray:
        return np.array([float(annotation[i].get(col, -1)) for i in ids])

    notes: list[str] = []

    def known(*cols: str) -> np.ndarray:
        keep = np.ones(len(ids), bool)
        for c in cols:
            keep &= gt(c) >= 0
        if not keep.all():
            notes.append(f"{int((~keep).sum())} recording(s) with unknown {' / '.join(cols)} left out of that score")
        return keep

    s: dict[str, float] = {}
    k = known("filling level")
    s["s1"] = weighted_f1(gt("filling level")[k], est["Filling level"][k])
    k = known("filling type")
    s["s2"] = weighted_f1(gt("filling type")[k], est["Filling type"][k])
    for key, g, e, fn in (("s3", "container capacity", "Container capacity", score_type1),
                          ("s4", "width at the top", "Width at the top", score_type2),
                          ("s5", "width at the bottom", "Width at the bottom", score_type2),
                          ("s6", "height", "Height", score_type2),
                          ("s7", "container mass", "Container mass", score_type1)):
        k = known(g)
        s[key] = fn(gt(g)[k], est[e][k])

    # s8: the official recomputation from the estimated level and capacity, annotated density
    k = known("filling mass", "filling density", "filling level", "container capacity")
    lvl, cap = est["Filling level"][k], est["Container capacity"][k]
    attempted = [not np.all(est[c][k] == -1) for c in ("Filling type", "Filling level", "Container capacity")]
    share = sum(attempted) / 3
    if attempted[1] and attempted[2]:
        frac = np.where(lvl >= 0, np.array([0.0, 0.5, 0.9])[np.clip(lvl, 0, 2).astype(int)], -1.0)
        mass = frac * cap * gt("filling density")[k]
        mass[(lvl == -1) | (cap == -1)] = -1.0
        offset = filling_mass_offset(gt("container capacity")[k], gt("filling level")[k],
                                     gt("filling density")[k], gt("filling mass")[k])
        s["s8"] = (score_type3(gt("filling mass")[k], mass) + offset) * share
        notes.append(f"s8: annotation offset {offset:.6f} added, scaled by {share:.3f} (tasks attempted)")
    else:
        s["s8"] = 0.0
        notes.append("s8: level or capacity not estimated anywhere: 0")
    s["s11"] = weighted_f1(joint_type_level(gt("filling type"), gt("filling level")),
                           joint_type_level(est["Filling type"], est["Filling level"]))
    s["s12"] = s["s3"] / 2 + (s["s4"] + s["s5"] + s["s6"]) / 6
    s["overall"] = (s["s1"] + s["s2"] + s["s3"] + (s["s4"] + s["s5"] + s["s6"]) / 3 + s["s7"] + s["s8"]) / 8
    k = known("filling mass")
    s["filling_mass_submitted"] = score_type3(gt("filling mass")[k], est["Filling mass"][k])
    if missing:
        notes.append(f"{len(missing)} annotated recording(s) missing from the submission: scored as not estimated")
    if extra:
        notes.append(f"{len(extra)} submission row(s) not in the annotation: ignored")
    return ScoreReport(scores=s, n=len(ids), missing=missing, extra=extra, notes=notes)


def format_score_table(report: ScoreReport) -> str:
    """The scores as a text table (percentages, as the official script prints them)."""
    width = max(len(v) for v in SCORE_NAMES.values())
    lines = [f"{'score':<24} {'what':<{width}} {'%':>7}", "-" * (34 + width)]
    for key, value in report.scores.items():
        lines.append(f"{key:<24} {SCORE_NAMES[key]:<{width}} {100 * value:7.2f}")
    lines.append(f"{report.n} annotated recording(s)" + (f", {len(report.missing)} missing" if report.missing else "")
                 + (f", {len(report.extra)} not annotated" if report.extra else ""))
    lines += [f"note: {n}" for n in report.notes]
    return "\n".join(lines)


def write_score_json(path: str | Path, report: ScoreReport) -> Path:
    """The report as JSON, written atomically."""
    return write_atomic(path, lambda tmp: tmp.write_text(json.dumps(report.to_json(), indent=2) + "\n"))
