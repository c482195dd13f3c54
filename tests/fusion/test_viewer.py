"""The viewer (``fillmass view``): data loading, the scene graph driven headless through the GUI
handles, the serving rules (127.0.0.1, a port in use, no files outside viser's client), and one
look at the page in headless Chromium."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from fusion.ccm import open_recording
from fusion.viewer import PortInUseError, View, ViewerApp, check_port, start_server
from fusion.viewer_data import (
    camera_pose_wxyz,
    display_image,
    fused_cloud,
    overlay_mask,
    plane_frame,
    read_results,
    read_truth,
)

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "assets" / "sample"


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = wxyz
    return Rotation.from_quat([x, y, z, w]).apply(v)


def _write_results(folder: Path, rid: str = "000000", *, version: int | None = None) -> Path:
    """A results folder as ``fillmass estimate`` keeps it: one recording's JSON with a fitted
    primitive (posed on the true container of the sample), a failed estimator and the sound's
    probabilities. Hand-made data to test the viewer's reading and display, not an estimate."""
    from recon.primitives import Frustum
    from recon.simexport import primitive_to_dict

    pose = np.load(SAMPLE / "_gt" / rid / "container_poses.npy")[0]
    fit = Frustum(radius_bottom=0.021, radius_top=0.036, height=0.088, pose=pose)
    result = {"id": rid, "row": {"Filling mass": 98.0},
              "tasks": {"capacity": {"status": "ok", "reason": ""},
                        "container mass": {"status": "failed", "reason": "no container-mass estimator"}},
              "capacity": {"frustum_points": {"capacity": 2.1e-4, "status": "ok", "reason": "",
                                              "width_top": 0.072, "width_bottom": 0.042, "height": 0.088,
                                              "primitive": primitive_to_dict(fit)},
                           "lode": {"capacity": -1.0, "status": "failed", "reason": "fewer than 2 masks"}},
              "audio": {"type_proba": [0.05, 0.05, 0.1, 0.8], "level_proba": [0.1, 0.7, 0.2],
                        "filling_type": 3, "filling_level": 1}}
    folder.mkdir(parents=True, exist_ok=True)
    doc = result if version is None else {"format": "fillmass-pipeline-cache", "version": version, "id": rid,
                                          "key": "k", "digest": "d", "result": result}
    (folder / f"{rid}.json").write_text(json.dumps(doc))
    if version is None:  # and the segmented container points, as fillmass fuse writes them
        import trimesh

        (folder / rid).mkdir(exist_ok=True)
        trimesh.PointCloud(fit.mesh().sample(500, seed=0)).export(folder / rid / "container.ply")
    return folder


# --------------------------------------------------------------------------------------------
# data


def test_display_image_depth_colours_and_mask_overlay():
    d = np.full((20, 30), np.nan, np.float32)
    d[:, :15] = 0.5
    d[:, 15:25] = 1.5
    img = display_image(d, "depth")
    assert img.shape == (20, 30, 3) and img.dtype == np.uint8
    assert (img[:, 25:] == 0).all()  # invalid depth is black
    assert not np.array_equal(img[0, 0], img[0, 20])  # near and far differ
    grey = display_image(np.full((4, 5), 77, np.uint8), "ir1")
    assert grey.shape == (4, 5, 3) and (grey == 77).all()

    rgb = np.full((20, 30, 3), 100, np.uint8)
    m = np.zeros((20, 30), bool)
    m[5:15, 5:15] = True
    out = overlay_mask(rgb, m)
    assert (out[~m] == 100).all() and (out[m] != 100).any()
    assert overlay_mask(rgb, np.ones((10, 10), bool)) is rgb  # another size: left alone


