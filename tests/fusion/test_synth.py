import json

import numpy as np
import pytest

from fusion.ccm import list_recordings
from fusion.cli import main
from fusion.mass import LEVEL_FRACTIONS, filling_mass
from fusion.synth import SynthConfig, ccm_like_rig, container_acoustics, synthesize_recordings
from recon.synthetic.containers import CCM_CONTAINERS

TINY = dict(n=2, n_frames=2, scale=0.25, audio_duration=(3.0, 3.5))


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "train"
    rows = synthesize_recordings(out, SynthConfig(seed=3, **TINY), progress=False)
    return out, rows


def test_synthetic_set_reads_as_ccm_with_exact_ground_truth(tiny_set):
    out, rows = tiny_set
    listing = list_recordings(out)
    assert not listing.errors and [r.id for r in listing.recordings] == ["000000", "000001"]
    for rec, row in zip(listing.recordings, rows):
        assert rec.annotation == pytest.approx(row)
        assert rec.views == ("c1", "c2", "c3", "c4") and not rec.missing
        assert not rec.rig["c4"].has_extrinsics
        # Intrinsics carry the written size, so projection matches the frames.
        cam = rec.rig["c1"].camera("ir1")
        assert (cam.width, cam.height) == (320, 180)
        assert rec.frame("c1", "depth", 1).shape == (180, 320)
        assert rec.frame_count("c2", "rgb") == 2
        a = rec.audio()
        assert a.channels == 8 and a.rate == 44100 and 3.0 <= a.duration <= 3.5 + 1e-3
        gt = json.loads((out / "_gt" / rec.id / "scene.json").read_text())
        cap = gt["capacity_m3"]
        assert row["container capacity"] == pytest.approx(cap * 1e6, abs=1e-3)
        expect_g = 1000 * filling_mass(cap, row["filling level"], row["filling type"])
        assert row["filling mass"] == pytest.approx(expect_g, abs=1e-3)
        assert gt["filling_fraction"] == LEVEL_FRACTIONS[row["filling level"]]
        assert (row["filling type"] == 0) == (row["filling level"] == 0)
        assert (out / "_gt" / rec.id / "masks" / "c1_rgb_visible_0000.png").is_file()


def test_same_seed_same_set_other_seed_other_set(tiny_set, tmp_path):
    out, rows = tiny_set
    again = synthesize_recordings(tmp_path / "a", SynthConfig(seed=3, **TINY), progress=False)
    assert again == rows
    a = list_recordings(tmp_path / "a").recordings[1]
    b = list_recordings(out).recordings[1]
    np.testing.assert_array_equal(np.nan_to_num(a.frame("c3", "depth", 0)), np.nan_to_num(b.frame("c3", "depth", 0)))
    np.testing.assert_array_equal(a.audio().samples, b.audio().samples)
    other = synthesize_recordings(tmp_path / "b", SynthConfig(seed=4, n=1, n_frames=1, scale=0.25, audio_duration=(3.0, 3.5)), progress=False)
    assert other[0] != rows[0]


def test_acoustics_match_the_container_cavity():
    for cid, c in CCM_CONTAINERS.items():
        ac = container_acoustics(c)
        vol = np.pi * ac.height / 3 * (ac.radius_top**2 + ac.radius_top * ac.radius_bottom + ac.radius_bottom**2)
        assert vol == pytest.approx(c.capacity, rel=0.02), cid
        assert ac.kind == {1: "cup", 2: "cup", 3: "cup", 7: "box", 8: "box", 9: "box"}.get(cid, "glass")


def test_builtin_rig_sees_the_table():
    rig = ccm_like_rig()
    for v in rig.posed_views():
        for imager in ("rgb", "ir1", "ir2"):
            cam = v.camera(imager)
            uv, z = cam.project(np.array([[0.0, 0.1, 0.15]]))
            assert cam.in_image(uv)[0] and 0.5 < z[0] < 2.0
    assert not rig["c4"].has_extrinsics


def test_cli_synth(tmp_path, capsys):
    assert main(["synth", str(tmp_path / "s"), "--n", "1", "--seed", "1", "--n-frames", "1", "--scale", "0.25",
                 "--audio-duration", "3", "3.2"]) == 0
    assert "wrote 1 recording(s)" in capsys.readouterr().out
    assert (tmp_path / "s" / "annotation.csv").is_file()


