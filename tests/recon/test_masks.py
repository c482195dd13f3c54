"""Masks: the given / depth / maskrcnn segmenters, the visual hull, container points."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.camera import Camera, Intrinsics, look_at
from recon.clouds import CloudConfig, ViewFrame, fit_table_plane, view_cloud
from recon.masks import (
    MaskRCNNWeightsError,
    container_points,
    mask_iou,
    segment_container,
    segment_maskrcnn,
    visual_hull,
)

REPO = Path(__file__).resolve().parents[2]


def _cam(eye, w=120, h=90) -> Camera:
    K = np.array([[110.0, 0, (w - 1) / 2], [0, 110.0, (h - 1) / 2], [0, 0, 1]])
    R, t = look_at(np.array(eye, float), np.zeros(3))
    return Camera(Intrinsics(K, w, h), R, t)


def _sphere_mask(cam: Camera, r: float = 0.08) -> np.ndarray:
    o, d = cam.pixel_rays()
    b = np.einsum("ij,ij->i", o, d)
    disc = b * b - (np.einsum("ij,ij->i", o, o) - r * r)
    return (disc > 0).reshape(cam.height, cam.width)


def _surface_distance(mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.fixture(scope="module")
def synth_set(tmp_path_factory) -> Path:
    """One synthetic recording (seed 5: a red cup, opaque), 2 frames, half resolution."""
    out = tmp_path_factory.mktemp("synth10")
    subprocess.run([sys.executable, "-m", "fusion.cli", "synth", str(out), "--n", "1", "--seed", "5",
                    "--scale", "0.5", "--n-frames", "2", "--containers", "ccm", "--video", "png",
                    "--workers", "1"], check=True, cwd=REPO, capture_output=True)
    return out


def _frames(root: Path, k: int):
    from fusion.ccm import list_recordings
    from fusion.fuse import view_frames

    rec = list_recordings(root).recordings[0]
    frames, problems = view_frames(rec, k)
    assert not problems
    return rec, frames


def test_given_masks_checked_per_view():
    fr = {"c1": ViewFrame("c1", None, np.zeros((6, 8, 3), np.uint8), None),
          "c2": ViewFrame("c2", None, np.zeros((6, 8, 3), np.uint8), None),
          "c3": ViewFrame("c3", None, np.zeros((6, 8, 3), np.uint8), None)}
    good = np.zeros((6, 8), np.uint8)
    good[2:4, 2:5] = 255
    res = segment_container(fr, method="given", given={"c1": good, "c2": np.zeros((5, 8), np.uint8)})
    assert res["c1"].status == "ok" and res["c1"].area == 6
    assert res["c2"].status == "failed" and "8x5" in res["c2"].reason
    assert res["c3"].status == "failed" and "no given mask" in res["c3"].reason


def test_depth_without_plane_fails_with_reason():
    fr = {"c1": ViewFrame("c1", None, np.zeros((6, 8, 3), np.uint8), None)}
    res = segment_container(fr, method="depth", plane=None)
    assert res["c1"].status == "failed" and "plane" in res["c1"].reason


def test_visual_hull_flags_the_odd_mask():
    cams = {n: _cam(e) for n, e in {"c1": (0.8, 0.6, 0.5), "c2": (-0.8, 0.6, 0.5), "c3": (0.0, 1.0, 0.2)}.items()}
    masks = {n: _sphere_mask(c) for n, c in cams.items()}
    hull = visual_hull(masks, cams, voxel=0.005, bounds=(np.full(3, -0.15), np.full(3, 0.15)))
    assert not hull.inconsistent
    assert min(hull.agreement.values()) > 0.85
    vol = len(hull.centers) * 0.005**3
    assert 4 / 3 * np.pi * 0.08**3 < vol < 2.0 * 4 / 3 * np.pi * 0.08**3  # a hull contains the object
    bad = dict(masks)
    bad["c2"] = np.roll(masks["c2"], 35, axis=1)
    hull = visual_hull(bad, cams, voxel=0.005, bounds=(np.full(3, -0.3), np.full(3, 0.3)))
    assert "c2" in hull.inconsistent


def test_maskrcnn_code_path_and_missing_weights(tmp_path, monkeypatch):
    fr = {"c1": ViewFrame("c1", None, np.random.default_rng(0).integers(0, 255, (64, 80, 3), dtype=np.uint8), None)}
    res = segment_maskrcnn(fr, weights="random", min_score=0.0)
    assert set(res) == {"c1"}
    r = res["c1"]
    assert r.status in ("ok", "failed") and (r.mask is None or r.mask.shape == (64, 80))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(MaskRCNNWeightsError, match="nothing can be downloaded"):
        segment_maskrcnn(fr, weights=None)
    with pytest.raises(MaskRCNNWeightsError, match="not found"):
        segment_maskrcnn(fr, weights=tmp_path / "nope.pth")


def test_depth_segmenter_on_synthetic(synth_set):
    """Seed 5, recording 0 (a red cup held by the hand): IoU against the visible ground truth."""
    import cv2

    rec, frames = _frames(synth_set, 1)
    posed = {n: f for n, f in frames.items() if f.camera is not None}
    clouds = {n: view_cloud(f, config=CloudConfig(stride=2)) for n, f in posed.items()}
    pl = fit_table_plane(np.concatenate([c.points for c in clouds.values()]),
                         np.concatenate([c.normals for c in clouds.values()]))
    scene = json.loads((synth_set / "_gt" / rec.id / "scene.json").read_text())
    assert not scene["container"]["transparent"]
    res = segment_container(posed, method="depth", plane=pl)
    ious = []
    for n, m in res.items():
        gt = cv2.imread(str(synth_set / "_gt" / rec.id / "masks" / f"{n}_rgb_visible_0001.png"), 0) > 0
        ious.append(mask_iou(m.mask, gt) if m.mask is not None else 0.0)
    # The cup is found in every view (0.97 / 0.88 / 0.97 when this was written).
    assert np.median(ious) >= 0.85 and min(ious) >= 0.6, ious

    # Handed the clouds, the segmenter back-projects nothing itself and gives the same masks.
    import recon.clouds as rc

    def no_backprojection(*a, **k):
        raise AssertionError("view_cloud called although the clouds were given")

    full = {n: view_cloud(f) for n, f in posed.items()}
    orig = rc.view_cloud
    rc.view_cloud = no_backprojection
    try:
        again = segment_container(posed, method="depth", plane=pl, clouds=full)
        one = segment_container({"c1": posed["c1"]}, method="depth", plane=pl, clouds={"c1": full["c1"]})
    finally:
        rc.view_cloud = orig
    assert one["c1"].status == "ok"
    for n in res:
        if res[n].mask is not None:
            assert mask_iou(res[n].mask, again[n].mask) > 0.95, n

    # Container points from the ground-truth masks lie on the true surface.
    import trimesh

    gt_masks = {n: cv2.imread(str(synth_set / "_gt" / rec.id / "masks" / f"{n}_rgb_visible_0001.png"), 0) > 0
                for n in posed}
    cp = container_points(clouds, gt_masks, voxel=0.003)
    assert len(cp) > 100 and cp.normals.shape == cp.points.shape
    solid = trimesh.load(synth_set / "_gt" / rec.id / "container_solid.ply", force="mesh")
    T = np.load(synth_set / "_gt" / rec.id / "container_poses.npy")[1]
    local = (cp.points - T[:3, 3]) @ T[:3, :3]
    d = _surface_distance(solid, local)
    assert np.median(d) < 0.006, np.median(d)
    # From the depth masks, checked against the other views' depth: as close.
    cp = container_points(clouds, res, voxel=0.003, frames=posed)
    assert len(cp) > 100
    d = _surface_distance(solid, (cp.points - T[:3, 3]) @ T[:3, :3])
    assert np.median(d) < 0.006, np.median(d)


def _two_spheres_depth(cam: Camera, spheres) -> np.ndarray:
    o, d = cam.pixel_rays()
    best = np.full(len(o), np.inf)
    for c, r in spheres:
        oc = o - np.asarray(c, float)
        b = np.einsum("ij,ij->i", oc, d)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
        s = -b - np.sqrt(np.where(disc > 0, disc, np.nan))
        best = np.fmin(best, np.where(np.isfinite(s), s, np.inf))
    pts = o + np.where(np.isfinite(best), best, np.nan)[:, None] * d
    return cam.to_camera(pts)[:, 2].reshape(cam.height, cam.width).astype(np.float32)


def test_container_points_carve_what_other_views_see_outside_their_masks():
    """A mask that took the hand along (view c1) loses the hand's points: views c2 and c3 see
    them, at their depth, outside their masks. Without the frames they stay."""
    cup, hand = ((0.0, 0.0, 0.0), 0.08), ((0.0, 0.0, 0.15), 0.045)
    cams = {n: _cam(e) for n, e in {"c1": (0.8, 0.6, 0.5), "c2": (-0.8, 0.6, 0.5), "c3": (0.0, 1.0, 0.2)}.items()}
    frames, clouds, masks = {}, {}, {}
    for n, cam in cams.items():
        depth = _two_spheres_depth(cam, [cup, hand])
        frames[n] = ViewFrame(n, cam, np.full((cam.height, cam.width, 3), 90, np.uint8), depth)
        clouds[n] = view_cloud(frames[n])
        masks[n] = _sphere_mask(cam) & np.isfinite(depth)
    masks["c1"] = np.isfinite(frames["c1"].depth)  # cup and hand
    r_cup = lambda p: np.abs(np.linalg.norm(p, axis=1) - 0.08)
    loose = container_points(clouds, masks, outliers=False)
    carved = container_points(clouds, masks, outliers=False, frames=frames)
    assert np.mean(r_cup(loose.points) > 0.01) > 0.03  # the hand is in (4 % of the points)
    assert np.mean(r_cup(carved.points) > 0.01) < 0.01  # and carved out
    assert len(carved) > 0.7 * (r_cup(loose.points) < 0.01).sum()  # the cup stays


def _upsampled(fr: ViewFrame, f: int = 2) -> ViewFrame:
    """A view at ``f`` times the resolution whose every ``f``-th pixel is the original one."""
    intr = fr.camera.intrinsics
    K = np.diag([float(f), float(f), 1.0]) @ intr.K
    cam = fr.camera.with_intrinsics(Intrinsics(K, intr.width * f, intr.height * f, intr.dist))
    up = lambda a: np.repeat(np.repeat(a, f, axis=0), f, axis=1)
    return ViewFrame(fr.view, cam, up(fr.rgb), up(fr.depth))


def test_working_grid_is_every_other_pixel_of_the_full_one():
    """Steps 1-4 run on every f-th pixel with the camera scaled to match: a working pixel
    back-projects onto the full-resolution pixel it was taken from, and a working mask comes
    back onto those pixels."""
    from recon.masks import _to_full, _working_frame, world_grid

    cam = _cam((0.8, 0.6, 0.5), w=160, h=90)
    rng = np.random.default_rng(0)
    depth = (1.0 + 0.2 * rng.random((90, 160))).astype(np.float32)
    depth[10:20, 30:50] = np.nan
    fr = ViewFrame("c1", cam, rng.integers(0, 255, (90, 160, 3), dtype=np.uint8), depth)
    fw, f = _working_frame(fr, 80)
    assert f == 2 and fw.shape == (45, 80) and fw.camera.intrinsics.width == 80
    assert np.array_equal(np.isnan(fw.depth), np.isnan(depth[::2, ::2]))  # never averaged
    full, work = world_grid(fr), world_grid(fw)
    ok = np.isfinite(work[..., 0])
    assert np.allclose(work[ok], full[::2, ::2][ok], atol=1e-5)
    assert _working_frame(fr, 160)[1] == 1 and _working_frame(fr, 0)[1] == 1
    m = np.zeros((45, 80), bool)
    m[10:20, 20:40] = True
    up = _to_full(m, 2, (90, 160))
    assert up.shape == (90, 160) and up[::2, ::2][m].all() and not up[::2, ::2][~m].any()
    assert abs(int(up.sum()) - 4 * int(m.sum())) <= 4 * (10 + 20) + 1


def test_small_skin_blobs_inside_a_surface_do_not_cut_it():
    """With ``print_area`` on: print dots (< 4 cm^2, smooth depth all around) leave the surface
    whole; a hand-sized blob, and a small one on a depth edge, still cut."""
    from recon.clouds import depth_edges
    from recon.masks import _hand_sized

    depth = np.full((120, 160), 1.5, np.float32)
    depth[:, 120:] = 2.5  # a wall behind, beyond a depth jump at column 120
    skin = np.zeros(depth.shape, bool)
    skin[30:34, 30:34] = True  # 16 px at 1.5 m, fx 1000: 0.36 cm^2, inside
    skin[60:100, 40:80] = True  # 1600 px: 36 cm^2, a hand
    skin[30:34, 117:121] = True  # small, but on the edge
    smooth = np.isfinite(depth) & ~depth_edges(depth, jump=0.008, floor=0.008)
    cut = _hand_sized(skin, depth, 1000.0, 4e-4, smooth)
    assert not cut[30:34, 30:34].any()
    assert cut[60:100, 40:80].all() and cut[30:34, 117:121].all()
    assert np.array_equal(_hand_sized(skin, depth, 1000.0, 0.0, smooth), skin)  # off by default


def test_depth_segmenter_at_twice_the_resolution(synth_set):
    """The same recording at 1280x720 (every pixel doubled): the regions are found on the
    working grid (the original 640x360 pixels) and the mask is snapped at full resolution, so
    it matches the doubled ground truth as well as the 640x360 mask matches the original."""
    import cv2

    rec, frames = _frames(synth_set, 1)
    posed = {n: f for n, f in frames.items() if f.camera is not None}
    big = {n: _upsampled(f) for n, f in posed.items()}
    clouds = {n: view_cloud(f, config=CloudConfig(stride=2)) for n, f in big.items()}
    pl = fit_table_plane(np.concatenate([c.points for c in clouds.values()]),
                         np.concatenate([c.normals for c in clouds.values()]))
    small = segment_container(posed, method="depth", plane=pl)
    res = segment_container(big, method="depth", plane=pl, clouds=clouds)
    for n, m in res.items():
        gt = cv2.imread(str(synth_set / "_gt" / rec.id / "masks" / f"{n}_rgb_visible_0001.png"), 0) > 0
        assert m.status == "ok" and m.mask.shape == (2 * gt.shape[0], 2 * gt.shape[1]), (n, m.reason)
        gt2 = np.repeat(np.repeat(gt, 2, axis=0), 2, axis=1)
        iou_small = mask_iou(small[n].mask, gt)
        assert mask_iou(m.mask, gt2) >= min(0.85, iou_small - 0.05), (n, mask_iou(m.mask, gt2), iou_small)
