"""Container points against the true surface on synthetic sets: accuracy and where the error comes from.

    python bench/bench_points.py SET [SET ...] [--frame 1] [--limit N] [--stride 2] [--voxel 0.003]
                                 [--masks gt depth] [--decompose] [--views] [--per-recording]
                                 [--after 'align=1;align=1,align_sigma=0.003:0.005']

Each SET is a folder written by ``fillmass synth``; its ``_gt/`` (true masks, container mesh and
poses, the true camera poses and depth scales in ``scene.json``) is read here only, never by the
code under test. Printed per set and mask source (``gt``: the true visible masks; ``depth``: the
``depth`` segmenter):

- the fused container points (:func:`recon.masks.container_points` with ``frames=``, as the
  pipeline calls it, with the options of ``--before``, by default ``align=0``, and again with
  those of ``--after``) to the true surface
  (``_gt/<id>/container_solid.ply`` posed by ``container_poses.npy``): the median over
  recordings of each recording's median and 90th percentile distance (mm), opaque / all, per
  kind, and (``--views``) from each single view and each pair of views; the same after the one
  translation of all the points that fits the truth best ("shape": the shape's error without
  its position, which no view can tell), and the median signed distance then (negative: inside
  the solid, by the closest face's outward normal);
- with ``--decompose`` (true masks eroded by 2 px, each view on its own, opaque containers):
  the median distance after removing, one after the other, with the truth, each source of error:
  the view's calibration error (the true extrinsics), its depth scale error, the constant bias
  along the viewing ray over the container (the median range error), the smooth part of the
  range error (a 15 px median filter at 1280 wide), leaving the white noise; and the share of
  points that are not the container's surface (range error > 2 cm or the ray misses the
  container): mixed pixels (within 3 px of the true outline at 1280 wide) and the rest (hand,
  background).

Numbers are development numbers on the sets named; the load average is printed with the times.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from itertools import combinations
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from synthetic_truth import container_truth, select_recordings  # noqa: E402 (bench/)


def _scene(mesh):
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                     o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return sc


def _dist(sc, local: np.ndarray) -> np.ndarray:
    import open3d as o3d

    return sc.compute_distance(o3d.core.Tensor(np.asarray(local, np.float32))).numpy().astype(np.float64)


def _shape_distance(sc, local: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Distances after the one translation of all the points that best fits the truth (robust
    point-to-plane): the error of the shape, without where it is (which no view can tell)."""
    import open3d as o3d

    t = np.zeros(3)
    q = np.asarray(local, np.float64)
    for _ in range(iterations):
        ans = sc.compute_closest_points(o3d.core.Tensor((q + t).astype(np.float32)))
        c = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        r = np.einsum("ij,ij->i", q + t - c, n)
        w = 1.0 / (1.0 + (r / 0.003) ** 2)
        H = (n * w[:, None]).T @ n
        H += 1e-3 * np.trace(H) * np.eye(3)
        t -= np.linalg.solve(H, (n * (w * r)[:, None]).sum(axis=0))
    return _dist(sc, q + t), _signed(sc, q + t)


def _signed(sc, local: np.ndarray) -> np.ndarray:
    """Signed distances (negative inside the solid, by the closest face's outward normal): their
    median tells a shrunk cloud."""
    import open3d as o3d

    q = np.asarray(local, np.float64)
    ans = sc.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
    c = ans["points"].numpy().astype(np.float64)
    n = ans["primitive_normals"].numpy().astype(np.float64)
    return np.einsum("ij,ij->i", q - c, n)


def _parse(s: str) -> dict:
    out = {}
    for kv in filter(None, s.split(",")):
        k, v = kv.split("=")
        v = v.strip()
        if ":" in v:
            out[k.strip()] = tuple(float(x) for x in v.split(":"))
        else:
            out[k.strip()] = v if v.isalpha() else (float(v) if "." in v else int(v))
    return out