def test_cli_synth_options_are_the_config_fields():
    """`fillmass synth` repeats SynthConfig's fields (for a light CLI import): same names, types
    and defaults, all but the id of the first recording."""
    from dataclasses import fields

    from fusion.cli import Synth

    cli = {f.name: f for f in fields(Synth)}
    for f in fields(SynthConfig):
        if f.name == "first_id":
            continue
        assert f.name in cli, f.name
        assert cli[f.name].default == f.default and str(cli[f.name].type) == str(f.type), f.name


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_recording_is_named_and_stops_the_set(tmp_path, workers):
    config = SynthConfig(n=2, seed=5, n_frames=1, scale=0.25, audio_duration=(0.1, 0.2))  # too short
    with pytest.raises(RuntimeError, match=r"synthetic recording \d \(seed 5, index \d\) failed: ValueError: duration"):
        synthesize_recordings(tmp_path / "s", config, progress=False, workers=workers)


# -- the built-in rig and what every fixed view sees ------------------------------------------


def _real_calibration_folders(shared_data, tmp_path_factory) -> dict[str, "Path"]:
    """Every real CCM calibration in ../shared/data as a folder load_rig reads (c1..c4)."""
    folders = {"ccm_id12_0000": shared_data / "ccm_id12_0000" / "calib"}
    src = shared_data / "ccm_calibrations"
    for prefix in sorted({p.name[: -len("_c1_calib.pickle")] for p in src.glob("*_c1_calib.pickle")}):
        d = tmp_path_factory.mktemp(prefix)
        for i in range(1, 5):
            (d / f"c{i}_calib.pickle").symlink_to(src / f"{prefix}_c{i}_calib.pickle")
        folders[prefix] = d
    assert len(folders) == 6
    return folders


@pytest.fixture(scope="module")
def real_calibrations(shared_data, tmp_path_factory):
    return _real_calibration_folders(shared_data, tmp_path_factory)


def test_builtin_rig_is_the_median_of_the_real_calibrations(real_calibrations):
    from fusion.synth import load_rig, median_rig

    median = median_rig([load_rig(f) for f in real_calibrations.values()])
    built = ccm_like_rig()
    assert built.names == median.names and not built["c4"].has_extrinsics
    for v in median.posed_views():
        for imager in ("rgb", "ir1", "ir2"):
            a, b = built[v.name].camera(imager), v.camera(imager)
            angle = np.degrees(np.arccos(np.clip((np.trace(a.R @ b.R.T) - 1) / 2, -1, 1)))
            assert angle < 0.01 and np.linalg.norm(a.center - b.center) < 2e-4, (v.name, imager)
            np.testing.assert_allclose(a.K, b.K, atol=0.06)
    # The robot's view looks along -y from the side of c1 and c2, at the handover region.
    for name in ("c1", "c2", "c3"):
        cam = built[name].camera("rgb")
        assert cam.center[1] > 0.7 and cam.R[2, 1] < -0.9


SEES_MIN_PX = 300  # visible container pixels at full resolution (1280x720)


def _share_seeing(config: SynthConfig, *, scale: float = 0.2) -> dict[str, float]:
    """Per fixed view, the share of the set's recordings in which the container's visible
    mask has >= SEES_MIN_PX px (full-resolution equivalent) in range of the depth sensor at
    the first and the last frame (ray casting the ground truth, no render)."""
    from fusion.synth import prepare_recording
    from recon.synthetic.render import container_visibility
    from recon.synthetic.sensor import SensorConfig

    sensor = SensorConfig()
    seen: dict[str, list[bool]] = {}
    for k in range(config.n):
        p = prepare_recording(config, k)
        for v in p.render_rig.posed_views():
            ok = True
            for f in (0, config.n_frames - 1):
                vis, z = container_visibility(p.scene, v, frame=f, scale=scale)
                in_range = vis & (z >= sensor.min_depth) & (z <= sensor.max_depth)
                ok &= bool(in_range.sum() >= SEES_MIN_PX * scale**2)
            seen.setdefault(v.name, []).append(ok)
    return {name: float(np.mean(s)) for name, s in seen.items()}


def test_every_fixed_view_sees_the_container_with_the_builtin_rig():
    share = _share_seeing(SynthConfig(n=24, seed=4242))
    assert set(share) == {"c1", "c2", "c3"}
    assert min(share.values()) >= 0.95, share


