"""Property tests (hypothesis) of the cameras and of the calibration pickle reader.

Derandomized and without an example database, so that every run (CI included) draws the same
examples; few examples, no deadline (the machine is shared), well under a few seconds in all.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.calibfile import CalibrationFileError, read_ccm_calibration
from calib.camera import Camera, Intrinsics, View

PROPS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def rotations(draw) -> np.ndarray:
    q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@st.composite
def cameras(draw) -> Camera:
    fx = draw(st.floats(100, 3000))
    fy = fx * draw(st.floats(0.8, 1.25))
    w, h = draw(st.integers(16, 4000)), draw(st.integers(16, 3000))
    cx, cy = draw(st.floats(0, w)), draw(st.floats(0, h))
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    t = np.array(draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3)))
    return Camera(Intrinsics(K=K, width=w, height=h), draw(rotations()), t)


@st.composite
def points_in_front(draw, cam: Camera, n: int = 8) -> np.ndarray:
    """World points at 0.05-20 m in front of the camera, within 2 focal lengths' angle."""
    xy = np.array(draw(st.lists(st.floats(-2, 2), min_size=2 * n, max_size=2 * n))).reshape(n, 2)
    z = np.array(draw(st.lists(st.floats(0.05, 20), min_size=n, max_size=n)))
    pc = np.column_stack([xy * z[:, None], z])
    return (pc - cam.t) @ cam.R


@PROPS
@given(st.data())
def test_project_then_back_project_returns_the_points(data):
    cam = data.draw(cameras())
    X = data.draw(points_in_front(cam))
    uv, z = cam.project(X)
    assert np.all(np.isfinite(uv)) and np.all(z > 0)
    np.testing.assert_allclose(cam.back_project(uv, z), X, atol=1e-9 * (1 + np.abs(X).max()))


@PROPS
@given(st.data())
def test_back_project_then_project_returns_the_pixels(data):
    cam = data.draw(cameras())
    n = 6
    u = np.array(data.draw(st.lists(st.floats(0, cam.width), min_size=n, max_size=n)))
    v = np.array(data.draw(st.lists(st.floats(0, cam.height), min_size=n, max_size=n)))
    z = np.array(data.draw(st.lists(st.floats(0.05, 20), min_size=n, max_size=n)))
    uv = np.column_stack([u, v])
    uv2, z2 = cam.project(cam.back_project(uv, z))
    np.testing.assert_allclose(uv2, uv, atol=1e-7 * max(cam.width, cam.height))
    np.testing.assert_allclose(z2, z, rtol=1e-9)


@PROPS
@given(st.data())
def test_rays_pass_through_the_back_projected_points(data):
    cam = data.draw(cameras())
    X = data.draw(points_in_front(cam))
    uv, z = cam.project(X)
    o, d = cam.rays(uv)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(o, np.broadcast_to(cam.center, o.shape), atol=1e-12)
    along = np.einsum("ij,ij->i", X - o, d)
    assert np.all(along > 0)
    np.testing.assert_allclose(o + along[:, None] * d, X, atol=1e-8 * (1 + np.abs(X).max()))


@PROPS
@given(cameras())
def test_centre_and_poses_agree(cam):
    np.testing.assert_allclose(cam.to_camera(cam.center[None])[0], 0.0, atol=1e-9)
    np.testing.assert_allclose(cam.world_to_camera @ cam.camera_to_world, np.eye(4), atol=1e-9)
    P = cam.projection_matrix
    X = np.array([0.3, -0.2, 1.0])
    h = P @ np.append(X, 1.0)
    uv, z = cam.project(X[None])
    if z[0] > 1e-6:
        np.testing.assert_allclose(uv[0], h[:2] / h[2], rtol=1e-9, atol=1e-6)


@PROPS
@given(cameras(), st.lists(st.floats(-5, -1e-3), min_size=1, max_size=5))
def test_points_behind_the_camera_have_no_pixel(cam, zs):
    pc = np.column_stack([np.zeros((len(zs), 2)), zs])
    uv, z = cam.project((pc - cam.t) @ cam.R)
    assert np.all(np.isnan(uv)) and np.all(z < 0)


@PROPS
@given(st.lists(st.floats(-0.05, 0.05), min_size=5, max_size=5),
       st.lists(st.floats(-0.4, 0.4), min_size=8, max_size=8))
def test_undistort_inverts_distort(dist, xy):
    intr = Intrinsics(K=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), width=640, height=480, dist=dist)
    xy = np.array(xy).reshape(4, 2)
    np.testing.assert_allclose(intr.undistort(intr.distort(xy)), xy, atol=1e-6)


