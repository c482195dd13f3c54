"""LoDE: the vectorised scan reproduces a plain per-point port of the official loop."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.calibfile import read_ccm_calibration
from recon.lode import LodeConfig, lode, lode_centroid, lode_scan, mask_centroid
from recon.primitives import Box, Frustum, Revolution, pose_from_axis, render_silhouette

LODE_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "lode_id15"


def lode_loop_reference(cameras, masks, centroid, config: LodeConfig = LodeConfig()):
    """The official scan (CORSMAL/LoDE ``getObjectDimensions``), one circle at a time.

    A port of its loops as they are: ``cv2.projectPoints`` with the 3x3 rotation as ``rvec`` and
    no distortion, ``astype(int)`` pixels, the first radius (from the largest) whose points all
    fall inside both masks. Only change: a point outside the image counts as outside the mask
    (the official indexing wraps negative pixels round and raises on the others).

    Returns (width, height, mean radius over fitted heights, radii, converged), metres.
    """
    radiuses = np.linspace(config.radius_max, config.radius_min, num=config.n_radii)
    angles = np.linspace(0.0, config.angle_max_deg, num=config.n_angles)
    heights = np.linspace(config.height_min, config.height_max, num=config.n_heights)
    est, conv = [], []
    for height in heights:
        for rad in radiuses:
            p3d = np.array([[centroid[0] + rad * math.cos(math.radians(a)),
                             centroid[1] + rad * math.sin(math.radians(a)), height] for a in angles])
            inside = True
            for cam, seg in zip(cameras, masks):
                p2d, _ = cv2.projectPoints(p3d, np.array(cam.R), np.array(cam.t), np.array(cam.K),
                                           np.zeros(5))
                p2d = p2d.squeeze().astype(int)
                h, w = seg.shape
                ok = (p2d[:, 0] >= 0) & (p2d[:, 0] < w) & (p2d[:, 1] >= 0) & (p2d[:, 1] < h)
                if not ok.all():
                    inside = False
                    continue
                are_in = seg[p2d[:, 1], p2d[:, 0]]
                if np.count_nonzero(are_in) != are_in.shape[0]:
                    inside = False
            if inside:
                est.append(rad)
                conv.append(True)
                break
            if rad == config.radius_min:
                est.append(rad)
                conv.append(False)
                break
    est, conv = np.array(est), np.array(conv)
    z = heights[conv]
    return 2 * est.max(), z[-1] - z[0], est[conv].mean(), est, conv


def _real_pair():
    cams = [read_ccm_calibration(LODE_DIR / "calibration" / f"c{i}_calib.pickle").camera("rgb")
            for i in (1, 2)]
    masks = [cv2.imread(str(LODE_DIR / "masks" / f"c{i}_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
             for i in (1, 2)]
    return cams, masks


needs_real = pytest.mark.skipif(not LODE_DIR.is_dir(), reason=f"{LODE_DIR} not found")


@needs_real
@pytest.mark.parametrize("shape", ["frustum", "stemmed"])
def test_fast_scan_reproduces_the_loop_on_rendered_masks(shape):
    cams, _ = _real_pair()
    base = np.array([0.17, 0.07, -0.02])
    if shape == "frustum":
        prim = Frustum(0.028, 0.042, 0.13, pose=pose_from_axis(base, [0.05, 0.0, 1.0]))
        cfg = LodeConfig()
    else:  # a stemmed glass, on a coarser scan to keep the loop short
        z = np.array([0.0, 0.004, 0.008, 0.07, 0.09, 0.13, 0.16])
        r = np.array([0.035, 0.035, 0.004, 0.004, 0.03, 0.04, 0.036])
        prim = Revolution(z, r, stem_height=0.07, pose=pose_from_axis(base, [0, 0, 1.0]))
        cfg = LodeConfig(height_min=-0.05, height_max=0.25, n_heights=150, n_radii=73)
    masks = [render_silhouette(prim, c, segments=96) for c in cams]
    centroid = lode_centroid(cams, masks)
    fast = lode_scan(cams, masks, centroid, config=cfg)
    width, height, mean_r, radii, conv = lode_loop_reference(cams, masks, centroid, cfg)
    assert fast.status == "ok"
    assert np.array_equal(fast.converged, conv)
    assert np.array_equal(fast.radii, radii)
    assert fast.width == width and fast.height == height
    assert fast.capacity == pytest.approx(np.pi * mean_r**2 * height, rel=1e-12)
    # LoDE's known excess: circles below the base and above the rim still fit both silhouettes.
    assert fast.height >= prim.height - 0.002


@needs_real
def test_centroid_matches_opencv_triangulation():
    cams, masks = _real_pair()
    c1, c2 = mask_centroid(masks[0]), mask_centroid(masks[1])
    X = cv2.triangulatePoints(cams[0].projection_matrix, cams[1].projection_matrix,
                              c1.reshape(2, 1), c2.reshape(2, 1)).ravel()
    # Both are linear DLT but weigh the equations differently (OpenCV's solver is not
    # normalised): microns apart; the scan uses x, y only.
    assert np.allclose(lode_centroid(cams, masks)[:2], X[:2] / X[3], atol=2e-5)


@needs_real
def test_real_lode_pair_width_and_height():
    """Object 15 of the CORSMAL Containers set: a glass bottle 295 mm tall and 77.1 mm wide."""
    cams, masks = _real_pair()
    res = lode(cams, masks)
    assert res.status == "ok"
    assert res.width == pytest.approx(0.0771, rel=0.05)
    # Measured 317.6 mm: LoDE's known excess (+7.7 %) puts its height outside 5 %; it must still
    # be the bottle, not something else.
    assert 0.295 <= res.height <= 0.295 * 1.10


def test_bad_input_fails_with_a_reason():
    cam_masks = [np.zeros((48, 64), bool), np.zeros((48, 64), bool)]
    from calib.camera import Camera, Intrinsics, look_at

    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    cams = [Camera(Intrinsics(K, 64, 48), *look_at(np.array([x, -1.0, 0.3]), np.zeros(3)))
            for x in (-0.5, 0.5)]
    res = lode(cams, cam_masks)
    assert res.status == "failed" and "empty" in res.reason and res.capacity == -1.0
    assert lode(cams[:1], cam_masks[:1]).status == "failed"
    # A box far larger than the largest radius: no circle... still fits somewhere; a mask that
    # lies away from the centroid's vertical line fits nowhere.
    m = np.zeros((48, 64), bool)
    m[0:3, 0:3] = True
    res = lode_scan(cams, [m, m], np.array([0.0, 0.0, 0.0]))
    assert res.status == "failed" and res.width == -1.0


def test_box_masks_give_a_lode_estimate():
    from calib.camera import Camera, Intrinsics, look_at

    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    cams = [Camera(Intrinsics(K, 640, 480), *look_at(np.array([x, -0.8, 0.35]), np.array([0, 0, 0.1])))
            for x in (-0.4, 0.4)]
    box = Box(0.08, 0.05, 0.15)
    masks = [render_silhouette(box, c) for c in cams]
    res = lode(cams, masks)
    assert res.status == "ok"
    assert 0.04 <= res.width <= 0.1 and res.height >= 0.15
