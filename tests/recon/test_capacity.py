"""estimate_capacity: every estimator on rendered silhouettes, the CCM conventions, failures."""

from __future__ import annotations

import numpy as np
import pytest

from recon.capacity import (
    DEFAULT_WALLS,
    ESTIMATORS,
    CapacityObservation,
    FrameObservation,
    estimate_capacity,
)
from recon.primitives import Box, Frustum, Revolution, pose_from_axis
from tests.recon.test_fits import _rig, _visible_surface_points


def _observation(prim, *, frames=1, points=False, **kw):
    cams = _rig()
    out = []
    for k in range(frames):
        # The container moves a little between frames, as in a handover.
        T = np.array(prim.pose)
        T[:3, 3] += [0.004 * k, -0.003 * k, 0.002 * k]
        moved = type(prim)(**{**{f: getattr(prim, f) for f in prim.__dataclass_fields__}, "pose": T})
        masks = {f"c{i + 1}": moved.silhouette(c, segments=128) for i, c in enumerate(cams)}
        pts = nrm = None
        if points:
            # As dense as a depth camera's (one point per mask pixel): opaque by the data's test.
            area = sum(int(m.sum()) for m in masks.values())
            pts, nrm = _visible_surface_points(moved, cams, n=3 * area if points == "dense" else 4000)
        out.append(FrameObservation({f"c{i + 1}": c for i, c in enumerate(cams)}, masks, pts, nrm))
    return CapacityObservation(tuple(out), **kw)


CUP = Frustum(0.03, 0.044, 0.12, pose=pose_from_axis(np.array([0.01, 0.0, 0.06]), [0.05, 0.0, 1.0]))
BOX = Box(0.14, 0.06, 0.2, pose=pose_from_axis(np.array([0.0, 0.01, 0.03]), [0, 0, 1.0], yaw=0.5))


def test_auto_on_a_cup_gives_the_cavity_with_default_walls():
    res = estimate_capacity(_observation(CUP, frames=2))["auto"]
    assert res.status == "ok", res.reason
    wall, bottom = DEFAULT_WALLS["round"]
    assert res.capacity == pytest.approx(CUP.capacity(wall=wall, bottom=bottom), rel=0.08)
    assert res.height == pytest.approx(0.12, rel=0.04)
    assert res.width_top == pytest.approx(0.088, rel=0.06)
    assert res.frames_used == 2 and np.isfinite(res.uncertainty)
    assert not isinstance(res.primitive, Box)


def test_auto_on_a_box_follows_the_annotation_convention():
    obs = _observation(BOX)
    outer = estimate_capacity(obs)["auto"]
    assert outer.status == "ok" and isinstance(outer.primitive, Box) and outer.kind == "box"
    assert outer.capacity == pytest.approx(BOX.outer_volume, rel=0.08)
    cavity = estimate_capacity(obs, box_capacity="cavity")["auto"]
    w, b = DEFAULT_WALLS["box"]
    assert cavity.capacity == pytest.approx(outer.capacity * cavity.primitive.capacity(wall=w, bottom=b, lid=w)
                                            / cavity.primitive.outer_volume, rel=1e-6)


def test_walls_are_overridable_and_change_the_capacity():
    obs = _observation(CUP)
    thin = estimate_capacity(obs, estimators=["frustum_silhouettes"], walls={"round": (0.0, 0.0)})
    thick = estimate_capacity(obs, estimators=["frustum_silhouettes"], walls={"round": (0.004, 0.02)})
    p = thin["frustum_silhouettes"].primitive
    assert thin["frustum_silhouettes"].capacity == pytest.approx(p.outer_volume, rel=1e-9)
    assert thick["frustum_silhouettes"].capacity < 0.8 * thin["frustum_silhouettes"].capacity


def test_a_stemmed_glass_holds_its_bowl():
    z = np.array([0.0, 0.004, 0.008, 0.07, 0.075, 0.10, 0.13, 0.16])
    r = np.array([0.035, 0.035, 0.004, 0.004, 0.018, 0.036, 0.04, 0.037])
    glass = Revolution(z, r, stem_height=0.07, pose=pose_from_axis(np.array([0.0, 0.0, 0.03]), [0, 0, 1.0]))
    res = estimate_capacity(_observation(glass))["auto"]
    assert res.status == "ok" and res.kind == "stemmed"
    wall, bottom = DEFAULT_WALLS["stemmed"]
    assert res.capacity == pytest.approx(glass.capacity(wall=wall, bottom=bottom), rel=0.1)


def test_every_estimator_runs_and_lode_is_the_seed_formula():
    res = estimate_capacity(_observation(CUP, points=True), estimators=ESTIMATORS)
    assert list(res) == list(ESTIMATORS)
    for name, r in res.items():
        assert r.status == "ok", (name, r.reason)
        assert r.seconds >= 0
    # The seed's LoDE capacity is an outer volume (no walls) from a too-tall height.
    assert res["lode"].height > CUP.height
    assert res["cylinder_points"].capacity == pytest.approx(CUP.capacity(wall=0.0015, bottom=0.006), rel=0.25)
    assert res["frustum_points"].capacity == pytest.approx(CUP.capacity(wall=0.0015, bottom=0.006), rel=0.15)


