"""Rendering: masks against projected ground truth, the depth noise model, stereo, glass, depth
registered to the rgb imager."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from calib import Intrinsics, Rig, View, look_at, read_ccm_calibration
from recon.synthetic import render
from recon.synthetic.containers import BoxContainer, ccm_container
from recon.synthetic.render import RenderedFrame, ViewRenderer, iter_recording, render_recording, render_view
from recon.synthetic.scene import Scene, SceneObject, Surface, pose_matrix, random_scene, rig_for_scene, worn_view
from recon.synthetic.sensor import SensorConfig, align_depth, depth_noise_std

IR1 = SensorConfig.ideal(depth_registration="ir1")


@pytest.fixture(scope="module")
def ccm_rig(shared_data) -> Rig:
    d = shared_data / "ccm_id12_0000" / "calib"
    return Rig({f"c{i}": read_ccm_calibration(d / f"c{i}_calib.pickle") for i in range(1, 5)})


def crop(intr: Intrinsics, u0: int, v0: int, w: int, h: int) -> Intrinsics:
    """The same imager's pixels [u0, u0 + w) x [v0, v0 + h): real focal length, fewer rays."""
    K = np.array(intr.K)
    K[0, 2] -= u0
    K[1, 2] -= v0
    return Intrinsics(K=K, width=w, height=h, dist=intr.dist)


def crop_view(view: View, boxes: dict[str, tuple[int, int, int, int]]) -> View:
    intr = {k: crop(view.intrinsics[k], *boxes[k]) for k in view.imagers}
    return View(name=view.name, intrinsics=intr, extrinsics=view.extrinsics)


def raster(cam, mesh: trimesh.Trimesh) -> np.ndarray:
    """Exact pixel-centre coverage of a mesh's projection (union of its projected triangles).

    A pixel is covered when its centre lies inside or on the edge of a triangle, tested with
    edge functions on every pixel centre of the triangle's bounding box.
    """
    uv, z = cam.project(mesh.vertices)
    assert np.all(z > 0)
    out = np.zeros((cam.height, cam.width), bool)
    tri = uv[mesh.faces]  # (F, 3, 2)
    lo = np.ceil(tri.min(axis=1)).astype(int)
    hi = np.floor(tri.max(axis=1)).astype(int)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [cam.width - 1, cam.height - 1])
    keep = np.all(hi >= lo, axis=1)
    tri, lo, size = tri[keep], lo[keep], (hi - lo + 1)[keep]
    # Bucket triangles by bounding-box size so that each bucket is one vectorised test.
    for s in np.unique(size.max(axis=1)):
        sel = size.max(axis=1) == s
        t, l0 = tri[sel], lo[sel]
        g = np.arange(s)
        gu, gv = np.meshgrid(g, g)
        pu = l0[:, 0, None] + gu.ravel()[None]  # (k, s*s)
        pv = l0[:, 1, None] + gv.ravel()[None]
        inside = np.ones(pu.shape, bool)
        area = ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
                - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0]))
        sign = np.where(area >= 0, 1.0, -1.0)[:, None]
        for a, b in ((0, 1), (1, 2), (2, 0)):
            e = ((t[:, b, 0] - t[:, a, 0])[:, None] * (pv - t[:, a, 1][:, None])
                 - (t[:, b, 1] - t[:, a, 1])[:, None] * (pu - t[:, a, 0][:, None]))
            inside &= sign * e >= -1e-9
        inside &= (pu < cam.width) & (pv < cam.height)
        out[pv[inside], pu[inside]] = True
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def container_boxes(view: View, scene: Scene, frame: int, margin: int = 12):
    """Crop rectangle per imager around the container's projection (clipped to the image)."""
    mesh = scene.container_mesh(frame)
    boxes = {}
    for k in view.imagers:
        cam = view.camera(k)
        uv, _ = cam.project(mesh.vertices)
        u0 = max(int(np.floor(uv[:, 0].min())) - margin, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - margin, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + margin, cam.width)
        v1 = min(int(np.ceil(uv[:, 1].max())) + margin, cam.height)
        assert u1 - u0 > 2 * margin and v1 - v0 > 2 * margin, f"container not in view {view.name}/{k}"
        boxes[k] = (u0, v0, u1 - u0, v1 - v0)
    return boxes


@pytest.mark.parametrize("cid", [5, 7])
def test_masks_match_projected_ground_truth(ccm_rig, cid):
    rng = np.random.default_rng(cid)
    scene = random_scene(rng, container=ccm_container(cid), filling_type="rice", filling_fraction=0.5,
                         n_frames=3, hand=False)
    rig = rig_for_scene(ccm_rig, scene)
    for view in rig:
        frame = 2
        v = crop_view(view, container_boxes(view, scene, frame))
        fr = ViewRenderer(scene, v, rng=rng).render(frame)
        gt_mesh = scene.container_mesh(frame)
        for imager in ("rgb", "ir1", "ir2"):
            gt = raster(v.camera(imager), gt_mesh)
            assert gt.sum() > 300
            assert iou(fr.mask(imager, amodal=True), gt) >= 0.998, (view.name, imager)
            # Nothing occludes a container without a hand: visible == amodal.
            assert iou(fr.mask(imager), gt) >= 0.998, (view.name, imager)


def test_hand_occludes_but_amodal_mask_stays_whole(ccm_rig):
    rng = np.random.default_rng(1)
    scene = random_scene(rng, container=ccm_container(1), filling_type="pasta", filling_fraction=0.9,
                         n_frames=2, held=True)
    rig = rig_for_scene(ccm_rig, scene)
    hidden = []
    for view in rig:
        v = crop_view(view, container_boxes(view, scene, 1, margin=40))
        fr = ViewRenderer(scene, v, rng=rng).render(1)
        gt = raster(v.camera("rgb"), scene.container_mesh(1))
        assert iou(fr.amodal_rgb, gt) >= 0.998, view.name
        assert not np.any(fr.mask_rgb & ~fr.amodal_rgb)
        hidden.append(1 - fr.mask_rgb.sum() / fr.amodal_rgb.sum())
    assert max(hidden) > 0.03, hidden  # the hand hides part of the container somewhere


