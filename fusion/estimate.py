"""``fillmass estimate`` (recordings -> official submission CSV) and ``fillmass score``."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

__all__ = ["Estimate", "Score"]

ASSETS = Path(__file__).resolve().parents[1] / "assets"


@dataclass(frozen=True)
class Estimate:
    """Estimate capacity, filling type, level and mass of every recording of ROOT and write the
    official submission CSV (a per-recording cache makes re-runs and killed runs cheap)."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root (a 2021 split folder or a 2020 root)."""
    out: Path = Path("submission.csv")
    """Submission CSV (the 20 official columns; -1 where not estimated). Execution time is in ms,
    per recording: the unit of the official toolkit (its README, "Execution time [ms]", and
    randgen.py), which the evaluation reads; issue 13 said seconds, the toolkit decides."""
    estimators: tuple[str, ...] = ("auto",)
    """Capacity estimators (recon.capacity); the first that succeeds fills the CSV."""
    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    """Container masks for the capacity."""
    frames: tuple[int, ...] = (0, 1, 2)
    """Frames the capacity is estimated on (each fitted alone, the median kept)."""
    frame_spread: int = 0
    """N > 0: instead of --frames, N frames spread evenly inside each recording (at 1/(N+1), ...,
    N/(N+1) of it; a CCM recording's first frames are 33 ms apart, its container may still stand
    on the table)."""
    mask_dir: Path | None = None
    """For --masks given: <mask-dir>/<id>/masks/<view>_rgb_visible_NNNN.png (a synthetic set's _gt)."""
    audio_model: Path | None = ASSETS / "audio_model"
    """Audio model folder (fillmass audio train); the shipped one by default."""
    embedding_model: Path | None = None
    """Model folder trained on VGGish embeddings, used where the root has ROOT/embeddings/<id>.npy."""
    embeddings: Path | None = None
    """Folder of <id>.npy VGGish embeddings (default ROOT/embeddings)."""
    densities: Literal["ccm2021", "seed", "ccm2020"] = "ccm2021"
    """Density table of the filling mass."""
    mass: Literal["argmax", "expectation"] = "argmax"
    """Filling mass from the decided type and level, or the expectation over their probabilities."""
    workers: int = 0
    """0: this process; N: a local Dask cluster of N worker processes."""
    scheduler: str | None = None
    """tcp://HOST:PORT of an existing Dask scheduler (overrides --workers)."""
    cache: Path | None = None
    """Cache folder (default OUT.cache beside the CSV)."""
    report: Path | None = None
    """Per-recording statuses and timings, JSON (default OUT.report.json)."""
    threads: int = 1
    """Threads of every pool (torch, OpenCV, BLAS, OpenMP) inside one recording, the same serially
    and in each worker (results alike, no oversubscription); parallelise with --workers."""
    progress: bool = True
    """Show a progress bar (recordings done, rate, time left)."""

    def run(self) -> int:
        from .pipeline import PipelineConfig, PipelineError, run_pipeline, write_report

        config = PipelineConfig(estimators=tuple(self.estimators), masks=self.masks, frames=tuple(self.frames),
                                frame_spread=self.frame_spread, mask_dir=self.mask_dir,
                                audio_model=self.audio_model, embedding_model=self.embedding_model,
                                embeddings=self.embeddings, densities=self.densities, mass=self.mass,
                                threads=self.threads)
        try:
            rep = run_pipeline(self.root, self.out, config, workers=self.workers, scheduler=self.scheduler,
                               cache=self.cache, progress=self.progress)
        except PipelineError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        report = self.report or self.out.with_name(self.out.stem + ".report.json")
        write_report(report, rep)
        reasons: dict[str, int] = {}
        for r in rep.results.values():
            for task, st in r.tasks.items():
                if st["status"] != "ok":
                    reasons[f"{task}: {st['reason']}"] = reasons.get(f"{task}: {st['reason']}", 0) + 1
        for reason, n in sorted(reasons.items()):
            print(f"not estimated in {n} recording(s): {reason}", file=sys.stderr)
        print(rep.summary())
        print(f"wrote {rep.out} and {report}")
        return 0


