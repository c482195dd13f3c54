"""The ``fillmass fit`` and ``fillmass compare`` subcommands (kept light: :mod:`fusion.compare`
and the estimators are imported when they run)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

__all__ = ["Fit", "Compare"]


@dataclass(frozen=True)
class Fit:
    """Run capacity estimators on every recording of ROOT and write one row per recording: the
    CORSMAL capacity (mL) and dimension (mm) columns, -1 where not estimated, then each
    estimator's capacity, status and reason. Bad recordings are reported and skipped."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root (a 2021 split folder or a 2020 root)."""
    out: Path = Path("predictions.csv")
    """Predictions CSV (written whole or not at all)."""
    estimators: tuple[str, ...] = ("auto",)
    """Capacity estimators (recon.capacity.ESTIMATORS); the first that succeeds fills the CORSMAL columns."""
    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    """Container masks: from depth (default), given in --masks-dir, or Mask R-CNN."""
    masks_dir: Path | None = None
    """For --masks given: DIR/<id>/masks/<view>_rgb_visible_NNNN.png (the layout of a synthetic set's _gt)."""
    frames: tuple[int, ...] = (0, 1, 2)
    """Frames fitted (each alone, the median kept)."""
    id: tuple[str, ...] = ()
    """Recording ids (default: all)."""
    box_capacity: Literal["outer", "cavity"] = "outer"
    """A box's capacity: the outer volume, as the CCM annotation (default), or the cavity, as the
    synthetic ground truth."""
    progress: bool = True
    """Progress bar on stderr."""

    def run(self) -> int:
        from .ccm import RecordingError
        from .compare import write_fit_csv

        try:
            rep = _fit_root(self, self.estimators)
        except (RecordingError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        try:
            write_fit_csv(self.out, rep.fits, rep.estimators)
        except OSError as e:
            print(f"error: {e.filename or self.out}: cannot write ({e.strerror or e})", file=sys.stderr)
            return 2
        _print_failures(rep)
        n_ok = len(rep.fits) - len(rep.bad)
        print(f"{len(rep.fits)} recording(s): {n_ok} fitted, {len(rep.bad)} skipped; {rep.seconds:.1f} s")
        print(f"wrote {self.out}")
        return 0 if n_ok else 1


def _fit_root(cmd: "Fit | Compare", estimators: tuple[str, ...]):
    """``fusion.compare.fit_root`` with a command's options."""
    from .compare import fit_root

    return fit_root(cmd.root, estimators=estimators, ids=cmd.id or None, masks=cmd.masks, mask_dir=cmd.masks_dir,
                    frames=cmd.frames, box_capacity=cmd.box_capacity, progress=cmd.progress)


def _print_failures(rep) -> None:
    """Each estimator's reasons for not estimating, counted (stderr); numbers are replaced by #
    so that one kind of failure is one line (each recording's own reason is in the CSV)."""
    import re

    reasons: dict[str, int] = {}
    for f in rep.fits:
        for name, e in f.estimates.items():
            if e["status"] != "ok":
                key = f"{name}: " + re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", e["reason"])
                reasons[key] = reasons.get(key, 0) + 1
    for reason, n in sorted(reasons.items()):
        print(f"not estimated in {n} recording(s): {reason}", file=sys.stderr)


@dataclass(frozen=True)
class Compare:
    """Run every capacity estimator on ROOT and, when it has an annotation, compare them:
    DIR/comparison.md and comparison.csv (CORSMAL capacity score, median relative error,
    failures and seconds per estimator, overall and per container kind), comparison_scores.png
    and comparison_estimates.png; DIR/estimates.csv always (as fillmass fit writes it)."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root."""
    out: Path
    """Output folder."""
    estimators: tuple[str, ...] = ()
    """Capacity estimators (default: all of recon.capacity.ESTIMATORS)."""
    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    """Container masks: from depth (default), given in --masks-dir, or Mask R-CNN."""
    masks_dir: Path | None = None
    """For --masks given: DIR/<id>/masks/<view>_rgb_visible_NNNN.png (the layout of a synthetic set's _gt)."""
    frames: tuple[int, ...] = (0, 1, 2)
    """Frames fitted (each alone, the median kept)."""
    id: tuple[str, ...] = ()
    """Recording ids (default: all)."""
    annotation: Path | None = None
    """Annotation CSV (default ROOT/annotation.csv when it exists)."""
    box_capacity: Literal["outer", "cavity"] = "outer"
    """A box's capacity: the outer volume, as the CCM annotation (default), or the cavity, as the
    synthetic ground truth."""
    progress: bool = True
    """Progress bar on stderr."""

    def run(self) -> int:
        from recon.capacity import ESTIMATORS

        from .ccm import RecordingError, read_annotations
        from .compare import compare_estimates, container_kinds, write_comparison, write_fit_csv

        estimators = tuple(self.estimators) or ESTIMATORS
        ann_path = self.annotation or (self.root / "annotation.csv")
        truth = None
        try:
            if self.annotation is not None or ann_path.is_file():
                truth = read_annotations(ann_path)  # read first: a bad file stops before the long part
            rep = _fit_root(self, estimators)
        except (RecordingError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        try:
            est_csv = write_fit_csv(self.out / "estimates.csv", rep.fits, rep.estimators)
            _print_failures(rep)
            if truth is None:
                print(f"wrote {est_csv}; no scores: they need an annotation ({ann_path} not found; "
                      "give one with --annotation)")
                return 0
            if self.id:
                wanted = {str(int(f.id)) if f.id.isdigit() else f.id for f in rep.fits}
                truth = {k: v for k, v in truth.items() if k in wanted}
            gt_dir = self.root / "_gt"
            kinds = container_kinds(truth, gt_dir=gt_dir if gt_dir.is_dir() else None)
            comp = compare_estimates({f.id: f.estimates for f in rep.fits if f.error is None}, truth, kinds,
                                     estimators=rep.estimators)
            about = [f"Root: `{self.root}`, {len(rep.fits)} recording(s), {len(rep.bad)} skipped; masks "
                     f"`{self.masks}`, frames {list(self.frames)}, boxes: {self.box_capacity} volume; "
                     f"annotation `{ann_path}`; kinds from "
                     + ("the synthetic `_gt/<id>/scene.json` (for grouping only)" if gt_dir.is_dir()
                        else "the CCM container ids"),
                     f"Wall time {rep.seconds:.1f} s ({rep.seconds / max(1, len(rep.fits)):.2f} s per recording, "
                     "masks and points included)."]
            paths = write_comparison(self.out, comp, about=about)
        except OSError as e:
            print(f"error: {e.filename or self.out}: cannot write ({e.strerror or e})", file=sys.stderr)
            return 2
        print(paths["markdown"].read_text().split("\n![")[0].rstrip())
        print(f"\nwrote {est_csv}, " + ", ".join(str(p) for p in paths.values()))
        return 0