def test_camera_pose_is_the_inverse_of_the_extrinsics():
    rec = open_recording(SAMPLE, 0)
    cam = rec.rig["c1"].camera("rgb")
    wxyz, pos = camera_pose_wxyz(cam)
    np.testing.assert_allclose(pos, cam.center, atol=1e-9)
    # OpenCV axes: the camera's +z (optical axis) in the world is the third row of R.
    np.testing.assert_allclose(_rotate(wxyz, [0, 0, 1]), cam.R[2], atol=1e-9)
    np.testing.assert_allclose(_rotate(wxyz, [1, 0, 0]), cam.R[0], atol=1e-9)
    # A world point seen by the camera: local point (rotated, shifted) maps back to it.
    X = cam.center + 0.7 * cam.R[2]
    np.testing.assert_allclose(_rotate(wxyz, cam.to_camera(X)[0]) + pos, X, atol=1e-9)

    n = np.array([0.03, -0.04, 1.0])
    n /= np.linalg.norm(n)
    q, origin = plane_frame(n, 0.05, near=np.array([0.2, 0.1, 0.4]))
    np.testing.assert_allclose(_rotate(q, [0, 0, 1]), n, atol=1e-9)
    assert abs(origin @ n - 0.05) < 1e-12


def test_fused_cloud_and_truth_of_the_sample():
    rec = open_recording(SAMPLE, 0)
    cloud = fused_cloud(rec, 0, stride=2, max_points=20_000)
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (20_000, 3)
    assert cloud.colors.dtype == np.uint8 and cloud.n_total > 20_000
    assert any("decimated" in n for n in cloud.notes) and any("c4" in n for n in cloud.notes)
    # The table is found from the data, a horizontal plane (the synthetic set's is z = 0 here).
    assert cloud.plane is not None and cloud.plane.tilt_deg < 3.0
    # Without recon.clouds: a plain back-projection, said in the notes, and no table.
    import sys

    saved = sys.modules.get("recon.clouds")
    sys.modules["recon.clouds"] = None  # makes the import fail
    try:
        plain = fused_cloud(rec, 0, stride=4, max_points=20_000)
    finally:
        sys.modules["recon.clouds"] = saved
    assert plain.plane is None and len(plain.points) > 1000 and any("unavailable" in n for n in plain.notes)
    # Both put the table points at the same height.
    assert abs(np.median(plain.points[:, 2]) - np.median(cloud.points[:, 2])) < 0.05
    truth = read_truth(SAMPLE, "000000")
    assert truth is not None and truth.container is not None and truth.poses.shape == (2, 4, 4)
    assert read_truth(SAMPLE, "999999") is None


def test_read_results_versions_and_bad_folders(tmp_path):
    res = read_results(_write_results(tmp_path / "r"), "000000")
    assert res.problems == [] and set(res.estimators) == {"frustum_points", "lode"}
    fp = res.estimators["frustum_points"]
    assert fp.mesh is not None and fp.mesh.is_watertight and abs(fp.capacity - 2.1e-4) < 1e-12
    assert res.estimators["lode"].mesh is None and res.estimators["lode"].reason == "fewer than 2 masks"

    old = read_results(_write_results(tmp_path / "old", version=99), "000000")
    assert any("another version" in p and "000000.json" in p for p in old.problems)
    assert "frustum_points" in old.estimators  # shown as far as it reads

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "000000.json").write_text(json.dumps({"format": "something-else", "result": {}}))
    assert any("not a fillmass pipeline result" in p for p in read_results(foreign, "000000").problems)
    (foreign / "000000.json").write_text("{not json")
    assert any("unreadable" in p for p in read_results(foreign, "000000").problems)
    assert any("not found" in p for p in read_results(tmp_path / "missing", "000000").problems)
    assert any("no result for recording 000001" in p for p in read_results(tmp_path / "r", "000001").problems)

    # Masks: the results' own first, the synthetic set's truth otherwise.
    from PIL import Image

    from fusion.viewer_data import recording_masks

    m, src = recording_masks("000000", "c1", "rgb", 0, root=SAMPLE, results=tmp_path / "r")
    assert src == "ground truth" and m.shape == (360, 640) and m.any()
    est = np.zeros((360, 640), np.uint8)
    est[10:20, 10:30] = 255
    (tmp_path / "r" / "000000" / "masks").mkdir(parents=True)
    Image.fromarray(est).save(tmp_path / "r" / "000000" / "masks" / "c1_rgb_visible_0000.png")
    m, src = recording_masks("000000", "c1", "rgb", 0, root=SAMPLE, results=tmp_path / "r")
    assert src == "estimated" and m.sum() == 200
    assert recording_masks("000000", "c1", "ir2", 0, root=SAMPLE, results=tmp_path / "r") == (None, "")

    # Mesh files in <id>/meshes/ are shown (without a summary: status unknown); one that leaves
    # the results folder (a symlink out) is not read.
    meshes = tmp_path / "r" / "000000" / "meshes"
    meshes.mkdir()
    fp.mesh.export(meshes / "hull.ply")
    outside = tmp_path / "secret.ply"
    fp.mesh.export(outside)
    os.symlink(outside, meshes / "sneaky.ply")
    res = read_results(tmp_path / "r", "000000")
    assert res.estimators["hull"].mesh is not None and res.estimators["hull"].status == "?"
    assert "sneaky" not in res.estimators and any("leaves the results folder" in p for p in res.problems)

    # The container points fillmass fuse writes.
    from fusion.viewer_data import container_points

    assert container_points(tmp_path / "r", "000001") == (None, "")
    pts, note = container_points(tmp_path / "r", "000000")
    assert pts.shape == (500, 3) and pts.dtype == np.float32 and note == ""
    (tmp_path / "r" / "000000" / "container.ply").write_bytes(b"ply\nformat nonsense\n")
    pts, note = container_points(tmp_path / "r", "000000")
    assert pts is None and "container.ply" in note


