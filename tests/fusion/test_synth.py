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
