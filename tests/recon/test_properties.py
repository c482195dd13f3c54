"""Property tests (hypothesis): primitive volumes and capacities against their closed forms.

The references are computed independently: closed forms where there is one, otherwise the
integral of ``pi r(z)^2`` over the height by Gauss-Legendre quadrature on each piece of the
profile (exact for the piecewise quadratic integrand). Derandomized, no example database.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from recon.meshes import frustum_volume
from recon.primitives import Box, Cylinder, Frustum, Revolution

PROPS = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow])

size = st.floats(0.005, 0.5)
thin = st.floats(0.0, 0.05)


def _integral(z: np.ndarray, r: np.ndarray, *, wall: float = 0.0, z0: float = 0.0) -> float:
    """``int pi max(r(z) - wall, 0)^2 dz`` from ``z0`` to the top, r linear between the knots."""
    x, w = np.polynomial.legendre.leggauss(8)
    cuts = np.unique(np.concatenate([z, [z0]]))
    # where r - wall crosses 0 the integrand has a kink: split there too
    for a, b, ra, rb in zip(z[:-1], z[1:], r[:-1], r[1:]):
        if (ra - wall) * (rb - wall) < 0:
            cuts = np.append(cuts, a + (wall - ra) / (rb - ra) * (b - a))
    cuts = np.sort(cuts[cuts >= z0])
    total = 0.0
    for a, b in zip(cuts[:-1], cuts[1:]):
        zz = (a + b) / 2 + (b - a) / 2 * x
        rr = np.clip(np.interp(zz, z, r) - wall, 0.0, None)
        total += (b - a) / 2 * np.sum(w * np.pi * rr * rr)
    return float(total)


@PROPS
@given(size, size)
def test_cylinder(r, h):
    c = Cylinder(r, h)
    np.testing.assert_allclose(c.outer_volume, np.pi * r * r * h, rtol=1e-12)


@PROPS
@given(size, size, thin, thin)
def test_cylinder_capacity(r, h, wall, bottom):
    cap = Cylinder(r, h).capacity(wall=wall, bottom=bottom)
    expect = np.pi * (r - wall) ** 2 * (h - bottom) if r > wall and h > bottom else 0.0
    np.testing.assert_allclose(cap, expect, rtol=1e-12, atol=1e-18)


@PROPS
@given(size, size, size)
def test_frustum_volume_closed_form(r0, r1, h):
    f = Frustum(r0, r1, h)
    np.testing.assert_allclose(f.outer_volume, np.pi * h / 3 * (r0 * r0 + r0 * r1 + r1 * r1), rtol=1e-12)
    np.testing.assert_allclose(f.outer_volume, _integral(np.array([0, h]), np.array([r0, r1])), rtol=1e-10)


@PROPS
@given(size, size, size, thin, thin)
def test_frustum_capacity_is_the_integral_of_the_inner_radius(r0, r1, h, wall, bottom):
    cap = Frustum(r0, r1, h).capacity(wall=wall, bottom=bottom)
    expect = _integral(np.array([0, h]), np.array([r0, r1]), wall=wall, z0=bottom) if h > bottom else 0.0
    np.testing.assert_allclose(cap, expect, rtol=1e-9, atol=1e-15)
    assert 0.0 <= cap <= Frustum(r0, r1, h).outer_volume


@PROPS
@given(size, size, size, st.floats(0.01, 0.99))
def test_frustum_volume_adds_up_when_cut(r0, r1, h, s):
    rm = r0 + (r1 - r0) * s
    whole = frustum_volume(r0, r1, h)
    np.testing.assert_allclose(frustum_volume(r0, rm, s * h) + frustum_volume(rm, r1, (1 - s) * h), whole, rtol=1e-12)
    np.testing.assert_allclose(frustum_volume(r0, 0.0, h), np.pi * r0 * r0 * h / 3, rtol=1e-12)  # a cone
    np.testing.assert_allclose(frustum_volume(r0, r0, h), np.pi * r0 * r0 * h, rtol=1e-12)  # a cylinder


@PROPS
@given(size, size, size, thin, thin, thin)
def test_box(w, d, h, wall, bottom, lid):
    b = Box(w, d, h)
    np.testing.assert_allclose(b.outer_volume, w * d * h, rtol=1e-12)
    dims = (w - 2 * wall, d - 2 * wall, h - bottom - lid)
    expect = dims[0] * dims[1] * dims[2] if min(dims) > 0 else 0.0
    np.testing.assert_allclose(b.capacity(wall=wall, bottom=bottom, lid=lid), expect, rtol=1e-12, atol=1e-18)


@st.composite
def profiles(draw):
    k = draw(st.integers(2, 8))
    steps = draw(st.lists(st.floats(0.002, 0.1), min_size=k - 1, max_size=k - 1))
    z = np.concatenate([[0.0], np.cumsum(steps)])
    r = np.array(draw(st.lists(size, min_size=k, max_size=k)))
    return z, r


@PROPS
@given(profiles())
def test_revolution_outer_volume(zr):
    z, r = zr
    np.testing.assert_allclose(Revolution(z, r).outer_volume, _integral(z, r), rtol=1e-10)


@PROPS
@given(profiles(), thin, thin, st.floats(0.0, 0.9))
def test_revolution_capacity(zr, wall, bottom, stem_share):
    z, r = zr
    stem = stem_share * z[-1]
    rev = Revolution(z, r, stem_height=stem)
    z0 = stem + bottom
    expect = _integral(z, r, wall=wall, z0=z0) if z0 < z[-1] else 0.0
    np.testing.assert_allclose(rev.capacity(wall=wall, bottom=bottom), expect, rtol=1e-9, atol=1e-15)


@PROPS
@given(size, size, size, thin, thin)
def test_two_point_revolution_is_a_frustum(r0, r1, h, wall, bottom):
    rev, f = Revolution([0, h], [r0, r1]), Frustum(r0, r1, h)
    np.testing.assert_allclose(rev.outer_volume, f.outer_volume, rtol=1e-12)
    np.testing.assert_allclose(rev.capacity(wall=wall, bottom=bottom), f.capacity(wall=wall, bottom=bottom),
                               rtol=1e-9, atol=1e-15)


@PROPS
@given(size, size, st.floats(-1, 1), st.floats(-1, 1), st.floats(-np.pi, np.pi))
def test_volume_does_not_depend_on_the_pose(r, h, x, y, angle):
    pose = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    pose[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    pose[:3, 3] = (x, y, 0.3)
    assume(r > 0.01 and h > 0.01)
    a, b = Cylinder(r, h), Cylinder(r, h, pose=pose)
    np.testing.assert_allclose(a.outer_volume, b.outer_volume, rtol=1e-12)
    m = b.mesh(segments=256)
    assert m.is_watertight
    # a 256-gon inscribed in the circle: area ratio sin(2 pi / n) n / (2 pi)
    n = 256
    np.testing.assert_allclose(m.volume, a.outer_volume * np.sin(2 * np.pi / n) * n / (2 * np.pi), rtol=1e-6)
