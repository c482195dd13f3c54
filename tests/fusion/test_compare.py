"""``fillmass fit`` and ``fillmass compare``: the predictions CSV, -1 and reasons for estimators
that fail, scores against a hand computation, the plots, bad recordings skipped and reported,
bad input named, and the demo's comparison from the pipeline's own results."""

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.compare import (RecordingFit, compare_estimates, container_kinds, fit_columns, fit_rows,
                            write_results_comparison)

ESTIMATORS = ("lode", "box_silhouettes")


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    """Three quarter-resolution recordings of one frame (``fillmass synth --scale 0.25 --n 3 --n-frames 1``)."""
    from fusion.synth import SynthConfig, synthesize_recordings

    root = tmp_path_factory.mktemp("compare") / "set"
    synthesize_recordings(root, SynthConfig(n=3, seed=808, scale=0.25, n_frames=1, audio_duration=(2.0, 2.5)),
                          progress=False, workers=1)
    return root


@pytest.fixture(scope="session")
def masks_without_1(tiny, tmp_path_factory) -> Path:
    """The ground-truth masks of recordings 0 and 2 only: recording 1 has none."""
    d = tmp_path_factory.mktemp("masks")
    for rid in ("000000", "000002"):
        shutil.copytree(tiny / "_gt" / rid / "masks", d / rid / "masks")
    return d


