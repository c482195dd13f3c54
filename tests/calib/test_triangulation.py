"""Triangulation, pycolmap conversions and bundle adjustment, on the real CCM c1..c3 cameras."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from calib import Camera, Intrinsics, Rig, View, look_at, read_ccm_calibration
from calib.chessboard import chessboard_points
from calib.colmap import (
    camera_from_pycolmap,
    camera_to_pycolmap,
    intrinsics_from_pycolmap,
    intrinsics_to_pycolmap,
    pixels_to_pycolmap,
)
from calib.triangulation import refine_rig, reprojection_errors, triangulate_points


@pytest.fixture(scope="module")
def ccm_rig(shared_data) -> Rig:
    views = [
        read_ccm_calibration(shared_data / f"ccm_id12_0000/calib/c{i}_calib.pickle") for i in range(1, 5)
    ]
    return Rig({v.name: v for v in views})


@pytest.fixture(scope="module")
def ccm_cameras(ccm_rig) -> list[Camera]:
    # c4 has no extrinsics in the file, so the posed cameras are c1..c3.
    cams = ccm_rig.cameras("rgb")
    assert list(cams) == ["c1", "c2", "c3"]
    return list(cams.values())


def _workspace_points(n: int, seed: int) -> np.ndarray:
    """Points in a 30 cm box on the table (where the CCM containers stand)."""
    return np.random.default_rng(seed).uniform([-0.15, -0.15, 0.0], [0.15, 0.15, 0.3], size=(n, 3))


def _project_all(cameras, P) -> np.ndarray:
    return np.stack([c.project(P)[0] for c in cameras])


def _numeric_jacobian(cameras, X, h=1e-6) -> np.ndarray:
    """(n, 2m, 3) d(pixels)/d(point) at each point of X."""
    J = np.empty((len(X), 2 * len(cameras), 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        d = (_project_all(cameras, X + e) - _project_all(cameras, X - e)) / (2 * h)
        J[:, :, k] = d.transpose(1, 0, 2).reshape(len(X), -1)
    return J


def _angle_deg(Ra, Rb) -> float:
    # ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2): accurate near zero, unlike the trace formula.
    return float(np.rad2deg(2 * np.arcsin(min(1.0, np.linalg.norm(Ra - Rb) / (2 * np.sqrt(2))))))


# --------------------------------------------------------------------------------------------
# Triangulation


def test_triangulation_is_exact_without_noise_including_distortion(ccm_cameras):
    dist = np.array([-0.1, 0.05, 0.001, -0.001, 0.01])
    distorted = Intrinsics(ccm_cameras[0].K, 1280, 720, dist)
    cams = ccm_cameras + [Camera(distorted, *look_at([0.8, -1.0, 0.9], [0, 0, 0.1]))]
    P = _workspace_points(200, seed=1)
    res = triangulate_points(cams, _project_all(cams, P))
    np.testing.assert_allclose(res.points, P, atol=1e-9)
    assert np.nanmax(res.reprojection_errors) < 1e-6
    assert res.reasons == ("",) * 200 and np.all(res.n_views == 4)


def test_triangulation_error_matches_first_order_covariance(ccm_cameras):
    """0.5 px noise in c1..c3: the 3D errors follow the covariance sigma^2 (J^T J)^-1."""
    sigma = 0.5
    P = _workspace_points(500, seed=2)
    uv = _project_all(ccm_cameras, P)
    rng = np.random.default_rng(3)
    noisy = uv + rng.normal(0, sigma, uv.shape)
    res = triangulate_points(ccm_cameras, noisy)
    err = res.points - P
    J = _numeric_jacobian(ccm_cameras, P)
    info = np.einsum("nki,nkj->nij", J, J) / sigma**2
    d2 = np.einsum("ni,nij,nj->n", err, info, err)
    # Mahalanobis distances of a 3-dof Gaussian: mean 3 (standard error 0.11 for 500 points).
    rms_mm = 1000 * np.sqrt(np.mean(np.sum(err**2, axis=1)))
    pred_mm = 1000 * np.sqrt(np.mean(np.trace(np.linalg.inv(info), axis1=1, axis2=2)))
    print(
        f"\nc1..c3, 0.5 px noise, 500 points in a 30 cm box: 3D rms {rms_mm:.2f} mm "
        f"(first-order prediction {pred_mm:.2f} mm), max {1000 * np.abs(err).max():.2f} mm per axis, "
        f"mean Mahalanobis^2 {d2.mean():.2f} (expect 3), reprojection rms {res.rms:.3f} px"
    )
    assert 2.6 < d2.mean() < 3.4
    assert rms_mm < 2.0
    # A 3-parameter fit to 2m residuals leaves E[sum r^2] = sigma^2 (2m - 3) per point, so the
    # RMS over its m 2D observations is sigma sqrt((2m - 3) / m) (= sigma for m = 3 views).
    assert res.rms == pytest.approx(sigma * np.sqrt((6 - 3) / 3), rel=0.05)


def test_refinement_lowers_every_points_reprojection_cost(ccm_cameras):
    P = _workspace_points(300, seed=4)
    uv = _project_all(ccm_cameras, P) + np.random.default_rng(5).normal(0, 1.0, (3, 300, 2))
    dlt = triangulate_points(ccm_cameras, uv, refine=False)
    ml = triangulate_points(ccm_cameras, uv, refine=True)
    c_dlt = np.sum(dlt.reprojection_errors**2, axis=0)
    c_ml = np.sum(ml.reprojection_errors**2, axis=0)
    assert np.all(c_ml <= c_dlt + 1e-9)
    assert c_ml.sum() < 0.97 * c_dlt.sum()
    # At the optimum the gradient J^T r vanishes.
    J = _numeric_jacobian(ccm_cameras, ml.points)
    r = (_project_all(ccm_cameras, ml.points) - uv).transpose(1, 0, 2).reshape(300, -1)
    assert np.abs(np.einsum("nki,nk->ni", J, r)).max() < 1e-3 * np.abs(J).max()


def test_missing_views_and_reasons(ccm_cameras):
    P = _workspace_points(6, seed=6)
    uv = _project_all(ccm_cameras, P)
    uv[0, 0] = np.nan  # point 0: seen by c2, c3
    uv[:2, 1] = np.nan  # point 1: seen by c3 only
    uv[:, 2] = np.nan  # point 2: seen by none
    uv[1, 3, 0] = np.nan  # point 3: half an observation is no observation
    res = triangulate_points(ccm_cameras, uv)
    assert res.valid.tolist() == [True, False, False, True, True, True]
    assert res.reasons[1] == "seen in 1 view(s), need 2" and res.reasons[2].startswith("seen in 0")
    assert res.n_views.tolist() == [2, 1, 0, 2, 3, 3]
    np.testing.assert_allclose(res.points[res.valid], P[res.valid], atol=1e-9)
    assert np.isnan(res.reprojection_errors[0, 0]) and np.isnan(res.reprojection_errors[1, 3])
    assert np.all(np.isnan(res.reprojection_errors[:, 1]))
    assert np.isfinite(res.reprojection_errors[1:, 0]).all()
    assert res.view_rms.shape == (3,)


def test_point_behind_a_camera_is_rejected():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    intr = Intrinsics(K, 640, 480)
    a = Camera(intr, np.eye(3), np.zeros(3))
    b = Camera(intr, np.eye(3), np.array([-0.2, 0.0, 0.0]))
    X = np.array([[0.1, 0.05, -1.0]])  # behind both cameras: a DLT finds it, cheirality rejects it
    uv = np.stack([np.asarray(c.K @ c.to_camera(X)[0]) for c in (a, b)])
    uv = (uv[:, :2] / uv[:, 2:])[:, None, :]
    res = triangulate_points([a, b], uv)
    assert not res.valid[0] and res.reasons[0].startswith("behind view")


def test_bad_shapes_are_refused(ccm_cameras):
    with pytest.raises(ValueError, match=r"\(3 views, n points, 2\)"):
        triangulate_points(ccm_cameras, np.zeros((2, 5, 2)))
    with pytest.raises(ValueError, match="min_views"):
        triangulate_points(ccm_cameras, np.zeros((3, 5, 2)), min_views=1)
    with pytest.raises(ValueError, match="4 points"):
        reprojection_errors(ccm_cameras, np.zeros((4, 3)), np.zeros((3, 5, 2)))


# --------------------------------------------------------------------------------------------
# pycolmap conversions


@pytest.mark.parametrize(
    "dist, model",
    [
        ((), "PINHOLE"),
        ((-0.12, 0.05, 0.001, -0.0005), "OPENCV"),
        ((0.1, -0.2, 0.001, 0.002, 0.05, 0.02, -0.01, 0.03), "FULL_OPENCV"),
    ],
)
def test_pycolmap_projection_equals_ours_plus_half_pixel(ccm_cameras, dist, model):
    base = ccm_cameras[1]
    cam = Camera(Intrinsics(base.K, base.width, base.height, np.array(dist, float)), base.R, base.t)
    pc, pose = camera_to_pycolmap(cam, camera_id=7)
    assert pc.model_name == model and pc.camera_id == 7
    P = _workspace_points(50, seed=8)
    ours, _ = cam.project(P)
    cam_pts = P @ pose.rotation.matrix().T + pose.translation
    np.testing.assert_allclose(cam_pts, cam.to_camera(P), atol=1e-12)
    theirs = pc.img_from_cam(cam_pts)
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5), fillmass (OpenCV) at (0, 0).
    np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-6)
    np.testing.assert_allclose(pixels_to_pycolmap(ours), ours + 0.5)
    back = camera_from_pycolmap(pc, pose)
    np.testing.assert_allclose(back.K, cam.K, atol=1e-12)
    np.testing.assert_allclose(back.dist, cam.dist, atol=1e-15)
    np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
    np.testing.assert_allclose(back.t, cam.t, atol=1e-12)


def test_pycolmap_default_camera_is_centred_in_our_convention():
    # COLMAP's own default principal point is (w / 2, h / 2): the image centre in its
    # convention, (w - 1) / 2 in ours.
    pc = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    intr = intrinsics_from_pycolmap(pc)
    np.testing.assert_allclose(intr.K[:2, 2], [319.5, 239.5])


def test_pycolmap_conversion_refusals_and_simple_models():
    K = np.array([[500.0, 0.3, 320], [0, 500, 240], [0, 0, 1]])
    with pytest.raises(ValueError, match="skew"):
        intrinsics_to_pycolmap(Intrinsics(K, 640, 480))
    K[0, 1] = 0
    with pytest.raises(ValueError, match="needs model OPENCV"):
        intrinsics_to_pycolmap(Intrinsics(K, 640, 480, np.array([0.1, 0, 0, 0])), model="PINHOLE")
    full = intrinsics_to_pycolmap(Intrinsics(K, 640, 480), model="FULL_OPENCV")
    assert full.model_name == "FULL_OPENCV"
    sr = pycolmap.Camera(
        camera_id=1, model="SIMPLE_RADIAL", width=640, height=480, params=[500.0, 320.5, 240.5, -0.1]
    )
    intr = intrinsics_from_pycolmap(sr)
    np.testing.assert_allclose(intr.K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(intr.dist[:2], [-0.1, 0.0])
    fish = pycolmap.Camera(
        camera_id=2, model="OPENCV_FISHEYE", width=640, height=480, params=[500.0, 500, 320, 240, 0, 0, 0, 0]
    )
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        intrinsics_from_pycolmap(fish)


# --------------------------------------------------------------------------------------------
# Bundle adjustment

BOARD = chessboard_points((9, 6), 0.04) + np.array([-0.06, -0.25, 0.0])  # 54 corners on the table


def _perturbed(cam: Camera, rng, *, deg: float = 1.0, metres: float = 0.01) -> Camera:
    """The camera turned by exactly `deg` about a random axis through its centre and moved by
    exactly `metres` in a random direction."""
    axis = rng.normal(size=3)
    move = rng.normal(size=3)
    dR = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.deg2rad(deg))[0]
    R = dR @ cam.R
    C = cam.center + move / np.linalg.norm(move) * metres
    return Camera(cam.intrinsics, R, -R @ C)


def _scene(ccm_cameras, n_free: int, seed: int):
    rng = np.random.default_rng(seed)
    free = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.4], size=(n_free, 3))
    P = np.vstack([BOARD, free])
    fixed = np.r_[np.ones(len(BOARD), bool), np.zeros(n_free, bool)]
    uv = _project_all(ccm_cameras, P)
    return P, fixed, uv, rng


def _moved_rig(rig: Rig, rng) -> Rig:
    """Every posed view moved rigidly (all its imagers together) by 1 deg and 1 cm."""
    views = {}
    for v in rig:
        if not v.has_extrinsics:
            views[v.name] = v
            continue
        rgb = v.camera("rgb")
        new = _perturbed(rgb, rng)
        ext = {}
        for k in v.imagers:
            c = v.camera(k)
            R_rel = c.R @ rgb.R.T
            ext[k] = (R_rel @ new.R, R_rel @ new.t + c.t - R_rel @ rgb.t)
        views[v.name] = View(v.name, v.intrinsics, ext)
    return Rig(views)


def test_bundle_adjustment_recovers_a_perturbed_ccm_rig_exactly_without_noise(ccm_rig, ccm_cameras):
    P, fixed, uv, rng = _scene(ccm_cameras, 200, seed=10)
    start = _moved_rig(ccm_rig, rng)
    known = np.where(fixed[:, None], P, np.nan)
    refined, pts, rep = refine_rig(start, uv, points=known, fixed_points=fixed)
    assert isinstance(refined, Rig) and refined.names == ccm_rig.names
    assert refined["c4"] is ccm_rig["c4"]  # no extrinsics: left alone
    assert rep.gauge == "54 fixed points" and rep.termination == "CONVERGENCE"
    assert rep.rms_before > 3.0 and rep.rms_after < 1e-6
    for name in ("c1", "c2", "c3"):
        for imager in ("rgb", "ir1", "ir2"):
            got, truth = refined.camera(name, imager), ccm_rig.camera(name, imager)
            assert _angle_deg(got.R, truth.R) < 1e-6, (name, imager)
            np.testing.assert_allclose(got.t, truth.t, atol=1e-7)
    np.testing.assert_allclose(pts, P, atol=1e-7)


def test_bundle_adjustment_with_noise_reduces_pose_errors_to_the_noise_floor(ccm_cameras):
    """Board corners at 0.1 px (sub-pixel corners), 200 free points at 0.5 px (features)."""
    P, fixed, uv, rng = _scene(ccm_cameras, 200, seed=11)
    sigma = np.where(fixed, 0.1, 0.5)[None, :, None]
    noisy = uv + rng.normal(size=uv.shape) * sigma
    start = [_perturbed(c, rng) for c in ccm_cameras]
    known = np.where(fixed[:, None], P, np.nan)
    refined, pts, rep = refine_rig(start, noisy, points=known, fixed_points=fixed)
    # The optimum BA reaches from the truth, to compare against.
    best, _, _ = refine_rig(ccm_cameras, noisy, points=known, fixed_points=fixed)
    rot = [_angle_deg(a.R, b.R) for a, b in zip(refined, ccm_cameras)]
    pos = [1000 * np.linalg.norm(a.center - b.center) for a, b in zip(refined, ccm_cameras)]
    print(
        f"\nBA on c1..c3 from 1 deg / 10 mm: rms {rep.rms_before:.2f} -> {rep.rms_after:.3f} px, "
        f"rotation errors {np.round(rot, 4)} deg, centre errors {np.round(pos, 2)} mm"
    )
    assert max(rot) < 0.1  # from 1 deg: a factor of 10 or more
    assert max(pos) < 2.5  # from 10 mm: a factor of 4 or more
    for a, b in zip(refined, best):
        assert _angle_deg(a.R, b.R) < 1e-4 and np.linalg.norm(a.center - b.center) < 1e-6
    # Residual rms: 2D noise of 54 x 0.1 px and 200 x 0.5 px per coordinate, less the
    # 3 * 200 + 18 fitted parameters: about 0.49 px.
    assert 0.38 < rep.rms_after < 0.58
    assert rep.rms_before > 5.0
    assert rep.n_points == 254 and rep.n_fixed_points == 54 and rep.dropped == ()
    np.testing.assert_array_equal(pts[fixed], P[fixed])


def test_bundle_adjustment_fixed_view_gauge_keeps_that_view_and_the_shape(ccm_cameras):
    """No known points: view 0 held, and the scale set by the initial baselines from view 0.
    Without noise the result is the truth scaled about view 0's centre by exactly that ratio."""
    P, _, uv, rng = _scene(ccm_cameras, 150, seed=12)
    free = P[len(BOARD):]
    uv = uv[:, len(BOARD):]
    start = [ccm_cameras[0]] + [_perturbed(c, rng) for c in ccm_cameras[1:]]
    cams = {"c1": start[0], "c2": start[1], "c3": start[2]}
    refined, pts, rep = refine_rig(cams, uv, fixed_views=["c1"])
    assert list(refined) == ["c1", "c2", "c3"] and "TWO_CAMS_FROM_WORLD" in rep.gauge
    assert rep.rms_after < 1e-6 and rep.rms_before > 1.0
    np.testing.assert_array_equal(refined["c1"].R, ccm_cameras[0].R)
    np.testing.assert_array_equal(refined["c1"].t, ccm_cameras[0].t)
    C0 = ccm_cameras[0].center
    s = sum(np.linalg.norm(c.center - C0) for c in start) / sum(
        np.linalg.norm(c.center - C0) for c in ccm_cameras
    )
    assert abs(s - 1) < 0.02
    for got, truth in zip(refined.values(), ccm_cameras):
        assert _angle_deg(got.R, truth.R) < 1e-6
        np.testing.assert_allclose(got.center, C0 + s * (truth.center - C0), atol=1e-7)
    np.testing.assert_allclose(pts, C0 + s * (free - C0), atol=1e-7)


