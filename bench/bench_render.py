"""Time the synthetic renderer (one CCM-like recording = 4 views x 10 frames at 1280x720) and
measure its depth noise against the stereo model.

Example::

    .venv/bin/python bench/bench_render.py --recordings 3

Prints, per recording, the wall-clock and CPU time of the static layers (room, table, person:
cast and shaded once per imager) and of the frames (moving parts, compositing, sensor models),
with the rays cast, the share of the frames spent registering depth to the rgb imager
(``align_depth``, the default ``SensorConfig.depth_registration="rgb"``), and the same views
rendered with ``depth_registration="ir1"`` (no registration). The machine's load average is
printed too: the development machine has two cores shared with other jobs, so wall time there
overstates the cost on an idle machine; CPU time (``time.process_time``, all threads) is the
steadier measure.

Then renders, with the clean sensor (``SensorConfig.ideal()``), a wall facing ir1 of the real c1 calibration (a 320x160 centre crop at the real
focal length) at several distances and prints the measured depth standard deviation and mean
against ``sqrt(sigma_z^2 + 1/12) mm`` (stereo model plus 1 mm quantisation), in the ir1 frame
and registered to the rgb imager (there against the exact rgb z of each pixel and
``sqrt(sigma_z^2 + 2/12) mm``: quantised in ir1, then again in rgb), with the holes.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import tyro

from calib import Rig, read_ccm_calibration
from recon.synthetic import render
from recon.synthetic.containers import ccm_container
from calib import Intrinsics, View
from recon.synthetic.render import ViewRenderer
from recon.synthetic.scene import Scene, SceneObject, Surface, pose_matrix, random_scene, rig_for_scene
from recon.synthetic.sensor import SensorConfig, depth_noise_std

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CALIB = REPO.parent / "shared" / "data" / "ccm_id12_0000" / "calib"

# (container id, filling, fraction): a clear glass with water (the costliest: peeled rays),
# a box with pasta, a cup with rice, a stemmed glass empty.
CASES = [(4, "water", 0.9), (8, "pasta", 0.5), (1, "rice", 0.9), (5, "none", 0.0)]


def noise_table(view: View, distances=(0.5, 1.0, 1.5, 2.0, 3.0)) -> None:
    """Depth statistics of a wall facing ir1 at known distances (real focal length)."""
    import trimesh

    def crop(k, w, h):
        K = np.array(view.intrinsics[k].K)
        K[0, 2] -= int(K[0, 2]) - w // 2
        K[1, 2] -= int(K[1, 2]) - h // 2
        return Intrinsics(K=K, width=w, height=h)

    # ir crops wider than the rgb one: the rgb crop sees only what ir1 measured.
    v = View(name=view.name, extrinsics=view.extrinsics,
             intrinsics={"rgb": crop("rgb", 320, 160), "ir1": crop("ir1", 400, 200),
                         "ir2": crop("ir2", 400, 200)})
    cam, rgb = v.camera("ir1"), v.camera("rgb")
    # The stereo model is the clean sensor's (the realistic one adds a smooth error on top).
    sensor = SensorConfig.ideal()
    print(f"\ndepth on a wall facing ir1 (f = {cam.K[0, 0]:.1f} px, B = {sensor.baseline} m, "
          f"subpixel = {sensor.subpixel} px), 3 frames; ir1: 400x200 in the ir1 frame, "
          f"rgb: 320x160 registered to rgb (vs the exact z of each rgb pixel):")
    print(f"{'z (m)':>6s} {'model sigma (mm)':>17s} | {'ir1: +quant.':>12s} {'measured':>9s} {'ratio':>6s} "
          f"{'mean - z':>9s} {'valid':>6s} | {'rgb: +2 quant.':>14s} {'measured':>9s} {'ratio':>6s} "
          f"{'mean err':>9s} {'holes':>6s}")
    v_, u_ = np.mgrid[0 : rgb.height, 0 : rgb.width]
    o, dirs = rgb.rays(np.column_stack([u_.ravel(), v_.ravel()]).astype(float))
    n = cam.R[2]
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
        sig = 1000 * depth_noise_std(z0, focal=cam.K[0, 0], baseline=sensor.baseline,
                                     subpixel=sensor.subpixel)
        row = f"{z0:6.2f} {sig:17.2f} |"
        for reg in ("ir1", "rgb"):
            r = ViewRenderer(scene, v, rng=np.random.default_rng(0),
                             sensor=replace(sensor, depth_registration=reg))
            d = np.stack([r.render(0).depth for _ in range(3)]).astype(float)
            if reg == "ir1":
                ok = d[d > 0]
                model = np.sqrt(sig**2 + 1 / 12)
                row += (f" {model:12.2f} {ok.std():9.2f} {ok.std() / model:6.2f} "
                        f"{ok.mean() - z0 * 1000:9.2f} {ok.size / d.size:6.1%} |")
            else:
                # Exact z of each rgb pixel on the wall (the plane z = z0 in ir1's frame).
                t = (z0 - (o - cam.center) @ n) / (dirs @ n)
                z_true = (1000 * t * (dirs @ rgb.R[2])).reshape(rgb.height, rgb.width)
                err = (d - z_true)[d > 0]
                model = np.sqrt(sig**2 + 2 / 12)
                row += (f" {model:14.2f} {err.std():9.2f} {err.std() / model:6.2f} {err.mean():9.2f} "
                        f"{np.mean(d == 0):6.2%}")
        print(row)


def main(recordings: int = 4, frames: int = 10, seed: int = 0, calib: Path = DEFAULT_CALIB,
         scale: float = 1.0, compare_ir1: bool = True) -> None:
    """Render ``recordings`` recordings and print their timings.

    Args:
        recordings: How many (cycling through a glass with water, a box, a cup, a wine glass).
        frames: Frames per recording.
        seed: Random seed.
        calib: Folder with the CCM calibration pickles c1..c4.
        scale: Fraction of 1280x720.
        compare_ir1: Also render each recording with depth in the ir1 frame (no registration).
    """
    rig0 = Rig({f"c{i}": read_ccm_calibration(calib / f"c{i}_calib.pickle") for i in range(1, 5)})
    rays = {"n": 0}
    cast = render._Geometry.cast
    align = render.align_depth
    spent = {"wall": 0.0, "cpu": 0.0}

    def counting_cast(self, origin, dirs, idx, **kwargs):
        rays["n"] += len(idx)  # rays traced (by Open3D or, for the room's boxes, in closed form)
        return cast(self, origin, dirs, idx, **kwargs)

    def timed_align(*args, **kwargs):
        w, c = time.perf_counter(), time.process_time()
        out = align(*args, **kwargs)
        spent["wall"] += time.perf_counter() - w
        spent["cpu"] += time.process_time() - c
        return out

    render._Geometry.cast = counting_cast
    render.align_depth = timed_align
    print(f"cores: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}")
    print("wall / CPU seconds; 1 thread = static + frames, views one after another")
    print(f"{'recording':24s} {'static':>13s} {'frames':>13s} {'of which align':>15s} "
          f"{'1 thread':>13s} {'Mrays':>6s} {'workers=2':>13s} {'1 thread, ir1':>14s}")
    totals = []
    for k in range(recordings):
        cid, filling, frac = CASES[k % len(CASES)]
        rng = np.random.default_rng(seed + k)
        scene = random_scene(rng, container=ccm_container(cid), filling_type=filling,
                             filling_fraction=frac, n_frames=frames)
        rig = rig_for_scene(rig0, scene)

        def sequential(sensor: SensorConfig):
            st_w = st_c = fr_w = fr_c = 0.0
            shared: dict = {}
            for view in rig:
                w0, c0 = time.perf_counter(), time.process_time()
                r = ViewRenderer(scene, view, rng=np.random.default_rng(seed), scale=scale, sensor=sensor,
                                 _frames=shared)
                w1, c1 = time.perf_counter(), time.process_time()
                for f in range(frames):
                    r.render(f)
                w2, c2 = time.perf_counter(), time.process_time()
                st_w, st_c = st_w + w1 - w0, st_c + c1 - c0
                fr_w, fr_c = fr_w + w2 - w1, fr_c + c2 - c1
            return st_w, st_c, fr_w, fr_c

        rays["n"] = 0
        spent["wall"] = spent["cpu"] = 0.0
        st_w, st_c, fr_w, fr_c = sequential(SensorConfig())
        al_w, al_c = spent["wall"], spent["cpu"]
        mrays = rays["n"] / 1e6
        w0, c0 = time.perf_counter(), time.process_time()
        render.render_recording(scene, rig0, rng=rng, scale=scale, workers=2)
        par_w, par_c = time.perf_counter() - w0, time.process_time() - c0
        ir_w = ir_c = float("nan")
        if compare_ir1:
            a, b, c, d = sequential(SensorConfig(depth_registration="ir1"))
            ir_w, ir_c = a + c, b + d
        name = f"{scene.container.name} + {filling}"
        totals.append((st_w + fr_w, st_c + fr_c, par_w, par_c, al_w, al_c, ir_w, ir_c))
        print(f"{name:24s} {st_w:6.2f}/{st_c:6.2f} {fr_w:6.2f}/{fr_c:6.2f} {al_w:7.2f}/{al_c:6.2f}  "
              f"{st_w + fr_w:6.2f}/{st_c + fr_c:6.2f} {mrays:6.1f} {par_w:6.2f}/{par_c:6.2f} "
              f"{ir_w:6.2f}/{ir_c:6.2f}")
    w = np.array(totals).reshape(-1, 8)
    if len(w):
        m = w.mean(axis=0)
        print(f"mean per recording ({len(rig0)} views x {frames} frames, scale {scale}): "
              f"1 thread {m[0]:.2f} s wall / {m[1]:.2f} s CPU, of which registering depth to rgb "
              f"{m[4]:.2f} s wall / {m[5]:.2f} s CPU "
              f"({1000 * m[5] / (len(rig0) * frames):.1f} ms CPU a frame); "
              f"render_recording(workers=2) {m[2]:.2f} s wall / {m[3]:.2f} s CPU; "
              f"with ir1 depth (no registration) {m[6]:.2f} s wall / {m[7]:.2f} s CPU; "
              f"load average after: {os.getloadavg()[0]:.2f}")
    render._Geometry.cast = cast
    render.align_depth = align
    noise_table(rig0["c1"])


if __name__ == "__main__":
    tyro.cli(main)
