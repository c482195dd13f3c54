"""``fillmass fuse``: outputs per recording, report.json, bad input, the real sample."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.camera import Camera, Intrinsics, look_at
from fusion.cli import main
from recon.clouds import ViewFrame

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fuse_synth")
    subprocess.run([sys.executable, "-m", "fusion.cli", "synth", str(out), "--n", "2", "--seed", "5",
                    "--scale", "0.5", "--n-frames", "2", "--containers", "ccm", "--video", "png",
                    "--workers", "1"], check=True, cwd=REPO, capture_output=True)
    return out


def _read_ply_count(path: Path) -> int:
    head = path.read_bytes()[:400].decode("ascii", "replace")
    return int(head.split("element vertex ")[1].split()[0])


def test_fuse_writes_outputs_and_bad_views_are_reported(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    # Recording 1: view 2 without depth, view 3 with all-invalid depth.
    shutil.rmtree(root / "view2" / "depth" / "000001")
    import cv2

    for p in (root / "view3" / "depth" / "000001").glob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), np.zeros_like(img))
    out = tmp_path / "out"
    assert main(["fuse", str(root), "--out", str(out)]) == 0
    r0 = json.loads((out / "000000" / "report.json").read_text())
    assert r0["status"] == "ok" and r0["frame_index"] == 1
    assert 0.0 < r0["table_plane"]["tilt_deg"] < 5.0
    assert {"invalid", "range", "edge"} <= set(r0["views"]["c1"]["rejected_pixels"])
    assert r0["segmenter"]["method"] == "depth"
    assert r0["container_points"]["total"] > 50
    assert _read_ply_count(out / "000000" / "container.ply") == r0["container_points"]["total"]
    assert _read_ply_count(out / "000000" / "scene.ply") > 1000
    assert (out / "000000" / "masks" / "view1_rgb.png").is_file()
    assert not list(out.rglob("*.tmp"))
    r1 = json.loads((out / "000001" / "report.json").read_text())
    assert r1["views"]["c2"]["status"] == "failed"
    assert "depth" in r1["views"]["c2"]["reason"]
    assert r1["views"]["c3"]["reason"] == "depth is all invalid"
    # Given masks: the ones just written, one removed and one of the wrong size.
    (out / "000000" / "masks" / "view2_rgb.png").unlink()
    cv2.imwrite(str(out / "000000" / "masks" / "view3_rgb.png"), np.zeros((10, 10), np.uint8))
    out2 = tmp_path / "out2"
    assert main(["fuse", str(root), "--id", "000000", "--masks", "given", "--masks-dir", str(out), "--out", str(out2)]) == 0
    r = json.loads((out2 / "000000" / "report.json").read_text())
    seg = r["segmenter"]["views"]
    assert seg["c1"]["status"] == "ok"
    assert seg["c2"]["status"] == "failed" and "view2_rgb.png" in seg["c2"]["reason"]
    assert seg["c3"]["status"] == "failed" and "10x10" in seg["c3"]["reason"]


def test_camera_behind_the_table_is_reported():
    from fusion.fuse import fuse_frame

    w, h = 120, 90
    K = np.array([[100.0, 0, 59.5], [0, 100.0, 44.5], [0, 0, 1]])
    frames = {}
    for name, eye in {"c1": (0.9, 0.9, 0.8), "c2": (-0.9, 0.9, 0.8), "c3": (0.0, 1.0, -0.6)}.items():
        R, t = look_at(np.array(eye), np.array([0.0, 0.0, 0.0]))
        cam = Camera(Intrinsics(K, w, h), R, t)
        o, d = cam.pixel_rays()
        s = -o[:, 2] / d[:, 2]  # the table z = 0, seen from above (c1, c2) or from below (c3)
        depth = (cam.to_camera(o + s[:, None] * d)[:, 2]).reshape(h, w).astype(np.float32)
        depth[(s.reshape(h, w) < 0) | (depth > 3.5)] = np.nan
        frames[name] = ViewFrame(name, cam, np.full((h, w, 3), 100, np.uint8), depth)
    res = fuse_frame(frames)
    assert "below the table" in res.report["views"]["c3"]["reason"]
    assert res.report["views"]["c1"]["status"] == "ok"


def test_fuse_real_sample(shared_data, tmp_path):
    sys.path.insert(0, str(REPO / "tests" / "fusion"))
    from realsample import build_real_ccm_root

    root = build_real_ccm_root(shared_data, tmp_path / "real")
    out = tmp_path / "out"
    assert main(["fuse", str(root), "--out", str(out)]) == 0
    r = json.loads((out / "000000" / "report.json").read_text())
    assert r["frame_index"] == 1  # the middle of frames 1 and 20: the held box
    pl = r["table_plane"]
    assert pl["tilt_deg"] < 5.0 and 0.03 <= pl["height_above_z0_at_table_m"] <= 0.06
    assert r["segmenter"]["views"]["c1"]["status"] == "ok"
    assert r["views"]["c4"] == {"status": "failed", "reason": "no rgb stream"}  # only its calibration