def test_bundle_adjustment_refines_focal_lengths_when_asked(ccm_cameras):
    P, fixed, uv, rng = _scene(ccm_cameras, 200, seed=13)
    start = []
    for c in ccm_cameras:
        K = c.K.copy()
        K[0, 0] *= 1.01
        K[1, 1] *= 0.99
        wrong = Camera(Intrinsics(K, c.width, c.height), c.R, c.t)
        start.append(_perturbed(wrong, rng, deg=0.5, metres=0.005))
    known = np.where(fixed[:, None], P, np.nan)
    held, _, rep_held = refine_rig(start, uv, points=known, fixed_points=fixed)
    free, _, rep = refine_rig(start, uv, points=known, fixed_points=fixed, fix_intrinsics=False)
    print(
        f"\nfocal lengths off by 1 %: rms after BA {rep_held.rms_after:.3f} px with them held, "
        f"{rep.rms_after:.2e} px with them refined"
    )
    assert rep_held.rms_after > 0.05  # the poses cannot absorb wrong focal lengths entirely
    assert rep.rms_after < 1e-5
    for a, truth in zip(free, ccm_cameras):
        np.testing.assert_allclose(a.K, truth.K, rtol=1e-7, atol=1e-6)
        assert _angle_deg(a.R, truth.R) < 1e-5
    for a, s in zip(held, start):
        np.testing.assert_array_equal(a.K, s.K)


