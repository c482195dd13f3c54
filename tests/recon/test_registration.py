"""Registration of a cloud in its camera frame to a world cloud (the worn view's pose)."""

from __future__ import annotations

import numpy as np
import pytest

from recon.registration import (
    TRUST_FITNESS,
    TRUST_FREE_SPACE,
    RegistrationConfig,
    is_trusted,
    pose_error,
    project_points_mask,
    register_cloud,
)


@pytest.fixture(scope="module")
def real_world_cloud(shared_data) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    from calib.calibfile import read_ccm_calibration
    from recon.clouds import CloudConfig, ViewFrame, view_cloud

    src = shared_data / "ccm_id12_0000"
    view = read_ccm_calibration(src / "calib" / "c1_calib.pickle", name="c1")
    rgb = cv2.imread(str(src / "frame_0020" / "c1_rgb.png"))[..., ::-1].copy()
    raw = cv2.imread(str(src / "frame_0020" / "c1_depth.png"), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) / 1000.0
    depth[raw == 0] = np.nan
    c = view_cloud(ViewFrame("c1", view.camera("rgb"), rgb, depth), config=CloudConfig(stride=8))
    keep = np.linalg.norm(c.points - c.points.mean(axis=0), axis=1) < 1.5
    return c.points[keep], c.colors[keep]


def _pose(angle_deg: float, axis, t) -> np.ndarray:
    import cv2

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(axis * np.radians(angle_deg))[0]
    T[:3, 3] = t
    return T


def _to_camera(world: np.ndarray, cam_to_world: np.ndarray) -> np.ndarray:
    Ti = np.linalg.inv(cam_to_world)
    return world @ Ti[:3, :3].T + Ti[:3, 3]


def test_feature_registration_recovers_a_known_pose(real_world_cloud):
    world, colors = real_world_cloud
    rng = np.random.default_rng(1)
    truth = _pose(35.0, (0.3, -1.0, 0.4), (0.2, 0.5, 1.1))  # camera-to-world of the "worn view"
    part = rng.random(len(world)) < 0.5  # a different sample of the same surfaces, with noise
    src = _to_camera(world[part] + rng.normal(0, 0.002, size=(part.sum(), 3)), truth)
    r = register_cloud(src, world, source_colors=colors[part], target_colors=colors,
                       config=RegistrationConfig(method="features", hypotheses=1, icp="point_to_plane",
                                                 max_range=10.0, ransac_iterations=3000))
    assert r.status == "ok" and r.method == "features"
    ang, dist = pose_error(r.pose, truth)
    assert ang < 1.0 and dist < 0.01, (ang, dist)
    assert r.trusted and r.fitness > 0.5 and r.inlier_rmse < 0.01
    d = r.to_dict()
    assert d["trusted"] and len(d["pose_camera_to_world"]) == 4 and d["signals"]["fitness"] == pytest.approx(r.fitness)


