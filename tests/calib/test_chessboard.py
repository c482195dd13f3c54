"""Chessboard calibration on boards rendered through known cameras.

The renderer below intersects the rays of 3x3 sub-pixel samples per pixel with the board plane
(through the camera's distortion) and averages them: an antialiased image whose true corner
positions are the projections of :func:`calib.chessboard.chessboard_points`.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib import Camera, Intrinsics, look_at, read_ccm_calibration
from calib.chessboard import (
    ChessboardNotFoundError,
    board_pose,
    calibrate_intrinsics,
    calibrate_rig,
    chessboard_points,
    find_chessboard_corners,
)

PATTERN = (9, 6)


def _sample_grid(intr: Intrinsics, S: int):
    """Undistorted normalised coordinates of S x S samples per pixel: x, y broadcastable."""
    off = (np.arange(S) + 0.5) / S - 0.5
    us = (np.arange(intr.width)[:, None] + off).ravel()
    vs = (np.arange(intr.height)[:, None] + off).ravel()
    if intr.has_distortion:
        uu, vv = np.meshgrid(us, vs)
        xy = intr.pixels_to_normalised(np.column_stack([uu.ravel(), vv.ravel()])).astype(np.float32)
        return xy[:, 0].reshape(uu.shape), xy[:, 1].reshape(uu.shape)
    K = intr.K
    y = ((vs - K[1, 2]) / K[1, 1])[:, None]
    x = (us[None, :] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return x.astype(np.float32), y.astype(np.float32)


def render_chessboard(
    camera: Camera,
    square_size: float,
    *,
    pattern=PATTERN,
    board_R=np.eye(3),
    board_t=np.zeros(3),
    supersample: int = 3,
    grid=None,
    noise: float = 1.5,
    seed: int = 0,
) -> np.ndarray:
    """(h, w) uint8 image of a board (board frame -> world: x_w = board_R x_b + board_t)."""
    cols, rows = pattern
    S = supersample
    x, y = grid if grid is not None else _sample_grid(camera.intrinsics, S)
    R = camera.R @ board_R
    t = camera.R @ board_t + camera.t
    # Normalised image coordinates -> board coordinates in squares, up to the plane's scale.
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    Hinv[:2] /= square_size
    H = Hinv.astype(np.float32)
    bz = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / bz
        Y = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / bz
    front = bz > 0
    # Square (a, c) spans X in [a - 1, a), Y in [c - 1, c); black when a + c is even, so the
    # outer square at the origin corner, (0, 0), is black, as the module docstring says.
    a, c = np.floor(X + 1), np.floor(Y + 1)
    board = front & (a >= 0) & (a <= cols) & (c >= 0) & (c <= rows)
    paper = front & (X >= -2) & (X < cols + 1) & (Y >= -2) & (Y < rows + 1)  # white margin
    black = board & (np.remainder(a + c, 2) == 0)
    img = np.where(black, np.float32(0.08), np.where(paper, np.float32(0.92), np.float32(0.45)))
    h, w = camera.height, camera.width
    img = img.reshape(h, S, w, S).mean(axis=(1, 3)) * 255
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _angle_deg(Ra, Rb) -> float:
    # ||Ra - Rb||_F = 2 sqrt(2) sin(angle / 2): accurate near zero, unlike the trace formula.
    return float(np.rad2deg(2 * np.arcsin(min(1.0, np.linalg.norm(Ra - Rb) / (2 * np.sqrt(2))))))


def test_chessboard_points_layout():
    P = chessboard_points((4, 3), 0.05)
    assert P.shape == (12, 3)
    np.testing.assert_allclose(P[1], [0.05, 0, 0])
    np.testing.assert_allclose(P[4], [0, 0.05, 0])
    np.testing.assert_allclose(P[-1], [0.15, 0.10, 0])
    with pytest.raises(ValueError, match="square"):
        chessboard_points((5, 5), 0.03)


# A camera with distortion and unequal focal lengths, for intrinsics.
K_TRUE = np.array([[620.0, 0.0, 322.5], [0.0, 615.0, 236.8], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.15, 0.08, 0.001, -0.0007])
INTR_TRUE = Intrinsics(K=K_TRUE, width=640, height=480, dist=DIST_TRUE)
SQUARE = 0.03


def _board_poses(n: int, seed: int = 3):
    """Board-to-camera poses: the printed face toward the camera, tilted up to ~35 degrees,
    turned in-plane anywhere, at 0.45-0.75 m, spread over the image with the whole board
    (and its white margin) inside it, as a careful calibration would be shot."""
    rng = np.random.default_rng(seed)
    cols, rows = PATTERN
    centre = np.array([(cols - 1) / 2, (rows - 1) / 2, 0]) * SQUARE
    outline = np.array([[-2, -2, 0], [cols + 1, -2, 0], [-2, rows + 1, 0], [cols + 1, rows + 1, 0]])
    outline = outline * SQUARE
    cam = Camera(INTR_TRUE, np.eye(3), np.zeros(3))
    poses = []
    while len(poses) < n:
        face = np.diag([1.0, -1.0, -1.0])  # board z toward the camera
        spin = cv2.Rodrigues(np.array([0, 0, rng.uniform(-np.pi, np.pi)]))[0]
        tilt = cv2.Rodrigues(np.r_[rng.uniform(-0.6, 0.6, 2), 0.0])[0]
        R = tilt @ face @ spin
        z = rng.uniform(0.45, 0.75)
        target = np.r_[rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.25, 0.25) * z, z]
        t = target - R @ centre
        uv, _ = cam.project(outline @ R.T + t)
        if np.all(uv > 3) and np.all(uv < [INTR_TRUE.width - 4, INTR_TRUE.height - 4]):
            poses.append((R, t))
    return poses


@pytest.fixture(scope="module")
def intrinsics_images():
    cam = Camera(INTR_TRUE, np.eye(3), np.zeros(3))
    grid = _sample_grid(INTR_TRUE, 3)
    poses = _board_poses(12)
    images = {
        f"pose{k:02d}": render_chessboard(cam, SQUARE, board_R=R, board_t=t, grid=grid, seed=k)
        for k, (R, t) in enumerate(poses)
    }
    return images, poses


def test_calibrate_intrinsics_recovers_k_distortion_and_board_poses(intrinsics_images):
    images, poses = intrinsics_images
    res = calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE, distortion="k1k2p1p2")
    K = res.intrinsics.K
    print(
        f"\nintrinsics from 12 rendered 640x480 views: rms {res.rms:.3f} px, "
        f"fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}, "
        f"dist {np.round(res.intrinsics.dist[:4], 4)}"
    )
    assert res.names == tuple(images) and res.skipped == ()
    assert res.rms < 0.2
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [620.0, 615.0], rtol=0.005)
    np.testing.assert_allclose([K[0, 2], K[1, 2]], [322.5, 236.8], atol=2.0)
    assert K[0, 1] == 0.0
    np.testing.assert_allclose(res.intrinsics.dist[:2], DIST_TRUE[:2], atol=0.02)
    # The model predicts new views: exact corners of 20 held-out board poses, spread over the
    # image, fit with a re-estimated pose to within a tenth of a pixel.
    P = chessboard_points(PATTERN, SQUARE)
    held_out = []
    for R, t in _board_poses(20, seed=11):
        uv, _ = Camera(INTR_TRUE, R, t).project(P)
        held_out.append(board_pose(uv, res.intrinsics, pattern=PATTERN, square_size=SQUARE)[2])
    print(f"held-out reprojection rms: max {max(held_out):.3f} px, mean {np.mean(held_out):.3f} px")
    assert max(held_out) < 0.1
    # Board poses come out in the board frame of chessboard_points, whatever the in-plane turn.
    for (R, t), (R_true, t_true) in zip(res.board_poses, poses):
        assert _angle_deg(R, R_true) < 0.2
        assert np.linalg.norm(t - t_true) < 0.002
    assert np.all(res.per_image_rms < 0.3)


def test_calibrate_intrinsics_constraints(intrinsics_images):
    images, _ = intrinsics_images
    pp = calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE, fix_principal_point=True)
    np.testing.assert_allclose(pp.intrinsics.K[:2, 2], [319.5, 239.5])  # OpenCV's image centre
    assert abs(pp.intrinsics.K[0, 0] / 620.0 - 1) < 0.01
    one_f = calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE, fix_aspect_ratio=True)
    K = one_f.intrinsics.K
    assert K[0, 0] == pytest.approx(K[1, 1], rel=1e-12) and abs(K[0, 0] / 617.5 - 1) < 0.01
    # Truth has fx / fy = 1.008: holding them equal costs reprojection error.
    assert one_f.rms > 1.5 * calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE).rms
    none = calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE, distortion="none")
    assert np.all(none.intrinsics.dist == 0) and none.rms > 0.2
    rational = calibrate_intrinsics(images, pattern=PATTERN, square_size=SQUARE, distortion="rational")
    assert rational.intrinsics.dist.size == 8 and rational.rms < 0.1


def test_calibrate_intrinsics_names_the_image_without_a_board(intrinsics_images):
    images, _ = intrinsics_images
    bad = dict(images)
    bad["empty_table"] = np.full((480, 640), 115, np.uint8)
    with pytest.raises(ChessboardNotFoundError, match="empty_table") as info:
        calibrate_intrinsics(bad, pattern=PATTERN, square_size=SQUARE)
    assert info.value.name == "empty_table" and info.value.pattern == PATTERN
    res = calibrate_intrinsics(
        {k: bad[k] for k in list(bad)[-4:]}, pattern=PATTERN, square_size=SQUARE, on_missing="skip"
    )
    assert res.skipped == ("empty_table",) and len(res.names) == 3
    with pytest.raises(ValueError, match="at least 3"):
        calibrate_intrinsics(
            {k: bad[k] for k in list(bad)[-3:]}, pattern=PATTERN, square_size=SQUARE, on_missing="skip"
        )


def test_find_chessboard_corners_on_a_real_image_without_a_board(shared_data):
    img = cv2.imread(str(shared_data / "ccm_id12_0000/frame_0001/c1_rgb.png"))
    with pytest.raises(ChessboardNotFoundError, match="c1_rgb"):
        find_chessboard_corners(img, PATTERN, name="c1_rgb.png")


RIG_SQUARE = 0.04
# Board placement in the CCM world so that all three posed views see it whole.
BOARD_IN_CCM = np.array([0.1 - 4 * RIG_SQUARE, -0.15 - 2.5 * RIG_SQUARE, 0.0])


@pytest.fixture(scope="module")
def rig_truth(shared_data):
    """The real CCM c1..c3 RGB cameras, re-expressed in the board frame, plus one synthetic
    camera looking from the far side of the table (it sees the board turned by a half turn)."""
    cams = {}
    for name in ("c1", "c2", "c3"):
        cam = read_ccm_calibration(shared_data / f"ccm_id12_0000/calib/{name}_calib.pickle").camera("rgb")
        # World -> board is a shift; the camera's R is unchanged.
        cams[name] = Camera(cam.intrinsics, cam.R, cam.R @ BOARD_IN_CCM + cam.t)
    centre = np.array([4 * RIG_SQUARE, 2.5 * RIG_SQUARE, 0.0])
    R, t = look_at(centre + [0.3, -1.0, 0.7], centre)
    cams["far"] = Camera(cams["c1"].intrinsics, R, t)
    images = {k: render_chessboard(c, RIG_SQUARE, seed=i) for i, (k, c) in enumerate(cams.items())}
    return cams, images


def test_detected_corners_match_true_projections_in_board_order(rig_truth):
    cams, images = rig_truth
    P = chessboard_points(PATTERN, RIG_SQUARE)
    for name, cam in cams.items():
        corners = find_chessboard_corners(images[name], PATTERN, name=name)
        uv, _ = cam.project(P)
        err = np.linalg.norm(corners - uv, axis=1)
        print(f"\n{name}: corner error rms {np.sqrt(np.mean(err ** 2)):.3f} px, max {err.max():.3f} px")
        assert err.max() < 0.5, name


def test_corner_order_is_canonical_from_any_of_the_four_grid_orders(rig_truth):
    """OpenCV 4.14 orders a 9x6 board consistently (rows flipped against chessboard_points),
    so the detections above only exercise the mirror fix; feed all four orders directly."""
    from calib.chessboard import _canonical_order

    cams, images = rig_truth
    cols, rows = PATTERN
    for name in ("c2", "far"):
        uv, _ = cams[name].project(chessboard_points(PATTERN, RIG_SQUARE))
        g = uv.reshape(rows, cols, 2)
        for order in (g, g[::-1], g[:, ::-1], g[::-1, ::-1]):
            got = _canonical_order(order.reshape(-1, 2), images[name], cols, rows)
            np.testing.assert_array_equal(got, uv)


def test_calibrate_rig_recovers_ccm_extrinsics(rig_truth):
    cams, images = rig_truth
    intr = {k: c.intrinsics for k, c in cams.items()}
    res = calibrate_rig(images, intr, pattern=PATTERN, square_size=RIG_SQUARE)
    assert res.rig.names == tuple(cams)
    for name, truth in cams.items():
        cam = res.rig.camera(name, "rgb")
        ang = _angle_deg(cam.R, truth.R)
        dt = np.linalg.norm(cam.t - truth.t)
        print(f"\n{name}: R error {ang:.4f} deg, t error {dt * 1000:.3f} mm, rms {res.rms[name]:.3f} px")
        assert ang < 0.2, name
        assert dt < 0.002, name
        assert res.rms[name] < 0.3
        # World z is up: every camera is above the table.
        assert cam.center[2] > 0.2


def test_calibrate_rig_errors(rig_truth):
    cams, images = rig_truth
    intr = {k: c.intrinsics for k, c in cams.items()}
    with pytest.raises(ValueError, match="half"):
        calibrate_rig(images, intr, pattern=(8, 6), square_size=RIG_SQUARE)
    with pytest.raises(KeyError, match="far"):
        no_far = {k: v for k, v in intr.items() if k != "far"}
        calibrate_rig(images, no_far, pattern=PATTERN, square_size=RIG_SQUARE)
    blank = dict(images, c2=np.full_like(images["c2"], 110))
    with pytest.raises(ChessboardNotFoundError, match="view c2"):
        calibrate_rig(blank, intr, pattern=PATTERN, square_size=RIG_SQUARE)


def test_board_pose_is_exact_on_exact_corners():
    cam = Camera(INTR_TRUE, np.eye(3), np.zeros(3))
    R, t = _board_poses(1, seed=7)[0]
    P = chessboard_points(PATTERN, SQUARE)
    uv, _ = Camera(INTR_TRUE, R, t).project(P)
    R_est, t_est, rms = board_pose(uv, cam.intrinsics, pattern=PATTERN, square_size=SQUARE)
    assert _angle_deg(R_est, R) < 1e-6 and np.linalg.norm(t_est - t) < 1e-8 and rms < 1e-6