def test_failures_carry_reasons_and_minus_one():
    cams = {f"c{i + 1}": c for i, c in enumerate(_rig())}
    empty = {k: np.zeros((c.height, c.width), bool) for k, c in cams.items()}
    obs = CapacityObservation.single(cams, empty)
    res = estimate_capacity(obs, estimators=["lode", "frustum_silhouettes", "frustum_points", "auto"])
    for name, r in res.items():
        assert r.status == "failed" and r.capacity == -1.0 and r.height == -1.0 and r.reason, name
    assert "points" in res["frustum_points"].reason
    one_view = CapacityObservation.single({"c1": cams["c1"]}, {"c1": CUP.silhouette(cams["c1"])})
    r = estimate_capacity(one_view, estimators=["auto", "lode"])
    assert r["auto"].status == "failed" and "two views" in r["auto"].reason
    assert r["lode"].status == "failed"
    assert estimate_capacity(CapacityObservation(()))["auto"].status == "failed"
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_capacity(obs, estimators=["nonsense"])


def test_known_kind_sets_the_walls_and_transparency_drops_the_points():
    obs = _observation(CUP, points=True)
    f = obs.frames[0]
    glass = CapacityObservation((f,), kind="glass", transparent=True)
    res = estimate_capacity(glass, estimators=["auto", "frustum_points"])
    assert res["auto"].kind == "glass"
    wall, bottom = DEFAULT_WALLS["glass"]
    assert res["auto"].capacity == pytest.approx(res["auto"].primitive.capacity(wall=wall, bottom=bottom))
    assert res["frustum_points"].status == "failed" and "transparent" in res["frustum_points"].reason


def test_a_degenerate_fit_is_a_failure_not_a_tiny_capacity():
    # Walls thicker than the cup leave a (near-)zero cavity: that is a failed estimate, not 0 mL.
    obs = _observation(CUP)
    res = estimate_capacity(obs, estimators=["frustum_silhouettes", "auto"], walls={"round": (0.043, 0.1)})
    for name, r in res.items():
        assert r.status == "failed" and r.capacity == -1.0, (name, r.capacity)
        assert "implausible fit" in r.reason, r.reason


def test_a_view_whose_mask_shows_something_else_is_dropped():
    # View c1's mask is another object beside the cup (a mask that took the wrong region):
    # auto leaves that view out, says so, and still finds the cup.
    obs = _observation(CUP, frames=1)
    f = obs.frames[0]
    cams = f.cameras
    wrong = Box(0.05, 0.05, 0.25, pose=pose_from_axis(np.array([0.12, 0.05, 0.0]), [0, 0, 1.0]))
    masks = dict(f.masks)
    masks["c1"] = wrong.silhouette(cams["c1"])
    res = estimate_capacity(CapacityObservation.single(cams, masks))["auto"]
    assert res.status == "ok", res.reason
    assert "view c1 dropped" in res.reason
    wall, bottom = DEFAULT_WALLS["round"]
    assert res.capacity == pytest.approx(CUP.capacity(wall=wall, bottom=bottom), rel=0.12)


