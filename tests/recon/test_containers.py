"""Containers: exact capacities against closed forms, watertight meshes, CCM presets."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest

from recon.synthetic.containers import (
    CCM_CONTAINERS,
    BoxContainer,
    RoundContainer,
    ccm_container,
    polygon_area_factor,
    random_container,
)


def frustum(R: float, r: float, h: float) -> float:
    return np.pi * h / 3 * (R * R + R * r + r * r)


def test_straight_cup_capacity_is_the_inner_frustum():
    c = RoundContainer("cup", 0.09, 0.06, 0.12, wall=0.002, bottom=0.006)
    # Inner radii: the outer ones less the (horizontal) wall, at the rim and at the floor,
    # where the outer taper has reached z = bottom.
    R, h = 0.045 - 0.002, 0.12 - 0.006
    r = 0.03 + (0.045 - 0.03) * 0.006 / 0.12 - 0.002
    assert c.capacity == pytest.approx(frustum(R, r, h), rel=1e-12)
    assert c.outer_volume == pytest.approx(frustum(0.045, 0.03, 0.12), rel=1e-12)


def test_box_capacity_is_the_inner_cuboid():
    b = BoxContainer(0.19, 0.07, 0.24, wall=0.0005)
    assert b.capacity == pytest.approx(0.189 * 0.069 * 0.239, rel=1e-12)
    open_box = replace(b, lid=False)
    assert open_box.capacity == pytest.approx(0.189 * 0.069 * 0.2395, rel=1e-12)


@pytest.mark.parametrize("segments", [16, 64, 128])
def test_polygonal_revolve_volume_is_exact(segments):
    for c in list(CCM_CONTAINERS.values())[:6]:
        cav = c.cavity_mesh(segments=segments)
        assert cav.is_volume
        assert cav.volume == pytest.approx(polygon_area_factor(segments) * c.capacity, rel=1e-9)


def test_fine_mesh_matches_smooth_capacity():
    for c in CCM_CONTAINERS.values():
        assert c.cavity_mesh(segments=512).volume == pytest.approx(c.capacity, rel=1e-3)


def all_test_containers():
    rng = np.random.default_rng(7)
    extra = [random_container(rng, kind=k) for k in ("cup", "glass", "stemmed", "box") for _ in range(6)]
    return list(CCM_CONTAINERS.values()) + extra


def test_solid_meshes_are_watertight_and_consistent():
    for c in all_test_containers():
        solid, outer, cav = c.solid_mesh(segments=48), c.outer_mesh(segments=48), c.cavity_mesh(segments=48)
        for m in (solid, outer, cav):
            assert m.is_watertight and m.is_winding_consistent and m.volume > 0, c
        # One closed profile: the material is exactly the envelope minus the cavity.
        assert solid.volume == pytest.approx(outer.volume - cav.volume, rel=1e-9, abs=1e-15)
        k = 1.0 if isinstance(c, BoxContainer) else polygon_area_factor(48)
        assert solid.volume == pytest.approx(k * c.material_volume, rel=1e-9)


def test_open_box_is_one_watertight_shell():
    b = BoxContainer(0.1, 0.05, 0.12, wall=0.001, lid=False)
    m = b.solid_mesh()
    assert m.is_volume and m.body_count == 1
    assert m.volume == pytest.approx(0.1 * 0.05 * 0.12 - 0.098 * 0.048 * 0.119, rel=1e-9)


def test_cavity_occupancy_matches_capacity():
    """Independent of any volume formula: count sample points inside the cavity mesh."""
    c = ccm_container(5)  # wine glass: a curved bowl on a stem
    cav = c.cavity_mesh(segments=256)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(cav.vertices.astype(np.float32)),
                        o3d.core.Tensor(cav.faces.astype(np.uint32)))
    lo, hi = cav.bounds
    rng = np.random.default_rng(0)
    pts = rng.uniform(lo, hi, size=(400_000, 3)).astype(np.float32)
    inside = scene.compute_occupancy(o3d.core.Tensor(pts)).numpy() > 0.5
    vol = inside.mean() * np.prod(hi - lo)
    assert vol == pytest.approx(c.capacity, rel=0.01)
    # The bowl only: nothing of the cavity reaches down into the stem.
    assert lo[2] >= c.height - c.bowl_height


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_filling_height_of_a_frustum_by_volume(fraction):
    c = RoundContainer("cup", 0.09, 0.05, 0.11, wall=0.0015, bottom=0.004)
    z = c.filling_height(fraction)
    # Closed form of the inner frustum cut at z: radius grows linearly from the floor.
    r_floor = 0.025 + 0.02 * 0.004 / 0.11 - 0.0015
    r_z = 0.025 + 0.02 * z / 0.11 - 0.0015
    assert frustum(r_floor, r_z, z - 0.004) == pytest.approx(fraction * c.capacity, rel=1e-10)
    f = c.filling_mesh(fraction, segments=128)
    assert f.is_volume
    assert f.volume == pytest.approx(polygon_area_factor(128) * fraction * c.capacity, rel=1e-9)
    assert f.bounds[1, 2] == pytest.approx(z, abs=1e-12)


def test_filling_by_volume_for_every_family():
    for c in all_test_containers():
        assert c.filling_mesh(0.0) is None
        assert c.filling_height(0.0) == pytest.approx(c.cavity_floor)
        lid = c.wall if isinstance(c, BoxContainer) and c.lid else 0.0
        assert c.filling_height(1.0) == pytest.approx(c.height - lid)
        prev = c.cavity_floor
        for frac in (0.25, 0.5, 0.9):
            z = c.filling_height(frac)
            assert z > prev
            prev = z
            assert c.volume_below(z) == pytest.approx(frac * c.capacity, rel=1e-9)
            m = c.filling_mesh(frac, segments=64)
            k = 1.0 if isinstance(c, BoxContainer) else polygon_area_factor(64)
            assert m.is_volume and m.volume == pytest.approx(k * frac * c.capacity, rel=1e-9)
            # The rendering inset keeps the filling strictly inside the cavity.
            inset = c.filling_mesh(frac, segments=64, inset=1e-4)
            assert inset.is_volume and 0.9 * m.volume < inset.volume < m.volume


def test_presets_match_the_ccm_annotation(ccm_train_containers):
    for cid, r in ccm_train_containers.items():
        c = ccm_container(cid)
        assert c.width_top * 1000 == pytest.approx(float(r["width at the top"]), abs=1e-9)
        assert c.width_bottom * 1000 == pytest.approx(float(r["width at the bottom"]), abs=1e-9)
        assert c.height * 1000 == pytest.approx(float(r["height"]), abs=1e-9)
        if isinstance(c, BoxContainer):
            assert c.depth * 1000 == pytest.approx(float(r["depth"]), abs=1e-9)
        else:
            assert float(r["depth"]) == -1 and c.depth is None
        ann = float(r["container capacity"]) * 1e-6
        assert c.capacity == pytest.approx(ann, rel=0.03), (cid, c.capacity * 1e6, ann * 1e6)
    kinds = {cid: ccm_container(cid).kind for cid in ccm_train_containers}
    assert kinds == {1: "cup", 2: "cup", 3: "cup", 4: "glass", 5: "stemmed", 6: "stemmed",
                     7: "box", 8: "box", 9: "box"}
    assert ccm_container(3).transparent and not ccm_container(1).transparent


def test_random_containers_cover_the_families_and_are_reproducible():
    a = [random_container(np.random.default_rng(3)) for _ in range(1)]
    b = [random_container(np.random.default_rng(3)) for _ in range(1)]
    assert a == b
    rng = np.random.default_rng(11)
    drawn = [random_container(rng) for _ in range(120)]
    assert {c.kind for c in drawn} == {"cup", "glass", "stemmed", "box"}
    caps = np.array([c.capacity for c in drawn])
    assert np.all(caps > 0)
    # Not just the nine presets: capacities spread well beyond them.
    preset_caps = np.array([c.capacity for c in CCM_CONTAINERS.values()])
    assert np.min(np.abs(caps[:, None] - preset_caps[None]) / preset_caps[None], axis=1).max() > 0.3
    for c in drawn[:30]:
        assert c.solid_mesh(segments=32).is_volume
    with pytest.raises(ValueError, match="kind"):
        random_container(rng, kind="bottle")


def test_invalid_dimensions_are_rejected_with_a_reason():
    with pytest.raises(ValueError, match="wall"):
        RoundContainer("cup", 0.05, 0.04, 0.1, wall=0.03)
    with pytest.raises(ValueError, match="bottom"):
        RoundContainer("glass", 0.05, 0.04, 0.1, bottom=0.2)
    with pytest.raises(ValueError, match="stem"):
        RoundContainer("stemmed", 0.05, 0.06, 0.15, bowl_height=0.08, bowl_width=0.05, stem_width=0.07)
    with pytest.raises(ValueError, match="positive"):
        BoxContainer(0.1, -0.05, 0.1)
    with pytest.raises(ValueError, match="fraction"):
        ccm_container(1).filling_height(1.5)
    with pytest.raises(KeyError, match="1..9"):
        ccm_container(12)
