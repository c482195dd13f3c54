"""The committed demo sample is what the generator writes for its recorded configuration."""

import json

import numpy as np

from fusion.ccm import list_recordings
from fusion.synth import SynthConfig, synthesize_recordings

from ..conftest import REPO

SAMPLE = REPO / "assets" / "sample"


def test_committed_sample_regenerates_identically(shared_data, tmp_path):
    manifest = json.loads((SAMPLE / "_gt" / "manifest.json").read_text())
    cfg = manifest["config"]
    assert cfg["calib"] == "../shared/data/ccm_id12_0000/calib"
    cfg["calib"] = REPO / cfg["calib"]
    cfg["audio_duration"] = tuple(cfg["audio_duration"])
    out = tmp_path / "sample"
    # The committed sample was written by one process (manifest "workers": 1); two worker
    # processes must write the same files.
    assert manifest["workers"] == 1
    synthesize_recordings(out, SynthConfig(**cfg), progress=False, workers=2)
    assert (out / "annotation.csv").read_text() == (SAMPLE / "annotation.csv").read_text()
    committed, fresh = list_recordings(SAMPLE), list_recordings(out)
    assert not committed.errors and len(committed) == 3
    for a, b in zip(committed.recordings, fresh.recordings):
        assert a.id == b.id and a.views == b.views
        np.testing.assert_array_equal(a.audio().samples, b.audio().samples)
        for view in a.views:
            assert a.frame_count(view, "depth") == b.frame_count(view, "depth") == cfg["n_frames"]
            for k in range(cfg["n_frames"]):
                np.testing.assert_array_equal(np.isnan(a.frame(view, "depth", k)), np.isnan(b.frame(view, "depth", k)))
                np.testing.assert_array_equal(np.nan_to_num(a.frame(view, "depth", k)), np.nan_to_num(b.frame(view, "depth", k)))
                np.testing.assert_array_equal(a.frame(view, "rgb", k), b.frame(view, "rgb", k))
            for imager in ("rgb", "ir1", "ir2"):
                np.testing.assert_allclose(a.rig[view].intrinsics[imager].K, b.rig[view].intrinsics[imager].K)
        for f in (out / "_gt" / b.id / "masks").iterdir():
            assert f.read_bytes() == (SAMPLE / "_gt" / a.id / "masks" / f.name).read_bytes(), f.name