def test_sequential_frames_equal_fresh_renders(ccm_rig):
    """The per-frame region of interest (grown from the previous frame) misses nothing."""
    rng = np.random.default_rng(4)
    scene = random_scene(rng, container=ccm_container(4), filling_type="water", filling_fraction=0.9,
                         n_frames=4, motion=0.05)
    rig = rig_for_scene(ccm_rig, scene)
    for name in ("c3", "c4"):
        seq = ViewRenderer(scene, rig[name], rng=rng, scale=0.25)
        for f in range(4):
            a = seq.render(f)
            b = ViewRenderer(scene, rig[name], rng=rng, scale=0.25).render(f)
            for k in ("mask_rgb", "mask_ir1", "mask_ir2", "amodal_rgb", "amodal_ir1", "amodal_ir2"):
                assert np.array_equal(getattr(a, k), getattr(b, k)), (name, f, k)
            assert a.mask_rgb.sum() > 0


def test_region_of_interest_changes_no_pixel(ccm_rig, monkeypatch):
    """Tracing every pixel of every frame gives the same images, depth and masks as tracing the
    region of interest only (which only saves time)."""
    rng = np.random.default_rng(11)
    scene = random_scene(rng, container=ccm_container(5), filling_type="water", filling_fraction=0.5,
                         n_frames=3, motion=0.05)
    rig = rig_for_scene(ccm_rig, scene)
    keys = ("rgb", "ir1", "ir2", "depth", "mask_rgb", "mask_ir1", "amodal_rgb", "amodal_ir1")
    for name in ("c3", "c4"):
        seq = ViewRenderer(scene, rig[name], rng=np.random.default_rng(2), scale=0.25)
        fast = [seq.render(f) for f in range(3)]
        with monkeypatch.context() as m:
            m.setattr(render._Imager, "roi", lambda self, fr: np.arange(self.n))
            ref = ViewRenderer(scene, rig[name], rng=np.random.default_rng(2), scale=0.25)
            full = [ref.render(f) for f in range(3)]
        for f in range(3):
            for k in keys:
                assert np.array_equal(getattr(fast[f], k), getattr(full[f], k)), (name, f, k)
        assert fast[2].mask_rgb.any()


def plane_scene(cam, z0: float, *, objects=(), container_pose=None) -> Scene:
    """A wall facing ``cam`` at depth ``z0`` (m) along its optical axis; the container far behind."""
    slab = trimesh.creation.box(extents=(6.0, 6.0, 0.02))
    slab.apply_translation([0, 0, z0 + 0.01])
    slab.apply_transform(cam.camera_to_world)
    wall = SceneObject("wall", slab, Surface((0.7, 0.7, 0.7), 0.7))
    c = ccm_container(9)
    if container_pose is None:
        container_pose = pose_matrix(np.eye(3), cam.center + 20 * cam.R[2])
    objs = (wall, *objects, SceneObject("container", c.solid_mesh(), Surface(), role="container"))
    return Scene(container=c, poses=container_pose[None], filling_type="none", filling_fraction=0.0,
                 objects=objs, head_pose=np.eye(4))


