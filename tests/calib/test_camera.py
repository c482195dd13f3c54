import cv2
import numpy as np
import pytest

from calib import Camera, Intrinsics, MissingExtrinsicsError, Rig, View, look_at


def _camera(dist=()):
    K = np.array([[900.0, 0.0, 640.0], [0.0, 905.0, 360.0], [0.0, 0.0, 1.0]])
    R, t = look_at(np.array([1.0, -1.2, 0.8]), np.array([0.0, 0.0, 0.1]))
    return Camera(Intrinsics(K=K, width=1280, height=720, dist=np.array(dist, float)), R, t)


def test_look_at_points_optical_axis_at_target():
    cam = _camera()
    uv, z = cam.project(np.array([[0.0, 0.0, 0.1]]))
    np.testing.assert_allclose(uv[0], [640.0, 360.0], atol=1e-9)
    np.testing.assert_allclose(z[0], np.linalg.norm([1.0, -1.2, 0.7]), rtol=1e-12)
    # World up appears up in the image (smaller v).
    uv_up, _ = cam.project(np.array([[0.0, 0.0, 0.2]]))
    assert uv_up[0, 1] < 360.0


@pytest.mark.parametrize("dist", [(), (-0.12, 0.05, 0.001, -0.0005, 0.01), (0.1, -0.2, 0.0, 0.0, 0.05, 0.02, -0.01, 0.03)])
def test_project_matches_opencv_and_back_projects(dist):
    cam = _camera(dist)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.4], size=(200, 3))
    uv, z = cam.project(pts)
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    back = cam.back_project(uv, z)
    np.testing.assert_allclose(back, pts, atol=1e-7)


def test_centre_rays_and_projection_matrix():
    cam = _camera()
    np.testing.assert_allclose(cam.center, [1.0, -1.2, 0.8], atol=1e-12)
    P = cam.projection_matrix
    X = np.array([0.1, 0.2, 0.05, 1.0])
    x = P @ X
    uv, _ = cam.project(X[None, :3])
    np.testing.assert_allclose(x[:2] / x[2], uv[0])
    o, d = cam.rays(uv)
    # The ray through the projection of X passes through X.
    s = np.dot(X[:3] - o[0], d[0])
    np.testing.assert_allclose(o[0] + s * d[0], X[:3], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    np.testing.assert_allclose(cam.camera_to_world @ cam.world_to_camera, np.eye(4), atol=1e-12)


def test_points_behind_camera_are_nan():
    cam = _camera()
    behind = cam.center + (cam.center - np.array([0.0, 0.0, 0.1]))
    uv, z = cam.project(behind[None])
    assert z[0] < 0 and np.all(np.isnan(uv))
    assert not cam.in_image(uv)[0]


def test_pixel_rays_and_scaled_intrinsics():
    cam = _camera()
    o, d = cam.pixel_rays(stride=80)
    assert d.shape == (9 * 16, 3)
    small = cam.intrinsics.scaled(0.25)
    assert (small.width, small.height) == (320, 180)
    pts = np.array([[0.05, -0.02, 0.1], [0.0, 0.1, 0.3]])
    uv_full, _ = cam.project(pts)
    uv_small, _ = cam.with_intrinsics(small).project(pts)
    # Pixel i of the small image covers full-resolution pixels 4i - 1.5 .. 4i + 2.5.
    np.testing.assert_allclose(uv_small, (uv_full + 0.5) * 0.25 - 0.5, atol=1e-9)


def test_invalid_inputs_raise():
    K = np.eye(3)
    with pytest.raises(ValueError, match="K must have shape"):
        Intrinsics(K=np.eye(2), width=10, height=10)
    with pytest.raises(ValueError, match="dist"):
        Intrinsics(K=K, width=10, height=10, dist=np.zeros(3))
    with pytest.raises(ValueError, match="rotation"):
        Camera(Intrinsics(K=K, width=10, height=10), R=np.diag([1.0, 1.0, -1.0]), t=np.zeros(3))


def test_view_without_extrinsics_is_explicit():
    intr = Intrinsics(K=np.eye(3), width=10, height=10)
    v = View("c4", {"rgb": intr})
    assert not v.has_extrinsics
    with pytest.raises(MissingExtrinsicsError, match="c4"):
        v.camera("rgb")
    cam = _camera()
    posed = View("c1", {"rgb": cam.intrinsics}, {"rgb": (cam.R, cam.t)})
    rig = Rig({"c1": posed, "c4": v})
    assert [w.name for w in rig.posed_views()] == ["c1"]
    assert set(rig.cameras("rgb")) == {"c1"}
    with pytest.raises(KeyError, match="no view 'c9'"):
        rig["c9"]
    with pytest.raises(KeyError, match="imager 'ir1'"):
        posed.camera("ir1")
