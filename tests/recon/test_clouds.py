"""Per-view clouds and the table plane: closed-form scenes, and the real CCM id12 frames."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Camera, Intrinsics, look_at
from recon.clouds import CloudConfig, PlaneNotFoundError, ViewFrame, fit_table_plane, view_cloud


def _camera(eye, target=(0.0, 0.0, 0.05), w=160, h=120) -> Camera:
    K = np.array([[120.0, 0, (w - 1) / 2], [0, 120.0, (h - 1) / 2], [0, 0, 1]])
    R, t = look_at(np.array(eye, float), np.array(target, float))
    return Camera(Intrinsics(K, w, h), R, t)


def _plane_depth(cam: Camera, normal, offset) -> np.ndarray:
    o, d = cam.pixel_rays()
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    s = (offset - o @ n) / (d @ n)
    pts = o + s[:, None] * d
    return cam.to_camera(pts)[:, 2].reshape(cam.height, cam.width).astype(np.float32)


def _real_frame(shared_data, frame: str) -> ViewFrame:
    import cv2

    from calib.calibfile import read_ccm_calibration

    src = shared_data / "ccm_id12_0000"
    view = read_ccm_calibration(src / "calib" / "c1_calib.pickle", name="c1")
    rgb = cv2.imread(str(src / frame / "c1_rgb.png"))[..., ::-1].copy()
    raw = cv2.imread(str(src / frame / "c1_depth.png"), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) / 1000.0
    depth[raw == 0] = np.nan
    ir1 = cv2.imread(str(src / frame / "c1_ir1_ir.png"))[..., 0]
    return ViewFrame("c1", view.camera("rgb"), rgb, depth, ir1, view.camera("ir1"))


def test_back_projection_recovers_a_tilted_plane():
    n = np.array([np.sin(np.radians(3.0)), 0.0, np.cos(np.radians(3.0))])
    cam = _camera((0.0, 1.2, 0.9))
    depth = _plane_depth(cam, n, 0.05)
    rgb = np.full((cam.height, cam.width, 3), 128, np.uint8)
    cloud = view_cloud(ViewFrame("c1", cam, rgb, depth))
    assert len(cloud) > 0.9 * depth.size
    assert np.allclose(cloud.points @ n, 0.05, atol=1e-5)
    pl = fit_table_plane(cloud.points, cloud.normals, min_inliers=100)
    assert abs(pl.tilt_deg - 3.0) < 0.05
    assert abs(pl.offset - 0.05) < 1e-3
    # Grid normals are those of the plane, facing the camera.
    good = np.linalg.norm(cloud.normals, axis=1) > 0.5
    assert np.median(np.abs(cloud.normals[good] @ n)) > 0.999


def test_edges_range_ir_and_invalid_pixels():
    cam = _camera((0.0, 1.2, 0.9))
    depth = _plane_depth(cam, (0, 0, 1), 0.0)
    depth[40:80, 60:100] -= 0.3  # a box in front: its outline is a depth edge
    depth[:5] = np.nan
    depth[5:8] = 9.0  # beyond max_range
    rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
    ir = np.full((cam.height, cam.width), 120, np.uint8)
    ir[:, :40] = 255  # saturated IR on the left
    fr = ViewFrame("c1", cam, rgb, depth, ir, cam)
    c = view_cloud(fr)
    assert c.rejected["invalid"] == 5 * cam.width
    assert c.rejected["range"] == 3 * cam.width
    assert c.rejected["edge"] > 100
    left = c.pixels[:, 0] < 38
    assert np.all(c.confidence[left] <= 0.3 + 1e-9)
    assert np.median(c.confidence[~left]) > 0.9
    strided = view_cloud(fr, config=CloudConfig(stride=2))
    assert 0.2 * len(c) < len(strided) < 0.3 * len(c)


def test_camera_frame_without_extrinsics():
    cam = _camera((0.0, 1.2, 0.9))
    depth = _plane_depth(cam, (0, 0, 1), 0.0)
    fr = ViewFrame("c4", None, np.zeros((cam.height, cam.width, 3), np.uint8), depth, intrinsics=cam.intrinsics)
    c = view_cloud(fr)
    assert c.frame == "camera"
    assert np.allclose(c.points[:, 2], depth[c.pixels[:, 1], c.pixels[:, 0]])
    posed = view_cloud(fr, pose=cam.camera_to_world)
    assert np.allclose(posed.points[:, 2], 0.0, atol=1e-6)


def test_no_plane_is_an_error():
    rng = np.random.default_rng(0)
    with pytest.raises(PlaneNotFoundError):
        fit_table_plane(rng.uniform(-1, 1, size=(3000, 3)))


@pytest.mark.parametrize("frame", ["frame_0001", "frame_0020"])
def test_real_table_plane(shared_data, frame):
    """The real depth, back-projected with the rgb camera, has a horizontal table 3-6 cm above
    the calibration's z = 0 (never assumed: the plane is found by RANSAC)."""
    fr = _real_frame(shared_data, frame)
    c = view_cloud(fr, config=CloudConfig(stride=2))
    pl = fit_table_plane(c.points, c.normals)
    assert pl.tilt_deg < 5.0
    inl = np.abs(pl.height(c.points)) < 0.01
    height = float(c.points[inl, 2].mean())
    assert 0.03 <= height <= 0.06, height
    assert pl.inlier_rms < 0.006
    # The table is the tablecloth at the bottom of the image.
    assert np.median(c.pixels[inl, 1]) > 0.7 * fr.shape[0]


