"""``fillmass export``: fits from the pipeline's results, files written, failures that write nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import ASSETS, main
from fusion.export_command import NoFitError, fit_from_result, read_result
from fusion.pipeline import RecordingResult, ResultCache
from recon.meshes import frustum_volume
from recon.primitives import Box, Frustum
from recon.simexport import primitive_to_dict

SAMPLE = ASSETS / "sample"
RID = "000002"
WALL, BOTTOM = 0.002, 0.006


def _pose() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [0.05, -0.1, 0.02]  # on a table 2 cm above the world's z = 0
    return pose


def _result(capacity: dict, *, audio: dict | None = None) -> RecordingResult:
    return RecordingResult(id=RID, row={"Configuration ID": 2}, tasks={"capacity": {"status": "ok", "reason": ""}},
                           capacity=capacity, audio=audio or {})


def _ok(primitive, **extra) -> dict:
    return {"estimator": "frustum_silhouettes", "status": "ok", "reason": "",
            "capacity": primitive.capacity(wall=WALL, bottom=BOTTOM),
            "primitive": primitive_to_dict(primitive), "wall": WALL, "bottom": BOTTOM, **extra}


@pytest.fixture
def results(tmp_path) -> Path:
    """A pipeline cache folder (written by the pipeline's own cache class) with a frustum fit and
    the sound's half-full water."""
    d = tmp_path / "results"
    prim = Frustum(0.028, 0.04, 0.11, pose=_pose())
    ResultCache(d).put("key", _result({"frustum_silhouettes": _ok(prim)},
                                      audio={"filling_type": 3, "filling_level": 1}))
    return d


def test_export_mjcf_from_the_pipelines_results(results, tmp_path, capsys):
    import mujoco

    out = tmp_path / "out"
    assert main(["export", str(SAMPLE), "--id", "2", "--results", str(results), "--format", "mjcf",
                 "--out", str(out), "--material-density", "1200"]) == 0
    summary = json.loads((out / "export.json").read_text())
    r0, r1, h = 0.028 - WALL, 0.04 - WALL, 0.11
    # The cavity from the floor at BOTTOM: radius interpolated there.
    rb = r0 + (r1 - r0) * BOTTOM / h
    capacity = float(frustum_volume(rb, r1, h - BOTTOM))
    assert summary["capacity_m3"] == pytest.approx(capacity, rel=0.01)
    assert summary["fill_fraction"] == 0.5
    assert summary["filling"]["mass"] == pytest.approx(1000.0 * 0.5 * capacity, rel=0.01)
    outer = float(frustum_volume(0.028, 0.04, h))
    assert summary["container"]["mass"] == pytest.approx(1200.0 * (outer - capacity), rel=0.01)
    assert np.allclose(summary["pose"], _pose())
    assert summary["source"]["estimator"] == "frustum_silhouettes"
    model = mujoco.MjModel.from_xml_path(str(out / "container.xml"))
    assert model.body_subtreemass[1] == pytest.approx(summary["total"]["mass"], rel=1e-6)
    assert "mass" in capsys.readouterr().out


def test_export_mesh_from_a_bare_result_with_overrides(tmp_path):
    import trimesh

    d = tmp_path / "results"
    d.mkdir()
    box = Box(0.09, 0.05, 0.15, pose=_pose())
    (d / f"{RID}.json").write_text(json.dumps(_result({"box_points": _ok(box, estimator="box_points")}).to_json()))
    out = tmp_path / "out"
    assert main(["export", str(SAMPLE), "--id", RID, "--results", str(d), "--format", "stl", "--out", str(out),
                 "--level", "0.9", "--filling", "rice", "--frame", "world"]) == 0
    summary = json.loads((out / "export.json").read_text())
    inner = (0.09 - 2 * WALL) * (0.05 - 2 * WALL) * (0.15 - BOTTOM)
    assert summary["filling"]["mass"] == pytest.approx(820.0 * 0.9 * inner, rel=1e-6)
    filling = trimesh.load(out / "filling.stl")
    assert filling.bounds[0, 2] == pytest.approx(0.02 + BOTTOM, abs=1e-6)  # world frame: the pose's lift


@pytest.mark.parametrize(
    "entry, reason",
    [
        ({"m": {"status": "failed", "reason": "silhouettes disagree"}}, "silhouettes disagree"),
        ({"m": {"status": "ok", "reason": "", "capacity": 1e-4}}, "no fitted primitive"),
        ({}, "no capacity estimate"),
    ],
)
def test_a_recording_without_a_fit_fails_with_the_reason_and_writes_nothing(tmp_path, capsys, entry, reason):
    d = tmp_path / "results"
    res = _result(entry)
    if not entry:
        res.tasks["capacity"] = {"status": "failed", "reason": "no capacity estimator available"}
    ResultCache(d).put("key", res)
    out = tmp_path / "out"
    assert main(["export", str(SAMPLE), "--id", RID, "--results", str(d), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert reason in err and "nothing written" in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_bad_results_folders_are_named(tmp_path):
    d = tmp_path / "results"
    with pytest.raises(NoFitError, match="not found"):
        read_result(d, RID)
    d.mkdir()
    with pytest.raises(NoFitError, match="no result for recording 000002"):
        read_result(d, RID)
    (d / f"{RID}.json").write_text("{not json")
    with pytest.raises(NoFitError, match="unreadable"):
        read_result(d, RID)
    (d / f"{RID}.json").write_text(json.dumps({"format": "fillmass-pipeline-cache", "version": 99, "result": {}}))
    with pytest.raises(NoFitError, match="version 99"):
        read_result(d, RID)
    (d / f"{RID}.json").write_text(json.dumps({"id": "000007", "capacity": {}}))
    with pytest.raises(NoFitError, match="holds recording '000007'"):
        read_result(d, RID)
    with pytest.raises(NoFitError, match="no estimate by 'lode'"):
        fit_from_result({"capacity": {"m": {}}}, estimator="lode")


def test_an_unknown_recording_and_a_taken_folder_write_nothing(results, tmp_path, capsys):
    assert main(["export", str(SAMPLE), "--id", "77", "--results", str(results), "--out", str(tmp_path / "o")]) == 2
    assert "no such recording" in capsys.readouterr().err and not (tmp_path / "o").exists()
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("x")
    assert main(["export", str(SAMPLE), "--id", RID, "--results", str(results), "--format", "obj",
                 "--out", str(taken)]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert [p.name for p in taken.iterdir()] == ["keep.txt"]


def test_walls_follow_the_capacity_estimators_kind():
    from recon.capacity import DEFAULT_WALLS

    cup = _ok(Frustum(0.03, 0.04, 0.1))
    del cup["wall"], cup["bottom"]
    fit = fit_from_result(_result({"m": dict(cup, kind="glass")}).to_json(), wall=0.1, bottom=0.1)
    assert (fit.wall, fit.bottom, fit.lid) == (*DEFAULT_WALLS["glass"], False)
    box = _ok(Box(0.1, 0.05, 0.2))
    del box["wall"], box["bottom"]
    fit = fit_from_result(_result({"m": dict(box, kind="box")}).to_json())
    assert (fit.wall, fit.bottom, fit.lid) == (*DEFAULT_WALLS["box"], True)
    fit = fit_from_result(_result({"m": cup}).to_json(), wall=0.003, bottom=0.004)
    assert (fit.wall, fit.bottom) == (0.003, 0.004)