def _box_surface(rng, lo, hi, n):
    """n points on the surface of an axis-aligned box, uniformly by area."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = rng.choice(3, size=n, p=areas / areas.sum())
    p = lo + rng.random((n, 3)) * size
    side = rng.random(n) < 0.5
    p[np.arange(n), face] = np.where(side, lo[face], hi[face])
    return p


def _table_scene(rng) -> np.ndarray:
    """A table (top at z = 0.05) with a container, a hand and an arm on it, and a person behind."""
    n = 12000
    top = np.column_stack([rng.uniform(-0.3, 0.9, n), rng.uniform(0.0, 0.8, n), np.full(n, 0.05)])
    container = _box_surface(rng, (0.25, 0.3, 0.12), (0.33, 0.37, 0.3), 1500)
    hand = _box_surface(rng, (0.2, 0.24, 0.15), (0.3, 0.3, 0.22), 800)
    arm = _box_surface(rng, (0.05, -0.15, 0.2), (0.22, 0.27, 0.28), 1500)
    person = _box_surface(rng, (-0.2, -0.35, -0.3), (0.3, -0.15, 0.7), 4000)
    return np.concatenate([top, container, hand, arm, person])


def _worn_pose(eye, target, up) -> np.ndarray:
    from calib.camera import look_at

    R, _ = look_at(np.asarray(eye, float), np.asarray(target, float), up=np.asarray(up, float))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R.T, eye
    return T


def test_gravity_registration_of_a_worn_camera_with_partial_overlap():
    """The fixed views see only the near half of the table, the worn view also the far half."""
    from recon.clouds import fit_table_plane

    rng = np.random.default_rng(3)
    world = _table_scene(rng)
    target = world[world[:, 1] < 0.45]  # nothing behind the fixed views
    plane = fit_table_plane(target, None)
    truth = _worn_pose((0.15, -0.1, 0.5), (0.3, 0.35, 0.15), plane.normal)
    src = _to_camera(_table_scene(rng) + rng.normal(0, 0.002, size=world.shape), truth)
    seen = (src[:, 2] > 0.2) & (np.abs(src[:, 0]) < 0.8 * src[:, 2]) & (np.abs(src[:, 1]) < 0.5 * src[:, 2])
    r = register_cloud(src[seen], target, plane=plane)
    assert r.status == "ok" and r.method == "gravity", r.signals
    ang, dist = pose_error(r.pose, truth)
    assert ang < 2.0 and dist < 0.01, (ang, dist, r.signals)
    assert r.signals["object_fitness"] > 0.6


def test_gravity_search_is_not_fooled_by_a_half_turn():
    """A scene symmetric but for what stands on the table: the half-turned pose must lose."""
    from recon.clouds import fit_table_plane

    rng = np.random.default_rng(4)
    world = _table_scene(rng)
    plane = fit_table_plane(world, None)
    truth = _worn_pose((0.6, -0.05, 0.55), (0.3, 0.35, 0.15), plane.normal)
    src = _to_camera(world, truth)
    seen = (src[:, 2] > 0.2) & (np.abs(src[:, 0]) < 0.8 * src[:, 2]) & (np.abs(src[:, 1]) < 0.5 * src[:, 2])
    r = register_cloud(src[seen], world, plane=plane)
    ang, dist = pose_error(r.pose, truth)
    assert ang < 2.0 and dist < 0.01, (ang, dist, r.signals)


def test_a_worn_view_without_a_table_falls_back_to_features_and_says_so():
    from recon.clouds import fit_table_plane

    rng = np.random.default_rng(5)
    world = _table_scene(rng)
    plane = fit_table_plane(world, None)
    d = rng.normal(size=(3000, 3))
    blob = 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0, 0, 1.0]  # a ball: no plane in view
    r = register_cloud(blob, world, plane=plane,
                       config=RegistrationConfig(hypotheses=1, ransac_iterations=2000, icp="point_to_plane"))
    assert r.method == "features" and "no table plane in the source" in r.signals["fallback"]
    assert not r.trusted


def test_registration_of_unrelated_clouds_is_not_trusted(real_world_cloud):
    world, _ = real_world_cloud
    rng = np.random.default_rng(2)
    noise = rng.uniform(-1, 1, size=(5000, 3)) + [0, 0, 2]
    r = register_cloud(noise, world, config=RegistrationConfig(hypotheses=1, icp="point_to_plane", max_range=10.0,
                                                               ransac_iterations=2000))
    assert not r.trusted and "not trusted" in r.reason


def test_too_few_points_fail_with_reason():
    r = register_cloud(np.zeros((10, 3)), np.zeros((10, 3)))
    assert r.status == "failed" and "too few points" in r.reason and r.pose is None


def test_trust_thresholds_name_each_failing_signal():
    ok, why = is_trusted({"fitness": TRUST_FITNESS + 0.1, "inlier_rmse_m": 0.005, "free_space_violation": 0.0})
    assert ok and why == ""
    ok, why = is_trusted({"fitness": TRUST_FITNESS - 0.1, "inlier_rmse_m": 0.005,
                          "free_space_violation": TRUST_FREE_SPACE + 0.1})
    assert not ok and "fitness" in why and "free-space" in why and "RMSE" not in why


def test_projected_mask_covers_the_points_and_drops_hidden_ones():
    from calib.camera import Intrinsics

    intr = Intrinsics(K=np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]), width=320, height=240)
    g = np.linspace(-0.05, 0.05, 41)
    square = np.array([(x, y, 1.0) for x in g for y in g])  # 10 cm square 1 m ahead: ~30 px wide
    m = project_points_mask(square, np.eye(4), intr, radius=1)
    assert 25 * 25 < m.sum() < 36 * 36 and m[120, 160] and not m[0, 0]
    depth = np.full((240, 320), 0.5, np.float32)  # something 0.5 m ahead hides the square
    assert project_points_mask(square, np.eye(4), intr, depth=depth).sum() == 0


def _plane_patch(rng, n, normal, offset, lo, hi, noise=0.002):
    """n noisy points of the plane ``normal . x = offset`` over the xy box [lo, hi]."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    xy = rng.uniform(lo, hi, size=(n, 2))
    z = (offset - xy @ normal[:2]) / normal[2]
    return np.column_stack([xy, z + rng.normal(0, noise, n)])


