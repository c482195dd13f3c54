"""Simulator export: shells against closed forms, files that reload, bodies that rest on a plane."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh

from recon import simexport
from recon.primitives import Box, Cylinder, Frustum, Revolution
from recon.simexport import (
    EXPORT_FORMATS,
    BoxShell,
    ExportError,
    RevolvedShell,
    build_sim_container,
    shell_from_dict,
    shell_from_primitive,
    shell_to_dict,
    write_sim_container,
)
from recon.synthetic.containers import ccm_container

# A straight cup and an open box with closed-form mass properties (m, kg/m^3).
R, H, T, B = 0.04, 0.10, 0.002, 0.006
BOX = (0.09, 0.06, 0.12, 0.0015, 0.003)  # width, depth, height, wall, bottom
RHO_CUP, RHO_BOX, RHO_WATER, RHO_RICE = 1200.0, 700.0, 1000.0, 820.0
FILL = 0.5


def _cylinder(a: float, z0: float, z1: float, rho: float) -> tuple[float, np.ndarray, np.ndarray]:
    h = z1 - z0
    m = rho * np.pi * a * a * h
    ixx = m * (3 * a * a + h * h) / 12
    return m, np.array([0, 0, (z0 + z1) / 2]), np.diag([ixx, ixx, m * a * a / 2])


def _cuboid(w: float, d: float, z0: float, z1: float, rho: float) -> tuple[float, np.ndarray, np.ndarray]:
    h = z1 - z0
    m = rho * w * d * h
    return m, np.array([0, 0, (z0 + z1) / 2]), np.diag([m * (d * d + h * h), m * (w * w + h * h),
                                                        m * (w * w + d * d)]) / 12


def _minus(a, b):
    """Mass properties of solid a with solid b (inside it) removed (parallel-axis theorem)."""
    m = a[0] - b[0]
    com = (a[0] * a[1] - b[0] * b[1]) / m
    inertia = np.zeros((3, 3))
    for (mi, ci, ii), sign in ((a, 1), (b, -1)):
        dv = ci - com
        inertia += sign * (ii + mi * (dv @ dv * np.eye(3) - np.outer(dv, dv)))
    return m, com, inertia


def cup_truth():
    solid = _minus(_cylinder(R, 0, H, RHO_CUP), _cylinder(R - T, B, H, RHO_CUP))
    filling = _cylinder(R - T, B, B + FILL * (H - B), RHO_WATER)
    return solid, filling


def box_truth():
    w, d, h, t, b = BOX
    solid = _minus(_cuboid(w, d, 0, h, RHO_BOX), _cuboid(w - 2 * t, d - 2 * t, b, h, RHO_BOX))
    filling = _cuboid(w - 2 * t, d - 2 * t, b, b + FILL * (h - b), RHO_RICE)
    return solid, filling


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


def _check_body(body, truth, tol=0.01):
    m, com, inertia = truth
    assert abs(body.mass - m) / m < tol
    # The centre of mass relative to the body's height (x, y are 0 up to rounding).
    assert np.max(np.abs(body.com - com)) < tol * com[2]
    assert _rel(body.inertia, inertia) < tol


# -- shells against closed forms ---------------------------------------------------------------


def test_cup_and_box_mass_properties_match_closed_forms():
    cup = RevolvedShell.from_outer(np.array([[R, 0.0], [R, H]]), wall=T, bottom=B)
    sc = build_sim_container(cup, fill_fraction=FILL, filling_density=RHO_WATER,
                             material_density=RHO_CUP, collision="hull")
    solid, filling = cup_truth()
    _check_body(sc.container, solid)
    _check_body(sc.filling_inertia, filling)
    assert sc.filling_height == pytest.approx(B + FILL * (H - B), abs=1e-9)
    total = simexport.combine_inertia([sc.container, sc.filling_inertia])
    assert total.mass == pytest.approx(solid[0] + filling[0], rel=0.01)

    box = BoxShell(*BOX)
    sc = build_sim_container(box, fill_fraction=FILL, filling_density=RHO_RICE,
                             material_density=RHO_BOX, collision="hull")
    solid, filling = box_truth()
    # Boxes are exact: no polygon factor.
    _check_body(sc.container, solid, tol=1e-9)
    _check_body(sc.filling_inertia, filling, tol=1e-9)


def test_container_mass_sets_the_density_and_lidded_box_is_its_hull():
    box = BoxShell(0.1, 0.05, 0.2, 0.0005, lid=True)
    sc = build_sim_container(box, container_mass=0.05)
    assert sc.container.mass == pytest.approx(0.05, rel=1e-9)
    assert len(sc.hulls) == 1 and sc.hulls[0].volume == pytest.approx(0.1 * 0.05 * 0.2, rel=1e-9)
    assert sc.capacity == pytest.approx(0.099 * 0.049 * 0.199, rel=1e-9)
    assert sc.filling is None and sc.filling_inertia is None


def test_revolved_shell_reproduces_the_synthetic_containers():
    for cid in (1, 2, 4):  # straight, flared, thick-bottomed glass
        c = ccm_container(cid)
        shell = RevolvedShell(c.outer_profile(), c.cavity_profile(), segments=64)
        assert shell.capacity == pytest.approx(c.capacity, rel=1e-9)
        # Offsetting the outer polyline samples a curved wall at other heights: close, not equal.
        offset = RevolvedShell.from_outer(c.outer_profile(), wall=c.wall, bottom=c.bottom)
        assert offset.capacity == pytest.approx(c.capacity, rel=1e-9 if c.flare == 0 else 1e-3)
        assert shell.solid_mesh().volume == pytest.approx(c.solid_mesh(segments=64).volume, rel=1e-9)
        for f in (0.2, 0.5, 0.9):
            assert shell.filling_height(f) == pytest.approx(c.filling_height(f), abs=1e-9)
            assert shell.filling_mesh(f).volume == pytest.approx(f * shell.cavity_mesh().volume, rel=1e-9)
    # A stemmed glass: its own cavity profile (a rounded bowl) passes through as it is.
    c = ccm_container(5)
    shell = RevolvedShell(c.outer_profile(), c.cavity_profile(), segments=64)
    assert shell.solid_mesh().volume == pytest.approx(c.solid_mesh(segments=64).volume, rel=1e-9)
    assert shell.filling_mesh(0.5).volume == pytest.approx(c.filling_mesh(0.5, segments=64).volume, rel=1e-9)
    assert shell_from_dict(shell_to_dict(shell)).capacity == pytest.approx(shell.capacity, rel=1e-12)


def test_shell_from_primitive_holds_the_primitives_capacity():
    wall, bottom = 0.002, 0.005
    c = ccm_container(5)
    op = c.outer_profile()
    prims = [
        Cylinder(0.035, 0.11),
        Frustum(0.025, 0.045, 0.12),
        Box(0.12, 0.05, 0.2),
        Revolution(op[:, 1], op[:, 0], stem_height=c.height - c.bowl_height),
    ]
    for p in prims:
        shell = shell_from_primitive(p, wall=wall, bottom=bottom)
        assert isinstance(shell, BoxShell if isinstance(p, Box) else RevolvedShell)
        assert shell.capacity == pytest.approx(p.capacity(wall=wall, bottom=bottom), rel=1e-9)
        assert shell.solid_mesh().is_volume and shell.cavity_mesh().is_volume


def test_bad_shells_fail_with_the_reason():
    with pytest.raises(ExportError, match="no opening at the rim"):
        RevolvedShell.from_outer(np.array([[0.01, 0.0], [0.01, 0.1]]), wall=0.011, bottom=0.005)  # wider than the radius
    with pytest.raises(ExportError, match="part way up"):
        RevolvedShell.from_outer(np.array([[0.03, 0.0], [0.03, 0.05], [0.004, 0.07], [0.03, 0.1]]),
                                 wall=0.005, bottom=0.005)
    with pytest.raises(ExportError, match="not below the rim"):
        RevolvedShell.from_outer(np.array([[0.03, 0.0], [0.03, 0.1]]), wall=0.002, bottom=0.2)
    with pytest.raises(ExportError, match="bottom up"):
        RevolvedShell.from_outer(np.array([[0.03, 0.1], [0.03, 0.0]]), wall=0.002, bottom=0.005)
    with pytest.raises(ExportError, match="no cavity"):
        BoxShell(0.01, 0.05, 0.1, 0.006)
    with pytest.raises(ExportError, match="fill_fraction"):
        build_sim_container(BoxShell(*BOX), fill_fraction=1.5)
    with pytest.raises(ExportError, match="neither a box"):
        shell_from_primitive(object(), wall=0.001, bottom=0.001)


# -- exports -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, tuple[simexport.SimContainer, dict[str, Path], tuple]]:
    """The cup and the open box, decomposed by CoACD once, written in every format."""
    cup = build_sim_container(
        RevolvedShell.from_outer(np.array([[R, 0.0], [R, H]]), wall=T, bottom=B),
        fill_fraction=FILL, filling_density=RHO_WATER, material_density=RHO_CUP, name="cup")
    box = build_sim_container(BoxShell(*BOX), fill_fraction=FILL, filling_density=RHO_RICE,
                              material_density=RHO_BOX, name="box")
    out = {}
    for name, sc, truth in (("cup", cup, cup_truth()), ("box", box, box_truth())):
        root = tmp_path_factory.mktemp(name)
        dirs = {}
        for fmt in EXPORT_FORMATS:
            write_sim_container(sc, root / fmt, format=fmt)
            dirs[fmt] = root / fmt
        out[name] = (sc, dirs, truth)
    return out


@pytest.fixture(params=["cup", "box"])
def export(request, exports):
    return exports[request.param]


def test_collision_hulls_are_convex_cover_the_solid_and_leave_the_cavity_open(export):
    sc, _, _ = export
    assert 2 <= len(sc.hulls) <= 16
    for h in sc.hulls:
        assert h.is_convex and h.is_volume
    lo = np.min([h.bounds[0] for h in sc.hulls], axis=0)
    hi = np.max([h.bounds[1] for h in sc.hulls], axis=0)
    assert np.allclose(lo, sc.solid.bounds[0], atol=2e-3) and np.allclose(hi, sc.solid.bounds[1], atol=2e-3)
    # Something dropped into the container falls in: the cavity's middle is in no hull.
    probe = np.array([[0.0, 0.0, 0.5 * (sc.shell.cavity_floor + sc.solid.bounds[1, 2])]])
    assert not any(h.contains(probe)[0] for h in sc.hulls)


def test_every_exported_file_reloads(export):
    sc, dirs, _ = export
    for fmt, d in dirs.items():
        summary = json.loads((d / "export.json").read_text())
        assert summary["format"] == fmt and summary["units"]["length"] == "m"
        assert summary["total"]["mass"] == pytest.approx(sc.total.mass, rel=1e-12)
        for fn in summary["files"]:
            assert (d / fn).is_file(), fn
            if fn.endswith((".obj", ".stl", ".ply", ".glb")):
                loaded = trimesh.load(d / fn, force="scene" if fn.endswith(".glb") else "mesh")
                if fn.endswith(".glb"):
                    assert set(loaded.geometry) == {"container", "filling"}
                    vol = {k: g.volume for k, g in loaded.geometry.items()}
                    assert vol["container"] == pytest.approx(sc.solid.volume, rel=1e-6)
                    assert vol["filling"] == pytest.approx(sc.filling.volume, rel=1e-6)
                else:
                    assert loaded.is_watertight, fn
        if fmt in ("obj", "stl", "ply"):
            solid = trimesh.load(d / f"container.{fmt}", force="mesh")
            assert solid.volume == pytest.approx(sc.solid.volume, rel=1e-5)
        if fmt in ("urdf", "mjcf", "sdf"):
            main = d / summary["files"][0]
            root = ET.parse(main).getroot()
            for el in root.iter():
                ref = el.get("filename") or el.get("file") or (el.text if el.tag == "uri" else None)
                if ref:
                    assert (main.parent / ref).is_file(), ref


def test_urdf_sdf_inertials_sit_at_the_centre_of_mass(export):
    sc, dirs, (solid, filling) = export
    robot = ET.parse(next(dirs["urdf"].glob("*.urdf"))).getroot()
    links = {ln.get("name"): ln for ln in robot.findall("link")}
    for name, truth in (("container", solid), ("filling", filling)):
        inert = links[name].find("inertial")
        com = np.array(inert.find("origin").get("xyz").split(), float)
        assert float(inert.find("mass").get("value")) == pytest.approx(truth[0], rel=0.01)
        assert np.max(np.abs(com - truth[1])) < 0.01 * truth[1][2]
        izz = float(inert.find("inertia").get("izz"))
        assert izz == pytest.approx(truth[2][2, 2], rel=0.01)
    assert robot.find("joint").get("type") == "fixed"
    model = ET.parse(dirs["sdf"] / "model.sdf").getroot().find("model")
    for ln in model.findall("link"):
        truth = solid if ln.get("name") == "container" else filling
        pose = np.array(ln.find("inertial/pose").text.split(), float)
        assert np.max(np.abs(pose[:3] - truth[1])) < 0.01 * truth[1][2]
        assert float(ln.find("inertial/mass").text) == pytest.approx(truth[0], rel=0.01)
        assert float(ln.find("inertial/inertia/ixx").text) == pytest.approx(truth[2][0, 0], rel=0.01)


def _mujoco_rest(mjcf: Path, seconds: float = 1.0):
    import mujoco

    spec = mujoco.MjSpec.from_file(str(mjcf))
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.01])
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    z0 = float(data.qpos[2])
    zs, v = [], []
    for _ in range(int(round(seconds / model.opt.timestep))):
        mujoco.mj_step(model, data)
        zs.append(float(data.qpos[2]))
        v.append(float(np.abs(data.qvel).max()))
    return model, data, np.array(zs) - z0, np.array(v)


def test_mujoco_loads_the_mjcf_and_the_container_rests_on_a_plane(export):
    import mujoco

    sc, dirs, (solid, filling) = export
    model, data, dz, v = _mujoco_rest(next(dirs["mjcf"].glob("*.xml")))
    container = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, sc.name)
    fill = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{sc.name}_filling")
    assert model.body_mass[container] == pytest.approx(solid[0], rel=0.01)
    assert model.body_mass[fill] == pytest.approx(filling[0], rel=0.01)
    assert np.max(np.abs(model.body_ipos[container] - solid[1])) < 0.01 * solid[1][2]
    assert model.body_subtreemass[container] == pytest.approx(solid[0] + filling[0], rel=0.01)
    # Neither sinking through the plane nor bouncing off it, and at rest at the end.
    assert np.max(np.abs(dz)) < 2e-3, np.max(np.abs(dz))
    assert v[-1] < 1e-2 and np.max(v[len(v) // 2:]) < 2e-2
    up = data.xmat[container].reshape(3, 3)[:, 2]
    assert up[2] > np.cos(np.radians(1.0))


def test_pybullet_loads_the_urdf_and_the_container_rests_on_a_plane(export):
    p = pytest.importorskip("pybullet")
    sc, dirs, (solid, filling) = export
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid), physicsClientId=cid)
        body = p.loadURDF(str(next(dirs["urdf"].glob("*.urdf"))), basePosition=[0, 0, 0],
                          flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        assert info[0] == pytest.approx(solid[0], rel=0.01)
        assert np.max(np.abs(np.array(info[3]) - solid[1])) < 0.01 * solid[1][2]
        assert p.getNumJoints(body, physicsClientId=cid) == 1
        assert p.getDynamicsInfo(body, 0, physicsClientId=cid)[0] == pytest.approx(filling[0], rel=0.01)
        z0 = p.getBasePositionAndOrientation(body, physicsClientId=cid)[0][2]
        zs = []
        for _ in range(240):  # 1 s at pybullet's default 240 Hz
            p.stepSimulation(physicsClientId=cid)
            zs.append(p.getBasePositionAndOrientation(body, physicsClientId=cid)[0][2])
        lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
        assert np.max(np.abs(np.array(zs) - z0)) < 3e-3
        assert np.max(np.abs(lin)) < 1e-2 and np.max(np.abs(ang)) < 5e-2
        quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)[1]
        up = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
        assert up[2] > np.cos(np.radians(1.0))
    finally:
        p.disconnect(cid)


def test_world_frame_meshes_follow_the_pose(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(0.3, [1, 0, 0])[:3, :3]
    pose[:3, 3] = [0.1, -0.2, 0.05]
    sc = build_sim_container(BoxShell(*BOX), pose=pose, collision="hull")
    write_sim_container(sc, tmp_path / "w", format="stl", frame="world")
    mesh = trimesh.load(tmp_path / "w" / "container.stl")
    assert np.allclose(mesh.center_mass, trimesh.transform_points([sc.container.com], pose)[0], atol=1e-6)
    assert np.allclose(json.loads((tmp_path / "w" / "export.json").read_text())["pose"], pose)


def test_a_failed_write_leaves_nothing(tmp_path, monkeypatch):
    sc = build_sim_container(BoxShell(*BOX), collision="hull")

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(simexport, "_mjcf", broken)
    with pytest.raises(OSError, match="disk full"):
        write_sim_container(sc, tmp_path / "out", format="mjcf")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "x").write_text("keep")
    with pytest.raises(ExportError, match="not an empty folder"):
        write_sim_container(sc, tmp_path / "taken", format="obj")
    assert [f.name for f in (tmp_path / "taken").iterdir()] == ["x"]
    write_sim_container(sc, tmp_path / "taken", format="obj", overwrite=True)
    assert sorted(f.name for f in (tmp_path / "taken").iterdir()) == ["container.obj", "export.json"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["taken"]
