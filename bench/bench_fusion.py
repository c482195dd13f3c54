"""Fusion, masks and the worn view on synthetic sets: prints the issue-10 numbers.

    python bench/bench_fusion.py SET [SET ...] [--frame 1] [--register] [--threads 2]

Each SET is a folder written by ``fillmass synth`` (its ``_gt/`` is read here, never by the
estimators). Printed per set: median mask IoU of the ``depth`` segmenter against the visible
ground truth (opaque / transparent containers, over views and recordings), the median distance
of the fused container points (from the depth masks, and from the ground-truth masks) to the
true surface, the time of back-projection (vectorised numpy vs Open3D) and of the fusion of the
three fixed views, and with ``--register`` the worn view's pose errors.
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--frame", type=int, default=1)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--register", action="store_true")
    a = ap.parse_args()

    import cv2
    import trimesh

    from fusion.ccm import list_recordings
    from fusion.fuse import view_frames
    from recon.clouds import CloudConfig, fit_table_plane, view_cloud
    from recon.masks import container_points, mask_iou, segment_container
    from recon.pointfusion import FusionConfig, fuse_clouds
    from recon.registration import pose_error, register_cloud

    print(f"cores: {os.cpu_count()}, frame {a.frame}, stride {a.stride}")
    for root in a.sets:
        iou = {False: [], True: []}
        dist_depth, dist_gt, t_np, t_o3d, t_fuse, t_masks, reg, t_bare = [], [], [], [], [], [], [], []
        recs = list_recordings(root).recordings
        for rec in recs:
            gt_dir = root / "_gt" / rec.id
            scene = json.loads((gt_dir / "scene.json").read_text())
            transparent = bool(scene["container"]["transparent"])
            frames, _ = view_frames(rec, a.frame)
            posed = {n: f for n, f in frames.items() if f.camera is not None and f.depth is not None}
            t0 = time.perf_counter()
            clouds = {n: view_cloud(f, config=CloudConfig(stride=a.stride)) for n, f in posed.items()}
            t1 = time.perf_counter()
            fused = fuse_clouds(clouds, config=FusionConfig(voxel=0.005))
            t2 = time.perf_counter()
            t_np.append(t1 - t0)
            t_fuse.append(t2 - t0)
            t3 = time.perf_counter()
            for f in posed.values():
                o3d_backproject(f, a.stride)
            t_o3d.append(time.perf_counter() - t3)
            t5 = time.perf_counter()
            for f in posed.values():
                numpy_backproject(f, a.stride)
            t_bare.append(time.perf_counter() - t5)
            P = np.concatenate([c.points for c in clouds.values()])
            N = np.concatenate([c.normals for c in clouds.values()])
            try:
                pl = fit_table_plane(P, N)
            except Exception as e:  # noqa: BLE001 - a bench reports and goes on
                print(f"  {rec.id}: no table plane ({e})")
                continue
            t4 = time.perf_counter()
            masks = segment_container(posed, method="depth", plane=pl)
            t_masks.append(time.perf_counter() - t4)
            gt_masks = {}
            for n, m in masks.items():
                g = cv2.imread(str(gt_dir / "masks" / f"{n}_rgb_visible_{a.frame:04d}.png"), 0) > 0
                gt_masks[n] = g
                if g.sum() < 50:
                    continue
                iou[transparent].append(mask_iou(m.mask, g) if m.mask is not None else 0.0)
            solid = trimesh.load(gt_dir / "container_solid.ply", force="mesh")
            T = np.load(gt_dir / "container_poses.npy")[a.frame]
            for ms, acc in ((masks, dist_depth), (gt_masks, dist_gt)):
                cp = container_points(clouds, ms, voxel=0.003)
                if len(cp):
                    local = (cp.points - T[:3, 3]) @ T[:3, :3]
                    acc.append(float(np.median(surface_distance(solid, local))))
            if a.register and "c4" in frames and frames["c4"].depth is not None:
                H = np.array(scene["head_pose_ir1_to_world"])
                off = np.eye(4)
                off[:3, 3] = (-0.0148, -0.0003, -0.0004)  # rgb in the ir1 frame (D435_IMAGER_OFFSETS)
                f4 = frames["c4"]
                src = view_cloud(f4, config=CloudConfig(stride=a.stride))
                r = register_cloud(src.points, fused.points, source_colors=src.colors, target_colors=fused.colors,
                                   source_depth=f4.depth, source_intrinsics=f4.intrinsics)
                e = pose_error(r.pose, H @ off) if r.pose is not None else (np.inf, np.inf)
                reg.append((e[0], e[1], r.fitness, r.inlier_rmse, r.trusted, r.seconds))
        print(f"\n{root} ({len(recs)} recordings)")
        for t, name in ((False, "opaque"), (True, "transparent")):
            v = iou[t]
            print(f"  mask IoU, depth segmenter, {name:<11}: median {np.median(v) if v else float('nan'):.3f} "
                  f"over {len(v)} views")
        print(f"  container points to true surface, median of recordings: depth masks "
              f"{np.median(dist_depth) * 1000 if dist_depth else float('nan'):.2f} mm ({len(dist_depth)}), "
              f"ground-truth masks {np.median(dist_gt) * 1000 if dist_gt else float('nan'):.2f} mm ({len(dist_gt)})")
        print(f"  back-projection of 3 views (stride {a.stride}): bare numpy {np.median(t_bare):.4f} s, "
              f"Open3D create_from_depth_image {np.median(t_o3d):.4f} s, view_cloud (with normals, edges, "
              f"IR confidence) {np.median(t_np):.3f} s (median per frame)")
        print(f"  fusion of the 3 fixed views (clouds + voxel grid + outliers): {np.median(t_fuse):.3f} s; "
              f"depth segmenter {np.median(t_masks):.3f} s (median per frame)")
        if reg:
            ok = [x[0] <= 2.0 and x[1] <= 0.01 for x in reg]
            print(f"  view-4 pose within 2 deg / 1 cm: {sum(ok)} of {len(reg)}; trusted {sum(x[4] for x in reg)}; "
                  f"median {np.median([x[5] for x in reg]):.1f} s")
            for x in reg:
                print(f"    err {x[0]:.2f} deg {x[1] * 100:.2f} cm, fitness {x[2]:.2f}, rmse {x[3] * 1000:.1f} mm, trusted {x[4]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
