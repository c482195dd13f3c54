"""Primitives: closed-form volumes and capacities, watertight posed meshes, silhouettes."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Camera, Intrinsics, look_at
from recon.meshes import frustum_volume, polygon_area_factor
from recon.primitives import Box, Cylinder, Frustum, Revolution, pose_from_axis, render_silhouette
from recon.synthetic.containers import BoxContainer, RoundContainer


def _pose(tilt: float = 0.2, yaw: float = 0.7, base=(0.1, -0.05, 0.3)) -> np.ndarray:
    axis = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    return pose_from_axis(np.array(base), axis, yaw=yaw)


def test_pose_from_axis_is_a_rigid_frame_with_the_axis_as_z():
    T = _pose()
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(T[:3, 2], [np.sin(0.2), 0, np.cos(0.2)], atol=1e-12)
    with pytest.raises(ValueError):
        pose_from_axis(np.zeros(3), np.zeros(3))


def test_cylinder_closed_forms():
    c = Cylinder(0.04, 0.12, pose=_pose())
    assert c.outer_volume == pytest.approx(np.pi * 0.04**2 * 0.12, rel=1e-12)
    assert c.capacity(wall=0.002, bottom=0.01) == pytest.approx(np.pi * 0.038**2 * 0.11, rel=1e-12)
    assert c.capacity(wall=0.05) == 0.0
    assert (c.width_top, c.width_bottom, c.height) == (0.08, 0.08, 0.12)


def test_frustum_capacity_matches_the_synthetic_cup():
    # The forward model's cup and the primitive must agree on what a wall and a bottom remove.
    cup = RoundContainer("cup", 0.09, 0.06, 0.12, wall=0.002, bottom=0.006)
    f = Frustum(0.03, 0.045, 0.12, pose=_pose())
    assert f.capacity(wall=0.002, bottom=0.006) == pytest.approx(cup.capacity, rel=1e-9)
    assert f.outer_volume == pytest.approx(cup.outer_volume, rel=1e-9)
    assert f.outer_volume == pytest.approx(float(frustum_volume(0.03, 0.045, 0.12)), rel=1e-12)


def test_revolution_of_a_stemmed_glass_holds_only_its_bowl():
    wine = RoundContainer("stemmed", 0.081, 0.067, 0.136, wall=0.0015, bottom=0.004, bowl_height=0.085,
                          bowl_width=0.088, belly=0.5, stem_width=0.008, foot_thickness=0.003)
    prof = wine.outer_profile()  # (r, z) from the foot to the rim
    z, idx = np.unique(prof[:, 1], return_index=True)
    r = prof[idx, 0]
    rev = Revolution(z, r, stem_height=wine.height - wine.bowl_height)
    # Our cavity is the outer profile less a horizontal wall; the model's inner bowl is an
    # ellipse offset normally, so compare loosely, then exactly against the closed form.
    assert rev.capacity(wall=0.0015, bottom=0.004) == pytest.approx(wine.capacity, rel=0.06)
    # Without the stem, the stem's own "cavity" (radius 4 mm less the wall) would count too.
    whole = Revolution(z, r).capacity(wall=0.0015, bottom=0.004)
    stem_cavity = np.pi * (0.004 - 0.0015) ** 2 * (wine.height - wine.bowl_height - 0.006)
    assert whole - rev.capacity(wall=0.0015, bottom=0.004) > 0.9 * stem_cavity


def test_revolution_capacity_exact_for_a_polyline():
    z = np.array([0.0, 0.02, 0.05, 0.10])
    r = np.array([0.03, 0.004, 0.035, 0.04])
    rev = Revolution(z, r, stem_height=0.02, pose=_pose())
    # Cavity from 0.025 up, radii less 1 mm.
    r25 = np.interp(0.025, z, r)
    expect = frustum_volume(r25 - 0.001, 0.034, 0.025) + frustum_volume(0.034, 0.039, 0.05)
    assert rev.capacity(wall=0.001, bottom=0.005) == pytest.approx(float(expect), rel=1e-12)
    # A wall thicker than the narrowest radius clips that part to a cone to the axis.
    rev2 = Revolution(np.array([0.0, 0.1]), np.array([0.01, 0.03]))
    # r - wall = 0.01 + 0.2 z - 0.02 crosses zero at z = 0.05; above it a cone to radius 0.01.
    assert rev2.capacity(wall=0.02) == pytest.approx(np.pi * 0.05 / 3 * 0.01**2, rel=1e-12)
    assert rev.outer_volume == pytest.approx(float(np.sum(frustum_volume(r[:-1], r[1:], np.diff(z)))), rel=1e-12)
    assert rev.width_bottom == 0.06 and rev.width_top == 0.08 and rev.height == 0.1


def test_box_closed_forms_match_the_synthetic_box():
    b = BoxContainer(0.19, 0.07, 0.24, wall=0.0005)
    p = Box(0.19, 0.07, 0.24, pose=_pose())
    assert p.outer_volume == pytest.approx(b.outer_volume, rel=1e-12)
    assert p.capacity(wall=0.0005, bottom=0.0005, lid=0.0005) == pytest.approx(b.capacity, rel=1e-12)


@pytest.mark.parametrize("segments", [16, 48, 128])
def test_meshes_are_watertight_posed_and_exact(segments):
    T = _pose()
    k = polygon_area_factor(segments)
    prims = [
        (Cylinder(0.04, 0.12, pose=T), k),
        (Frustum(0.03, 0.045, 0.1, pose=T), k),
        (Revolution(np.array([0, 0.02, 0.05, 0.1]), np.array([0.03, 0.004, 0.035, 0.04]), pose=T), k),
        (Box(0.1, 0.05, 0.2, pose=T), 1.0),
    ]
    for p, factor in prims:
        m = p.mesh(segments=segments)
        assert m.is_volume, type(p).__name__
        assert m.volume == pytest.approx(factor * p.outer_volume, rel=1e-9), type(p).__name__
        # Posed: the mesh's lowest point along the axis is the base, its highest the rim.
        h = (m.vertices - p.base_center) @ p.axis
        assert h.min() == pytest.approx(0.0, abs=1e-12) and h.max() == pytest.approx(p.height, abs=1e-12)


def test_silhouette_matches_the_rasterised_mesh():
    cam = Camera(Intrinsics(np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]), 640, 480),
                 *look_at(np.array([0.6, -0.5, 0.45]), np.array([0.1, -0.05, 0.36])))
    for p in (Frustum(0.03, 0.045, 0.12, pose=_pose()), Box(0.1, 0.05, 0.15, pose=_pose())):
        sil = render_silhouette(p, cam, segments=128)
        # Reference: every pixel centre whose ray hits the mesh (Open3D ray casting).
        import open3d as o3d

        m = p.mesh(segments=128)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                            o3d.core.Tensor(m.faces.astype(np.uint32)))
        v, u = np.mgrid[0:480, 0:640]
        uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
        o, d = cam.rays(uv)
        rays = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
        hit = np.isfinite(scene.cast_rays(rays)["t_hit"].numpy()).reshape(480, 640)
        assert sil.sum() > 2000
        # Boundary pixels may differ (fill rule); nothing else.
        disagree = sil ^ hit
        assert disagree.sum() < 0.03 * hit.sum(), disagree.sum()