def test_every_fixed_view_sees_the_container_with_every_real_rig(real_calibrations):
    from fusion.synth import load_rig

    # The six real calibrations are two set-ups (three identical copies each): one check each.
    distinct: dict[bytes, str] = {}
    for name, folder in real_calibrations.items():
        rig = load_rig(folder)
        key = b"".join(np.round(rig[v].camera(k).projection_matrix, 6).tobytes()
                       for v in ("c1", "c2", "c3") for k in ("rgb", "ir1", "ir2"))
        distinct.setdefault(key, name)
    assert len(distinct) == 2
    for name in distinct.values():
        share = _share_seeing(SynthConfig(n=20, seed=4242, calib=real_calibrations[name]))
        assert set(share) == {"c1", "c2", "c3"} and min(share.values()) >= 0.95, (name, share)


@pytest.mark.parametrize("calib", [None, "ccm_id12_0000"])
def test_rendered_views_have_valid_depth_on_the_container(calib, real_calibrations, tmp_path):
    """A few real renders (the realistic sensor, 0.25 and 0.5 of full size): every fixed view's
    visible container mask holds valid depth (opaque containers: most of it; glass: its rim)."""
    from fusion.ccm import open_recording

    folder = None if calib is None else real_calibrations[calib]
    for scale, seed in ((0.25, 4242), (0.5, 4243)):
        out = tmp_path / f"s{scale}"
        synthesize_recordings(out, SynthConfig(n=2, seed=seed, n_frames=2, scale=scale, calib=folder,
                                               audio_duration=(3.0, 3.2)), progress=False, workers=1)
        import cv2

        for rid in ("000000", "000001"):
            rec = open_recording(out, rid)
            gt = json.loads((out / "_gt" / rid / "scene.json").read_text())
            glass = gt["container"].get("transparent", False)
            for view in ("c1", "c2", "c3"):
                for k in range(2):
                    mask = cv2.imread(str(out / "_gt" / rid / "masks" / f"{view}_rgb_visible_{k:04d}.png"), 0) > 0
                    valid = np.isfinite(rec.frame(view, "depth", k))
                    assert mask.sum() >= SEES_MIN_PX * scale**2, (rid, view, k)
                    share = valid[mask].mean()
                    assert share > (0.0 if glass else 0.5), (rid, view, k, share)


def test_ground_truth_records_the_calibration_world_and_errors(tiny_set, tmp_path):
    """Default calibration: a board frame 4-6 cm under the table, tilted 1-2.2 degrees; small
    per-view errors; poses in the written (board) world, upright on the table's normal."""
    from fusion.synth import CALIBRATION_ERROR

    out, _ = tiny_set
    for rid in ("000000", "000001"):
        gt = json.loads((out / "_gt" / rid / "scene.json").read_text())
        cal = gt["calibration"]
        plane = cal["table_plane"]
        n = np.array(plane["normal"])
        assert 1.0 - 1e-9 <= plane["tilt_deg"] <= 2.2 + 1e-9
        B = np.array(cal["board_from_table"])
        # The table top at the handover region lies 4-6 cm above the board's z = 0.
        p = B[:3, :3] @ [0.25, 0.25, 0.0] + B[:3, 3]
        assert 0.04 - 1e-9 <= p[2] <= 0.06 + 1e-9 and abs(n @ p + plane["d"]) < 1e-12
        poses = np.load(out / "_gt" / rid / "container_poses.npy")
        np.testing.assert_allclose(poses[:, :3, 2], np.broadcast_to(n, (len(poses), 3)), atol=1e-9)
        assert set(cal["views"]) == {"c1", "c2", "c3"}
        for v in cal["views"].values():
            assert 0 < v["rotation_error_deg"] <= CALIBRATION_ERROR["angle_deg"] + 1e-9
            assert np.max(np.abs(v["centre_error_m"])) <= CALIBRATION_ERROR["shift_m"] * 1.8
        assert set(gt["sensor"]["views"]) == {"c1", "c2", "c3", "c4"}
        assert gt["sensor"]["preset"] == "realistic"
    exact = tmp_path / "exact"
    synthesize_recordings(exact, SynthConfig(seed=3, sensor="ideal", calibration="exact", **{**TINY, "n": 1}),
                          progress=False)
    gt = json.loads((exact / "_gt" / "000000" / "scene.json").read_text())
    assert gt["sensor"]["preset"] == "ideal" and np.allclose(gt["calibration"]["board_from_table"], np.eye(4))
    assert all(v["rotation_error_deg"] < 1e-5 and not any(v["centre_error_m"]) for v in gt["calibration"]["views"].values())
    assert gt["sensor"]["views"]["c1"]["depth_to_rgb_offset_px"] == [0.0, 0.0]