# --------------------------------------------------------------------------------------------
# the app, headless


@pytest.fixture(scope="module")
def server():
    s = start_server("127.0.0.1", 0)
    yield s
    s.stop()


@pytest.fixture(scope="module")
def app(server, tmp_path_factory):
    results = _write_results(tmp_path_factory.mktemp("results"))
    app = ViewerApp(server, SAMPLE, results=results, max_points=30_000, lighting="lights")
    yield app
    app.close()


def _server_nodes(server) -> set[str]:
    return set(server.scene._handle_from_node_name)


def test_scene_of_a_recording(app, server):
    names = app.node_names()
    assert {"/world", "/cloud", "/table", "/truth/container", "/truth/filling", "/fits/frustum_points",
            "/fits/_segmented"} <= names
    assert {"/cameras/c1", "/cameras/c2", "/cameras/c3"} <= names
    assert "/cameras/c4" not in names  # the worn view has no extrinsics
    assert "/fits/lode" not in names  # failed: no mesh, but listed with its reason
    assert names <= _server_nodes(server)
    assert "lode" in app._fit_toggles and app._fit_toggles["lode"].disabled
    assert "fewer than 2 masks" in app.md_capacity.content
    assert "210.0" in app.md_capacity.content and "+3.9 %" in app.md_capacity.content  # vs 202.14 mL
    assert "202.1" in app.md_capacity.content
    assert "| 72 | 42 | 88 |" in app.md_capacity.content and "| 69 | 39 | 85 |" in app.md_capacity.content
    assert "water" in app.md_audio.content and "98.0 g" in app.md_audio.content
    assert "no container-mass estimator" in app.md_tasks.content
    cloud = server.scene._handle_from_node_name["/cloud"]
    assert cloud.points.dtype == np.float32 and len(cloud.points) == 30_000


def test_switching_recordings_does_not_pile_up_nodes(app, server):
    app.gui_recording.value = "000000"
    first, n_server = app.node_names(), len(_server_nodes(server))
    n_gui = len(server.gui._gui_input_handle_from_uuid)
    app.gui_recording.value = "000001"
    assert app.rec.id == "000001"
    assert "dimensions (mm)" not in app.md_capacity.content  # no results for this one
    assert "/fits/frustum_points" not in app.node_names()  # no results for this one
    assert any("no result for recording 000001" in p for p in app.problems)
    assert "problem" in app.md_summary.content  # said on the panel, not only under Notes
    assert "/truth/container" in app.node_names()
    for rid in ("000002", "000000", "000001", "000000"):
        app.gui_recording.value = rid
    assert app.node_names() == first
    assert len(_server_nodes(server)) == n_server
    assert len(server.gui._gui_input_handle_from_uuid) == n_gui


