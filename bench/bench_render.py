"""Time the synthetic renderer (one CCM-like recording = 4 views x 10 frames at 1280x720) and
measure its depth noise against the stereo model.

Example::

    .venv/bin/python bench/bench_render.py --recordings 3

Prints, per recording, the wall-clock and CPU time of the static layers (room, table, person:
cast and shaded once per imager) and of the frames (moving parts, compositing, sensor models),
with the rays cast. The machine's load average is printed too: the development machine has two
cores shared with other jobs, so wall time there overstates the cost on an idle machine.

Then renders a wall facing ir1 of the real c1 calibration (a 320x160 centre crop at the real
focal length) at several distances and prints the measured depth standard deviation and mean
against ``sqrt(sigma_z^2 + 1/12) mm`` (stereo model plus 1 mm quantisation).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import tyro

from calib import Rig, read_ccm_calibration
from recon import render
from recon.containers import ccm_container
from calib import Intrinsics, View
from recon.render import ViewRenderer
from recon.scene import Scene, SceneObject, Surface, pose_matrix, random_scene, rig_for_scene
from recon.sensor import SensorConfig, depth_noise_std

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CALIB = REPO.parent / "shared" / "data" / "ccm_id12_0000" / "calib"

# (container id, filling, fraction): a clear glass with water (the costliest: peeled rays),
# a box with pasta, a cup with rice, a stemmed glass empty.
CASES = [(4, "water", 0.9), (8, "pasta", 0.5), (1, "rice", 0.9), (5, "none", 0.0)]


def noise_table(view: View, distances=(0.5, 1.0, 1.5, 2.0, 3.0)) -> None:
    """Depth statistics of a wall facing ir1 at known distances (real focal length)."""
    import trimesh

    intr = {}
    for k in view.imagers:
        K = np.array(view.intrinsics[k].K)
        K[0, 2] -= int(K[0, 2]) - 160
        K[1, 2] -= int(K[1, 2]) - 80
        intr[k] = Intrinsics(K=K, width=320, height=160)
    v = View(name=view.name, intrinsics=intr, extrinsics=view.extrinsics)
    cam = v.camera("ir1")
    sensor = SensorConfig()
    print(f"\ndepth on a wall facing ir1 (f = {cam.K[0, 0]:.1f} px, B = {sensor.baseline} m, "
          f"subpixel = {sensor.subpixel} px), 3 frames of 320x160:")
    print(f"{'z (m)':>6s} {'model sigma (mm)':>17s} {'+quant. (mm)':>13s} {'measured (mm)':>14s} "
          f"{'ratio':>6s} {'mean - z (mm)':>14s} {'valid':>6s}")
    for z0 in distances:
        slab = trimesh.creation.box(extents=(8.0, 8.0, 0.02))
        slab.apply_translation([0, 0, z0 + 0.01])
        slab.apply_transform(cam.camera_to_world)
        c = ccm_container(9)
        far = pose_matrix(np.eye(3), cam.center + 30 * cam.R[2])
        scene = Scene(container=c, poses=far[None], filling_type="none", filling_fraction=0.0,
                      objects=(SceneObject("wall", slab, Surface((0.7, 0.7, 0.7), 0.7)),
                               SceneObject("container", c.solid_mesh(), Surface(), role="container")),
                      head_pose=np.eye(4))
        r = ViewRenderer(scene, v, rng=np.random.default_rng(0), sensor=sensor)
        d = np.concatenate([r.render(0).depth.ravel() for _ in range(3)]).astype(float)
        ok = d[d > 0]
        sig = 1000 * depth_noise_std(z0, focal=cam.K[0, 0], baseline=sensor.baseline,
                                     subpixel=sensor.subpixel)
        model = np.sqrt(sig**2 + 1 / 12)
        print(f"{z0:6.2f} {sig:17.2f} {model:13.2f} {ok.std():14.2f} {ok.std() / model:6.2f} "
              f"{ok.mean() - z0 * 1000:14.2f} {ok.size / d.size:6.1%}")


def main(recordings: int = 4, frames: int = 10, seed: int = 0, calib: Path = DEFAULT_CALIB,
         scale: float = 1.0) -> None:
    """Render ``recordings`` recordings and print their timings.

    Args:
        recordings: How many (cycling through a glass with water, a box, a cup, a wine glass).
        frames: Frames per recording.
        seed: Random seed.
        calib: Folder with the CCM calibration pickles c1..c4.
        scale: Fraction of 1280x720.
    """
    rig0 = Rig({f"c{i}": read_ccm_calibration(calib / f"c{i}_calib.pickle") for i in range(1, 5)})
    rays = {"n": 0}
    cast = render._Geometry.cast

    def counting_cast(self, origins, dirs):
        rays["n"] += len(dirs)
        return cast(self, origins, dirs)

    render._Geometry.cast = counting_cast
    print(f"cores: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}")
    print(f"{'recording':30s} {'static wall/cpu s':>18s} {'frames wall/cpu s':>18s} "
          f"{'1 thread wall/cpu s':>20s} {'Mrays':>6s} {'2 threads wall/cpu s':>21s}")
    totals = []
    for k in range(recordings):
        cid, filling, frac = CASES[k % len(CASES)]
        rng = np.random.default_rng(seed + k)
        scene = random_scene(rng, container=ccm_container(cid), filling_type=filling,
                             filling_fraction=frac, n_frames=frames)
        rig = rig_for_scene(rig0, scene)
        rays["n"] = 0
        st_w = st_c = fr_w = fr_c = 0.0
        shared: dict = {}
        for view in rig:
            w0, c0 = time.perf_counter(), time.process_time()
            r = ViewRenderer(scene, view, rng=rng, scale=scale, _frames=shared)
            w1, c1 = time.perf_counter(), time.process_time()
            for f in range(frames):
                r.render(f)
            w2, c2 = time.perf_counter(), time.process_time()
            st_w += w1 - w0
            st_c += c1 - c0
            fr_w += w2 - w1
            fr_c += c2 - c1
        mrays = rays["n"] / 1e6
        w0, c0 = time.perf_counter(), time.process_time()
        render.render_recording(scene, rig0, rng=rng, scale=scale, workers=2)
        par_w, par_c = time.perf_counter() - w0, time.process_time() - c0
        name = f"{scene.container.name} + {filling}"
        totals.append((st_w + fr_w, st_c + fr_c, par_w, par_c))
        print(f"{name:30s} {st_w:8.2f} / {st_c:6.2f}   {fr_w:8.2f} / {fr_c:6.2f}   "
              f"{st_w + fr_w:9.2f} / {st_c + fr_c:6.2f}   {mrays:6.1f} {par_w:10.2f} / {par_c:6.2f}")
    w = np.array(totals).reshape(-1, 4)
    if len(w):
        print(f"mean per recording ({len(rig0)} views x {frames} frames, scale {scale}): "
              f"1 thread {w[:, 0].mean():.2f} s wall / {w[:, 1].mean():.2f} s CPU; "
              f"render_recording(workers=2) {w[:, 2].mean():.2f} s wall / {w[:, 3].mean():.2f} s "
              f"CPU; load average after: {os.getloadavg()[0]:.2f}")
    render._Geometry.cast = cast
    noise_table(rig0["c1"])


if __name__ == "__main__":
    tyro.cli(main)
