"""Fusion, masks and the worn view on synthetic sets: prints the issue-10 numbers.

    python bench/bench_fusion.py SET [SET ...] [--frame 1] [--limit N] [--ids 000003 ...]
                                 [--per-view] [--per-recording] [--dump DIR] [--register]
                                 [--no-timing] [--no-transparent] [--seg 'work_width=0,hand_reach=0']

Each SET is a folder written by ``fillmass synth`` (its ``_gt/`` is read here, never by the
estimators). Printed per set:

- mask IoU of the ``depth`` segmenter against the visible ground truth (views whose true mask
  has >= 50 px), median over views and recordings: opaque / transparent containers, per
  container kind and transparency, per view (``--per-view``), with the share of views that
  failed (IoU 0);
- the median (over recordings) of the median distance of the fused container points to the true
  surface, from the depth masks and from the ground-truth masks, and the share of points within
  3 mm and 10 mm;
- times per frame: back-projection (bare numpy, Open3D, ``view_cloud``), fusion of the three
  fixed views, the segmenter and the container points when the caller passes its clouds (as the
  pipeline does) and when the segmenter back-projects itself;
- per stage of one frame's fusion as the pipeline runs it (clouds of the 3 fixed views, table
  plane, masks given the clouds, container points) and their sum, in wall and CPU seconds
  (``time.process_time``: all threads of this process; on a shared machine the wall time grows
  with the load average, printed with it);
- with ``--register`` the worn view's pose errors.

``--dump DIR`` writes, per recording, the rgb of each view with the depth mask (green) and the
true mask's outline (red) for looking at failures.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from synthetic_truth import container_truth, select_recordings  # noqa: E402 (bench/)


def surface_distance(mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def o3d_backproject(fr, stride: int):
    import open3d as o3d

    K = fr.intrinsics.K
    intr = o3d.camera.PinholeCameraIntrinsic(fr.intrinsics.width, fr.intrinsics.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    d = np.nan_to_num(fr.depth, nan=0.0).astype(np.float32)
    pc = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(d), intr, fr.camera.world_to_camera,
                                                         depth_scale=1.0, depth_trunc=4.0, stride=stride)
    return np.asarray(pc.points)


def numpy_backproject(fr, stride: int) -> np.ndarray:
    """The bare vectorised back-projection (cached rays x depth, then to world), as Open3D's."""
    from recon.clouds import camera_rays

    xy = camera_rays(fr.intrinsics, stride)
    z = fr.depth[::stride, ::stride]
    ok = np.isfinite(z)
    pc = np.column_stack([xy[..., 0][ok] * z[ok], xy[..., 1][ok] * z[ok], z[ok]])
    T = fr.camera.camera_to_world
    return pc @ T[:3, :3].T + T[:3, 3]


CP_KW: dict = {}


def _med(v) -> float:
    return float(np.median(v)) if len(v) else float("nan")