def test_frame_slider_stream_and_toggles(app, server):
    app.gui_recording.value = "000000"
    poses = np.load(SAMPLE / "_gt" / "000000" / "container_poses.npy")
    truth = server.scene._handle_from_node_name["/truth/container"]
    np.testing.assert_allclose(truth.position, poses[0][:3, 3], atol=1e-6)
    frustum = server.scene._handle_from_node_name["/cameras/c1"]
    img0 = frustum.image.copy()
    app.gui_frame.value = 1
    np.testing.assert_allclose(truth.position, poses[1][:3, 3], atol=1e-6)
    assert app.frame == 1
    app.gui_stream.value = "depth"
    depth_img = server.scene._handle_from_node_name["/cameras/c1"].image
    assert depth_img.shape[2] == 3 and not np.array_equal(depth_img, img0)
    app.gui_stream.value = "ir1"  # the ir1 imager's own pose and size
    c1 = open_recording(SAMPLE, 0).rig["c1"].camera("ir1")
    np.testing.assert_allclose(server.scene._handle_from_node_name["/cameras/c1"].position, c1.center, atol=1e-9)
    app.gui_stream.value = "rgb"
    # The mask overlay changes the image; without it the frame is as decoded.
    with_mask = server.scene._handle_from_node_name["/cameras/c1"].image.copy()
    app.gui_masks.value = False
    assert not np.array_equal(with_mask, server.scene._handle_from_node_name["/cameras/c1"].image)
    app.gui_masks.value = True

    app.gui_cloud.value = False
    assert server.scene._handle_from_node_name["/cloud"].visible is False
    app.gui_cloud.value = True
    assert server.scene._handle_from_node_name["/cloud"].visible is True
    app._fit_toggles["frustum_points"].value = False
    assert server.scene._handle_from_node_name["/fits/frustum_points"].visible is False
    app._fit_toggles["frustum_points"].value = True
    cloud_h = server.scene._handle_from_node_name["/cloud"]
    image_colors = cloud_h.colors.copy()
    app.gui_cloud_color.value = "view"
    by_view = server.scene._handle_from_node_name["/cloud"].colors
    assert len(np.unique(by_view, axis=0)) == 3  # c1, c2, c3
    app.gui_cloud_color.value = "height"
    assert not np.array_equal(server.scene._handle_from_node_name["/cloud"].colors, image_colors)
    app.gui_cloud_color.value = "image"
    np.testing.assert_array_equal(server.scene._handle_from_node_name["/cloud"].colors, image_colors)
    app.gui_point_size.value = 0.005
    assert server.scene._handle_from_node_name["/cloud"].point_size == pytest.approx(0.005)
    # A click on a frustum puts the clicking browser's camera there.
    from types import SimpleNamespace

    client = SimpleNamespace(camera=SimpleNamespace())
    frustum = server.scene._handle_from_node_name["/cameras/c2"]
    app._look_through(SimpleNamespace(target=frustum, client=client))
    np.testing.assert_allclose(client.camera.position, open_recording(SAMPLE, 0).rig["c2"].camera("rgb").center)
    app.gui_image_view.value = "c4"  # the worn view: its image in the panel
    assert app.gui_image.image.shape[2] == 3 and "c4" in app.gui_image.label
    app.gui_frame.value = 0
    app.step(-1)  # wraps around
    assert app.frame == 1 and app.gui_frame.value == 1
    app.step(1)
    assert app.frame == 0
    app.gui_play.value = True  # plays in a thread, about 2 frames a second
    import time

    t0 = time.monotonic()
    while app.frame == 0 and time.monotonic() - t0 < 10:
        time.sleep(0.05)
    app.gui_play.value = False
    app._player.join(timeout=5)
    assert not app._player.is_alive() and time.monotonic() - t0 < 10
    app.gui_frame.value = 0


