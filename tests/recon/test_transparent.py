"""Transparent containers: see-through holes, the views' hole hull, the hook in segment_depth."""

from __future__ import annotations

import numpy as np
import pytest

from calib.camera import Camera, Intrinsics, look_at
from recon.clouds import Plane, ViewFrame
from recon.masks import mask_iou, segment_depth
from recon.transparent import (
    TransparentConfig,
    apply_transparent,
    find_transparent,
    hole_density,
    see_through_holes,
)

TABLE = Plane(np.array([0.0, 0.0, 1.0]), 0.0, 0.001)
CENTER = np.array([0.05, -0.02])
RADIUS, HEIGHT = 0.04, 0.13


def _cam(eye, w=320, h=240) -> Camera:
    K = np.array([[300.0, 0, (w - 1) / 2], [0, 300.0, (h - 1) / 2], [0, 0, 1]])
    R, t = look_at(np.array(eye, float), np.array([0.0, 0.0, 0.08]))
    return Camera(Intrinsics(K, w, h), R, t)


CAMS = {"c1": _cam([0.5, 0.85, 0.35]), "c2": _cam([-0.45, 0.9, 0.3]), "c3": _cam([0.05, 0.6, 0.2])}


def _render(cam: Camera, *, glass: bool, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth of a table (z = 0) before a wall (y = -0.6) and an upright cylinder on the table;
    and the cylinder's true mask. Glass: where the ray meets the cylinder, the depth is the
    background's (seen through) or missing, in 2x2 blocks (40 %)."""
    o, d = cam.pixel_rays()
    t_tab = np.where(d[:, 2] < -1e-9, -o[:, 2] / np.where(d[:, 2] < -1e-9, d[:, 2], -1), np.inf)
    t_wall = np.where(d[:, 1] < -1e-9, (-0.6 - o[:, 1]) / np.where(d[:, 1] < -1e-9, d[:, 1], -1), np.inf)
    t_bg = np.minimum(t_tab, t_wall)
    # Ray against the infinite cylinder about z through CENTER, cut at 0 <= z <= HEIGHT.
    ox, oy = o[:, 0] - CENTER[0], o[:, 1] - CENTER[1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox ** 2 + oy ** 2 - RADIUS ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t_cyl = (-b - np.sqrt(disc)) / (2 * a)
        z = o[:, 2] + t_cyl * d[:, 2]
    hit = (disc > 0) & (t_cyl > 0) & (z >= 0) & (z <= HEIGHT) & (t_cyl < t_bg)
    # The ray's depth along the optical axis: t times the direction's z in the camera frame.
    dz_cam = (d @ cam.R.T)[:, 2]
    h, w = cam.height, cam.width
    depth = (t_bg * dz_cam).reshape(h, w).astype(np.float32)
    hit = hit.reshape(h, w)
    if glass:
        rng = np.random.default_rng(seed)
        holes = np.kron(rng.random((h // 2, w // 2)) < 0.4, np.ones((2, 2), bool))
        depth[hit & holes] = np.nan
    else:
        depth[hit] = (t_cyl * dz_cam).reshape(h, w)[hit]
    return depth, hit


def _frames(*, glass: bool) -> tuple[dict[str, ViewFrame], dict[str, np.ndarray]]:
    frames, truth = {}, {}
    for i, (n, cam) in enumerate(CAMS.items()):
        depth, hit = _render(cam, glass=glass, seed=i)
        rgb = np.full((cam.height, cam.width, 3), 128, np.uint8)
        frames[n] = ViewFrame(n, cam, rgb, depth)
        truth[n] = hit
    return frames, truth


def test_shadow_holes_are_not_see_through():
    # A near box (1 m) before a far wall (2 m): the run of holes between them is a shadow; a
    # run of holes inside the wall is not.
    d = np.full((20, 60), 2.0, np.float32)
    d[:, 20:30] = 1.0
    d[:, 30:34] = np.nan  # the shadow beside the box
    d[5:8, 45:49] = np.nan  # a dropout inside the wall
    st = see_through_holes(d)
    assert not st[:, 30:34].any()
    assert st[5:8, 45:49].all()
    assert st.sum() == 12
    # Without the edge test every hole counts.
    assert hole_density(d, window=0.05, jump=None)[10, 32] > hole_density(d, window=0.05)[10, 32]


def test_glass_is_found_where_the_views_lose_depth():
    frames, truth = _frames(glass=True)
    res = find_transparent(frames, TABLE)
    assert res.status == "ok", res.reason
    assert np.linalg.norm(res.center[:2] - CENTER) < 0.02
    assert 0.06 < res.extent < 0.2
    for n, m in res.masks.items():
        assert mask_iou(m, truth[n]) > 0.6, n


def test_opaque_cylinder_gives_no_transparent_blob():
    frames, _ = _frames(glass=False)
    res = find_transparent(frames, TABLE)
    assert res.status == "failed"
    assert "no object-sized region" in res.reason


def test_one_view_is_not_enough():
    frames, _ = _frames(glass=True)
    res = find_transparent({"c1": frames["c1"]}, TABLE)
    assert res.status == "failed" and "2 posed views" in res.reason


def test_hook_replaces_only_when_the_data_say_glass():
    from recon.masks import MaskResult

    for glass in (True, False):
        frames, truth = _frames(glass=glass)
        before = {n: MaskResult(n, "rgb", None, "failed", "nothing") for n in frames}
        after = apply_transparent(frames, TABLE, before, config=TransparentConfig(refine=False))
        if glass:
            assert all(after[n].status == "ok" and after[n].reason.startswith("transparent:") for n in frames)
            assert np.median([mask_iou(after[n].mask, truth[n]) for n in frames]) > 0.6
        else:
            assert all(after[n] is before[n] for n in frames)
    off = apply_transparent(frames, TABLE, before, config=TransparentConfig(enabled=False))
    assert off == before


@pytest.mark.parametrize("stage", [TransparentConfig(refine=False), None])
def test_segment_depth_runs_the_stage(stage):
    frames, truth = _frames(glass=True)
    out = segment_depth(frames, TABLE, transparent=stage)
    tagged = [n for n, r in out.items() if r.status == "ok" and r.reason.startswith("transparent:")]
    if stage is None:
        assert not tagged
    else:
        assert sorted(tagged) == sorted(frames)
        assert np.median([mask_iou(out[n].mask, truth[n]) for n in frames]) > 0.6