def test_bundle_adjustment_drops_points_it_cannot_use(ccm_cameras):
    P, fixed, uv, rng = _scene(ccm_cameras, 40, seed=14)
    uv[:2, 60] = np.nan  # a free point seen once: dropped
    uv[:, 0] = np.nan  # a fixed point seen nowhere: dropped
    uv[1:, 1] = np.nan  # a fixed point seen once: dropped too (COLMAP needs tracks of 2)
    known = np.where(fixed[:, None], P, np.nan)
    refined, pts, rep = refine_rig(ccm_cameras, uv, points=known, fixed_points=fixed)
    assert dict(rep.dropped) == {
        0: "seen in 0 view(s), need 2",
        1: "seen in 1 view(s), need 2",
        60: "seen in 1 view(s), need 2",
    }
    assert np.isnan(pts[[0, 1, 60]]).all() and rep.n_points == len(P) - 3
    assert rep.n_fixed_points == len(BOARD) - 2
    assert rep.n_observations == 3 * (len(P) - 3)
    assert rep.rms_after < 1e-6
    with pytest.raises(ValueError, match="finite coordinates"):
        refine_rig(ccm_cameras, uv, fixed_points=fixed)
    with pytest.raises(ValueError, match="loss"):
        refine_rig(ccm_cameras, uv, loss="l2")
    with pytest.raises(KeyError, match="c9"):
        refine_rig(dict(zip(["c1", "c2", "c3"], ccm_cameras)), uv, fixed_views=["c9"])
