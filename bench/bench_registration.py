"""The worn view (c4) registered to the fixed views' fused cloud, against the synthetic truth.

    python bench/bench_registration.py SET [SET ...] [--n 12] [--frame middle] [--method gravity|features]
        [--cache DIR] [--config "yaw_step_deg=4.0;fine_search=False"] [--json OUT.json]

Each SET is a folder written by ``fillmass synth``; its ``_gt/<id>/scene.json`` gives the worn
camera's true pose (``head_pose_ir1_to_world``, the ir1 imager; the rgb imager sits at
``D435_IMAGER_OFFSETS['rgb']`` from it). The estimator never sees ``_gt``. The inputs of the
registration are what ``fillmass fuse`` hands it (the fused scene of views 1-3 at 1 cm, the table
plane, c4's cloud in its camera frame at stride 2, its depth and intrinsics); ``--cache`` keeps
them between runs, so that only the registration is timed. Printed per set: recordings within
2 deg and 1 cm, the median rotation and translation errors, the time per registration, and the
precision / recall of ``trusted`` against "really within 2 deg and 1 cm"; then one line per
recording (errors, fitness, inlier RMSE, the trust signals).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def true_rgb_pose(scene: dict) -> np.ndarray:
    from recon.synthetic.scene import D435_IMAGER_OFFSETS

    H = np.array(scene["head_pose_ir1_to_world"], dtype=np.float64)
    off = np.eye(4)
    off[:3, 3] = D435_IMAGER_OFFSETS["rgb"]
    return H @ off


def inputs(rec, k, cache: Path | None):
    """What the pipeline gives the registration for one recording (cached as .npz)."""
    f = None if cache is None else cache / f"{rec.id}_{k}.npz"
    if f is not None and f.is_file():
        z = np.load(f)
        return {key: z[key] for key in z.files}
    from fusion.fuse import view_frames
    from recon.clouds import CloudConfig, fit_table_plane, view_cloud
    from recon.pointfusion import FusionConfig, fuse_clouds

    frames, _ = view_frames(rec, k)
    posed = {n: fr for n, fr in frames.items() if fr.camera is not None and fr.depth is not None}
    ccfg = CloudConfig(stride=2)
    clouds = {n: view_cloud(fr, config=ccfg) for n, fr in posed.items()}
    P = np.concatenate([c.points for c in clouds.values()])
    N = np.concatenate([c.normals for c in clouds.values()])
    plane = fit_table_plane(P, N)
    scene = fuse_clouds(clouds, config=FusionConfig(voxel=0.01, outliers="statistical", normals="grid"))
    f4 = frames["c4"]
    src = view_cloud(f4, config=ccfg)
    K = f4.intrinsics.K
    d = dict(tp=scene.points, tc=scene.colors, tn=scene.normals, tv=scene.view, org=scene.origins,
             sp=src.points, sc=src.colors,
             sn=src.normals, depth=f4.depth, K=K, wh=np.array([f4.intrinsics.width, f4.intrinsics.height]),
             plane=np.r_[plane.normal, plane.offset],
             rgb4=f4.rgb)
    for n in ("c1", "c2", "c3"):
        if n in posed:
            d[f"cam_{n}"] = posed[n].camera.world_to_camera
            d[f"K_{n}"] = posed[n].intrinsics.K
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(f, **d)
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--n", type=int, default=0, help="first N recordings of each set (0: all)")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--frame", default="middle")
    ap.add_argument("--method", default="gravity", choices=("gravity", "features"))
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--json", type=Path, default=None, help="write every row (errors, signals) here")
    ap.add_argument("--config", default="", help="RegistrationConfig fields, as key=value[;key=value] (Python literals)")
    a = ap.parse_args()

    from calib.camera import Intrinsics
    from fusion.ccm import list_recordings
    from fusion.fuse import choose_frame
    from recon.clouds import Plane
    from recon.registration import RegistrationConfig, pose_error, register_cloud

    import ast

    kw = {}
    for item in filter(None, a.config.split(";")):
        key, val = item.split("=", 1)
        kw[key.strip()] = ast.literal_eval(val.strip())
    dump = {}
    for root in a.sets:
        recs = list_recordings(root).recordings
        recs = recs[a.start:a.start + a.n] if a.n else recs[a.start:]
        rows = []
        for rec in recs:
            scene = json.loads((root / "_gt" / rec.id / "scene.json").read_text())
            truth = true_rgb_pose(scene)
            k = choose_frame(rec.frame_count("c4", "rgb"), int(a.frame) if a.frame.isdigit() else a.frame)
            d = inputs(rec, k, None if a.cache is None else a.cache / root.name)
            w, h = (int(x) for x in d["wh"])
            intr = Intrinsics(K=d["K"], width=w, height=h)
            pl = Plane(normal=d["plane"][:3], offset=float(d["plane"][3]), inlier_rms=0.0)
            t0 = time.perf_counter()
            c0 = time.process_time()
            if a.method == "features":
                r = register_cloud(d["sp"], d["tp"], source_colors=d["sc"], target_colors=d["tc"],
                                   source_depth=d["depth"], source_intrinsics=intr,
                                   config=RegistrationConfig(method="features"))
            else:
                r = register_cloud(d["sp"], d["tp"], source_colors=d["sc"], target_colors=d["tc"],
                                   source_depth=d["depth"], source_intrinsics=intr, target_normals=d["tn"],
                                   source_normals=d["sn"], plane=pl, config=RegistrationConfig(**kw),
                                   target_view=d.get("tv"), target_origins=d.get("org"))
            dt = time.perf_counter() - t0
            dc = time.process_time() - c0
            e = pose_error(r.pose, truth) if r.pose is not None else (float("inf"), float("inf"))
            rows.append(dict(id=rec.id, rot=e[0], trans=e[1], fit=r.fitness, rmse=r.inlier_rmse,
                             trusted=r.trusted, s=dt, cpu=dc, signals=r.signals, reason=r.reason))
        tr = np.array([x["trusted"] for x in rows])
        print(f"\n{root} ({len(rows)} recordings, frame {a.frame}, method {a.method}; "
              f"load average {os.getloadavg()[0]:.1f})")
        print(f"  median error {np.median([x['rot'] for x in rows]):.2f} deg, "
              f"{np.median([x['trans'] for x in rows]) * 100:.2f} cm; median {np.median([x['s'] for x in rows]):.2f} s "
              f"wall (max {max(x['s'] for x in rows):.2f}), {np.median([x['cpu'] for x in rows]):.2f} s CPU per registration")
        for deg, cm in ((2.0, 1.0), (5.0, 2.0)):
            ok = np.array([x["rot"] <= deg and x["trans"] <= cm / 100 for x in rows])
            prec = (ok & tr).sum() / max(tr.sum(), 1)
            rec_ = (ok & tr).sum() / max(ok.sum(), 1)
            print(f"  within {deg:g} deg / {cm:g} cm: {ok.sum()} of {len(rows)}; trusted {tr.sum()}: precision "
                  f"{prec:.2f} ({(ok & tr).sum()}/{tr.sum()}), recall {rec_:.2f} ({(ok & tr).sum()}/{ok.sum()})")
        if not a.quiet:
            for x in rows:
                sig = " ".join(f"{k}={v:.3g}" for k, v in (x["signals"] or {}).items())
                print(f"    {x['id']}: err {x['rot']:6.2f} deg {x['trans'] * 100:6.2f} cm, fitness {x['fit']:.2f}, "
                      f"rmse {x['rmse'] * 1000:.1f} mm, trusted {int(x['trusted'])}, {x['s']:.1f} s ({x['cpu']:.1f} CPU)  {sig}")
        dump[str(root)] = [{k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in x.items()} for x in rows]
    if a.json is not None:
        a.json.write_text(json.dumps(dump, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
