"""Pipeline benchmarks: the filling mass from class probabilities (argmax vs expectation, per
density table); where a recording's time goes, stage by stage; batches serial vs on a local Dask
cluster, with the time projected for CCM.

    python bench/bench_pipeline.py mass OOF.csv --annotation ANNOTATION.csv
        OOF.csv: out-of-fold predictions of `fillmass audio eval ROOT --out DIR` (DIR/oof.csv),
        keyed by file (CCM names under <container>/, as ../shared/data/ccm_vggish); each row is
        matched to the annotation by container, scenario, background, light, type and level, and
        the mass computed with the annotated capacity, so that only the audio's part is measured.

    python bench/bench_pipeline.py stages ROOT [--n N] [--workers 2]
        `run_pipeline` on ROOT (a fresh cache) with every stage of a recording timed (wall and
        CPU seconds, exclusive of the timed stages it calls), serially or on a local cluster of
        --workers processes; prints the table per recording and the peak RSS of each process.

    python bench/bench_pipeline.py batch OUT --n 48 [--scale 1.0] [--calib DIR] [--workers 2]
        Synthesises OUT/set (half the recordings on the built-in rig, seed --seed, half on
        --calib's, seed --seed + 1) unless it exists (or --root names a set), runs the pipeline
        serially and with --workers, checks the CSVs agree, prints both stage tables, scores
        the serial CSV, measures the mass methods on it, and projects the time of CCM's 1,140
        recordings (at the wall rate measured, and from the CPU seconds of the parent and the
        workers on 2 idle cores).

    python bench/bench_pipeline.py frames SET [SET ...] [--frames 0 0,1 0,1,2 spread3] [--cache DIR]
        `auto`'s capacity score with depth masks for each choice of frames (indices, or spreadM:
        M frames spread evenly over the recording), and its CPU seconds per recording: every
        frame's observation once (kept in --cache), each choice's estimate on its frames.

Times are this machine's (2 cores, shared with other jobs: the load average is printed with
each table); the CPU seconds are the process's own and do not grow with the load.
"""

from __future__ import annotations

import argparse
import csv
import functools
import os
import shutil
import sys
import threading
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


# --------------------------------------------------------------------------------------------
# Where a recording's time goes


STAGES: tuple[tuple[str, str, str], ...] = (
    # (module, attribute, stage); a stage's time excludes the timed stages it calls
    ("fusion.ccm", "FrameSource.read", "frames: decode"),
    ("fusion.fuse", "view_frames", "view_frames (rest)"),
    ("recon.clouds", "view_cloud", "clouds (view_cloud)"),
    ("recon.clouds", "fit_table_plane", "table plane (rest)"),
    ("recon.clouds", "fit_planes", "planes (RANSAC)"),
    ("recon.masks", "segment_container", "masks (rest)"),
    ("recon.masks", "container_points", "container points"),
    ("fusion.pipeline", "capacity_observation", "capacity_observation (rest)"),
    ("recon.capacity", "estimate_capacity", "capacity estimators"),
    ("audio.io", "read_audio", "audio: read"),
    ("audio.classifiers", "VectorClassifier.featurize", "audio: features"),
    ("audio.nets", "MelCNN.featurize", "audio: features"),
    ("audio.nets", "EmbeddingGRU.featurize", "audio: features"),
    ("audio.classifiers", "VectorClassifier.predict_features", "audio: model"),
    ("audio.nets", "_NetClassifier.predict_features", "audio: model"),
    ("fusion.pipeline", "_ensemble", "audio: model folder"),
    ("fusion.pipeline", "_audio", "audio (rest)"),
    ("fusion.pipeline", "mass_from_probabilities", "mass"),
    ("fusion.pipeline", "code_state", "code digests"),
    ("fusion.pipeline", "process_recording", "process_recording (rest)"),
    ("fusion.pipeline", "cache_key", "parent: cache key (input hashing)"),
    ("fusion.pipeline", "ResultCache.get", "parent: cache read"),
    ("fusion.pipeline", "ResultCache.put", "parent: cache write"),
    ("fusion.pipeline", "write_submission", "parent: CSV"),
)
MASKS_STAGES = ("masks (rest)", "planes (RANSAC)", "container points")  # recon.masks and the RANSAC it calls
ESTIMATOR_STAGES = ("capacity estimators",)
_TIMES: dict[str, list[float]] = {}  # stage -> [wall s, cpu s, calls]
_STACK = threading.local()