def test_real_held_box_stands_out(shared_data):
    """Frame 20: the pasta box held by the person is found as a compact cluster in view 1."""
    from recon.masks import segment_depth

    fr = _real_frame(shared_data, "frame_0020")
    c = view_cloud(fr, config=CloudConfig(stride=2))
    pl = fit_table_plane(c.points, c.normals)
    m = segment_depth({"c1": fr}, pl)["c1"]
    assert m.status == "ok", m.reason
    ys, xs = np.nonzero(m.mask)
    # The box is at columns ~675-775, rows ~265-405 of the rgb frame.
    assert 660 < np.median(xs) < 790 and 260 < np.median(ys) < 410
    assert 5000 < m.area < 25000
    # Most of the box's blue face is in the mask. (The real depth is offset by ~10-30 px from
    # the rgb at this outline; the segmenter moves the mask back onto the rgb edges.)
    rgb = fr.rgb.astype(int)
    blue = (rgb[..., 2] > rgb[..., 0] + 25) & (rgb[..., 2] > rgb[..., 1] + 10)
    box = np.zeros_like(blue)
    box[260:410, 670:780] = True
    face = blue & box
    assert face.sum() > 4000
    assert (m.mask & face).sum() > 0.6 * face.sum()
    # The box's depth lies where the mask was before it was moved onto the rgb outline.
    dm = m.mask if m.depth_mask is None else m.depth_mask
    ys, xs = np.nonzero(dm)
    pts = fr.camera.back_project(np.column_stack([xs, ys]).astype(float), fr.depth[ys, xs])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = np.percentile(pts, [5, 95], axis=0)
    assert 0.1 < np.max(hi - lo) < 0.4
    assert 0.2 < np.median(pl.height(pts)) < 0.7


def _sphere_frames(r=0.1):
    frames = []
    for name, eye in {"c1": (0.8, 0.6, 0.5), "c2": (-0.8, 0.6, 0.5), "c3": (0.0, 1.0, 0.2)}.items():
        cam = _camera(eye, target=(0, 0, 0), w=160, h=120)
        o, d = cam.pixel_rays()
        b = np.einsum("ij,ij->i", o, d)
        disc = b * b - (np.einsum("ij,ij->i", o, o) - r * r)
        s = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        depth = cam.to_camera(o + s[:, None] * d)[:, 2].reshape(cam.height, cam.width).astype(np.float32)
        frames.append(ViewFrame(name, cam, np.full((cam.height, cam.width, 3), 90, np.uint8), depth))
    return frames


def test_fusion_and_tsdf_of_a_sphere():
    from recon.pointfusion import FusionConfig, Roi, fuse_clouds, tsdf_mesh

    frames = _sphere_frames()
    clouds = [view_cloud(f) for f in frames]
    fused = fuse_clouds(clouds, config=FusionConfig(voxel=0.004, normals="knn"))
    assert set(fused.views) == {"c1", "c2", "c3"} and len(set(fused.view.tolist())) == 3
    r = np.linalg.norm(fused.points, axis=1)
    assert np.median(np.abs(r - 0.1)) < 0.001
    # Normals face outwards, towards the cameras that saw the points.
    assert np.median(np.einsum("ij,ij->i", fused.normals, fused.points / r[:, None])) > 0.95
    mesh = tsdf_mesh(frames, voxel=0.004, roi=Roi(np.full(3, -0.2), np.full(3, 0.2)))
    v = np.asarray(mesh.vertices)
    assert len(v) > 500
    assert np.median(np.abs(np.linalg.norm(v, axis=1) - 0.1)) < 0.003