def test_a_frame_with_a_bad_mask_is_left_out_and_the_spread_is_kept():
    obs = _observation(CUP, frames=3)
    frames = list(obs.frames)
    # Frame 1's masks took the forearm too (a band beside the cup in every view): that frame
    # fits worse than the others and is left out.
    cut = {}
    for v, m in frames[1].masks.items():
        m = m.copy()
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        h, w = rows[-1] - rows[0], cols[-1] - cols[0]
        top = rows[0] + h // 3
        m[top : top + h // 3, cols[-1] : min(cols[-1] + 2 * w, m.shape[1])] = True
        cut[v] = m
    frames[1] = FrameObservation(frames[1].cameras, cut)
    res = estimate_capacity(CapacityObservation(tuple(frames)))["auto"]
    assert res.status == "ok", res.reason
    # Left out by its misfit, or failed as implausible: either way, said, and not in the median.
    assert res.frames_used == 2 and ("left out" in res.reason or "failed" in res.reason), res.reason
    wall, bottom = DEFAULT_WALLS["round"]
    assert res.capacity == pytest.approx(CUP.capacity(wall=wall, bottom=bottom), rel=0.08)
    assert np.isfinite(res.uncertainty) and res.uncertainty >= 0


def test_one_frame_still_has_an_uncertainty():
    res = estimate_capacity(_observation(BOX))["auto"]
    assert res.status == "ok" and res.frames_used == 1
    assert np.isfinite(res.uncertainty) and 0 <= res.uncertainty < 0.3 * res.capacity


def test_depth_points_join_the_silhouette_objective():
    # fit_silhouettes(points=...) adds the points' distance to the surface: a box fit with its
    # visible faces' points stays on them (auto leaves this off by default, USE_POINTS).
    from recon.fit_points import point_residuals
    from recon.fit_silhouettes import fit_silhouettes

    cams = _rig()
    masks = [BOX.silhouette(c, segments=128) for c in cams]
    pts, _ = _visible_surface_points(BOX, cams)
    start = Frustum(0.05, 0.05, 0.18, pose=pose_from_axis(np.array([0.0, 0.01, 0.04]), [0, 0, 1.0]))
    fit = fit_silhouettes(cams, masks, kind="box", init=start, points=pts)
    assert fit.status == "ok", fit.reason
    assert fit.primitive.outer_volume == pytest.approx(BOX.outer_volume, rel=0.06)
    assert np.median(np.abs(point_residuals(fit.primitive, pts))) < 0.003
    # Points far off the masks' box pull the fit away: the term is really in the objective.
    off = fit_silhouettes(cams, masks, kind="box", init=start, points=pts + [0.02, -0.02, 0.0], point_weight=20.0)
    assert off.status == "ok"
    assert np.linalg.norm(off.primitive.base_center[:2] - fit.primitive.base_center[:2]) > 0.004


def test_shared_fits_give_the_same_answer_as_separate_calls():
    obs = _observation(CUP)
    together = estimate_capacity(obs, estimators=["frustum_silhouettes", "revolution_silhouettes", "auto"])
    for name in together:
        alone = estimate_capacity(obs, estimators=[name])[name]
        assert alone.capacity == pytest.approx(together[name].capacity, rel=1e-9), name


def test_opaque_points_choose_the_family_and_say_so():
    # With depth on the whole visible surface, the points decide box or round (their cross-
    # section), and only that family is fitted further.
    for prim, family in ((CUP, "round"), (BOX, "box")):
        res = estimate_capacity(_observation(prim, frames=2, points="dense"))["auto"]
        assert res.status == "ok", res.reason
        assert f"family {family} from the depth points" in res.reason, res.reason
        assert isinstance(res.primitive, Box) == (family == "box")


def test_points_that_contradict_the_silhouettes_win_for_an_opaque_container():
    # The masks of a cup drawn as a box's (a segmentation that squared it off) with the cup's
    # own depth: the points say round, and auto follows them.
    import recon.capacity as C

    cams = _rig()
    area = sum(int(CUP.silhouette(c).sum()) for c in cams)
    pts, nrm = _visible_surface_points(CUP, cams, n=3 * area)
    square = Box(0.085, 0.085, 0.12, pose=np.array(CUP.pose))
    masks = {f"c{i + 1}": square.silhouette(c) for i, c in enumerate(cams)}
    obs = CapacityObservation.single({f"c{i + 1}": c for i, c in enumerate(cams)}, masks, points=pts, normals=nrm)
    res = estimate_capacity(obs)["auto"]
    assert res.status == "ok" and not isinstance(res.primitive, Box), res.reason
    assert "family round from the depth points" in res.reason
    # Without the points the same masks are a box.
    res = estimate_capacity(CapacityObservation.single(obs.frames[0].cameras, masks))["auto"]
    assert isinstance(res.primitive, Box), res.reason
    assert C.FAMILY_DEPTH > 0.5


def test_later_frames_start_from_the_previous_fit(monkeypatch):
    # With WARM_START set, frames 2 and 3 start warm (the previous frame's frustum and box) with
    # fewer evaluations, and give the same capacity as fits started from LoDE.
    import scipy.optimize

    import recon.capacity as C

    calls = []
    real = scipy.optimize.least_squares

    def counting(fun, x0, **kw):
        sol = real(fun, x0, **kw)
        calls.append(sol.nfev + sol.njev * len(x0))
        return sol

    monkeypatch.setattr(scipy.optimize, "least_squares", counting)
    obs = _observation(BOX, frames=3)
    monkeypatch.setattr(C, "WARM_START", (0.6, 0.5))  # off by default
    warm = estimate_capacity(obs)["auto"]
    n_warm, calls[:] = sum(calls), []
    monkeypatch.setattr(C, "WARM_START", None)
    cold = estimate_capacity(obs)["auto"]
    n_cold = sum(calls)
    assert warm.status == cold.status == "ok"
    assert warm.capacity == pytest.approx(cold.capacity, rel=0.04)
    assert n_warm < 0.8 * n_cold, (n_warm, n_cold)


def test_a_container_too_big_to_hold_is_reported_not_estimated():
    # Masks that agree on something of 18 L (the person behind, a bin): no hand-held container.
    big = Frustum(0.12, 0.12, 0.4, pose=pose_from_axis(np.array([0.0, 0.0, -0.08]), [0, 0, 1.0]))
    res = estimate_capacity(_observation(big), estimators=["frustum_silhouettes", "auto"])
    for name, r in res.items():
        assert r.status == "failed" and r.capacity == -1.0, (name, r.capacity)
        assert "implausible fit" in r.reason and "mL outside" in r.reason, r.reason