@dataclass(frozen=True)
class Score:
    """Score a submission CSV against an annotation CSV with the CORSMAL challenge scores."""

    submission: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="SUBMISSION")]
    """Submission CSV (the official 20 columns)."""
    annotation: Path
    """Annotation CSV (the official CCM 2021 columns)."""
    out: Path | None = None
    """JSON file for the scores (default: SUBMISSION.scores.json)."""

    def run(self) -> int:
        from .ccm import RecordingError, read_annotations
        from .scores import SubmissionError, format_score_table, read_submission, score_submission, write_score_json

        try:
            sub = read_submission(self.submission)
            # the columns the scores read: without them every score would silently be 0
            ann = read_annotations(self.annotation, required=("filling type", "filling level", "container capacity"))
            report = score_submission(sub, ann)
        except (SubmissionError, RecordingError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(format_score_table(report))
        out = self.out or self.submission.with_name(self.submission.stem + ".scores.json")
        try:
            write_score_json(out, report)
        except OSError as e:
            print(f"error: cannot write {out} ({e.strerror or e}); nothing written", file=sys.stderr)
            return 2
        print(f"wrote {out}")
        return 0


DEMO_ESTIMATORS: tuple[str, ...] = ("auto", "lode", "frustum_silhouettes", "revolution_points", "box_points")
"""Capacity estimators the demo compares (``auto`` fills the submission)."""


def run_demo(root: Path, out: Path, *, model: Path | None = None, estimators: tuple[str, ...] = DEMO_ESTIMATORS,
             progress: bool = True) -> int:
    """The whole pipeline on a sample root: a table per recording against its annotation, the
    scores, and in ``out``: the submission CSV, ``report.md``, the comparison report of the
    capacity estimators (``comparison.md`` / ``.csv`` / ``*.png``, ``estimates.csv``: from the
    pipeline's own per-estimator results) and the fitted meshes."""
    from .ccm import read_annotations
    from .mass import FILLING_LEVELS, FILLING_TYPES
    from .pipeline import PipelineConfig, PipelineError, run_pipeline, write_report
    from .scores import format_score_table, read_submission, score_submission, write_score_json

    out = Path(out)
    sub = out / "submission.csv"
    config = PipelineConfig(estimators=tuple(estimators), audio_model=model or ASSETS / "audio_model")
    print(f"\nthe whole pipeline ({', '.join(estimators)}; the first that succeeds fills the CSV):")
    try:
        rep = run_pipeline(root, sub, config, progress=progress)
    except PipelineError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_report(out / "submission.report.json", rep)
    truth = read_annotations(root / "annotation.csv") if (root / "annotation.csv").is_file() else {}
    lines: list[str] = []
    for rid, r in sorted(rep.results.items()):
        gt = truth.get(str(int(rid))) if rid.isdigit() else None
        lines.append(f"recording {rid}" + (f" (container {gt['container id']})" if gt else ""))
        if r.error:
            lines.append(f"  not processed: {r.error}")
            continue
        cap_gt = f"{gt['container capacity']:.0f} mL" if gt else "?"
        for name, e in r.capacity.items():
            got = f"{e['capacity'] * 1e6:8.0f} mL" if e["status"] == "ok" else f"  failed: {e['reason'][:70]}"
            lines.append(f"  capacity {name:<22}{got}   (annotated {cap_gt})")
        if not r.capacity:
            lines.append(f"  capacity: {r.tasks['capacity']['reason']}")
        a = r.audio
        if a:
            t, lv = a["filling_type"], a["filling_level"]
            t_gt = f"{FILLING_TYPES[int(gt['filling type'])]}" if gt else "?"
            l_gt = f"{FILLING_LEVELS[int(gt['filling level'])]}" if gt else "?"
            lines.append(f"  type  {FILLING_TYPES[t]:<10} p={a['type_proba'][t]:.2f}   (annotated {t_gt})")
            lines.append(f"  level {FILLING_LEVELS[lv]:<10} p={a['level_proba'][lv]:.2f}   (annotated {l_gt})")
        else:
            lines.append(f"  type and level: {r.tasks['audio']['reason']}")
        m = r.row["Filling mass"]
        lines.append((f"  filling mass {m:.0f} g" if m >= 0 else f"  filling mass: {r.tasks['filling mass']['reason']}")
                     + (f"   (annotated {gt['filling mass']:.0f} g)" if gt else ""))
    print("\n".join(lines))
    report_lines = ["# fillmass demo", "", f"root: {root}", "", "```", *lines, "```", ""]
    if truth:
        scores = score_submission(read_submission(sub), truth)
        table = format_score_table(scores)
        print("\nscores (3 recordings: an illustration, not an accuracy):\n" + table)
        write_score_json(out / "scores.json", scores)
        report_lines += ["## Scores", "", "```", table, "```", ""]
    # the comparison report from the estimates the pipeline already made: no estimator runs twice
    from .compare import format_comparison_table, write_results_comparison

    gt_dir = root / "_gt"
    comp, compared = write_results_comparison(
        out, rep.results, truth, estimators=tuple(estimators), gt_dir=gt_dir if gt_dir.is_dir() else None,
        title="fillmass demo: capacity estimators compared",
        about=[f"Root: `{root}`, {len(rep.results)} recording(s); the pipeline's estimates ({config.masks} masks, "
               f"frames {list(config.frames)}); {len(rep.results)} recordings: an illustration, not an accuracy."])
    if comp is not None:
        cmp_table = format_comparison_table(comp)
        print(f"\ncapacity estimators compared (kinds from {'_gt' if gt_dir.is_dir() else 'the container ids'}, "
              "for grouping only):\n" + cmp_table)
        report_lines += ["## Capacity estimators", "", cmp_table, "",
                         "Per kind, and the plots: [comparison.md](comparison.md).", ""]
    meshes = _write_meshes(rep, out / "meshes")
    (out / "report.md").write_text("\n".join(report_lines) + "\n")
    print(f"\nwrote {sub}, {out / 'report.md'}, {out / 'scores.json'}, "
          + ", ".join(str(p) for p in compared.values())
          + f" and {len(meshes)} mesh(es) in {out / 'meshes'}")
    print(f"open the viewer on it: fillmass view {root} --results {sub.with_name(sub.name + '.cache')}")
    return 0


def _write_meshes(rep, folder: Path) -> list[Path]:
    """Each estimator's fitted shape as a PLY (world frame, m)."""
    try:
        from recon.simexport import ExportError, primitive_from_dict
    except ImportError:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for rid, r in sorted(rep.results.items()):
        for name, e in r.capacity.items():
            if e.get("status") != "ok" or not e.get("primitive"):
                continue
            try:
                mesh = primitive_from_dict(e["primitive"]).mesh()
            except (ExportError, ValueError):
                continue
            path = folder / f"{rid.replace('/', '_')}_{name}.ply"
            mesh.export(path)
            written.append(path)
    return written
