"""Exported containers resting in MuJoCo, rendered offscreen to a PNG (the README's picture).

Three containers of the synthetic CCM presets — a cup half full of water, a wine glass 90 %
full, a cereal box (open) half full of rice — go through the simulator export
(:mod:`recon.simexport`, MJCF), are loaded side by side on a ground plane, simulated for one
second and rendered. Prints, per container, the export time, the mass, the drift of the body's
height over the second and the largest speed in its last half.

    MUJOCO_GL=egl python bench/screenshot_mujoco.py [--out docs/mujoco_export.png]

The containers are the forward model's presets (``recon.synthetic``), a bench may use them; the
cavities are the presets' own, so this shows the exporter, not a fit.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from fusion.export_command import FILLING_RGBA  # noqa: E402
from recon.simexport import BoxShell, RevolvedShell, build_sim_container, write_sim_container  # noqa: E402
from recon.synthetic.containers import ccm_container  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def containers():
    cup, wine, box = ccm_container(1), ccm_container(5), ccm_container(7)
    water, rice = FILLING_RGBA["water"], FILLING_RGBA["rice"]
    yield "red_cup", RevolvedShell(cup.outer_profile(), cup.cavity_profile()), 0.5, 1000.0, 1100.0, (0.7, 0.1, 0.1, 0.55), water
    yield "wine_glass", RevolvedShell(wine.outer_profile(), wine.cavity_profile()), 0.9, 1000.0, 2500.0, (0.85, 0.9, 0.95, 0.35), water
    yield "cereal_box", BoxShell(box.width, box.depth, box.height, 0.002), 0.5, 820.0, 700.0, (0.85, 0.75, 0.2, 0.5), rice


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "mujoco_export.png")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args()

    scene = mujoco.MjSpec()
    scene.visual.global_.offwidth, scene.visual.global_.offheight = args.width, args.height
    scene.visual.headlight.ambient = [0.35, 0.35, 0.35]
    scene.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                      builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=[0.55, 0.7, 0.85],
                      rgb2=[0.08, 0.1, 0.14], width=512, height=512)
    tex = scene.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=[0.82, 0.84, 0.86],
                            rgb2=[0.68, 0.7, 0.73], width=512, height=512)
    mat = scene.add_material(name="grid", texrepeat=[20, 20])
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    scene.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.01], material="grid")
    scene.worldbody.add_light(pos=[0.3, -0.6, 1.2], dir=[-0.25, 0.5, -1.0], diffuse=[0.8, 0.8, 0.8], castshadow=True)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, shell, fill, rho_fill, rho_mat, rgba, frgba) in enumerate(containers()):
            t = time.perf_counter()
            sc = build_sim_container(shell, fill_fraction=fill, filling_density=rho_fill,
                                     material_density=rho_mat, name=name, rgba=rgba, filling_rgba=frgba)
            write_sim_container(sc, Path(tmp) / name, format="mjcf")
            seconds = time.perf_counter() - t
            child = mujoco.MjSpec.from_file(str(Path(tmp) / name / f"{name}.xml"))
            for m in child.meshes:  # attach() keeps names, not the child's mesh folder
                m.file = str(Path(tmp) / name / m.file)
            frame = scene.worldbody.add_frame(pos=[(k - 1) * 0.22, 0.0, 0.0])
            scene.attach(child, frame=frame, prefix=f"c{k}_")
            rows.append((name, sc, seconds))
        model = scene.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"c{k}_{name}") for k, (name, _, _) in enumerate(rows)]
    z0 = data.xipos[bodies, 2].copy()
    n = int(round(1.0 / model.opt.timestep))
    drift = np.zeros(len(bodies))
    vmax = np.zeros(len(bodies))
    for i in range(n):
        mujoco.mj_step(model, data)
        drift = np.maximum(drift, np.abs(data.xipos[bodies, 2] - z0))
        if i >= n // 2:
            for j, b in enumerate(bodies):
                dof = model.jnt_dofadr[model.body_jntadr[b]]
                vmax[j] = max(vmax[j], np.abs(data.qvel[dof:dof + 6]).max())

    print(f"{'container':<12}{'export s':>10}{'hulls':>7}{'mass g':>9}{'filling g':>11}{'z drift mm':>12}{'max |v| (last 0.5 s)':>23}")
    for (name, sc, sec), d, v in zip(rows, drift, vmax):
        fm = sc.filling_inertia.mass * 1e3 if sc.filling_inertia else 0.0
        print(f"{name:<12}{sec:>10.2f}{len(sc.hulls):>7}{sc.total.mass * 1e3:>9.1f}{fm:>11.1f}{d * 1e3:>12.3f}{v:>23.2e}")

    cam = mujoco.MjvCamera()
    cam.lookat[:] = [0.0, 0.0, 0.09]
    cam.distance, cam.azimuth, cam.elevation = 0.75, 120.0, -22.0
    opt = mujoco.MjvOption()  # groups 0-2 shown: visual meshes and filling; hulls (group 3) hidden
    with mujoco.Renderer(model, args.height, args.width) as renderer:
        renderer.update_scene(data, camera=cam, scene_option=opt)
        img = renderer.render()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(args.out)
    print(f"wrote {args.out} ({args.width}x{args.height}, after 1 s of simulation)")


if __name__ == "__main__":
    main()
