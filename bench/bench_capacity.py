"""Capacity estimators on a synthetic set with exact ground truth; LoDE loop vs vectorised.

Make a set first (any seed; say which in the numbers you report):

    fillmass synth /tmp/cap_synth --n 24 --seed 7 --scale 0.5 --n-frames 3

then

    python bench/bench_capacity.py /tmp/cap_synth [--masks visible|amodal|depth] [--frames 0 1 2]
        [--estimators lode auto ...] [--points] [--lode-speed] [--cache DIR] [--ids 000000 ...]
        [--json OUT.json]

(``auto`` uses the points, when given, only to tell a transparent container: its depth misses
the fitted surface, and it gets a glass's walls.)

``--masks depth`` runs what ``fillmass estimate`` runs: :func:`fusion.pipeline.capacity_observation`
(the views' clouds, the table plane found from them, ``recon.masks``' depth masks and the
container points inside them); ``--cache DIR`` keeps those observations as ``DIR/<id>.npz``
(masks, cameras, points, table; plain arrays, read without pickle) so that a second run fits
again without recomputing the masks (delete the folder after changing ``recon/masks.py``).

Otherwise masks are the generator's ``_gt`` masks (``_gt/<id>/masks/c{n}_rgb_{visible,amodal}_NNNN.png``),
cameras the recording's own calibration (read with :mod:`fusion.ccm`), so this measures the
estimators on perfect segmentation. ``--points`` adds depth points: the recording's depth frames
back-projected inside the (eroded) ``_gt`` visible mask — through glass that is the background,
as a real depth camera gives. Ground truth is the generator's cavity capacity for every kind, so
boxes are scored with ``box_capacity="cavity"`` here (CCM's own annotation of boxes is the outer
volume; the difference is ~2 % for cardboard walls).

Prints the CORSMAL capacity score ``mean(exp(-|est - gt| / gt))`` (-1 scores 0) per estimator,
overall and per container kind, the median relative error, failures and seconds per recording,
and the time of the whole ``estimate_capacity`` call per recording (every estimator asked; the
silhouette estimators and ``auto`` share their fits within a call, so an estimator's own seconds
depend on which ran before it: the total is the number to compare), in wall and in CPU seconds
(``time.process_time``; with the load average: on a shared machine the CPU time is the number to
read), and ``auto``'s family (box or round) per true kind. ``--json`` keeps every recording's
estimates, statuses, reasons and times.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.ccm import open_recording  # noqa: E402
from calib.camera import Camera, Intrinsics  # noqa: E402
from recon.capacity import ESTIMATORS, CapacityObservation, FrameObservation, estimate_capacity  # noqa: E402
from recon.lode import lode_centroid, lode_scan  # noqa: E402

DEFAULT = ("lode", "lode_slices", "cylinder_silhouettes", "frustum_silhouettes", "box_silhouettes",
           "revolution_silhouettes", "auto")


def _ids(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "_gt").iterdir() if p.is_dir())


def observation(root: Path, rid: str, *, masks: str, frames: list[int], points: bool):
    rec = open_recording(root, rid)
    gt_dir = root / "_gt" / rid
    scene = json.loads((gt_dir / "scene.json").read_text())
    out = []
    for k in frames:
        cams, ms, pts = {}, {}, []
        for name in rec.rig.names:
            view = rec.rig[name]
            if not view.has_extrinsics:
                continue
            p = gt_dir / "masks" / f"{name}_rgb_{masks}_{k:04d}.png"
            if not p.exists():
                continue
            m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 0
            cam = view.camera("rgb")
            cams[name], ms[name] = cam, m
            if points and m.any():
                vis = cv2.imread(str(gt_dir / "masks" / f"{name}_rgb_visible_{k:04d}.png"),
                                 cv2.IMREAD_GRAYSCALE) > 0
                vis = cv2.erode(vis.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                depth = rec.frame(name, "depth", k)
                v, u = np.nonzero(vis & np.isfinite(depth))
                if len(u):
                    pts.append(cam.back_project(np.column_stack([u, v]).astype(float), depth[v, u]))
        out.append(FrameObservation(cams, ms, points=np.vstack(pts) if pts else None))
    return CapacityObservation(tuple(out)), scene


def save_observation(obs: CapacityObservation, path: Path) -> None:
    """Write an observation as plain arrays (``np.load`` without pickle reads it back)."""
    d: dict[str, np.ndarray] = {"n_frames": np.array(len(obs.frames))}
    for i, f in enumerate(obs.frames):
        names = sorted(f.masks)
        d[f"f{i}_views"] = np.array(names, dtype="U8")
        for v in names:
            c = f.cameras[v]
            d[f"f{i}_{v}_K"], d[f"f{i}_{v}_dist"] = c.K, c.dist
            d[f"f{i}_{v}_R"], d[f"f{i}_{v}_t"] = c.R, c.t
            d[f"f{i}_{v}_wh"] = np.array([c.width, c.height])
            d[f"f{i}_{v}_mask"] = np.asarray(f.masks[v], bool)
        if f.points is not None:
            d[f"f{i}_points"] = np.asarray(f.points, np.float32)
            if f.normals is not None:
                d[f"f{i}_normals"] = np.asarray(f.normals, np.float32)
        if f.table is not None:
            d[f"f{i}_table_n"], d[f"f{i}_table_d"] = np.asarray(f.table[0]), np.array(f.table[1])
        d[f"f{i}_point_stride"] = np.array(int(f.point_stride))
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **d)
    tmp.replace(path)


def load_observation(path: Path, frames: list[int] | None = None) -> CapacityObservation:
    z = np.load(path, allow_pickle=False)
    out = []
    for i in range(int(z["n_frames"])):
        if frames is not None and i not in frames:
            continue
        cams, masks = {}, {}
        for v in (str(x) for x in z[f"f{i}_views"]):
            w, h = (int(x) for x in z[f"f{i}_{v}_wh"])
            cams[v] = Camera(Intrinsics(z[f"f{i}_{v}_K"], w, h, z[f"f{i}_{v}_dist"]), z[f"f{i}_{v}_R"], z[f"f{i}_{v}_t"])
            masks[v] = z[f"f{i}_{v}_mask"]
        get = (lambda k: z[k].astype(float) if k in z else None)
        table = (z[f"f{i}_table_n"], float(z[f"f{i}_table_d"])) if f"f{i}_table_n" in z else None
        stride = int(z[f"f{i}_point_stride"]) if f"f{i}_point_stride" in z else 1
        out.append(FrameObservation(cams, masks, get(f"f{i}_points"), get(f"f{i}_normals"), table,
                                    point_stride=stride))
    return CapacityObservation(tuple(out))


def depth_observation(root: Path, rid: str, *, frames: list[int], cache: Path | None):
    """The pipeline's observation (depth masks) of a recording, from ``cache`` when there."""
    scene = json.loads((root / "_gt" / rid / "scene.json").read_text())
    path = None if cache is None else cache / f"{rid}_f{'-'.join(map(str, frames))}.npz"
    if path is not None and path.exists():
        return load_observation(path), scene
    from fusion.pipeline import capacity_observation

    obs, _notes = capacity_observation(open_recording(root, rid), frames=tuple(frames), masks="depth")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_observation(obs, path)
    return obs, scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path)
    ap.add_argument("--masks", choices=["visible", "amodal", "depth"], default="visible",
                    help="_gt visible / amodal masks, or the pipeline's depth masks (recon.masks)")
    ap.add_argument("--cache", type=Path, default=None, help="keep --masks depth observations here (npz)")
    ap.add_argument("--ids", nargs="+", default=None, help="only these recordings")
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--estimators", nargs="+", default=list(DEFAULT), choices=ESTIMATORS)
    ap.add_argument("--points", action="store_true",
                    help="give the estimators depth points (name the *_points estimators to run them)")
    ap.add_argument("--lode-speed", action="store_true", help="time the per-point loop port against the vectorised scan")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--json", type=Path, default=None,
                    help="write every recording's estimates (capacity, status, family, seconds) here")
    args = ap.parse_args()
    est = list(args.estimators)

    scores = defaultdict(lambda: defaultdict(list))
    rel = defaultdict(list)
    fails = defaultdict(int)
    secs = defaultdict(list)
    total, cpu = [], []
    family = defaultdict(lambda: defaultdict(int))  # auto's family (box / round) per true kind
    rows = []
    ids = args.ids or _ids(args.root)
    for rid in ids:
        if args.masks == "depth":
            obs, scene = depth_observation(args.root, rid, frames=args.frames, cache=args.cache)
        else:
            obs, scene = observation(args.root, rid, masks=args.masks, frames=args.frames, points=args.points)
        gt = scene["capacity_m3"]
        kind = scene["container"]["kind"]
        t0, c0 = time.perf_counter(), time.process_time()
        res = estimate_capacity(obs, estimators=est, box_capacity="cavity")
        total.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if "auto" in res:
            a = res["auto"]
            fam = "failed" if a.status != "ok" else ("box" if a.kind == "box" else "round")
            family[kind][fam] += 1
        rows.append({"id": rid, "kind": kind, "gt_m3": gt, "wall_s": total[-1], "cpu_s": cpu[-1],
                     "estimates": {n: {"capacity_m3": r.capacity, "status": r.status, "reason": r.reason,
                                       "kind": r.kind, "seconds": r.seconds} for n, r in res.items()}})
        line = [f"{rid} {kind:8s} gt {gt * 1e6:7.1f} mL"]
        for name, r in res.items():
            s = float(np.exp(-abs(r.capacity - gt) / gt)) if r.status == "ok" else 0.0
            scores[name][kind].append(s)
            scores[name]["all"].append(s)
            secs[name].append(r.seconds)
            if r.status == "ok":
                rel[name].append((r.capacity - gt) / gt)
            else:
                fails[name] += 1
            line.append(f"{name}={r.capacity * 1e6:.0f}" if r.status == "ok" else f"{name}=FAIL({r.reason[:40]})")
        if args.verbose:
            print(" ".join(line), flush=True)

    kinds = sorted({k for d in scores.values() for k in d if k != "all"})
    what = "depth masks (fusion.pipeline.capacity_observation), their points" if args.masks == "depth" else \
        f"_gt {args.masks} masks{', depth points' if args.points else ''}"
    print(f"\n{len(ids)} recordings of {args.root}, {what}, frames {args.frames}\n")
    head = "| estimator | score | " + " | ".join(kinds) + " | median rel. err. | failures | s / recording |"
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for name in est:
        d = scores[name]
        per = " | ".join(f"{np.mean(d[k]):.3f} (n={len(d[k])})" for k in kinds)
        med = np.median(rel[name]) if rel[name] else float("nan")
        print(f"| {name} | {np.mean(d['all']):.3f} | {per} | {med:+.3f} | {fails[name]} | {np.mean(secs[name]):.3f} |")
    if family:
        print("\nauto's family per true kind (box / round / failed): " + ", ".join(
            f"{k} {family[k]['box']}/{family[k]['round']}/{family[k]['failed']}" for k in sorted(family)))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    c = np.array(cpu)
    import os

    print(f"\nestimate_capacity CPU (time.process_time): {c.mean():.3f} s / recording (median "
          f"{np.median(c):.3f}, max {c.max():.3f}); load average {os.getloadavg()[0]:.1f}")
    t = np.array(total)
    print(f"\nestimate_capacity, all {len(est)} estimators together: {t.mean():.3f} s / recording "
          f"(median {np.median(t):.3f}, max {t.max():.3f}; {len(args.frames)} frame(s), "
          f"{obs.frames[0].masks[next(iter(obs.frames[0].masks))].shape[::-1] if obs.frames and obs.frames[0].masks else '?'} px)")

    if args.lode_speed:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from tests.recon.test_lode import lode_loop_reference

        obs, _ = observation(args.root, ids[0], masks=args.masks, frames=[args.frames[0]], points=False)
        f = obs.frames[0]
        names = [n for n in ("c1", "c2") if n in f.masks]
        cams, masks = [f.cameras[n] for n in names], [f.masks[n] for n in names]
        c = lode_centroid(cams, masks)
        t = time.perf_counter()
        fast = lode_scan(cams, masks, c)
        n_fast = 20
        t = time.perf_counter()
        for _ in range(n_fast):
            fast = lode_scan(cams, masks, c)
        t_fast = (time.perf_counter() - t) / n_fast
        t = time.perf_counter()
        width, height, *_ = lode_loop_reference(cams, masks, c)
        t_loop = time.perf_counter() - t
        same = width == fast.width and height == fast.height
        print(f"\nLoDE on {ids[0]} (c1, c2): loop {t_loop:.2f} s, vectorised {t_fast * 1000:.1f} ms "
              f"({t_loop / t_fast:.0f}x), same width and height: {same}")


if __name__ == "__main__":
    main()