def test_world_table_plane_takes_the_view_that_sees_the_table_best():
    """A near, steep view with the right plane against a far, grazing one whose plane is tilted."""
    from recon.clouds import Plane
    from recon.registration import world_table_plane

    rng = np.random.default_rng(7)
    good = _plane_patch(rng, 4000, (0, 0, 1), 0.05, (-0.3, -0.3), (0.3, 0.3))
    tilted = np.array([np.sin(np.radians(3.0)), 0.0, np.cos(np.radians(3.0))])
    bad = _plane_patch(rng, 6000, tilted, 0.05, (-0.4, -0.4), (0.4, 0.4))
    points = np.concatenate([good, bad])
    view = np.r_[np.zeros(len(good), int), np.ones(len(bad), int)]
    origins = np.array([[0.0, -0.3, 0.9], [2.0, 0.0, 0.35]])  # view 0 above, view 1 far and low
    joint = Plane(normal=np.array([np.sin(np.radians(1.8)), 0, np.cos(np.radians(1.8))]), offset=0.05, inlier_rms=0.0)
    plane, vi = world_table_plane(points, view, origins, joint)
    assert vi == 0
    assert np.degrees(np.arccos(np.clip(plane.normal @ [0, 0, 1], -1, 1))) < 0.3
    assert abs(plane.offset - 0.05) < 0.003
    # No view's own plane near the joint one: the joint plane is kept, and the caller is told.
    far = Plane(normal=np.array([0.0, 0.0, 1.0]), offset=0.5, inlier_rms=0.0)
    assert world_table_plane(points, view, origins, far)[1] is None


def test_source_table_refit_removes_a_ransac_tilt():
    from recon.registration import RegistrationConfig, _refit_source_table

    rng = np.random.default_rng(8)
    n_true = np.array([0.0, -1.0, -1.0]) / np.sqrt(2.0)  # towards the camera, camera 0.5 m above
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(n_true, e1)
    ab = rng.uniform(-0.4, 0.4, size=(5000, 2))
    pts = -0.5 * n_true + ab[:, :1] * e1 + ab[:, 1:] * e2 + rng.normal(0, 0.002, (5000, 1)) * n_true
    pts = pts[pts[:, 2] > 0.1]
    n_bad = n_true + 0.03 * e1  # a RANSAC plane ~1.7 degrees off
    n_bad /= np.linalg.norm(n_bad)
    n, h = _refit_source_table(pts, n_bad, 0.5, RegistrationConfig())
    assert np.degrees(np.arccos(np.clip(n @ n_true, -1, 1))) < 0.3 and abs(h - 0.5) < 0.003
    n0, h0 = _refit_source_table(pts, n_bad, 0.5, RegistrationConfig(table_refit_band=0.0))
    assert np.allclose(n0, n_bad) and h0 == 0.5


def test_a_pose_from_another_frame_is_refined_when_offered():
    """global_search off: only the offered pose (3 degrees, 2 cm off) is refined, and it comes closer.

    (The refinement's count of points within a voxel is flat over ~1 degree / 1 cm on this sparse
    scene: the bound is that, not the 2 degrees / 1 cm target.)"""
    from recon.clouds import fit_table_plane

    rng = np.random.default_rng(3)
    world = _table_scene(rng)
    target = world[world[:, 1] < 0.45]
    plane = fit_table_plane(target, None)
    truth = _worn_pose((0.15, -0.1, 0.5), (0.3, 0.35, 0.15), plane.normal)
    src = _to_camera(_table_scene(rng) + rng.normal(0, 0.002, size=world.shape), truth)
    seen = (src[:, 2] > 0.2) & (np.abs(src[:, 0]) < 0.8 * src[:, 2]) & (np.abs(src[:, 1]) < 0.5 * src[:, 2])
    off = _pose(3.0, plane.normal, (0.0, 0.0, 0.0)) @ truth
    off[:3, 3] += (0.015, -0.012, 0.0)
    r = register_cloud(src[seen], target, plane=plane, extra_poses=[off],
                       config=RegistrationConfig(global_search=False))
    assert r.method == "gravity" and r.signals["hypotheses"] == 1, r.signals
    ang, dist = pose_error(r.pose, truth)
    ang0, dist0 = pose_error(off, truth)
    assert ang < 2.0 and dist < 0.015 and ang < ang0 and dist < dist0, (ang, dist, ang0, dist0)
    r = register_cloud(src[seen], target, plane=plane,
                       config=RegistrationConfig(global_search=False, hypotheses=1, ransac_iterations=500,
                                                 icp="point_to_plane"))
    assert r.method == "features" and "no candidate pose" in r.signals["fallback"]