def small_view(view: View, w: int = 320, h: int = 160) -> View:
    """Centre crops of every imager at the real focal length."""
    boxes = {}
    for k in view.imagers:
        intr = view.intrinsics[k]
        cx, cy = intr.K[0, 2], intr.K[1, 2]
        boxes[k] = (int(cx) - w // 2, int(cy) - h // 2, w, h)
    return crop_view(view, boxes)


@pytest.mark.parametrize("z0", [0.5, 1.5])
def test_depth_noise_follows_the_stereo_model(ccm_rig, z0):
    view = small_view(ccm_rig["c1"])
    cam = view.camera("ir1")
    sensor = IR1
    scene = plane_scene(cam, z0)
    r = ViewRenderer(scene, view, rng=np.random.default_rng(0), sensor=sensor)
    d = np.concatenate([r.render(0).depth.ravel() for _ in range(3)]).astype(np.float64)
    valid = d[d > 0]
    assert valid.size > 0.5 * d.size
    assert np.all(valid == np.round(valid))  # integer millimetres
    sigma = depth_noise_std(z0, focal=cam.K[0, 0], baseline=sensor.baseline, subpixel=sensor.subpixel)
    expected = np.sqrt((sigma * 1000) ** 2 + 1 / 12)  # plus 1 mm quantisation
    measured = valid.std()
    assert measured == pytest.approx(expected, rel=0.2), (measured, expected)
    assert valid.mean() == pytest.approx(z0 * 1000, abs=0.3)
    # Dropouts are rare on a plain wall; the rest of the invalid pixels are those ir2 cannot see.
    w = view.intrinsics["ir1"].width
    disparity = cam.K[0, 0] * sensor.baseline / z0
    seen_by_ir2 = 1 - disparity / w
    assert (d > 0).mean() == pytest.approx(seen_by_ir2 * (1 - sensor.dropout), abs=0.02)


def test_ir_pair_disparity_is_focal_times_baseline_over_depth(ccm_rig):
    view = small_view(ccm_rig["c2"], w=400, h=100)
    cam1, cam2 = view.camera("ir1"), view.camera("ir2")
    z0 = 1.0
    fr = render_view(plane_scene(cam1, z0), view, frame=0, rng=np.random.default_rng(2),
                     sensor=SensorConfig.ideal(ir_noise=0.0))
    a, b = fr.ir1.astype(float), fr.ir2.astype(float)
    baseline = np.linalg.norm(cam2.center - cam1.center)
    expected = cam1.K[0, 0] * baseline / z0
    shifts = np.arange(10, 60)
    # ir2 sits at +x of ir1: a point at column u in ir1 appears at u - disparity in ir2.
    score = [np.corrcoef(a[:, 80:320].ravel(), b[:, 80 - s : 320 - s].ravel())[0, 1] for s in shifts]
    best = shifts[int(np.argmax(score))]
    assert abs(best - expected) <= 1.0, (best, expected)
    assert max(score) > 0.8  # the dots are what matches


def test_glass_is_seen_through_except_at_its_rim(ccm_rig):
    glass = ccm_container(4)  # green glass: 3 mm walls, 14 mm base
    base = ccm_rig["c1"]
    eye, target = np.array([0.0, -0.62, 0.33]), np.array([0.0, 0.0, 0.05])
    R, t = look_at(eye, target)
    device = np.linalg.inv(pose_matrix(R, t))
    wall = trimesh.creation.box(extents=(4.0, 0.02, 4.0))
    wall.apply_translation([0, 0.5, 0])
    surf = Surface(glass.color, 0.6, kind="glass")
    scene = Scene(container=glass, poses=np.eye(4)[None], filling_type="none", filling_fraction=0.0,
                  objects=(SceneObject("wall", wall, Surface((0.7, 0.7, 0.7), 0.7)),
                           SceneObject("container", glass.solid_mesh(), surf, role="container")),
                  head_pose=device)
    posed = worn_view(base, scene)
    view = crop_view(posed, container_boxes(posed, scene, 0, margin=15))
    sensor = replace(IR1, flying=0.0, edge_invalid=0.0, dropout=0.0, stereo_occlusion=False)
    fr = ViewRenderer(scene, view, rng=np.random.default_rng(3), sensor=sensor).render(0)
    cam = view.camera("ir1")
    depth = fr.depth.astype(float) / 1000
    glass_px = fr.amodal_ir1
    assert glass_px.sum() > 2000

    # Exact depths along each pixel's ray: of the wall behind, and of the rim's plane z = H.
    v, u = np.nonzero(np.ones_like(depth, bool))
    o, d = cam.rays(np.column_stack([u, v]).astype(float))
    dz = d @ cam.R[2]
    z_wall = ((0.49 - o[:, 1]) / d[:, 1] * dz).reshape(depth.shape)
    z_rim = ((glass.height - o[:, 2]) / d[:, 2] * dz).reshape(depth.shape)
    sigma = depth_noise_std(1.1, focal=cam.K[0, 0], baseline=sensor.baseline, subpixel=sensor.subpixel)

    # The rim: the flat top annulus of the wall, projected.
    rim = trimesh.creation.annulus(r_min=glass.width_top / 2 - glass.wall, r_max=glass.width_top / 2,
                                   height=1e-6, sections=256)
    rim.apply_translation([0, 0, glass.height])
    rim_px = raster(cam, rim) & glass_px
    assert rim_px.sum() > 50
    ok = depth[rim_px] > 0
    assert ok.mean() > 0.8
    assert np.abs(depth[rim_px][ok] - z_rim[rim_px][ok]).max() < 0.004

    # The body: away from the rim and the silhouette, depth is invalid or the wall's.
    body = cv2.erode(glass_px.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    body &= ~cv2.dilate(rim_px.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert body.sum() > 1000
    valid = depth[body] > 0
    assert valid.mean() == pytest.approx(1 - sensor.through_dropout, abs=0.06)
    err = np.abs(depth[body][valid] - z_wall[body][valid])
    assert np.quantile(err, 0.99) < 5 * sigma + 0.001
    # The glass itself (at ~0.65 m) is reported on the body only where the inner wall is seen at
    # grazing incidence through the opening (a few pixels).
    assert np.mean(depth[body][valid] > 1.0) > 0.995

    # Colour: the green glass tints the grey wall behind it; the wall stays grey.
    body_rgb = cv2.erode(fr.amodal_rgb.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    inside = fr.rgb[body_rgb].astype(float).mean(axis=0)
    outside = fr.rgb[~cv2.dilate(fr.amodal_rgb.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)]
    outside = outside.astype(float).mean(axis=0)
    assert abs(outside[1] / outside[0] - 1) < 0.02
    assert inside[1] / inside[0] > 1.1 and inside[1] < outside[1]


def test_render_recording_outputs(ccm_rig):
    rng = np.random.default_rng(8)
    scene = random_scene(rng, container=ccm_container(8), filling_type="pasta", filling_fraction=0.5,
                         n_frames=2)
    rec = render_recording(scene, ccm_rig, rng=np.random.default_rng(0), scale=0.125)
    assert list(rec) == ["c1", "c2", "c3", "c4"]
    for name, frames in rec.items():
        assert [f.frame for f in frames] == [0, 1]
        f = frames[0]
        assert isinstance(f, RenderedFrame)
        assert f.rgb.shape == (90, 160, 3) and f.rgb.dtype == np.uint8
        assert f.ir1.shape == f.ir2.shape == f.depth.shape == (90, 160)
        assert f.depth.max() > 0
        assert f.depth.dtype == np.uint16 and f.ir1.dtype == np.uint8
        assert f.mask_ir1.dtype == bool and f.amodal_ir1.sum() >= f.mask_ir1.sum() > 0
    # Reproducible, whatever the threads, the iteration or the views chosen.
    again = render_recording(scene, ccm_rig, rng=np.random.default_rng(0), scale=0.125, workers=1)
    assert np.array_equal(again["c3"][1].depth, rec["c3"][1].depth)
    streamed = list(iter_recording(scene, ccm_rig, rng=np.random.default_rng(0), scale=0.125))
    assert [(f.view, f.frame) for f in streamed] == [(v, i) for v in rec for i in (0, 1)]
    assert all(np.array_equal(f.rgb, rec[f.view][f.frame].rgb) for f in streamed)
    only = render_recording(scene, ccm_rig, rng=np.random.default_rng(0), scale=0.125, views=["c4"])
    assert list(only) == ["c4"] and np.array_equal(only["c4"][1].ir2, rec["c4"][1].ir2)
    with pytest.raises(ValueError, match="extrinsics"):
        ViewRenderer(scene, ccm_rig["c4"], rng=rng)
    with pytest.raises(ValueError, match="water"):
        random_scene(rng, container=ccm_container(7), filling_type="water", filling_fraction=0.5)
    with pytest.raises(ValueError, match="'none'"):
        replace(scene, filling_type="none")
    assert isinstance(scene.container, BoxContainer)


def test_flying_pixels_sit_between_the_two_sides_of_an_edge():
    from recon.synthetic.sensor import NoisePool, depth_from_range

    z = np.full((60, 80), 2.0, np.float32)
    z[:, :40] = 1.0
    cfg = SensorConfig.ideal(flying=1.0, edge_invalid=0.0, dropout=0.0, subpixel=1e-6)
    d = depth_from_range(z, focal=640.0, config=cfg, pool=NoisePool(np.random.default_rng(0), 10_000))
    far_edge = d[:, 40].astype(float) / 1000  # the far side's first column
    assert np.all((far_edge > 1.0) & (far_edge < 2.0))
    assert far_edge.std() > 0.1  # spread between the two sides, not one value
    assert np.all(d[:, :40] == 1000) and np.all(d[:, 41:] == 2000)
    cfg = SensorConfig.ideal(flying=0.0, edge_invalid=1.0, dropout=0.0)
    d = depth_from_range(z, focal=640.0, config=cfg, pool=NoisePool(np.random.default_rng(0), 10_000))
    assert np.all(d[:, 40] == 0) and np.all(d[:, 39] > 0) and np.all(d[:, 41] > 0)


def test_stereo_shadow_left_of_a_foreground_object(ccm_rig):
    """ir2 sits at +x: it cannot see a band of the background left of a nearer object, of
    width f B (1/z_near - 1/z_far) pixels."""
    view = small_view(ccm_rig["c3"], w=320, h=60)
    cam = view.camera("ir1")
    z_near, z_far = 0.8, 1.6
    slab = trimesh.creation.box(extents=(3.0, 3.0, 0.02))
    slab.apply_translation([1.5, 0, z_near + 0.01])  # covers x >= 0 in the camera frame
    slab.apply_transform(cam.camera_to_world)
    near = SceneObject("board", slab, Surface((0.5, 0.5, 0.5), 0.6))
    scene = plane_scene(cam, z_far, objects=(near,))
    sensor = replace(IR1, flying=0.0, edge_invalid=0.0, dropout=0.0)
    d = ViewRenderer(scene, view, rng=np.random.default_rng(1), sensor=sensor).render(0).depth
    edge = int(np.ceil(cam.K[0, 2]))  # first column of the near board (x >= 0)
    assert np.all(np.abs(d[:, edge + 2:].astype(float) - z_near * 1000) < 10)
    row_band = [(d[r, :edge] == 0)[::-1].argmin() for r in range(d.shape[0])]  # invalid run
    baseline = np.linalg.norm(view.camera("ir2").center - cam.center)
    expected = cam.K[0, 0] * baseline * (1 / z_near - 1 / z_far)
    assert np.median(row_band) == pytest.approx(expected, abs=1.5)


def test_lambert_shading_of_a_plain_wall(ccm_rig):
    view = small_view(ccm_rig["c1"], w=80, h=60)
    cam = view.camera("rgb")
    scene = plane_scene(cam, 1.2)
    sensor = SensorConfig.ideal(rgb_noise=0.0)
    fr = render_view(scene, view, frame=0, rng=np.random.default_rng(0), sensor=sensor)
    n = -cam.R[2]  # the wall faces the rgb camera
    lam = max(0.0, float(n @ scene.light_direction))
    expected = 255 * (0.7 * (scene.ambient + (1 - scene.ambient) * lam)) ** (1 / 2.2)
    # The wall is slightly tilted for the rgb imager (it faces ir1): within a level or two.
    assert np.abs(fr.rgb.reshape(-1, 3).mean(axis=0) - expected).max() < 2.0


def blobs(q: np.ndarray, s: float) -> np.ndarray:
    """The blob texture's weight at points ``q`` (n, 3), in float64 (the oracle of the
    renderer's compiled float32 one)."""
    tp = 2 * np.pi
    f = (np.sin(tp * q[:, 0] / s + 1.7 * np.sin(tp * q[:, 1] / (1.9 * s)))
         + np.sin(tp * q[:, 1] / (1.3 * s) + 1.3 * np.sin(tp * q[:, 2] / (1.7 * s)))
         + np.sin(tp * q[:, 2] / (0.9 * s) + 1.1 * np.sin(tp * q[:, 0] / (2.3 * s))))
    return np.clip((f - 0.3) * 2, 0, 1)


def test_textured_wall_shows_its_pattern_where_each_ray_meets_it(ccm_rig):
    view = small_view(ccm_rig["c1"], w=120, h=90)
    cam = view.camera("rgb")
    base, c0, c1, s = np.array([0.6, 0.5, 0.4]), np.array([0.1, 0.3, 0.8]), np.array([0.9, 0.2, 0.1]), 0.01
    scene = plane_scene(cam, 0.8)
    wall = replace(scene.objects[0], surface=Surface(tuple(base), 0.7, texture="blobs", texture_scale=s,
                                                     texture_colors=(tuple(c0), tuple(c1))))
    scene = replace(scene, objects=(wall, *scene.objects[1:]))
    fr = render_view(scene, view, frame=0, rng=np.random.default_rng(0), sensor=SensorConfig.ideal(rgb_noise=0.0))
    # Where each pixel's ray meets the wall (a plane 0.8 m in front of the camera, facing it).
    origins, dirs = cam.pixel_rays()
    n = -cam.R[2]
    p0 = cam.center + 0.8 * cam.R[2]
    t = ((p0 - origins) @ n) / (dirs @ n)
    q = origins + dirs * t[:, None]
    w1, w2 = blobs(q, s), 0.7 * blobs(q * 1.7 + 0.13, s)
    albedo = base + (c0 - base) * w1[:, None]
    albedo += (c1 - albedo) * w2[:, None]
    lam = max(0.0, float(n @ scene.light_direction))
    expected = 255 * (albedo * (scene.ambient + (1 - scene.ambient) * lam)) ** (1 / 2.2)
    err = np.abs(fr.rgb.reshape(-1, 3) - expected)
    assert np.std(w1) > 0.2 and np.std(w2) > 0.1  # the pattern varies across the image
    # 8-bit rounding, the 4096-step gamma table (up to 1.5 levels in the darks) and float32.
    assert np.percentile(err, 99.9) < 2.0 and err.max() < 3.0


def test_static_layer_hits_what_open3d_hits(ccm_rig):
    """Walls, floor and table in closed form and the person cast only within its projected
    bounds: the same surfaces at the same distances as one Open3D cast of everything."""
    scene = random_scene(np.random.default_rng(7), container=ccm_container(3), filling_type="rice",
                         filling_fraction=0.5, n_frames=1, held=True)
    objs = scene.static_objects
    verts = [np.asarray(o.mesh.vertices) for o in objs]
    fast = render._Geometry(objs, verts, analytic_boxes=True)
    plain = render._Geometry(objs, verts)
    assert {objs[i].name for i in fast.box_object} == {"walls", "floor", "table"}
    culled = 0
    for view in rig_for_scene(ccm_rig, scene):
        cam = view.camera("ir1").with_intrinsics(view.intrinsics["ir1"].scaled(0.25))
        dirs, _ = render._pixel_dirs(cam)
        idx = np.arange(len(dirs))
        meshes = fast.mesh_pixels(cam)
        culled += meshes is not None and not meshes.all()
        a = fast.cast(cam.center.astype(np.float32), dirs, idx, meshes=meshes)
        b = plain.cast(cam.center.astype(np.float32), dirs, idx)
        np.testing.assert_array_equal(a.obj, b.obj)
        hit = b.obj >= 0
        np.testing.assert_allclose(a.t[hit], b.t[hit], rtol=1e-6)
        # Normals up to orientation (shading turns them to the viewer).
        np.testing.assert_allclose(np.abs(a.normal[hit]), np.abs(b.normal[hit]), atol=1e-5)
    assert culled >= 3  # the calibrated views see the person from outside its bounds


def test_compiled_sine_is_accurate_to_float32():
    from recon.synthetic import _kernels
    import numba

    x = np.concatenate([np.linspace(-2e4, 2e4, 400_001), np.random.default_rng(0).uniform(-7, 7, 100_000)])
    x = x.astype(np.float32)
    sin = numba.njit(lambda a: np.array([_kernels._sin(v) for v in a]))
    assert np.abs(sin(x) - np.sin(x.astype(np.float64))).max() < 2.5e-7


def test_random_rig_moves_posed_views_a_little(ccm_rig):
    from recon.synthetic.scene import random_rig

    rig = random_rig(np.random.default_rng(0), ccm_rig, max_angle_deg=3.0, max_shift=0.05)
    assert rig.names == ccm_rig.names and not rig["c4"].has_extrinsics
    for name in ("c1", "c2", "c3"):
        a, b = ccm_rig[name], rig[name]
        shift = np.linalg.norm(a.camera("ir1").center - b.camera("ir1").center)
        assert 0 < shift <= 0.05 * np.sqrt(3) + 1e-9
        # The device moves rigidly: its imagers keep their baseline.
        for k in ("ir2", "rgb"):
            da = np.linalg.norm(a.camera(k).center - a.camera("ir1").center)
            db = np.linalg.norm(b.camera(k).center - b.camera("ir1").center)
            assert db == pytest.approx(da, abs=1e-9)
        dR = a.camera("ir1").R @ b.camera("ir1").R.T
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) <= 3.0 + 1e-6


def test_ground_truth_meshes_in_the_world(ccm_rig):
    rng = np.random.default_rng(5)
    c = ccm_container(2)
    scene = random_scene(rng, container=c, filling_type="water", filling_fraction=0.9, n_frames=4)
    for f in range(4):
        m = scene.container_mesh(f)
        assert m.is_volume
        assert m.volume == pytest.approx(c.solid_mesh().volume, rel=1e-9)
        fill = scene.filling_mesh(f)
        assert fill.volume == pytest.approx(0.9 * c.capacity, rel=2e-3)
        # The liquid's surface stays level: the top of the filling is one horizontal plane.
        top = fill.vertices[:, 2].max()
        assert top == pytest.approx(scene.poses[f][2, 3] + c.filling_height(0.9), abs=1e-9)
    motion = np.linalg.norm(scene.poses[-1][:3, 3] - scene.poses[0][:3, 3])
    assert 0 < motion <= 0.02 + 1e-9
    # Every view (c4 posed from the head) sees the container.
    for view in rig_for_scene(ccm_rig, scene):
        uv, z = view.camera("rgb").project(scene.container_mesh(0).vertices)
        assert np.all(z > 0) and view.camera("rgb").in_image(uv).mean() > 0.5


# -- depth registered to the rgb imager (CCM's depth is aligned to colour) -----------------------


def exact_depth(cam, meshes) -> np.ndarray:
    """z in ``cam``'s frame of the first surface along every pixel centre's ray (inf: none),
    cast with a ray-casting scene of its own."""
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    o, d = cam.rays(np.column_stack([u.ravel(), v.ravel()]).astype(float))
    t = rc.cast_rays(o3d.core.Tensor(np.hstack([o, d]).astype(np.float32)))["t_hit"].numpy()
    return (t * (d @ cam.R[2])).reshape(cam.height, cam.width)


def centre_crops(view: View, sizes: dict[str, tuple[int, int]]) -> View:
    boxes = {}
    for k, (w, h) in sizes.items():
        K = view.intrinsics[k].K
        boxes[k] = (int(K[0, 2]) - w // 2, int(K[1, 2]) - h // 2, w, h)
    return crop_view(view, boxes)


def test_align_depth_of_a_zoom_takes_the_nearest_point(ccm_rig):
    """dst = src zoomed 1.5 times about the same centre: src pixel i lands at 1.5 i + 0.3, and a
    dst pixel takes the depth of the nearest of them (ties impossible), or on a hole the depth
    of another within 1 pixel (in x and y), or none."""
    src = small_view(ccm_rig["c2"], w=200, h=120).camera("ir1")
    K = np.array(src.K)
    K[:2] *= 1.5
    K[:2, 2] += 0.3
    dst = src.with_intrinsics(Intrinsics(K=K, width=300, height=180))
    v, u = np.mgrid[0:120, 0:200]
    depth = np.rint(1500 + 400 * np.sin(u / 23.0) * np.cos(v / 17.0)).astype(np.uint16)  # < 2 % steps
    rows = np.rint((np.arange(180) - 0.3) / 1.5).astype(int)[:, None]
    cols = np.rint((np.arange(300) - 0.3) / 1.5).astype(int)[None, :]
    assert np.array_equal(align_depth(depth, src, dst), depth[rows, cols])
    # A distorted dst takes its own projection (numpy) into the same z-buffer: a negligible
    # distortion changes nothing.
    tiny = dst.with_intrinsics(Intrinsics(K=K, width=300, height=180, dist=np.array([1e-12, 0, 0, 0, 0])))
    assert tiny.intrinsics.has_distortion
    assert np.array_equal(align_depth(depth, src, tiny), depth[rows, cols])

    depth[np.random.default_rng(0).random(depth.shape) < 0.2] = 0
    out = align_depth(depth, src, dst)
    nearest = depth[rows, cols]
    assert np.array_equal(out[nearest > 0], nearest[nearest > 0])
    for yy in range(0, 180, 7):
        for xx in range(300):
            i = [k for k in range(200) if abs(1.5 * k + 0.3 - xx) < 1]
            j = [k for k in range(120) if abs(1.5 * k + 0.3 - yy) < 1]
            near = depth[np.ix_(j, i)]
            if out[yy, xx] == 0:
                assert not np.any(near)
            else:
                assert out[yy, xx] in near
    with pytest.raises(ValueError, match="does not match"):
        align_depth(depth[:, :-1], src, dst)
    with pytest.raises(ValueError, match="depth_registration"):
        SensorConfig.ideal(depth_registration="ir2")


def test_rgb_registered_depth_is_the_rgb_imagers_geometry(ccm_rig):
    """A box in front of a wall: the depth is on the rgb grid (its valid near pixels are the rgb
    container mask), back-projects with the rgb camera onto the true surfaces within the stereo
    noise, and has holes only in the occlusion shadow, left of the box (rgb sits left of ir1)."""
    base = ccm_rig["c1"]
    view = centre_crops(base, {"rgb": (360, 300), "ir1": (400, 320), "ir2": (400, 320)})
    cam, rgb = view.camera("ir1"), view.camera("rgb")
    z_wall, z_box = 1.0, 0.6
    box = ccm_container(8)  # biscuit box, opaque
    # Upright, its middle on ir1's axis at z_box, its wide side facing the camera.
    x = cam.R[0] * [1, 1, 0]
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross([0, 0, 1], x), [0, 0, 1]])
    t = cam.center + z_box * cam.R[2] - [0, 0, box.height / 2]
    scene = plane_scene(cam, z_wall, container_pose=pose_matrix(R, t))
    fr = ViewRenderer(scene, view, rng=np.random.default_rng(5), sensor=SensorConfig.ideal()).render(0)
    assert fr.depth.shape == fr.rgb.shape[:2] == (300, 360) and fr.depth.dtype == np.uint16
    depth = fr.depth.astype(float) / 1000
    valid = depth > 0
    z_true = exact_depth(rgb, [scene.objects[0].mesh, scene.container_mesh(0)])
    assert np.all(np.isfinite(z_true))
    wall_true = z_true > 0.8

    # The box's valid depth pixels are the rgb mask (in ir1, with f = 640 px instead of 920, the
    # box is 30 % smaller and elsewhere); the rest is the box's outline (flying pixels).
    assert fr.mask_rgb.sum() > 20_000
    near = valid & (depth < 0.8)
    assert iou(near, fr.mask_rgb) >= 0.9
    assert iou(near, ~wall_true) >= 0.9

    # Back-projected with the rgb camera, the points lie on the true surfaces, within the noise,
    # away from the box's outline (where a pixel may take the other side's depth).
    edge = cv2.dilate(wall_true.astype(np.uint8), np.ones((5, 5), np.uint8)) != cv2.erode(
        wall_true.astype(np.uint8), np.ones((5, 5), np.uint8))
    sensor = SensorConfig.ideal()
    sigma = depth_noise_std(z_true, focal=cam.K[0, 0], baseline=sensor.baseline, subpixel=sensor.subpixel)
    ok = valid & ~edge
    err = depth[ok] - z_true[ok]
    assert ok.sum() > 0.8 * ok.size
    assert np.mean(np.abs(err) < 4 * sigma[ok] + 0.001) > 0.995
    for part in (wall_true, ~wall_true):
        e = depth[ok & part] - z_true[ok & part]
        assert abs(e.mean()) < 0.0005
    v, u = np.nonzero(ok & wall_true)
    pts = rgb.back_project(np.column_stack([u, v]).astype(float), depth[v, u])
    off_wall = (pts - cam.center) @ cam.R[2] - z_wall  # the wall is z = z_wall in ir1's frame
    assert np.quantile(np.abs(off_wall), 0.99) < 4 * depth_noise_std(
        z_wall, focal=cam.K[0, 0], baseline=sensor.baseline, subpixel=sensor.subpixel) + 0.001

    # Holes on the wall: ir1 cannot see a band left of the box (rgb sees it), nor ir2 a band
    # left of it in ir1 (stereo occlusion), which lands left of the box in rgb too.
    holes = ~valid & wall_true
    cols = np.flatnonzero(fr.mask_rgb.any(axis=0))
    left, right = cols[0], cols[-1]
    rows = np.flatnonzero(fr.mask_rgb.any(axis=1))
    band = holes[rows[5] : rows[-5]]
    b_rgb = (rgb.R @ cam.center + rgb.t)[0]  # ir1 in the rgb frame: +15 mm along x
    b_ir = np.linalg.norm(view.camera("ir2").center - cam.center)
    width = rgb.K[0, 0] * b_rgb * (1 / z_box - 1 / z_wall) + rgb.K[0, 0] / cam.K[0, 0] * (
        cam.K[0, 0] * b_ir * (1 / z_box - 1 / z_wall))
    assert band[:, left - int(width) + 3 : left - 1].mean() > 0.97
    assert band[:, : left - int(width) - 4].mean() < 0.02
    assert band[:, right + 2 :].mean() < 0.02
    assert holes[:, right + 2 :].mean() < 0.02


def test_rgb_registration_shadow_is_the_rgb_ir1_parallax(ccm_rig):
    """Without stereo occlusion, the only holes beside a nearer board are what rgb sees and ir1
    does not: a band left of it, f_rgb b (1/z_near - 1/z_far) pixels wide (b: ir1's offset from
    rgb), less what the resampling fills at its two ends."""
    view = centre_crops(ccm_rig["c3"], {"rgb": (300, 60), "ir1": (400, 100), "ir2": (400, 100)})
    cam, rgb = view.camera("ir1"), view.camera("rgb")
    z_near, z_far = 0.8, 1.6
    slab = trimesh.creation.box(extents=(3.0, 3.0, 0.02))
    slab.apply_translation([1.5, 0, z_near + 0.01])  # covers x >= 0 in ir1's frame
    slab.apply_transform(cam.camera_to_world)
    scene = plane_scene(cam, z_far, objects=(SceneObject("board", slab, Surface((0.5, 0.5, 0.5), 0.6)),))
    sensor = SensorConfig.ideal(flying=0.0, edge_invalid=0.0, dropout=0.0, stereo_occlusion=False)
    d = ViewRenderer(scene, view, rng=np.random.default_rng(1), sensor=sensor).render(0).depth
    z_true = exact_depth(rgb, [scene.objects[0].mesh, slab])
    board = z_true < 1.0
    first = board.argmax(axis=1)  # the board's first column in each rgb row
    assert np.all(board[np.arange(len(first)), first]) and np.all(first > 40)
    inner = cv2.erode(board.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert np.all(np.abs(d[inner].astype(float) - 1000 * z_true[inner]) < 10)
    # The last wall point ir1 sees and the first board point land a mean sample spacing s
    # (f_rgb / f_ir1 = 1.44 px) beyond the band's ends, and each fills the pixels within 1 px.
    b = (rgb.R @ cam.center + rgb.t)[0]
    gap = rgb.K[0, 0] * b * (1 / z_near - 1 / z_far)
    s = rgb.K[0, 0] / cam.K[0, 0]
    assert gap > 8
    start = (np.abs(d.astype(float) - 800) < 20).argmax(axis=1)  # the board's first depth column
    assert np.all(np.abs(start - first) <= 1)
    band = np.array([(d[r, : start[r]] == 0)[::-1].argmin() for r in range(d.shape[0])])
    assert np.median(band) == pytest.approx(gap + s - 2, abs=1.0)
    # Elsewhere the wall has no holes at all (no pinholes from the resampling), and none right
    # of the board's edge.
    far_left = np.concatenate([d[r, : max(start[r] - int(gap) - 3, 0)] for r in range(d.shape[0])])
    assert far_left.size > 5000 and np.all(far_left > 0)
    assert np.all(d[board] > 0)


@pytest.mark.parametrize("dropout", [0.0, SensorConfig.ideal().dropout])
def test_rgb_registered_wall_keeps_the_stereo_noise_and_has_no_pinholes(ccm_rig, dropout):
    view = centre_crops(ccm_rig["c1"], {"rgb": (320, 160), "ir1": (400, 200), "ir2": (400, 200)})
    cam, rgb = view.camera("ir1"), view.camera("rgb")
    z0 = 1.0
    scene = plane_scene(cam, z0)
    sensor = SensorConfig.ideal(dropout=dropout)
    r = ViewRenderer(scene, view, rng=np.random.default_rng(0), sensor=sensor)
    z_true = 1000 * exact_depth(rgb, [scene.objects[0].mesh])
    frames = [r.render(0).depth.astype(float) for _ in range(3)]
    holes = np.mean([np.mean(f == 0) for f in frames])
    if dropout == 0:
        assert holes == 0
        return
    assert holes < 0.02
    assert holes < dropout * 1.5  # a dropped ir1 pixel's rgb pixels mostly find a neighbour
    err = np.concatenate([(f - z_true)[f > 0] for f in frames])
    sigma = 1000 * depth_noise_std(z0, focal=cam.K[0, 0], baseline=sensor.baseline, subpixel=sensor.subpixel)
    expected = np.sqrt(sigma**2 + 2 / 12)  # 1 mm quantisation in ir1, again in rgb
    assert err.std() == pytest.approx(expected, rel=0.1), (err.std(), expected)
    assert abs(err.mean()) < 0.1  # no pull towards the camera (a minimum over footprints has it)


def test_realistic_sensor_errors_are_the_drawn_ones(ccm_rig):
    """The default (realistic) sensor: depth off by the recorded scale, a smooth correlated
    error of the configured size, ramps of mixed pixels and no flying pixels at a box's
    outline, the depth shifted against rgb by the recorded registration offset."""
    base = ccm_rig["c1"]
    view = centre_crops(base, {"rgb": (480, 300), "ir1": (440, 280), "ir2": (440, 280)})
    cam, rgb = view.camera("ir1"), view.camera("rgb")
    z_wall, z_box = 1.0, 0.6
    box = ccm_container(8)
    x = cam.R[0] * [1, 1, 0]
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross([0, 0, 1], x), [0, 0, 1]])
    t = cam.center + z_box * cam.R[2] - [0, 0, box.height / 2]
    scene = plane_scene(cam, z_wall, container_pose=pose_matrix(R, t))
    sensor = SensorConfig(depth_scale_error=0.05, registration_offset=(3.0, 3.0))  # scale clipped to +-2 %
    fr = ViewRenderer(scene, view, rng=np.random.default_rng(14), sensor=sensor).render(0)
    state = fr.sensor_state
    scale = state["depth_scale"]
    du, dv = state["depth_to_rgb_offset_px"]
    assert 0.003 < abs(scale - 1) <= 0.02 + 1e-9 and np.hypot(du, dv) == pytest.approx(3.0 * cam.K[0, 0] / 640)
    depth = np.where(fr.depth > 0, fr.depth / 1000, np.nan)
    z_true = exact_depth(rgb, [scene.objects[0].mesh, scene.container_mesh(0)])
    # The registration offset: the near region of the depth is that of the same render without
    # the offset (the same draws otherwise), moved by (du, dv).
    same = ViewRenderer(scene, view, rng=np.random.default_rng(14),
                        sensor=replace(sensor, registration_offset=(0.0, 0.0))).render(0)
    near = (fr.depth > 0) & (fr.depth < 800)
    near0 = (same.depth > 0) & (same.depth < 800)
    best = max(((iou(np.roll(near0, (dy, dx), axis=(0, 1)), near), dx, dy)
                for dx in range(-5, 6) for dy in range(-5, 6)))
    assert abs(best[1] - du) <= 1 and abs(best[2] - dv) <= 1, (best, du, dv)
    # Away from the outline, the error is the scale plus a smooth field (9 x 9 means keep it).
    wall = cv2.erode((z_true > 0.8).astype(np.uint8), np.ones((25, 25), np.uint8)).astype(bool)
    wall &= np.isfinite(depth)
    true_shifted = np.roll(z_true, (round(dv), round(du)), axis=(0, 1))
    ratio = depth[wall] / true_shifted[wall]
    assert np.median(ratio) == pytest.approx(scale, abs=0.004)
    err = np.where(wall, depth - scale * true_shifted, 0).astype(np.float32)
    smooth = cv2.blur(err, (9, 9)) / np.maximum(cv2.blur(wall.astype(np.float32), (9, 9)), 1e-6)
    inner = cv2.erode(wall.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    lf = z_wall**2 * sensor.depth_lowfreq / (cam.K[0, 0] * sensor.baseline)
    assert 0.4 * lf < smooth[inner].std() < 1.6 * lf
    # The box's outline: a ramp of intermediate depths, and no flying pixels.
    z = np.nan_to_num(depth, nan=0.0)
    lo = cv2.erode(np.where(z > 0, z, 9).astype(np.float32), np.ones((5, 5), np.uint8))
    hi = cv2.dilate(z.astype(np.float32), np.ones((5, 5), np.uint8))
    span = (z > 0) & (hi - lo > 0.1)
    mixed = span & (z - lo > 0.03) & (hi - z > 0.03)
    assert span.sum() > 300 and mixed.sum() > 0.3 * span.sum()
    pad = np.pad(np.where(z > 0, z, np.nan), 1, constant_values=np.nan)
    with np.errstate(invalid="ignore"):
        fly = (z > 0) & np.all([np.isfinite(q) & (np.abs(q - z) > 0.05) for q in
                                (pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:])], axis=0)
    assert fly.sum() == 0


def test_ideal_sensor_is_the_clean_one():
    ideal = SensorConfig.ideal()
    assert ideal.depth_lowfreq == ideal.depth_scale_error == ideal.edge_ramp == 0
    assert ideal.registration_offset == (0.0, 0.0) and ideal.subpixel == 0.06 and ideal.dot_pattern == "random"
    assert SensorConfig.ideal(subpixel=0.1).subpixel == 0.1
    with pytest.raises(ValueError, match="registration_offset"):
        SensorConfig(registration_offset=(2.0, 1.0))


def _table_holes(depth_mm: np.ndarray) -> np.ndarray:
    """Areas (px) of the connected invalid regions that keep more than 4 px from every depth
    edge (valid pixels whose 3 x 3 valid depths span > 10 cm), as bench/sim_vs_real.py counts
    a table's holes; the image border counts as an edge."""
    z = depth_mm.astype(np.float32) / 1000
    ok = depth_mm > 0
    lo = cv2.erode(np.where(ok, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
    hi = cv2.dilate(np.where(ok, z, -1e3).astype(np.float32), np.ones((3, 3), np.uint8))
    edges = ok & (hi - lo > 0.10)
    edges[:5], edges[-5:], edges[:, :5], edges[:, -5:] = True, True, True, True
    band = cv2.dilate(edges.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    k, lab, st, _ = cv2.connectedComponentsWithStats((~ok).astype(np.uint8), connectivity=8)
    touch = set(np.unique(lab[band & (lab > 0)]).tolist())
    return np.array([st[i, cv2.CC_STAT_AREA] for i in range(1, k) if i not in touch], int)


def test_realistic_sensor_loses_depth_at_outlines_only_where_it_cannot_see(ccm_rig):
    """The default sensor's invalid pixels at a box's outline are the shadows beside it (hidden
    from ir2 or from the rgb imager), which touch the edge; away from edges it leaves rare holes
    of about a pixel, as the real id12 table shows (32 per megapixel, 1 px). Random invalid
    pixels along the ramps (``edge_ramp_invalid``, ``edge_invalid``) leave holes of several
    pixels a few pixels away from the detected edge."""
    view = centre_crops(ccm_rig["c1"], {"rgb": (640, 400), "ir1": (560, 360), "ir2": (560, 360)})
    cam = view.camera("ir1")
    box = ccm_container(8)
    x = cam.R[0] * [1, 1, 0]
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross([0, 0, 1], x), [0, 0, 1]])
    t = cam.center + 1.2 * cam.R[2] - [0, 0, box.height / 2]
    scene = plane_scene(cam, 1.4, container_pose=pose_matrix(R, t))
    areas = {}
    for name, sensor in (("default", SensorConfig()),
                         ("ramp runs", SensorConfig(edge_ramp_invalid=0.02, edge_invalid=0.05))):
        r = ViewRenderer(scene, view, rng=np.random.default_rng(5), sensor=sensor)
        areas[name] = np.concatenate([_table_holes(r.render(0).depth) for _ in range(3)])
    # A 20 cm step: its ramp spreads it below 10 cm per 3 px, so no edge is detected and the
    # shadows beside the box (> 100 px, in every frame) count too; the ramp runs are the holes
    # of a few pixels.
    d, runs = areas["default"], areas["ramp runs"]
    few = lambda a: a[(a > 1) & (a <= 100)]  # noqa: E731
    single = d[d <= 100]
    assert len(single) / (3 * 640 * 400) * 1e6 < 150 and np.median(single) == 1, d
    assert few(d).sum() < 0.5 * few(runs).sum(), (few(d), few(runs))
