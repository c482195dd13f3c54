"""Inter-view alignment and local plane projection of fused points (recon.pointfusion)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from recon.pointfusion import align_views, project_to_surface


def _cylinder_patch(rng, centre_angle, n=1500, radius=0.04, height=0.12, spread=np.radians(80)):
    """Points of a vertical cylinder's side seen from one direction (angles centre +- spread)."""
    a = centre_angle + rng.uniform(-spread, spread, n)
    z = rng.uniform(0.0, height, n)
    return np.column_stack([radius * np.cos(a), radius * np.sin(a), z])


def _box_views(rng, n=1500):
    """Three views of a 8 x 6 x 12 cm box: two or three side faces each and the top, so that every
    pair shares a face across each horizontal axis through a third view."""
    w, d, h = 0.08, 0.06, 0.12
    faces = []
    for k in range(3):
        pts = []
        for f in ((0, 1), (1, 2), (2, 0, 1))[k]:
            m = n // 2
            if f == 0:
                pts.append(np.column_stack([rng.uniform(0, w, m), np.zeros(m), rng.uniform(0, h, m)]))
            elif f == 1:
                pts.append(np.column_stack([np.full(m, w), rng.uniform(0, d, m), rng.uniform(0, h, m)]))
            elif f == 2:
                pts.append(np.column_stack([rng.uniform(0, w, m), np.full(m, d), rng.uniform(0, h, m)]))
            else:
                pts.append(np.column_stack([np.zeros(m), rng.uniform(0, d, m), rng.uniform(0, h, m)]))
        top = np.column_stack([rng.uniform(0, w, n // 3), rng.uniform(0, d, n // 3), np.full(n // 3, h)])
        faces.append(np.vstack(pts + [top]))
    return faces


def test_align_views_recovers_relative_offsets_of_a_box():
    rng = np.random.default_rng(3)
    views = _box_views(rng)
    true = np.array([[0.004, -0.003, 0.002], [-0.005, 0.002, -0.003], [0.001, 0.004, 0.003]])
    P = np.vstack([v + true[i] + rng.normal(0, 0.0007, v.shape) for i, v in enumerate(views)])
    V = np.concatenate([np.full(len(v), i) for i, v in enumerate(views)])
    al = align_views(P, V, view_sigma=np.full(3, 0.02))
    # Only the differences between views are observable; with equal, loose priors the mean
    # translation stays where it was.
    est_rel = al.offsets - al.offsets.mean(axis=0)
    true_rel = -(true - true.mean(axis=0))
    assert np.abs(est_rel - true_rel).max() < 0.0012
    assert np.abs(al.offsets.mean(axis=0)).max() < 0.0008
    assert al.rms_after < 0.5 * al.rms_before


def test_align_views_keeps_the_unobservable_direction_and_trusts_the_tighter_prior():
    rng = np.random.default_rng(5)
    # Two views of a cylinder 120 degrees apart, seeing +-80 degrees each: they share the arc
    # about 60 degrees. View 1 is shifted by 5 mm along the axis (not observable) and by 5 mm
    # along y: 4.3 mm across the shared arc (observable), 2.5 mm along it (only through the
    # curvature of a 40 degree arc: not moved).
    a = _cylinder_patch(rng, 0.0)
    b = _cylinder_patch(rng, np.radians(120))
    shift = np.array([0.0, 0.005, 0.005])
    P = np.vstack([a, b + shift]) + rng.normal(0, 0.0005, (len(a) + len(b), 3))
    V = np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    # View 0 (near) is trusted much more than view 1 (far): view 1 takes nearly all the move.
    al = align_views(P, V, view_sigma=np.array([0.001, 0.02]))
    n = np.array([np.cos(np.radians(60)), np.sin(np.radians(60)), 0.0])
    tangent = np.array([-n[1], n[0], 0.0])
    assert abs(al.offsets[1] @ n + shift @ n) < 0.0008
    assert abs(al.offsets[1] @ tangent) < 0.0015
    assert np.abs(al.offsets[0]).max() < 0.001
    # Along the axis the surfaces agree whatever the shift (but for the patches' ends, whose
    # normals the PCA tilts): far less than the 5 mm moves there.
    assert abs(al.offsets[1, 2]) < 0.002 and abs(al.offsets[0, 2]) < 0.001


def test_align_views_leaves_a_single_view_and_caps_the_shift():
    rng = np.random.default_rng(1)
    a = _cylinder_patch(rng, 0.0)
    al = align_views(a, np.zeros(len(a), int))
    assert np.all(al.offsets == 0) and al.iterations == 0
    # A 5 cm disagreement is not a calibration error: the translation stays within max_shift.
    b = _cylinder_patch(rng, np.radians(100)) + [0.05, 0.0, 0.0]
    P = np.vstack([a, b])
    V = np.r_[np.zeros(len(a), int), np.ones(len(b), int)]
    al = align_views(P, V, max_shift=0.02, max_distance=0.06)
    assert np.linalg.norm(al.offsets, axis=1).max() <= 0.02 + 1e-9


def test_project_to_surface_reduces_noise_without_shrinking_a_cylinder():
    rng = np.random.default_rng(2)
    r0 = 0.035
    a = rng.uniform(0, 2 * np.pi, 20000)
    z = rng.uniform(0, 0.1, 20000)
    clean = np.column_stack([r0 * np.cos(a), r0 * np.sin(a), z])
    noisy = clean + rng.normal(0, 0.0015, clean.shape)
    out = project_to_surface(noisy, radius=0.006)
    r_in = np.hypot(noisy[:, 0], noisy[:, 1])
    r_out = np.hypot(out[:, 0], out[:, 1])
    assert np.std(r_out - r0) < 0.6 * np.std(r_in - r0)
    # The plane of a 6 mm neighbourhood on a 35 mm radius lies ~0.3 mm inside; no more.
    assert abs(np.median(r_out) - r0) < 0.0004
    # The outline (top and bottom rim) does not move inwards along the surface.
    assert out[:, 2].max() > 0.099 and out[:, 2].min() < 0.001


def test_project_to_surface_keeps_isolated_points():
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert np.array_equal(project_to_surface(p), p)


@pytest.mark.parametrize("align", [False, True])
def test_container_points_align_option(align):
    """container_points(align=True) moves the views together; the point count is unchanged."""
    from calib.camera import Camera, Intrinsics, look_at
    from recon.clouds import ViewFrame, view_cloud
    from recon.masks import container_points

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    intr = Intrinsics(K=K, width=320, height=240)
    # A vertical cylinder (r 4 cm) at the origin, seen by two cameras 0.6 m away, 110 deg apart.
    frames, masks, clouds = {}, {}, {}
    # c2's error lies along the normal of the surface both views see (about 55 deg): a shift
    # along that surface would not be observable from it.
    shifts = {"c1": np.zeros(3), "c2": np.array([0.004, 0.005, 0.0])}
    for n, ang in (("c1", 0.0), ("c2", np.radians(110))):
        eye = np.array([0.6 * np.cos(ang), 0.6 * np.sin(ang), 0.15])
        R, tt = look_at(eye, np.array([0.0, 0.0, 0.06]))
        cam = Camera(intrinsics=intr, R=R, t=tt)
        o, d = cam.pixel_rays()
        o = o[0]
        # Ray-cylinder intersection (x^2 + y^2 = r^2, 0 <= z <= 0.12).
        A = d[:, 0] ** 2 + d[:, 1] ** 2
        B = 2 * (o[0] * d[:, 0] + o[1] * d[:, 1])
        C = o[0] ** 2 + o[1] ** 2 - 0.04 ** 2
        disc = B * B - 4 * A * C
        with np.errstate(invalid="ignore"):
            t = (-B - np.sqrt(disc)) / (2 * A)
        hit = o + t[:, None] * d
        ok = (disc > 0) & (hit[:, 2] >= 0) & (hit[:, 2] <= 0.12)
        zc = np.full(len(d), np.nan)
        zc[ok] = cam.to_camera(hit[ok])[:, 2] + rng.normal(0, 0.0005, ok.sum())
        depth = zc.reshape(240, 320).astype(np.float32)
        rgb = np.full((240, 320, 3), 90, np.uint8)
        frames[n] = ViewFrame(view=n, camera=cam, rgb=rgb, depth=depth)
        masks[n] = ok.reshape(240, 320)
        c = view_cloud(frames[n])
        clouds[n] = replace(c, points=c.points + shifts[n])  # the view's own (calibration) error
    cp = container_points(clouds, masks, outliers=False, align=align, align_sigma=(0.01, 0.0))
    base = container_points(clouds, masks, outliers=False, align=False)
    assert len(cp) == len(base)

    def circle(p):
        # Least-squares circle in x, y (Kasa): the views' disagreement shows as the residual;
        # a common shift, which no view can tell, does not.
        A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
        b = p[:, 0] ** 2 + p[:, 1] ** 2
        cx, cy, c = np.linalg.lstsq(A, b, rcond=None)[0]
        r = np.sqrt(c + cx * cx + cy * cy)
        return r, float(np.std(np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r))

    r_base, s_base = circle(base.points)
    r_cp, s_cp = circle(cp.points)
    if align:
        assert s_cp < 0.7 * s_base  # what is left is mostly the 0.5 mm depth noise
        assert abs(r_cp - 0.04) < 0.001  # neither shrunk nor inflated
    else:
        assert s_cp == s_base and s_base > 0.001