# --------------------------------------------------------------------------------------------
# The calibration pickle reader


def _payload(K, R, t):
    intr = {k: K.copy() for k in ("rgb", "ir1", "ir2")}
    extr = {k: {"rvec": R.copy(), "tvec": t.reshape(3, 1).copy(), "projMatrix": K @ np.column_stack([R, t])}
            for k in ("rgb", "ir1", "ir2")}
    return [intr, extr]


@PROPS
@given(cameras(), st.integers(0, pickle.HIGHEST_PROTOCOL), st.booleans())
def test_a_valid_pickle_reads_back_exactly(tmp_path_factory, cam, protocol, lists):
    """Real CCM files are protocol 0 (numpy 1.x); the writer uses 2; numpy 2 at protocol 5
    pickles arrays through ``_frombuffer`` (it was refused before this test); numpy arrays or
    nested lists (a hand-made file) read the same."""
    payload = _payload(np.array(cam.K), np.array(cam.R), np.array(cam.t))
    if lists:
        payload = [{k: v.tolist() for k, v in payload[0].items()},
                   {k: {kk: vv.tolist() for kk, vv in e.items()} for k, e in payload[1].items()}]
    p = tmp_path_factory.mktemp("pk") / "c2_calib.pickle"
    p.write_bytes(pickle.dumps(payload, protocol=protocol))
    view = read_ccm_calibration(p)
    assert view.name == "c2"
    np.testing.assert_allclose(view.intrinsics["rgb"].K, cam.K, rtol=0, atol=0)
    c = view.camera("rgb")
    np.testing.assert_allclose(c.R, cam.R, atol=1e-9)
    np.testing.assert_allclose(c.t, cam.t, atol=0)


leaves = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(), st.text(max_size=5),
                   st.binary(max_size=8),
                   st.lists(st.floats(), min_size=0, max_size=12).map(np.array),
                   st.integers(0, 4).map(lambda n: np.eye(n)),
                   st.integers(0, 3).map(lambda n: np.zeros((n, 3, 4), np.float32)))
keys = st.sampled_from(["rgb", "ir1", "ir2", "rvec", "tvec", "projMatrix", "K", 0, 1])
payloads = st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                       st.dictionaries(keys, kids, max_size=4),
                                                       st.tuples(kids, kids)), max_leaves=25)


@st.composite
def near_valid(draw):
    """A valid payload with one part replaced by something generated."""
    payload = _payload(np.diag([500.0, 500.0, 1.0]), np.eye(3), np.array([0.0, 0.0, 1.0]))
    where = draw(st.sampled_from(["K", "rvec", "tvec", "projMatrix", "intr", "extr", "len"]))
    junk = draw(payloads)
    if where == "K":
        payload[0]["rgb"] = junk
    elif where == "intr":
        payload[0] = junk
    elif where == "extr":
        payload[1] = junk
    elif where == "len":
        payload = payload + [junk] * draw(st.integers(1, 3))
    else:
        payload[1][draw(st.sampled_from(["rgb", "ir1", "ir2"]))][where] = junk
    return payload


@PROPS
@given(st.one_of(payloads, near_valid()), st.integers(0, 5))
def test_any_payload_reads_or_is_refused_naming_the_file(tmp_path_factory, payload, protocol):
    p = tmp_path_factory.mktemp("pk") / "000000.pickle"
    p.write_bytes(pickle.dumps(payload, protocol=protocol))
    try:
        view = read_ccm_calibration(p, name="c1")
    except CalibrationFileError as e:
        assert e.path == p and str(p) in str(e) and e.reason
        return
    assert isinstance(view, View)
    for k in ("rgb", "ir1", "ir2"):
        assert np.all(np.isfinite(view.intrinsics[k].K))


@PROPS
@given(st.binary(max_size=200))
def test_random_bytes_are_refused(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("pk") / "000000.pickle"
    p.write_bytes(data)
    with pytest.raises(CalibrationFileError):
        read_ccm_calibration(p, name="c1")


class _ObjectArray:
    """A pickle asking numpy's ``_frombuffer`` (allowed for protocol 5) for an object array,
    whose elements would be pointers read from the file."""

    def __reduce__(self):
        return (np._core.numeric._frombuffer, (b"\0" * 8, np.dtype("O"), (1,), "C"))


def test_an_object_array_from_a_buffer_is_refused(tmp_path):
    p = tmp_path / "000000.pickle"
    p.write_bytes(pickle.dumps([_ObjectArray(), None], protocol=2))
    with pytest.raises(CalibrationFileError, match="OBJECT array"):
        read_ccm_calibration(p, name="c1")
