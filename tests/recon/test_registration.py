"""Registration of a cloud in its camera frame to a world cloud (the worn view's pose)."""

from __future__ import annotations

import numpy as np

from recon.registration import RegistrationConfig, pose_error, register_cloud


def _real_world_cloud(shared_data) -> tuple[np.ndarray, np.ndarray]:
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


def test_registration_recovers_a_known_pose(shared_data):
    world, colors = _real_world_cloud(shared_data)
    rng = np.random.default_rng(1)
    truth = _pose(35.0, (0.3, -1.0, 0.4), (0.2, 0.5, 1.1))  # camera-to-world of the "worn view"
    part = rng.random(len(world)) < 0.5  # a different sample of the same surfaces, with noise
    src_w = world[part] + rng.normal(0, 0.002, size=(part.sum(), 3))
    Ti = np.linalg.inv(truth)
    src = src_w @ Ti[:3, :3].T + Ti[:3, 3]
    r = register_cloud(src, world, source_colors=colors[part], target_colors=colors,
                       config=RegistrationConfig(hypotheses=1, icp="point_to_plane", max_range=10.0, ransac_iterations=5000))
    assert r.status == "ok"
    ang, dist = pose_error(r.pose, truth)
    assert ang < 1.0 and dist < 0.01, (ang, dist)
    assert r.trusted and r.fitness > 0.5 and r.inlier_rmse < 0.01
    d = r.to_dict()
    assert d["trusted"] and len(d["pose_camera_to_world"]) == 4


def test_registration_of_unrelated_clouds_is_not_trusted(shared_data):
    world, _ = _real_world_cloud(shared_data)
    rng = np.random.default_rng(2)
    noise = rng.uniform(-1, 1, size=(5000, 3)) + [0, 0, 2]
    r = register_cloud(noise, world, config=RegistrationConfig(hypotheses=1, icp="point_to_plane", max_range=10.0, ransac_iterations=5000))
    assert not r.trusted and "not trusted" in r.reason


def test_too_few_points_fail_with_reason():
    r = register_cloud(np.zeros((10, 3)), np.zeros((10, 3)))
    assert r.status == "failed" and "too few points" in r.reason and r.pose is None