def _dump(path: Path, frames, masks, gt_masks, title: str) -> None:
    """Per view, a crop around the true mask (x3): rgb with the depth mask (green) and the true
    outline (red), and the depth (black: invalid)."""
    import cv2

    tiles = []
    for n in sorted(masks):
        fr = frames[n]
        bgr = np.ascontiguousarray(fr.rgb[..., ::-1])
        over = bgr.copy()
        m = masks[n].mask
        if m is not None:
            over[m] = (0.5 * over[m] + np.array([0, 120, 0])).astype(np.uint8)
        g = gt_masks.get(n)
        if g is not None:
            cnt, _ = cv2.findContours(g.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(over, cnt, -1, (0, 0, 255), 1)
        d = fr.depth
        dv = np.zeros_like(bgr)
        if d is not None:
            dd = np.nan_to_num((np.clip(d, 0.3, 2.5) - 0.3) / 2.2 * 255, nan=0).astype(np.uint8)
            dv = cv2.applyColorMap(dd, cv2.COLORMAP_TURBO)
            dv[~np.isfinite(d)] = 0
        h, w = g.shape if g is not None else bgr.shape[:2]
        ys, xs = np.nonzero(g) if g is not None and g.any() else (np.array([h // 2]), np.array([w // 2]))
        cy, cx = int(np.median(ys)), int(np.median(xs))
        half = 60
        y0, x0 = min(max(0, cy - half), h - 2 * half), min(max(0, cx - half), w - 2 * half)
        crop = lambda im: cv2.resize(im[y0:y0 + 2 * half, x0:x0 + 2 * half], None, fx=2.5, fy=2.5,
                                     interpolation=cv2.INTER_NEAREST)
        tiles.append(np.hstack([crop(over), crop(dv)]))
    img = np.hstack(tiles)
    cv2.putText(img, title, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    cv2.imwrite(str(path), img)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--frame", type=int, default=1)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0, help="first N recordings of each set (0: all)")
    ap.add_argument("--ids", nargs="*", default=None)
    ap.add_argument("--per-view", action="store_true")
    ap.add_argument("--per-recording", action="store_true")
    ap.add_argument("--dump", type=Path, default=None)
    ap.add_argument("--register", action="store_true")
    ap.add_argument("--points", default="", help="container_points options, e.g. 'erode=3,min_confidence=0.5'")
    ap.add_argument("--no-timing", action="store_true", help="skip the back-projection timings")
    ap.add_argument("--no-transparent", action="store_true",
                    help="skip recon.transparent's stage after the depth segmenter (to compare the segmenter alone)")
    ap.add_argument("--seg", default="", help="DepthSegmenterConfig options, e.g. 'work_width=0,print_area=0.0'")
    a = ap.parse_args()
    for kv in filter(None, a.points.split(",")):
        k, v = kv.split("=")
        CP_KW[k.strip()] = float(v) if "." in v else int(v)

    import cv2
    import trimesh

    from fusion.fuse import view_frames
    from recon.clouds import CloudConfig, fit_table_plane, view_cloud
    from recon.masks import DepthSegmenterConfig, container_points, mask_iou, segment_container

    seg_kw = {}
    for kv in filter(None, a.seg.split(",")):
        k, v = kv.split("=")
        seg_kw[k.strip()] = float(v) if "." in v or "e" in v else int(v)
    seg_cfg = DepthSegmenterConfig(**seg_kw)
    from recon.pointfusion import FusionConfig, fuse_clouds

    print(f"cores: {os.cpu_count()}, frame {a.frame}, stride {a.stride}")
    if a.dump:
        a.dump.mkdir(parents=True, exist_ok=True)
    for root in a.sets:
        iou = {False: [], True: []}
        by_kind: dict[tuple, list] = defaultdict(list)
        by_view: dict[tuple, list] = defaultdict(list)
        dist = {"depth": [], "gt": []}
        within = {"depth": [], "gt": []}
        t = defaultdict(list)
        stage: dict[str, list] = defaultdict(list)
        reg = []
        recs = select_recordings(root, ids=a.ids, limit=a.limit)
        for rec in recs:
            gt_dir, scene, kind, transparent = container_truth(root, rec.id)
            frames, _ = view_frames(rec, a.frame)
            posed = {n: f for n, f in frames.items() if f.camera is not None and f.depth is not None}
            t0 = time.perf_counter()
            c0 = time.process_time()
            clouds = {n: view_cloud(f, config=CloudConfig(stride=a.stride)) for n, f in posed.items()}
            t1 = time.perf_counter()
            stage["clouds"].append((t1 - t0, time.process_time() - c0))
            fuse_clouds(clouds, config=FusionConfig(voxel=0.005))
            t["view_cloud"].append(t1 - t0)
            t["fusion"].append(time.perf_counter() - t0)
            if not a.no_timing:
                t3 = time.perf_counter()
                for f in posed.values():
                    o3d_backproject(f, a.stride)
                t["o3d"].append(time.perf_counter() - t3)
                t5 = time.perf_counter()
                for f in posed.values():
                    numpy_backproject(f, a.stride)
                t["bare"].append(time.perf_counter() - t5)
            P = np.concatenate([c.points for c in clouds.values()])
            N = np.concatenate([c.normals for c in clouds.values()])
            t8, c8 = time.perf_counter(), time.process_time()
            try:
                pl = fit_table_plane(P, N)
            except Exception as e:  # noqa: BLE001 - a bench reports and goes on
                print(f"  {rec.id}: no table plane ({e})")
                continue
            stage["plane"].append((time.perf_counter() - t8, time.process_time() - c8))
            t4, c4 = time.perf_counter(), time.process_time()
            if a.no_transparent:
                from recon.masks import segment_depth

                masks = segment_depth(posed, pl, config=seg_cfg, clouds=clouds, transparent=None)
            else:
                masks = segment_container(posed, method="depth", plane=pl, clouds=clouds, depth_config=seg_cfg)
            t["masks_given_clouds"].append(time.perf_counter() - t4)
            stage["masks"].append((time.perf_counter() - t4, time.process_time() - c4))
            if not a.no_timing:
                t6 = time.perf_counter()
                segment_container(posed, method="depth", plane=pl, depth_config=seg_cfg)
                t["masks_alone"].append(time.perf_counter() - t6)
            gt_masks = {}
            row = []
            for n, m in masks.items():
                g = cv2.imread(str(gt_dir / "masks" / f"{n}_rgb_visible_{a.frame:04d}.png"), 0) > 0
                gt_masks[n] = g
                if g.sum() < 50:
                    continue
                v = mask_iou(m.mask, g) if m.mask is not None else 0.0
                iou[transparent].append(v)
                by_kind[(kind, transparent)].append(v)
                by_view[(n, transparent)].append(v)
                row.append(f"{n} {v:.2f}" + ("" if m.status == "ok" else " (failed)"))
            solid = trimesh.load(gt_dir / "container_solid.ply", force="mesh")
            T = np.load(gt_dir / "container_poses.npy")[a.frame]
            dd = {}
            for key, ms in (("depth", masks), ("gt", gt_masks)):
                t7, c7 = time.perf_counter(), time.process_time()
                cp = container_points(clouds, ms, voxel=0.003, frames=posed, **CP_KW)
                if key == "depth":
                    t["container_points"].append(time.perf_counter() - t7)
                    stage["container_points"].append((time.perf_counter() - t7, time.process_time() - c7))
                if len(cp):
                    local = (cp.points - T[:3, 3]) @ T[:3, :3]
                    d = surface_distance(solid, local)
                    dist[key].append(float(np.median(d)))
                    within[key].append((float(np.mean(d < 0.003)), float(np.mean(d < 0.01))))
                    dd[key] = f"{np.median(d) * 1000:.1f} mm ({len(cp)} pts)"
            if a.per_recording:
                print(f"  {rec.id} {kind:<8}{' T' if transparent else '  '} held={scene.get('held')}: "
                      f"{', '.join(row)}; points {dd.get('depth', '-')} / gt {dd.get('gt', '-')}", flush=True)
            if a.dump:
                _dump(a.dump / f"{root.name}_{rec.id}.png", posed, masks, gt_masks,
                      f"{rec.id} {kind} {'transparent' if transparent else 'opaque'} " + " ".join(row))
            if a.register and "c4" in frames and frames["c4"].depth is not None:
                from recon.registration import pose_error, register_cloud

                fused = fuse_clouds(clouds, config=FusionConfig(voxel=0.005))
                H = np.array(scene["head_pose_ir1_to_world"])
                off = np.eye(4)
                off[:3, 3] = (-0.0148, -0.0003, -0.0004)  # rgb in the ir1 frame (D435_IMAGER_OFFSETS)
                f4 = frames["c4"]
                src = view_cloud(f4, config=CloudConfig(stride=a.stride))
                r = register_cloud(src.points, fused.points, source_colors=src.colors, target_colors=fused.colors,
                                   source_depth=f4.depth, source_intrinsics=f4.intrinsics)
                e = pose_error(r.pose, H @ off) if r.pose is not None else (np.inf, np.inf)
                reg.append((e[0], e[1], r.fitness, r.inlier_rmse, r.trusted, r.seconds))
        print(f"\n{root} ({len(recs)} recordings, frame {a.frame})")
        print("  | containers | views | median IoU | views IoU >= 0.5 | failed (IoU 0) |")
        print("  |---|---|---|---|---|")
        rows = [("opaque", iou[False]), ("transparent", iou[True])]
        rows += [(f"{k}{' (transparent)' if tr else ''}", v) for (k, tr), v in sorted(by_kind.items())]
        if a.per_view:
            rows += [(f"view {n}{' (transparent)' if tr else ' (opaque)'}", v) for (n, tr), v in sorted(by_view.items())]
        for name, v in rows:
            v = np.asarray(v)
            print(f"  | {name} | {len(v)} | {_med(v):.3f} | {np.mean(v >= 0.5) if len(v) else float('nan'):.2f} | "
                  f"{np.mean(v == 0) if len(v) else float('nan'):.2f} |")
        for key, name in (("depth", "depth masks"), ("gt", "ground-truth masks")):
            w = np.asarray(within[key]) if within[key] else np.full((1, 2), np.nan)
            print(f"  container points to the true surface, {name}: median {_med(dist[key]) * 1000:.2f} mm "
                  f"({len(dist[key])} recordings; within 3 / 10 mm: {np.median(w[:, 0]):.2f} / {np.median(w[:, 1]):.2f})")
        if not a.no_timing:
            print(f"  back-projection of 3 views (stride {a.stride}): bare numpy {_med(t['bare']):.4f} s, "
                  f"Open3D create_from_depth_image {_med(t['o3d']):.4f} s, view_cloud (with normals, edges, "
                  f"IR confidence) {_med(t['view_cloud']):.3f} s (median per frame)")
            print(f"  fusion of the 3 fixed views (clouds + voxel grid + outliers): {_med(t['fusion']):.3f} s; "
                  f"depth segmenter {_med(t['masks_given_clouds']):.3f} s given the clouds, "
                  f"{_med(t['masks_alone']):.3f} s alone; container points {_med(t['container_points']):.3f} s "
                  "(median per frame)")
        else:
            print(f"  depth segmenter given the clouds {_med(t['masks_given_clouds']):.3f} s; container points "
                  f"{_med(t['container_points']):.3f} s (median per frame)")
        names = ("clouds", "plane", "masks", "container_points")
        n_ok = min(len(stage[k]) for k in names)
        if n_ok:
            S = {k: np.asarray(stage[k][:n_ok]) for k in names}
            tot = sum(S.values())
            print(f"  one frame's fusion, stride {a.stride} (median per frame over {n_ok}; wall / CPU s; "
                  f"load average {os.getloadavg()[0]:.1f}):")
            print("  | stage | wall s | CPU s |")
            print("  |---|---|---|")
            for k in names:
                print(f"  | {k} | {np.median(S[k][:, 0]):.3f} | {np.median(S[k][:, 1]):.3f} |")
            print(f"  | total | {np.median(tot[:, 0]):.3f} | {np.median(tot[:, 1]):.3f} |")
        if reg:
            ok = [x[0] <= 2.0 and x[1] <= 0.01 for x in reg]
            print(f"  view-4 pose within 2 deg / 1 cm: {sum(ok)} of {len(reg)}; trusted {sum(x[4] for x in reg)}; "
                  f"median {np.median([x[5] for x in reg]):.1f} s")
            for x in reg:
                print(f"    err {x[0]:.2f} deg {x[1] * 100:.2f} cm, fitness {x[2]:.2f}, rmse {x[3] * 1000:.1f} mm, trusted {x[4]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
