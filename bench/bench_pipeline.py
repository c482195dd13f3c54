"""Pipeline benchmarks: the filling mass from class probabilities (argmax vs expectation, per
density table), and batches serial vs on a local Dask cluster, with the time projected for CCM.

    python bench/bench_pipeline.py mass OOF.csv --annotation ANNOTATION.csv
        OOF.csv: out-of-fold predictions of `fillmass audio eval ROOT --out DIR` (DIR/oof.csv),
        keyed by file (CCM names under <container>/, as ../shared/data/ccm_vggish); each row is
        matched to the annotation by container, scenario, background, light, type and level, and
        the mass computed with the annotated capacity, so that only the audio's part is measured.

    python bench/bench_pipeline.py batch OUT --n 48 [--scale 1.0] [--calib DIR] [--workers 2]
        Synthesises OUT/set (half the recordings on the built-in rig, half on --calib's), runs
        `fillmass estimate` serially and with --workers, checks the CSVs agree, scores them,
        measures the mass methods on it, and projects the time of CCM's 1,140 recordings.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from audio.embeddings import parse_ccm_name  # noqa: E402
from fusion.ccm import read_annotations  # noqa: E402
from fusion.mass import DENSITY_TABLES, density_table, mass_from_probabilities  # noqa: E402
from fusion.scores import score_type3  # noqa: E402

CCM_RECORDINGS = 1140


def _mass_table(items, title: str) -> str:
    """items: (capacity m^3, type_proba, level_proba, type, level, container id, gt mass g)."""
    lines = [title, "", "| density table | argmax | expectation |", "|---|---|---|"]
    gt = np.array([it[6] for it in items], float)
    for name in DENSITY_TABLES:
        try:
            table = density_table(name)
        except ValueError as e:
            lines.append(f"| {name} | ({e}) | |")
            continue
        cells = []
        for method in ("argmax", "expectation"):
            est = np.array([1e3 * mass_from_probabilities(c, pt, pl, t, lv, method=method, densities=table,
                                                          container_id=cid)
                            for c, pt, pl, t, lv, cid, _ in items])
            cells.append(f"{score_type3(gt, est):.4f}")
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def bench_mass(oof: Path, annotation: Path) -> int:
    ann = read_annotations(annotation)
    index = {(int(r["container id"]), int(r["scenario"]), int(r["background"]), int(r["illumination"]),
              int(r["filling type"]), int(r["filling level"])): r for r in ann.values()}
    items, unmatched = [], 0
    with open(oof, newline="") as f:
        for row in csv.DictReader(f):
            rel = Path(row["file"])
            labels = parse_ccm_name(rel.stem)
            cid = next((int(p) for p in rel.parts[:-1] if p.isdigit()), None)
            key = None if labels is None or cid is None else (
                cid, labels["scenario"], labels["background"], labels["illumination"], labels["filling type"],
                labels["filling level"])
            a = index.get(key)
            if a is None:
                unmatched += 1
                continue
            pt = [float(row[c]) for c in ("None", "Pasta", "Rice", "Water")]
            pl = [float(row[c]) for c in ("Empty", "Half-full", "Full")]
            items.append((a["container capacity"] * 1e-6, pt, pl, int(row["Filling type"]), int(row["Filling level"]),
                          cid, float(a["filling mass"])))
    print(_mass_table(items, f"filling-mass score (exp(-|e|/gt), the submission's own mass) of {len(items)} "
                             f"recordings of {oof} with their annotated capacity ({unmatched} unmatched)"))
    return 0


def _run(cmd: list[str]) -> float:
    import subprocess

    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=REPO)
    return time.perf_counter() - t0


def bench_batch(out: Path, n: int, scale: float, calib: Path | None, workers: int, n_frames: int) -> int:
    import json

    py = sys.executable
    root = out / "set"
    if not (root / "annotation.csv").is_file():
        half = n // 2
        t = _run([py, "-m", "fusion.cli", "synth", str(out / "a"), "--n", str(half), "--seed", "21", "--scale",
                  str(scale), "--n-frames", str(n_frames)])
        extra = ["--calib", str(calib)] if calib else []
        t += _run([py, "-m", "fusion.cli", "synth", str(out / "b"), "--n", str(n - half), "--seed", "22", "--scale",
                   str(scale), "--n-frames", str(n_frames), *extra])
        print(f"synthesised {n} recordings in {t:.0f} s")
        _merge(out / "a", out / "b", root, half)
    times = {}
    for label, extra in (("serial", []), (f"--workers {workers}", ["--workers", str(workers)])):
        sub = out / f"sub_{label.replace(' ', '').replace('-', '')}.csv"
        for p in (sub.with_name(sub.name + ".cache"),):
            if p.exists():
                import shutil

                shutil.rmtree(p)
        times[label] = _run([py, "-m", "fusion.cli", "estimate", str(root), "--out", str(sub), "--no-progress",
                             *extra])
        times[label + " csv"] = sub
    a, b = (list(csv.reader(open(times[k + " csv"]))) for k in ("serial", f"--workers {workers}"))
    t_col = a[0].index("Execution time")
    same = [r[:t_col] for r in a] == [r[:t_col] for r in b]
    print(f"\nserial and --workers {workers} CSVs identical (but the execution time): {same}")
    print(f"\n| run | wall s | s / recording | projected for {CCM_RECORDINGS} CCM recordings |\n|---|---|---|---|")
    for label in ("serial", f"--workers {workers}"):
        per = times[label] / n
        print(f"| {label} | {times[label]:.1f} | {per:.2f} | {per * CCM_RECORDINGS / 60:.0f} min |")
    sub = times["serial csv"]
    _run([py, "-m", "fusion.cli", "score", str(sub), "--annotation", str(root / "annotation.csv"),
          "--out", str(out / "scores.json")])
    rep = json.loads(sub.with_name(sub.stem + ".report.json").read_text())
    ann = read_annotations(root / "annotation.csv")
    items = []
    for rid, r in rep["recordings"].items():
        a = r["audio"]
        if a:
            g = ann[str(int(rid))]
            items.append((g["container capacity"] * 1e-6, a["type_proba"], a["level_proba"], a["filling_type"],
                          a["filling_level"], None, float(g["filling mass"])))
    print()
    print(_mass_table(items, f"filling-mass score on {root} with the annotated capacity (audio only)"))
    per_rec = [r["seconds"] for r in rep["recordings"].values() if r["seconds"]]
    print(f"\nper recording inside the pipeline: median {np.median(per_rec):.2f} s, max {np.max(per_rec):.2f} s")
    caps = [(k, v["status"], v["reason"][:80]) for r in rep["recordings"].values() for k, v in r["tasks"].items()
            if v["status"] != "ok"]
    reasons: dict[str, int] = {}
    for k, _, why in caps:
        reasons[f"{k}: {why}"] = reasons.get(f"{k}: {why}", 0) + 1
    for why, c in sorted(reasons.items(), key=lambda x: -x[1])[:8]:
        print(f"not estimated {c}x: {why}")
    return 0


def _merge(a: Path, b: Path, root: Path, offset: int) -> None:
    """One root from two synthetic sets, b's ids shifted by ``offset``."""
    import shutil

    from fusion.ccm import write_annotations

    rows = list(read_annotations(a / "annotation.csv").values())
    shutil.copytree(a, root, ignore=shutil.ignore_patterns("_gt", "annotation.csv"))
    for p in sorted(b.rglob("*")):
        rel = p.relative_to(b)
        if rel.parts[0] == "_gt" or rel.name == "annotation.csv" or p.is_dir():
            continue
        parts = list(rel.parts)
        for i, s in enumerate(parts):
            stem = s.split(".")[0]
            if stem.isdigit() and len(stem) == 6:
                parts[i] = f"{int(stem) + offset:06d}" + s[len(stem):]
        dest = root.joinpath(*parts)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, dest)
    for r in read_annotations(b / "annotation.csv").values():
        rows.append({**r, "id": int(r["id"]) + offset})
    write_annotations(root / "annotation.csv", rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("mass")
    m.add_argument("oof", type=Path)
    m.add_argument("--annotation", type=Path, default=REPO.parent / "shared/data/ccm_annotations/ccm_train_annotation.csv")
    b = sub.add_parser("batch")
    b.add_argument("out", type=Path)
    b.add_argument("--n", type=int, default=48)
    b.add_argument("--scale", type=float, default=1.0)
    b.add_argument("--n-frames", type=int, default=4)
    b.add_argument("--calib", type=Path, default=REPO.parent / "shared/data/ccm_id12_0000/calib")
    b.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.cmd == "mass":
        return bench_mass(args.oof, args.annotation)
    return bench_batch(args.out, args.n, args.scale, args.calib, args.workers, args.n_frames)


if __name__ == "__main__":
    sys.exit(main())