@pytest.fixture(scope="session")
def fitted(tiny, masks_without_1, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fit") / "predictions.csv"
    assert main(["fit", str(tiny), "--out", str(out), "--estimators", *ESTIMATORS, "--masks", "given",
                 "--masks-dir", str(masks_without_1), "--no-progress"]) == 0
    return out


def _read(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        return list(r.fieldnames), list(r)


def test_fit_writes_one_row_per_recording_with_every_estimator(fitted):
    header, rows = _read(fitted)
    assert header == fit_columns(ESTIMATORS)
    assert header[:5] == ["Configuration ID", "Container capacity", "Width at the top", "Width at the bottom", "Height"]
    assert [r["Configuration ID"] for r in rows] == ["0", "1", "2"]
    for r in (rows[0], rows[2]):  # masks given: something estimates
        ok = [n for n in ESTIMATORS if r[f"{n} status"] == "ok"]
        assert ok, r
        assert r["Capacity estimator"] == ok[0]
        assert float(r["Container capacity"]) == pytest.approx(float(r[f"{ok[0]} capacity"]))
        assert 5 < float(r["Container capacity"]) < 20000 and float(r["Height"]) > 10
    # recording 1 has no mask: every estimator -1, with the reason, and nothing in the CORSMAL columns
    r = rows[1]
    for n in ESTIMATORS:
        assert r[f"{n} capacity"] == "-1" and r[f"{n} status"] == "failed"
        assert "no frame with a container mask" in r[f"{n} reason"] and "no given mask" in r[f"{n} reason"]
    assert [r[c] for c in header[1:5]] == ["-1"] * 4 and r["Capacity estimator"] == ""
    assert not list(fitted.parent.glob(".*.tmp"))


def test_fit_rows_give_minus_one_for_a_failing_estimator():
    ok = {"capacity": 3e-4, "width_top": 0.08, "width_bottom": -1.0, "height": 0.1, "status": "ok", "reason": "",
          "seconds": 0.1}
    bad = {"capacity": -1.0, "width_top": -1.0, "width_bottom": -1.0, "height": -1.0, "status": "failed",
           "reason": "no circle fits", "seconds": 0.1}
    rows = fit_rows([RecordingFit("000004", {"a": bad, "b": ok}), RecordingFit("000005", error="broken (x.pickle)")],
                    ("a", "b"))
    r = rows[0]
    assert r["Configuration ID"] == 4 and r["a capacity"] == -1 and r["a reason"] == "no circle fits"
    assert r["b capacity"] == pytest.approx(300.0) and r["Capacity estimator"] == "b"
    assert r["Container capacity"] == pytest.approx(300.0) and r["Width at the top"] == pytest.approx(80.0)
    assert r["Width at the bottom"] == -1 and r["Height"] == pytest.approx(100.0)
    s = rows[1]
    assert s["Container capacity"] == -1 and s["a status"] == s["b status"] == "skipped"
    assert s["b reason"] == "broken (x.pickle)" and s["b capacity"] == -1


def test_scores_match_a_hand_computation(tmp_path):
    ann = {"0": {"container id": 1, "container capacity": 200.0, "depth": -1},
           "1": {"container id": 7, "container capacity": 1000.0, "depth": 69.0},
           "2": {"container id": 123, "container capacity": 500.0, "depth": -1},
           "3": {"container id": 4, "container capacity": -1, "depth": -1}}  # unknown capacity: left out
    ml = 1e-6
    est = {"000000": {"a": {"capacity": 250 * ml, "status": "ok", "seconds": 0.5},
                      "b": {"capacity": -1.0, "status": "failed", "seconds": 0.1}},
           "000001": {"a": {"capacity": 900 * ml, "status": "ok", "seconds": 1.5},
                      "b": {"capacity": 1000 * ml, "status": "ok", "seconds": 0.3}}}
    # recording 2 was skipped: a failure of both
    (tmp_path / "000002").mkdir()
    (tmp_path / "000002" / "scene.json").write_text(json.dumps({"container": {"kind": "stemmed"}}))
    kinds = container_kinds(ann, gt_dir=tmp_path)
    assert kinds == {"0": "cup", "1": "box", "2": "stemmed", "3": "glass"}
    assert container_kinds({"9": {"container id": 200, "depth": 40.0}, "8": {"container id": 201}}) == \
        {"9": "box", "8": "unknown"}
    comp = compare_estimates(est, ann, kinds)
    assert comp.estimators == ("a", "b") and comp.groups == ("all", "box", "cup", "stemmed")
    a, b = comp.scores[("a", "all")], comp.scores[("b", "all")]
    assert a.n == b.n == 3
    assert a.score == pytest.approx((math.exp(-0.25) + math.exp(-0.1) + 0) / 3)
    assert b.score == pytest.approx((0 + 1 + 0) / 3)
    assert a.median_abs_rel_error == pytest.approx(0.175) and a.median_rel_error == pytest.approx(0.075)
    assert (a.failures, b.failures) == (1, 2)
    assert a.seconds == pytest.approx(1.0) and b.seconds == pytest.approx(0.2)
    assert comp.scores[("a", "cup")].score == pytest.approx(math.exp(-0.25))
    assert comp.scores[("b", "box")].score == pytest.approx(1.0)
    assert comp.scores[("a", "stemmed")].score == 0 and comp.scores[("a", "stemmed")].failures == 1
    assert any("without an annotated capacity" in n for n in comp.notes)
    assert any("not estimated" in n for n in comp.notes)


@pytest.fixture(scope="session")
def compared(tiny, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("cmp")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        # the generator's masks: this checks the comparison, not the depth segmenter
        assert main(["compare", str(tiny), "--out", str(out), "--estimators", "lode", "frustum_silhouettes",
                     "box_silhouettes", "--masks", "given", "--masks-dir", str(tiny / "_gt"), "--no-progress"]) == 0
    return out, buf.getvalue()


def test_compare_scores_every_estimator_as_computed_by_hand(compared, tiny):
    out, text = compared
    _, est = _read(out / "estimates.csv")
    _, ann = _read(tiny / "annotation.csv")
    gt = {str(int(r["id"])): float(r["container capacity"]) for r in ann}
    _, table = _read(out / "comparison.csv")
    names = ("lode", "frustum_silhouettes", "box_silhouettes")
    assert {r["estimator"] for r in table} == set(names)
    for name in names:
        scores = []
        for r in est:
            e, g = float(r[f"{name} capacity"]), gt[r["Configuration ID"]]
            scores.append(0.0 if e == -1 else math.exp(-abs(e - g) / g))
        row = next(r for r in table if r["estimator"] == name and r["group"] == "all")
        assert int(row["n"]) == 3
        assert float(row["score"]) == pytest.approx(np.mean(scores), abs=1e-5)
        assert int(row["failures"]) == sum(r[f"{name} status"] != "ok" for r in est)
        assert float(row["score"]) > 0.2  # perfect masks: most estimates are near the truth
        assert name in text
    kinds = {r["group"] for r in table} - {"all"}
    scenes = {json.loads((p / "scene.json").read_text())["container"]["kind"] for p in (tiny / "_gt").iterdir() if p.is_dir()}
    assert kinds == scenes
    md = (out / "comparison.md").read_text()
    assert "| estimator | score (n=3)" in md and "Per kind:" in md and "masks `given`" in md


def test_compare_plots_are_valid_images(compared):
    from PIL import Image

    out, _ = compared
    for name in ("comparison_scores.png", "comparison_estimates.png"):
        with Image.open(out / name) as im:
            im.verify()
        with Image.open(out / name) as im:
            assert im.format == "PNG" and im.width >= 400 and im.height >= 300
            px = np.asarray(im.convert("L"), float)
        assert px.std() > 10 and (px < 128).mean() > 0.002  # drawn, not blank


def test_bad_recording_is_skipped_and_reported(tiny, masks_without_1, fitted, tmp_path, capsys):
    root = tmp_path / "set"
    shutil.copytree(tiny, root, ignore=shutil.ignore_patterns("_gt", "annotation.csv"))
    broken = root / "view2" / "calib" / "000001.pickle"
    broken.write_bytes(b"not a pickle")
    out = tmp_path / "cmp"
    assert main(["compare", str(root), "--out", str(out), "--estimators", *ESTIMATORS, "--masks", "given",
                 "--masks-dir", str(masks_without_1), "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "skipped: recording 000001" in cap.err and str(broken) in cap.err
    assert "no scores: they need an annotation" in cap.out
    assert not (out / "comparison.md").exists()
    _, rows = _read(out / "estimates.csv")
    _, clean = _read(fitted)
    assert [r["Configuration ID"] for r in rows] == ["0", "1", "2"]
    assert rows[1]["Container capacity"] == "-1"
    for n in ESTIMATORS:
        assert rows[1][f"{n} status"] == "skipped" and str(broken) in rows[1][f"{n} reason"]
    # the others are what a run without the broken recording gives: nothing of it leaks
    for i in (0, 2):
        assert {k: v for k, v in rows[i].items()} == clean[i]


@pytest.mark.parametrize("args, message", [
    (["fit", "{missing}", "--out", "{tmp}/p.csv"], "root folder not found"),
    (["fit", "{root}", "--out", "{tmp}/p.csv", "--estimators", "nope"], "unknown estimator(s) ['nope']"),
    (["fit", "{root}", "--out", "{tmp}/p.csv", "--masks", "given"], "--masks given needs --masks-dir"),
    (["fit", "{root}", "--out", "{tmp}/p.csv", "--masks", "given", "--masks-dir", "{missing}"], "masks folder not found"),
    (["fit", "{root}", "--out", "{tmp}/p.csv", "--id", "99"], "no such recording"),
    (["compare", "{root}", "--out", "{tmp}/c", "--annotation", "{tmp}/bad.csv"], "annotation CSV has no 'id' column"),
])
def test_bad_input_is_named(args, message, tiny, tmp_path, capsys):
    (tmp_path / "bad.csv").write_text("container id,capacity\n1,2\n")
    subs = {"missing": str(tmp_path / "missing"), "tmp": str(tmp_path), "root": str(tiny)}
    assert main([a.format(**subs) for a in args]) == 2
    err = capsys.readouterr().err
    assert message in err
    if "{missing}" in args:
        assert str(tmp_path / "missing") in err
    if "bad.csv" in " ".join(args):
        assert str(tmp_path / "bad.csv") in err
    assert not (tmp_path / "p.csv").exists()


def test_demo_comparison_reuses_the_pipeline_results(tmp_path):
    from fusion.pipeline import RecordingResult

    def cap(ml, status="ok"):
        return {"capacity": ml * 1e-6 if status == "ok" else -1.0, "width_top": 0.07, "width_bottom": 0.05,
                "height": 0.1, "uncertainty": float("nan"), "status": status, "reason": "" if status == "ok" else "x",
                "seconds": 0.2, "estimator": "?"}

    results = {
        "000000": RecordingResult("000000", {}, capacity={"auto": cap(220), "lode": cap(0, "failed")}),
        "000001": RecordingResult("000001", {}, tasks={"capacity": {"status": "failed", "reason": "no frame with a mask"}}),
        "000002": RecordingResult("000002", {}, error="recording 000002: unreadable (a.mp4)"),
    }
    ann = {"0": {"container id": 3, "container capacity": 200.0}, "1": {"container id": 7, "container capacity": 3000.0},
           "2": {"container id": 5, "container capacity": 300.0}}
    comp, paths = write_results_comparison(tmp_path, results, ann, estimators=("auto", "lode"))
    assert comp.scores[("auto", "all")].score == pytest.approx(math.exp(-0.1) / 3)
    assert comp.scores[("lode", "all")].failures == 3
    assert set(paths) == {"estimates_csv", "markdown", "csv", "scores_png", "estimates_png"}
    _, rows = _read(paths["estimates_csv"])
    assert rows[0]["auto capacity"] == "220.000" and rows[0]["lode capacity"] == "-1"
    assert rows[1]["auto reason"] == "no frame with a mask" and rows[2]["auto status"] == "skipped"
    comp, paths = write_results_comparison(tmp_path / "no_truth", results, None, estimators=("auto",))
    assert comp is None and set(paths) == {"estimates_csv"}