def _med(v) -> float:
    v = [x for x in v if np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def decompose_view(fr, cloud, gt_mask, solid, T_obj, true_w2c, depth_scale, dist_sc) -> dict:
    """Per-view error decomposition of the points inside the (eroded) true mask, with the truth.

    Returns median distances (m) after each successive correction and the outlier shares.
    """
    import cv2
    import open3d as o3d

    h, w = gt_mask.shape
    m = cv2.erode(gt_mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    px = cloud.pixels
    keep = m[px[:, 1], px[:, 0]]
    if keep.sum() < 30:
        return {}
    P = cloud.points[keep]
    uv = px[keep]
    cam = fr.camera
    pc = P @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]  # what the sensor measured
    Tinv = np.linalg.inv(T_obj)

    def dist_world(pw):
        return _dist(dist_sc, pw @ Tinv[:3, :3].T + Tinv[:3, 3])

    out = {"n": int(len(P))}
    d0 = dist_world(P)
    c2w_true = np.linalg.inv(true_w2c)
    pw_true = pc @ c2w_true[:3, :3].T + c2w_true[:3, 3]
    d1 = dist_world(pw_true)
    pc_s = pc / depth_scale
    pw_s = pc_s @ c2w_true[:3, :3].T + c2w_true[:3, 3]
    d2 = dist_world(pw_s)
    # The true range along each measured point's ray, from the true camera centre.
    rng_meas = np.linalg.norm(pc_s, axis=1)
    dirs_c = pc_s / rng_meas[:, None]
    dirs_w = dirs_c @ c2w_true[:3, :3].T
    org = np.broadcast_to(c2w_true[:3, 3], dirs_w.shape)
    # Ray-cast the posed solid (object -> world).
    V = np.asarray(solid.vertices) @ T_obj[:3, :3].T + T_obj[:3, 3]
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(np.asarray(solid.faces, np.uint32)))
    rays = np.hstack([org, dirs_w]).astype(np.float32)
    t_hit = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    e = rng_meas - t_hit  # range error along the ray (inf where the ray misses)
    surf = np.isfinite(e) & (np.abs(e) < 0.02)
    # Outline distance at 1280 wide.
    s = w / 1280.0
    dt_in = cv2.distanceTransform(gt_mask.astype(np.uint8), cv2.DIST_L2, 3)
    dt_out = cv2.distanceTransform((~gt_mask).astype(np.uint8), cv2.DIST_L2, 3)
    edge_d = np.minimum(dt_in, dt_out)[uv[:, 1], uv[:, 0]] / s
    mixed = ~surf & (edge_d <= 3.0)
    other = ~surf & ~mixed
    out.update(written=np.median(d0), true_calib=np.median(d1), no_scale=np.median(d2),
               mixed=float(mixed.mean()), other=float(other.mean()),
               d_surface_only=np.median(d2[surf]) if surf.any() else np.nan,
               d_written_surface_only=np.median(d0[surf]) if surf.any() else np.nan)
    if surf.sum() < 30:
        return out
    es = e[surf]
    bias = float(np.median(es))
    # Smooth part: median of the range error over a 15 px (1280 wide) window on the image grid.
    grid = np.full((h, w), np.nan, np.float32)
    us, vs = uv[surf, 0], uv[surf, 1]
    grid[vs, us] = es - bias
    k = max(3, int(round(15 * s)) | 1)
    filled = np.nan_to_num(grid, nan=0.0)
    cnt = cv2.boxFilter(np.isfinite(grid).astype(np.float32), -1, (k, k), normalize=False)
    smooth = cv2.boxFilter(filled, -1, (k, k), normalize=False) / np.maximum(cnt, 1)
    sm = smooth[vs, us].astype(np.float64)
    white = es - bias - sm
    t_s = t_hit[surf]
    d_s = dirs_w[surf]
    o_s = org[surf]

    def dist_range(r):
        return dist_world(o_s + d_s * r[:, None])

    out.update(
        bias_mm=bias * 1000,
        no_bias=np.median(dist_range(t_s + es - bias)),
        no_smooth=np.median(dist_range(t_s + white)),
        white_std_mm=float(np.std(white)) * 1000,
        smooth_std_mm=float(np.std(sm)) * 1000,
        ray_err_mm=float(np.median(np.abs(es))) * 1000,
        ray_bias_after_scale_mm=bias * 1000,
        calib_shift_mm=float(np.linalg.norm(np.median(P - pw_true, axis=0))) * 1000,
        range_m=float(np.median(pc[:, 2])),
    )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--frame", type=int, default=1)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--voxel", type=float, default=0.003)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--ids", nargs="*", default=None)
    ap.add_argument("--masks", nargs="+", default=["gt", "depth"], choices=["gt", "depth"])
    ap.add_argument("--before", default="align=0", help="container_points options of the baseline (default: the "
                    "points without the alignment between views)")
    ap.add_argument("--after", default="", help="container_points options to compare, e.g. 'align=1,align_sigma=0.003:0.005'; several separated by ';'")
    ap.add_argument("--decompose", action="store_true")
    ap.add_argument("--views", action="store_true", help="also single views and pairs")
    ap.add_argument("--per-recording", action="store_true")
    a = ap.parse_args()
    before = _parse(a.before)
    afters = [(f"after{i + 1}" if ";" in a.after else "after", _parse(x)) for i, x in enumerate(a.after.split(";"))] if a.after else []

    import cv2
    import trimesh

    from fusion.fuse import view_frames
    from recon.clouds import CloudConfig, fit_table_plane, view_cloud
    from recon.masks import container_points, segment_container

    print(f"cores {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, frame {a.frame}, stride {a.stride}, "
          f"voxel {a.voxel}; before {before or 'defaults'}; " + "; ".join(f"{n} {kw}" for n, kw in afters))
    for root in a.sets:
        recs = select_recordings(root, ids=a.ids, limit=a.limit)
        res: dict[tuple, list] = defaultdict(list)  # (masks, config, group) -> [(median, p90)]
        dec: list[dict] = []
        times: dict[str, list] = defaultdict(list)
        for rec in recs:
            gt_dir, scene, kind, transparent = container_truth(root, rec.id)
            frames, _ = view_frames(rec, a.frame)
            posed = {n: f for n, f in frames.items() if f.camera is not None and f.depth is not None}
            clouds = {n: view_cloud(f, config=CloudConfig(stride=a.stride)) for n, f in posed.items()}
            solid = trimesh.load(gt_dir / "container_solid.ply", force="mesh")
            T = np.load(gt_dir / "container_poses.npy")[a.frame]
            dsc = _scene(solid)
            gt_masks = {n: cv2.imread(str(gt_dir / "masks" / f"{n}_rgb_visible_{a.frame:04d}.png"), 0) > 0
                        for n in posed}
            allm = {"gt": gt_masks}
            if "depth" in a.masks:
                P = np.concatenate([c.points for c in clouds.values()])
                N = np.concatenate([c.normals for c in clouds.values()])
                try:
                    pl = fit_table_plane(P, N)
                    allm["depth"] = segment_container(posed, method="depth", plane=pl, clouds=clouds)
                except Exception as e:  # noqa: BLE001 - a bench reports and goes on
                    print(f"  {rec.id}: no depth masks ({e})")
            if a.decompose and not transparent:
                for n, f in posed.items():
                    tv = scene["calibration"]["views"][n]["true_world_to_camera"]["rgb"]
                    ds = scene["sensor"]["views"][n]["depth_scale"]
                    d = decompose_view(f, clouds[n], gt_masks[n], solid, T, np.array(tv), ds, dsc)
                    if d:
                        d.update(view=n, rec=rec.id, kind=kind)
                        dec.append(d)
            line = []
            for mk in a.masks:
                if mk not in allm:
                    continue
                ms = allm[mk]
                configs = [("before", before)] + afters
                for cname, kw in configs:
                    subsets = [tuple(posed)]
                    if a.views:
                        subsets += [(n,) for n in posed] + list(combinations(posed, 2))
                    for sub in subsets:
                        t0, c0 = time.perf_counter(), time.process_time()
                        cp = container_points({n: clouds[n] for n in sub}, {n: ms[n] for n in sub if n in ms},
                                              voxel=a.voxel, frames={n: posed[n] for n in sub}, **kw)
                        if len(sub) == len(posed):
                            times[(mk, cname)].append((time.perf_counter() - t0, time.process_time() - c0))
                        if not len(cp):
                            continue
                        local = (cp.points - T[:3, 3]) @ T[:3, :3]
                        d = _dist(dsc, local)
                        ds, sg = _shape_distance(dsc, local) if len(local) >= 30 else (d, d * np.nan)
                        r = (float(np.median(d)), float(np.percentile(d, 90)), float(np.median(ds)),
                             float(np.percentile(ds, 90)), float(np.median(sg)))
                        grp = "all" if len(sub) == len(posed) else f"{len(sub)} view{'s' if len(sub) > 1 else ''}"
                        keys = [(mk, cname, grp + (" transparent" if transparent else " opaque")), (mk, cname, grp)]
                        if len(sub) == len(posed):
                            keys.append((mk, cname, f"kind {kind}{' T' if transparent else ''}"))
                        for kk in keys:
                            res[kk].append(r)
                        if len(sub) == len(posed):
                            line.append(f"{mk}/{cname} {r[0] * 1000:.2f}/{r[1] * 1000:.1f} (shape {r[2] * 1000:.2f})")
            if a.per_recording:
                print(f"  {rec.id} {kind:<8}{'T' if transparent else ' '} " + "  ".join(line), flush=True)
        print(f"\n{root} ({len(recs)} recordings, frame {a.frame}); load average {os.getloadavg()[0]:.1f}")
        print("  median over recordings of each recording's median / p90 distance (mm); 'shape': after the one\n"
              "  translation of all the points that best fits the truth; 'signed': median signed distance then, negative\n"
              "  inside the solid (a shrunk cloud)")
        print("  | masks | points | group | recordings | median | p90 | shape median | shape p90 | shape signed (- inside) |")
        print("  |---|---|---|---|---|---|---|---|---|")
        for (mk, cname, grp), v in sorted(res.items(), key=lambda kv: (kv[0][0], kv[0][2], kv[0][1])):
            v = np.asarray(v) * 1000
            print(f"  | {mk} | {cname} | {grp} | {len(v)} | {np.median(v[:, 0]):.2f} | {np.median(v[:, 1]):.2f} | "
                  f"{np.median(v[:, 2]):.2f} | {np.median(v[:, 3]):.2f} | {np.nanmedian(v[:, 4]):+.2f} |")
        for (mk, cname), v in sorted(times.items()):
            v = np.asarray(v)
            print(f"  container_points time, {mk} masks, {cname}: median {np.median(v[:, 0]):.3f} s wall, "
                  f"{np.median(v[:, 1]):.3f} s CPU per frame")
        if dec:
            print("\n  Error decomposition (opaque, true masks eroded 2 px, single views; median over views, mm):")
            keys = ["written", "true_calib", "no_scale", "no_bias", "no_smooth"]
            names = ["as measured", "true extrinsics", "+ no depth scale error", "+ no ray bias",
                     "+ no smooth error (white only)"]
            for k, nm in zip(keys, names):
                print(f"    {nm:<32} {_med([d.get(k, np.nan) for d in dec]) * 1000:.2f}")
            print(f"    surface points only, as measured {_med([d.get('d_written_surface_only', np.nan) for d in dec]) * 1000:.2f}; "
                  f"no calib/scale {_med([d.get('d_surface_only', np.nan) for d in dec]) * 1000:.2f}")
            for k, nm in (("calib_shift_mm", "calibration shift of the points |median|"),
                          ("bias_mm", "ray bias after scale (signed median)"),
                          ("ray_err_mm", "median |range error| (surface pts)"),
                          ("smooth_std_mm", "smooth part std"), ("white_std_mm", "white part std"),
                          ("range_m", "range (m)")):
                vals = [d.get(k, np.nan) for d in dec]
                absv = [abs(x) for x in vals]
                print(f"    {nm:<40} median {_med(vals):.2f} (|.| {_med(absv):.2f})")
            print(f"    share of points: mixed (<= 3 px of the outline, off the surface) {_med([d['mixed'] for d in dec]):.3f} "
                  f"(mean {np.mean([d['mixed'] for d in dec]):.3f}), other off-surface {_med([d['other'] for d in dec]):.3f} "
                  f"(mean {np.mean([d['other'] for d in dec]):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