def _timed(fn, stage: str):
    """``fn`` timed into ``_TIMES[stage]``, exclusive of the timed functions it calls."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        stack = getattr(_STACK, "s", None)
        if stack is None:
            stack = _STACK.s = []
        stack.append([0.0, 0.0])  # wall and CPU of the timed callees
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            w, c = time.perf_counter() - w0, time.process_time() - c0
            inner = stack.pop()
            t = _TIMES.setdefault(stage, [0.0, 0.0, 0])
            t[0] += w - inner[0]
            t[1] += c - inner[1]
            t[2] += 1
            if stack:
                stack[-1][0] += w
                stack[-1][1] += c

    wrapper._bench_timed = fn
    return wrapper


def install_timers() -> int:
    """Wrap every function of :data:`STAGES` where it is defined and where a module bound it
    by name (idempotent); returns how many were wrapped."""
    import importlib

    n = 0
    for modname, attr, stage in STAGES:
        try:
            mod = importlib.import_module(modname)
        except ImportError:
            continue
        owner, name = mod, attr
        if "." in attr:
            owner, name = getattr(mod, attr.split(".")[0], None), attr.split(".")[1]
            if owner is None:
                continue
        fn = owner.__dict__.get(name)
        if fn is None or hasattr(fn, "_bench_timed"):
            continue
        wrapped = _timed(fn, stage)
        setattr(owner, name, wrapped)
        n += 1
        if owner is mod:
            for other in list(sys.modules.values()):
                if other is not mod and getattr(other, "__dict__", {}).get(name) is fn:
                    setattr(other, name, wrapped)
    return n


def _rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process, MB (VmRSS, VmHWM: getrusage's maxrss
    survives exec, so a spawned worker would report its parent's peak)."""
    kb = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmRSS:", "VmHWM:")):
                kb[line[:5]] = int(line.split()[1])
    return kb["VmRSS"] / 1024, kb["VmHWM"] / 1024


def take_times() -> dict:
    """The stage times of this process so far (then reset), its pid and RSS."""
    out = {k: list(v) for k, v in _TIMES.items()}
    _TIMES.clear()
    cur, peak = _rss_mb()
    return {"times": out, "pid": os.getpid(), "rss_mb": cur, "peak_rss_mb": peak, "cpu_s": time.process_time()}


def process_cpu() -> float:
    """This process's CPU seconds so far (all its threads)."""
    return time.process_time()


def _stage_table(times: dict[str, list[float]], n: int, *, title: str, wall: float | None = None,
                 workers: int = 1) -> str:
    """Per recording: wall and CPU seconds of each stage, and shares."""
    order = {s: i for i, (_, _, s) in enumerate(STAGES)}
    total_w = sum(v[0] for v in times.values())
    total_c = sum(v[1] for v in times.values())
    lines = [f"{title} (load average {os.getloadavg()[0]:.1f})", "",
             "| stage | calls / rec | wall s / rec | CPU s / rec | share of CPU |", "|---|---|---|---|---|"]
    for stage, (w, c, k) in sorted(times.items(), key=lambda kv: order.get(kv[0], 99)):
        lines.append(f"| {stage} | {k / n:.1f} | {w / n:.3f} | {c / n:.3f} | {100 * c / total_c:.1f} % |")
    lines.append(f"| **timed total** | | **{total_w / n:.3f}** | **{total_c / n:.3f}** | 100 % |")
    for label, group in (("recon.masks (segment_container, its RANSAC planes, container_points)", MASKS_STAGES),
                         ("capacity estimators (recon.capacity and fits)", ESTIMATOR_STAGES)):
        c = sum(times.get(s, [0, 0])[1] for s in group)
        lines.append(f"| share: {label} | | | {c / n:.3f} | {100 * c / total_c:.1f} % |")
    rest = total_c - sum(times.get(s, [0, 0])[1] for s in (*MASKS_STAGES, *ESTIMATOR_STAGES))
    lines.append(f"| share: everything else | | | {rest / n:.3f} | {100 * rest / total_c:.1f} % |")
    if wall is not None:
        busy = total_w / max(workers, 1)
        lines.append(f"| run wall (all in), / rec | | {wall / n:.3f} | | |")
        if workers > 1:
            lines.append(f"| Dask overhead and idle workers, / rec | | {(wall - busy) / n:.3f} | | |")
    return "\n".join(lines)