def test_real_recording_table_is_not_the_calibration_z0(server, shared_data, tmp_path):
    from tests.fusion.realsample import build_real_ccm_root

    root = build_real_ccm_root(shared_data, tmp_path / "real")
    app = ViewerApp(server, root, max_points=20_000, results=tmp_path / "nothing-here")
    assert "/table" in app.node_names() and "/cameras/c1" in app.node_names()
    assert 0.02 < app.plane.offset < 0.10 and 0.5 < app.plane.tilt_deg < 6.0  # ~5 cm, ~2.6 deg
    assert any("results folder" in n and "not found" in n for n in app.problems)
    assert any("no rgb stream" in n for n in app.problems)  # c2, c3: calibration only


# --------------------------------------------------------------------------------------------
# serving


def test_port_in_use_is_a_clear_error(capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    port = s.getsockname()[1]
    try:
        with pytest.raises(PortInUseError, match=f"port {port} on 127.0.0.1 is in use"):
            check_port("127.0.0.1", port)
        assert View(root=SAMPLE, port=port).run() == 2
        err = capsys.readouterr().err
        assert f"port {port}" in err and "--port" in err
    finally:
        s.close()
    assert View(root=Path("/nonexistent/ccm")).run() == 2
    assert "root folder not found" in capsys.readouterr().err


def test_binds_loopback_and_serves_no_other_files(server):
    assert View.__dataclass_fields__["host"].default == "127.0.0.1"
    assert server.get_host() == "127.0.0.1"
    port = server.get_port()
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read().lower()
    for path in ("/../../../../etc/passwd", "/%2e%2e/%2e%2e/%2e%2e/etc/passwd", "/..%2f..%2f..%2fetc%2fpasswd",
                 "/../pyproject.toml", "/assets/sample/annotation.csv", "//etc/passwd"):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
                body = r.read()
        except urllib.error.HTTPError as e:
            assert e.code in (400, 403, 404), path
            continue
        assert b"root:" not in body and b"container capacity" not in body, path
    assert server.request_share_url() is None  # no public tunnel


def test_text_from_files_is_inert_markdown():
    from fusion.viewer import _md_escape

    text = _md_escape("![x](http://example.invalid/p.png) <img src=x onerror=alert(1)> [a](b)\nnext")
    import re

    # Every character markdown or HTML would act on is escaped; the text stays on one line.
    assert not re.search(r"(?<!\\)[!\[\]()<>`*_]", text) and "\n" not in text
    assert text.replace("\\", "").startswith("![x](http://example.invalid/p.png)")


def test_cli_registers_view(capsys):
    from fusion.cli import main

    with pytest.raises(SystemExit) as e:
        main(["view", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--results" in out and "--port" in out and "--host" in out


# --------------------------------------------------------------------------------------------
# the page in a browser


@pytest.fixture(scope="module")
def chromium():
    from fusion.viewer_screenshot import find_chromium

    exe = find_chromium()
    if exe is None and shutil.which("apt-get") and os.geteuid() == 0:
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        try:
            subprocess.run(["apt-get", "update", "-qq"], env=env, capture_output=True, timeout=300)
            subprocess.run(["apt-get", "install", "-y", "-qq", "chromium"], env=env, capture_output=True, timeout=600)
        except (OSError, subprocess.TimeoutExpired):
            pass
        exe = find_chromium()
    if exe is None:
        pytest.skip("Chromium is not installed and could not be (needs root and Debian's 'chromium' package)")
    return exe


def test_page_renders_a_non_blank_scene(app, server, chromium, tmp_path):
    from fusion.viewer_screenshot import png_stats, screenshot

    app.gui_recording.value = "000000"
    out = screenshot(f"http://127.0.0.1:{server.get_port()}/", tmp_path / "viewer.png", size=(1280, 800),
                     settle=2.0, ready="document.body.innerText.includes('frustum_points')", chromium=chromium,
                     timeout=90)
    stats = png_stats(out, box=(0, 0, 840, 800))  # the 3D canvas, left of the side panel
    # A blank canvas is one colour; the scene has the cloud, frustum images and meshes.
    assert stats["std"] > 10.0 and stats["colors"] > 2000 and stats["top_share"] < 0.9, stats