def _merge_times(parts: list[dict[str, list[float]]]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for p in parts:
        for k, v in p.items():
            t = out.setdefault(k, [0.0, 0.0, 0])
            for i in range(3):
                t[i] += v[i]
    return out


def warm_up(root: str, rid: str, config) -> float:
    """Process one recording untimed (imports, model loading, compilation); its seconds."""
    from fusion.pipeline import process_recording

    t0 = time.perf_counter()
    process_recording(root, rid, config)
    take_times()
    return time.perf_counter() - t0


def timed_run(root: Path, out: Path, *, workers: int, config=None, n: int | None = None, warm: bool = False) -> dict:
    """``run_pipeline`` on ``root`` (a fresh cache) with the stages timed, in this process or on a
    local cluster of ``workers`` processes (made here so that their stages can be timed; the
    cluster's start and close are part of the wall time, as in ``fillmass estimate``). With
    ``warm``, each process first handles one recording untimed and the cluster is started
    before the clock: the per-recording cost of a long run, without its start-up."""
    from fusion.ccm import list_recordings
    from fusion.pipeline import PipelineConfig, run_pipeline

    config = config or PipelineConfig()
    if n is not None:  # a subset: a root of links to the first n recordings
        root = _subset(root, out.parent / f"subset_{n}", n)
    cache = out.with_name(out.name + ".cache")
    shutil.rmtree(cache, ignore_errors=True)
    out.unlink(missing_ok=True)
    install_timers()
    first = list_recordings(root).recordings[0].id
    startup = warm_up(str(root), first, config) if warm else 0.0
    take_times()
    procs = []
    if workers >= 1:
        import bench_pipeline as me  # by reference, so that the workers import this module
        from distributed import Client

        from fusion.pipeline import local_cluster

        t0 = time.perf_counter()
        with local_cluster(workers) as cluster, Client(cluster) as client:  # as `fillmass estimate` makes it
            client.run(me.install_timers)
            if warm:
                startup = max(client.run(me.warm_up, str(root), first, config).values())
                t0 = time.perf_counter()
            cpu0, load0 = client.run(me.process_cpu), os.getloadavg()[0]
            p0 = time.process_time()
            rep = run_pipeline(root, out, config, scheduler=cluster.scheduler_address, cache=cache, progress=False,
                               log=lambda s: None)
            wall = time.perf_counter() - t0
            p1 = time.process_time()
            done = client.run(me.take_times)
            procs = list(done.values())
            # (a worker restarted meanwhile has another address: all its CPU counts)
            workers_cpu = sum(d["cpu_s"] - cpu0.get(a, 0.0) for a, d in done.items())
    else:
        load0 = os.getloadavg()[0]
        p0 = time.process_time()
        t0 = time.perf_counter()
        rep = run_pipeline(root, out, config, cache=cache, progress=False, log=lambda s: None)
        wall = time.perf_counter() - t0
        p1 = time.process_time()
        workers_cpu = 0.0
    parent = take_times()
    times = _merge_times([parent["times"], *(p["times"] for p in procs)])
    return {"report": rep, "wall": wall, "times": times, "parent": parent, "workers": procs, "out": out,
            "n": len(rep.computed) + len(rep.bad), "startup": startup, "cpu_parent": p1 - p0,
            "cpu_workers": workers_cpu, "load": (load0, os.getloadavg()[0])}


def _subset(root: Path, dest: Path, n: int) -> Path:
    """A root holding the first ``n`` recordings of ``root`` (symbolic links, no copies)."""
    from fusion.ccm import list_recordings, write_annotations

    ids = [r.id for r in list_recordings(root).recordings][:n]
    shutil.rmtree(dest, ignore_errors=True)
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if rel.parts[0] == "_gt" or rel.name == "annotation.csv" or p.is_dir():
            continue
        if not any(i in rel.as_posix() for i in ids):
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        (dest / rel).symlink_to(p)
    if (root / "annotation.csv").is_file():
        rows = [r for k, r in read_annotations(root / "annotation.csv").items() if f"{int(k):06d}" in ids]
        write_annotations(dest / "annotation.csv", rows)
    return dest


def _rss_lines(run: dict) -> str:
    p = run["parent"]
    s = f"peak RSS: parent {p['peak_rss_mb']:.0f} MB (now {p['rss_mb']:.0f} MB)"
    for w in run["workers"]:
        s += f"; worker {w['pid']} {w['peak_rss_mb']:.0f} MB (now {w['rss_mb']:.0f} MB)"
    return s


def bench_stages(root: Path, n: int | None, workers: int, out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    run = timed_run(root, out / "sub.csv", workers=workers, n=n, warm=True)
    label = "serial" if workers == 0 else f"--workers {workers}"
    print(_stage_table(run["times"], run["n"], title=f"{root}, {run['n']} recordings, {label}, after a warm-up "
                                                     f"recording per process ({run['startup']:.1f} s): per recording",
                       wall=run["wall"], workers=max(workers, 1)))
    print(_rss_lines(run))
    return 0


# --------------------------------------------------------------------------------------------
# How many frames


def _frame_sets(spec: str, n: int) -> tuple[int, ...]:
    """``"0,1,2"``: those indices; ``"spread3"``: 3 frames spread evenly over the ``n`` of the
    recording (first, ..., last); ``"inner3"``: 3 frames spread evenly inside it (at 1/4, 1/2
    and 3/4 of it: neither the start, where a container may still stand on the table, nor the
    end, where a hand or gripper covers it), as ``fillmass estimate --frame-spread 3`` picks."""
    if spec.startswith("spread"):
        m = int(spec[6:])
        return tuple(dict.fromkeys(int(round(x)) for x in np.linspace(0, n - 1, m)))
    if spec.startswith("inner"):
        m = int(spec[5:])
        return tuple(dict.fromkeys(int(k) for k in np.floor(np.arange(1, m + 1) * n / (m + 1))))
    return tuple(int(k) for k in spec.split(","))


def bench_frames(roots: list[Path], specs: list[str], cache: Path) -> int:
    """``auto``'s capacity score (depth masks, as ``fillmass estimate``) with several frame
    choices, and what each costs: every frame's observation (decoding, clouds, table plane,
    masks, container points: ``capacity_observation`` of that frame alone, CPU s) is computed
    once and kept in ``cache`` (plain npz, as ``bench_capacity.py --cache``); a choice's
    observation is its frames' together, in order, which is what ``capacity_observation`` of
    those frames gives (it handles each frame alone). Ground truth and scoring as
    ``bench_capacity.py`` (the cavity, ``exp(-|e|/gt)``, a failure scores 0)."""
    import json

    import bench_capacity as bc
    from fusion.ccm import open_recording
    from fusion.pipeline import _ThreadLimits, capacity_observation
    from recon.capacity import CapacityObservation, estimate_capacity

    rows: dict[str, dict[str, list]] = {}
    with _ThreadLimits(1):
        for root in roots:
            for rid in bc._ids(root):
                scene = json.loads((root / "_gt" / rid / "scene.json").read_text())
                gt, kind = scene["capacity_m3"], scene["container"]["kind"]
                rec = open_recording(root, rid)
                n = min(rec.frame_count(v, "rgb") for v in rec.views if "rgb" in rec.streams(v))
                choice = {spec: _frame_sets(spec, n) for spec in specs}
                per_frame = {}
                for k in sorted({k for ks in choice.values() for k in ks}):
                    path = cache / root.name / f"{rid}_f{k}.npz"
                    side = path.with_suffix(".json")
                    if path.is_file() and side.is_file():
                        obs, cpu = bc.load_observation(path), json.loads(side.read_text())["cpu_s"]
                    else:
                        c0 = time.process_time()
                        obs, _ = capacity_observation(rec, frames=(k,), masks="depth")
                        cpu = time.process_time() - c0
                        path.parent.mkdir(parents=True, exist_ok=True)
                        bc.save_observation(obs, path)
                        side.write_text(json.dumps({"cpu_s": cpu, "load": os.getloadavg()[0]}))
                    per_frame[k] = (obs.frames, cpu)
                rec.close()
                for spec, ks in choice.items():
                    obs = CapacityObservation(tuple(f for k in ks for f in per_frame[k][0]))
                    c0 = time.process_time()
                    res = estimate_capacity(obs, estimators=("auto",), box_capacity="cavity")["auto"]
                    est_cpu = time.process_time() - c0
                    score = float(np.exp(-abs(res.capacity - gt) / gt)) if res.status == "ok" else 0.0
                    r = rows.setdefault(spec, {"score": [], "kind": [], "obs": [], "est": [], "n": []})
                    r["score"].append(score)
                    r["kind"].append(kind)
                    r["obs"].append(sum(per_frame[k][1] for k in ks))
                    r["est"].append(est_cpu)
                    r["n"].append(len(ks))
                print(f"{root.name} {rid} {kind:8s} " + " ".join(
                    f"{spec}={rows[spec]['score'][-1]:.2f}" for spec in specs), flush=True)
    kinds = sorted({k for r in rows.values() for k in r["kind"]})
    print(f"\n`auto` with depth masks on {', '.join(str(r) for r in roots)} "
          f"({len(next(iter(rows.values()))['score'])} recordings; load average {os.getloadavg()[0]:.1f})\n")
    print("| frames | frames used | capacity score | " + " | ".join(kinds) +
          " | observation CPU s / rec | auto CPU s / rec | total CPU s / rec |")
    print("|---|---|---|" + "---|" * len(kinds) + "---|---|---|")
    for spec, r in rows.items():
        sc, kd = np.array(r["score"]), np.array(r["kind"])
        per = " | ".join(f"{sc[kd == k].mean():.3f}" for k in kinds)
        o, e = np.mean(r["obs"]), np.mean(r["est"])
        print(f"| {spec} | {np.mean(r['n']):.1f} | {sc.mean():.3f} | {per} | {o:.2f} | {e:.2f} | {o + e:.2f} |")
    return 0


# --------------------------------------------------------------------------------------------
# A batch


def bench_batch(out: Path, n: int, scale: float, calib: Path | None, workers: int, n_frames: int, seed: int,
                root: Path | None) -> int:
    import json

    if root is None:
        root = out / "set"
        if not (root / "annotation.csv").is_file():
            from fusion.synth import SynthConfig, synthesize_recordings

            t0 = time.perf_counter()
            half = n // 2
            synthesize_recordings(out / "a", SynthConfig(n=half, seed=seed, scale=scale, n_frames=n_frames),
                                  progress=False, workers=2)
            synthesize_recordings(out / "b", SynthConfig(n=n - half, seed=seed + 1, scale=scale, n_frames=n_frames,
                                                         calib=calib), progress=False, workers=2)
            print(f"synthesised {n} recordings in {time.perf_counter() - t0:.0f} s")
            _merge(out / "a", out / "b", root, half)
    runs = {}
    for label, w in (("serial", 0), (f"--workers {workers}", workers)):
        runs[label] = timed_run(root, out / f"sub_{w}.csv", workers=w)
        r = runs[label]
        print(_stage_table(r["times"], r["n"], title=f"{root}, {r['n']} recordings, {label}: per recording",
                           wall=r["wall"], workers=max(w, 1)))
        print(_rss_lines(r) + "\n")
    a, b = (_rows_without_time(runs[k]["out"]) for k in runs)
    print(f"serial and --workers {workers} CSVs identical (but the execution time): {a == b}")
    print(_projection_table(runs))
    sub = runs["serial"]["out"]
    from fusion.cli import main as cli

    cli(["score", str(sub), "--annotation", str(root / "annotation.csv"), "--out", str(out / "scores.json")])
    rep = runs["serial"]["report"]
    ann = read_annotations(root / "annotation.csv")
    items = []
    for rid, r in rep.results.items():
        a = r.audio
        if a:
            g = ann[str(int(rid))]
            items.append((g["container capacity"] * 1e-6, a["type_proba"], a["level_proba"], a["filling_type"],
                          a["filling_level"], None, float(g["filling mass"])))
    print()
    print(_mass_table(items, f"filling-mass score on {root} with the annotated capacity (audio only)"))
    reasons: dict[str, int] = {}
    for r in rep.results.values():
        for k, v in r.tasks.items():
            if v["status"] != "ok":
                reasons[f"{k}: {v['reason'][:80]}"] = reasons.get(f"{k}: {v['reason'][:80]}", 0) + 1
    for why, c in sorted(reasons.items(), key=lambda x: -x[1])[:8]:
        print(f"not estimated {c}x: {why}")
    (out / "batch.json").write_text(json.dumps({k: {"wall": r["wall"], "n": r["n"], "times": r["times"],
                                                    "parent": r["parent"], "workers": r["workers"],
                                                    "cpu_parent": r["cpu_parent"], "cpu_workers": r["cpu_workers"],
                                                    "load": r["load"]}
                                                for k, r in runs.items()}, indent=1))
    return 0


def _projection_table(runs: dict[str, dict]) -> str:
    """Wall and CPU per recording of each run, and CCM's time from each: at the wall rate
    measured (this machine's load included) and from the CPU seconds on 2 otherwise idle cores
    (a serial run uses one of them)."""
    lines = [f"| run | wall s | wall s / rec | CPU s / rec (parent + workers) | load average (start, end) | "
             f"{CCM_RECORDINGS} CCM recordings at this wall rate | on 2 idle cores, from the CPU s |",
             "|---|---|---|---|---|---|---|"]
    for label, r in runs.items():
        n = r["n"]
        cpu = (r["cpu_parent"] + r["cpu_workers"]) / n
        cores = 1 if r["cpu_workers"] == 0 else 2
        lines.append(f"| {label} | {r['wall']:.1f} | {r['wall'] / n:.2f} | {cpu:.2f} | "
                     f"{r['load'][0]:.1f}, {r['load'][1]:.1f} | {r['wall'] / n * CCM_RECORDINGS / 60:.0f} min | "
                     f"{cpu * CCM_RECORDINGS / cores / 60:.0f} min |")
    return "\n".join(lines)


def _rows_without_time(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    t = rows[0].index("Execution time")
    return [r[:t] + r[t + 1:] for r in rows]


def _merge(a: Path, b: Path, root: Path, offset: int) -> None:
    """One root from two synthetic sets, b's ids shifted by ``offset``."""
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
    s = sub.add_parser("stages")
    s.add_argument("root", type=Path)
    s.add_argument("--n", type=int, default=None)
    s.add_argument("--workers", type=int, default=0)
    s.add_argument("--out", type=Path, default=Path("/tmp/fillmass_bench_stages"))
    f = sub.add_parser("frames")
    f.add_argument("roots", type=Path, nargs="+")
    f.add_argument("--frames", nargs="+", default=["0", "0,1", "0,1,2", "spread3"],
                   help="frame choices: indices (0,1,2) or spreadM (M frames spread over the recording)")
    f.add_argument("--cache", type=Path, default=Path("/tmp/fillmass_bench_frames"))
    b = sub.add_parser("batch")
    b.add_argument("out", type=Path)
    b.add_argument("--root", type=Path, default=None, help="an existing set instead of synthesising OUT/set")
    b.add_argument("--n", type=int, default=48)
    b.add_argument("--seed", type=int, default=21)
    b.add_argument("--scale", type=float, default=1.0)
    b.add_argument("--n-frames", type=int, default=3)
    b.add_argument("--calib", type=Path, default=REPO.parent / "shared/data/ccm_id12_0000/calib")
    b.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.cmd == "mass":
        return bench_mass(args.oof, args.annotation)
    if args.cmd == "frames":
        return bench_frames(args.roots, args.frames, args.cache)
    if args.cmd == "stages":
        return bench_stages(args.root, args.n, args.workers, args.out)
    return bench_batch(args.out, args.n, args.scale, args.calib, args.workers, args.n_frames, args.seed, args.root)


if __name__ == "__main__":
    sys.exit(main())
