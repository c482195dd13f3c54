"""The CORSMAL scores against hand-computed cases and an independent re-implementation of the
official evaluation script (CORSMALChallengeEvalToolkit/evaluate.py: position-aligned pandas
frames, in-place level mapping, the mass recomputed from the annotated density)."""

import csv
import json
import math

import numpy as np
import pytest

from fusion.ccm import read_annotations
from fusion.cli import main
from fusion.scores import (
    SUBMISSION_COLUMNS,
    SubmissionError,
    filling_mass_offset,
    joint_type_level,
    read_submission,
    score_submission,
    score_type1,
    score_type2,
    score_type3,
    weighted_f1,
    write_submission,
)


def test_type1_capacity_score_by_hand():
    # exp(-|110-100|/100), exp(-|50-100|/100), -1 -> 0, gt = est = 0 -> 1, gt = 0 != est -> 0
    got = score_type1([100, 100, 100, 0, 0], [110, 50, -1, 0, 3])
    assert got == pytest.approx((math.exp(-0.1) + math.exp(-0.5) + 0 + 1 + 0) / 5)
    assert score_type1([100, 200], [-1, -1]) == 0.0


def test_type2_dimension_score_by_hand():
    # 1 - 10/100, error 150 >= 100 -> 0, -1 -> 0, gt = est = 0 -> 1, gt = 0 != est -> 0
    got = score_type2([100, 100, 100, 0, 0], [110, 250, -1, 0, 5])
    assert got == pytest.approx((0.9 + 0 + 0 + 1 + 0) / 5)
    assert score_type2([100], [200]) == 0.0  # |err| = gt exactly: 0


def test_type3_filling_mass_score_by_hand():
    # gt = est = 0 -> exp(0); gt = 0, est = 2 g -> exp(-2); |90-100|/100; -1 -> 0
    got = score_type3([0, 0, 100, 100], [0, 2, 90, -1])
    assert got == pytest.approx((1 + math.exp(-2) + math.exp(-0.1) + 0) / 4)


def test_weighted_f1_by_hand():
    # classes 0 (support 2) and 1 (support 1); est [0, 1, 1]:
    # class 0: P = 1, R = 1/2, F1 = 2/3; class 1: P = 1/2, R = 1, F1 = 2/3 -> weighted 2/3
    assert weighted_f1([0, 0, 1], [0, 1, 1]) == pytest.approx(2 / 3)
    assert weighted_f1([0, 1], [-1, -1]) == 0.0
    # a -1 among estimates is a wrong label: class 0 P = 1, R = 1/2 -> F1 2/3 (support 2);
    # class 1 P = R = 1 (support 1) -> (2 * 2/3 + 1) / 3
    assert weighted_f1([0, 0, 1], [0, -1, 1]) == pytest.approx((2 * 2 / 3 + 1) / 3)


def test_joint_classes_follow_the_official_numbering():
    t = [0, 1, 1, 2, 2, 3, 3, 0, 3, -1]
    lv = [0, 1, 2, 1, 2, 1, 2, 1, 0, 1]
    assert joint_type_level(t, lv).tolist() == [0, 1, 2, 3, 4, 5, 6, -1, -1, -1]


def test_offset_reproduces_the_official_train_constant(shared_data):
    """The official script adds 0.047505 to s8 on the train set; computed from the annotation."""
    rows = list(read_annotations(shared_data / "ccm_annotations/ccm_train_annotation.csv").values())
    off = filling_mass_offset([r["container capacity"] for r in rows], [r["filling level"] for r in rows],
                              [r["filling density"] for r in rows], [r["filling mass"] for r in rows])
    assert off == pytest.approx(0.047505, abs=5e-7)


def _annotation(n=6):
    rows = {}
    kinds = [(0, 0), (1, 1), (2, 2), (3, 1), (3, 2), (2, 1)]
    dens = {0: 0.0, 1: 0.34, 2: 0.82, 3: 1.0}
    for i in range(n):
        t, lv = kinds[i % len(kinds)]
        cap = 200.0 + 100 * i
        rows[str(i)] = {"id": i, "container capacity": cap, "container mass": 10.0 + i, "width at the top": 80.0,
                        "width at the bottom": 60.0, "height": 100.0 + i, "filling type": t, "filling level": lv,
                        "filling density": dens[t], "filling mass": (0, 0.5, 0.9)[lv] * cap * dens[t]}
    return rows


def test_score_submission_with_a_missing_row_an_extra_row_and_not_estimated_cells():
    ann = _annotation(4)
    row = lambda i, **kw: {"Configuration ID": i, **{c: -1 for c in SUBMISSION_COLUMNS[1:]}, **kw}  # noqa: E731
    sub = {
        "0": row(0, **{"Container capacity": 200.0, "Filling type": 0, "Filling level": 0, "Filling mass": 0.0,
                       "Width at the top": 88.0}),
        "1": row(1, **{"Container capacity": 330.0, "Filling type": 1, "Filling level": 1, "Filling mass": 60.0}),
        # "2" missing
        "3": row(3, **{"Container capacity": -1, "Filling type": 3, "Filling level": 2, "Height": 0.0}),
        "9": row(9, **{"Container capacity": 5.0}),
    }
    rep = score_submission(sub, ann)
    assert rep.missing == ["2"] and rep.extra == ["9"] and rep.n == 4
    s = rep.scores
    # capacity: exact, |330-300|/300, missing, -1
    assert s["s3"] == pytest.approx((1 + math.exp(-0.1) + 0 + 0) / 4)
    # widths at the top: 1 - 8/80 on row 0 only
    assert s["s4"] == pytest.approx(0.9 / 4)
    assert s["s5"] == 0.0  # -1 everywhere
    assert s["s6"] == pytest.approx(0.0)  # height 0 vs 103: error = gt -> 0
    # type: gt [0, 1, 2, 3], est [0, 1, -1, 3] -> classes 0, 1, 3 perfect (F1 1), class 2 F1 0
    assert s["s2"] == pytest.approx(3 / 4)
    # level: gt [0, 1, 2, 1], est [0, 1, -1, 2]
    assert s["s1"] == pytest.approx(weighted_f1([0, 1, 2, 1], [0, 1, -1, 2]))
    # s8: recomputed masses with annotated densities: row 0: 0 (gt 0) -> 1; row 1: 0.5*330*0.34 = 56.1
    # vs 51; row 2 missing; row 3 capacity -1 -> 0; offset 0 (synthetic annotation exact); all 3 tasks
    assert s["s8"] == pytest.approx((1 + math.exp(-abs(56.1 - 51.0) / 51.0)) / 4)
    # the submission's own column: 0 vs 0 -> 1, 60 vs 51
    assert s["filling_mass_submitted"] == pytest.approx((1 + math.exp(-9 / 51)) / 4)
    assert s["s12"] == pytest.approx(s["s3"] / 2 + (s["s4"] + s["s5"] + s["s6"]) / 6)


def _official_scores(sub_path, ann_path):
    """An independent re-implementation of what evaluate.py computes, on pandas frames read the
    way it reads them (pd.read_csv, rows aligned by position), following its steps in order."""
    import pandas as pd
    est = pd.read_csv(sub_path, sep=",")
    gt = pd.read_csv(ann_path, sep=",")
    assert len(est) == len(gt)

    def f1(g, e):
        from sklearn.metrics import f1_score

        if all(x == -1 for x in e):
            return 0
        return f1_score(g.astype(str), e.astype(str), average="weighted")

    def t1(g, e):
        if all(x == -1 for x in e):
            return 0
        return np.sum(np.exp(-(np.abs(g - e) / g)) * (e > -1)) / len(g)

    def t2(g, e):
        if all(x == -1 for x in e):
            return 0
        err = np.abs(e - g)
        ec = np.where(err < g, 1 - err / g, 0.0)
        ec[(e == 0) & (g == 0)] = 1
        return np.sum(ec * (e > -1)) / len(g)

    def t3(g, e):
        if all(x == -1 for x in e):
            return 0
        ec = np.array(e, float)
        nz = g != 0
        ec[nz] = np.abs(e[nz] - g[nz]) / g[nz]
        ec[(g == 0) & (e == 0)] = 0
        return np.sum(np.exp(-ec) * (e > -1)) / len(g)

    lvl = est["Filling level"].values.astype(float)
    pct = np.where(lvl == 1, 50, np.where(lvl == 2, 90, lvl))
    mass = pct / 100.0 * est["Container capacity"].values * gt["filling density"].values
    mass[est["Filling level"].values == -1] = -1
    mass[est["Container capacity"].values == -1] = -1

    def joint(t, lv):
        out = np.full(len(t), -1)
        for code, (a, b) in enumerate([(0, 0), (1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2)]):
            out[(t == a) & (lv == b)] = code
        return out

    gt_pct = gt["filling level"].values
    offset = 1 - t3(gt["filling mass"].values,
                    np.where(gt_pct == 1, 0.5, np.where(gt_pct == 2, 0.9, 0.0)) * gt["container capacity"].values
                    * gt["filling density"].values)
    s = {
        "s1": f1(gt["filling level"].values, est["Filling level"].values),
        "s2": f1(gt["filling type"].values, est["Filling type"].values),
        "s3": t1(gt["container capacity"].values, est["Container capacity"].values),
        "s4": t2(gt["width at the top"].values, est["Width at the top"].values),
        "s5": t2(gt["width at the bottom"].values, est["Width at the bottom"].values),
        "s6": t2(gt["height"].values, est["Height"].values),
        "s7": t1(gt["container mass"].values, est["Container mass"].values),
        "s8": t3(gt["filling mass"].values, mass) + offset,
        "s11": f1(joint(gt["filling type"].values, gt["filling level"].values),
                  joint(est["Filling type"].values, est["Filling level"].values)),
    }
    s["s12"] = s["s3"] / 2 + (s["s4"] + s["s5"] + s["s6"]) / 6
    return s, est


def _random_submission(ann, rng):
    rows = []
    for i, a in ann.items():
        pt = rng.dirichlet(np.ones(4))
        pl = rng.dirichlet(np.ones(3))
        rows.append({
            "Configuration ID": int(i),
            "Container capacity": a["container capacity"] * rng.uniform(0.5, 1.5) if rng.random() > 0.2 else -1,
            "Container mass": a["container mass"] * rng.uniform(0.5, 1.5),
            "Filling mass": rng.uniform(0, 500),
            **dict(zip(("None", "Pasta", "Rice", "Water"), pt)), "Filling type": int(np.argmax(pt)),
            **dict(zip(("Empty", "Half-full", "Full"), pl)), "Filling level": int(np.argmax(pl)),
            "Width at the top": a["width at the top"] * rng.uniform(0.3, 2.2),
            "Width at the bottom": a["width at the bottom"] * rng.uniform(0.3, 2.2) if rng.random() > 0.3 else -1,
            "Height": a["height"] * rng.uniform(0.5, 1.5), "Execution time": rng.uniform(10, 5000),
        })
    rows[0]["Filling level"] = 2  # the script maps levels to 50 / 90 only when a 2 is present
    return rows


def test_scores_agree_with_an_independent_official_computation(shared_data, tmp_path):
    ann_path = shared_data / "ccm_annotations/ccm_train_annotation.csv"
    ann = read_annotations(ann_path)
    rng = np.random.default_rng(4)
    sub_path = write_submission(tmp_path / "sub.csv", _random_submission(ann, rng)[::-1])  # written sorted
    official, est = _official_scores(sub_path, ann_path)
    ours = score_submission(read_submission(sub_path), ann).scores
    for k, v in official.items():
        assert ours[k] == pytest.approx(v, abs=1e-4), k  # the CSV holds 3-4 decimals


def test_written_submission_passes_the_official_reading(tmp_path):
    """What evaluate.py needs of the file: the 20 columns by name, in the official order, numeric
    everywhere, rows in annotation order, codes and ranges as its README states."""
    import pandas as pd
    ann = _annotation(6)
    rows = _random_submission(ann, np.random.default_rng(1))
    rows[2]["Filling type"], rows[2]["Filling level"] = -1, -1
    path = write_submission(tmp_path / "s.csv", reversed(rows))
    df = pd.read_csv(path, sep=",")
    assert tuple(df.columns) == SUBMISSION_COLUMNS
    assert all(pd.api.types.is_numeric_dtype(df[c]) for c in df.columns)
    assert df["Configuration ID"].tolist() == list(range(6))
    assert df["Filling type"].dtype.kind == "i" and df["Filling level"].dtype.kind == "i"
    assert set(df["Filling type"]) <= {-1, 0, 1, 2, 3} and set(df["Filling level"]) <= {-1, 0, 1, 2}
    for c in ("None", "Pasta", "Rice", "Water", "Empty", "Half-full", "Full", "Object safety"):
        assert ((df[c] == -1) | df[c].between(0, 1)).all(), c
    for c in ("Container capacity", "Container mass", "Filling mass", "Width at the top", "Height", "Execution time"):
        assert ((df[c] == -1) | (df[c] >= 0)).all(), c
    assert (df[["Object safety", "Distance", "Angle difference"]] == -1).all().all()
    # and our own reader reads back what was written
    back = read_submission(path)
    assert back["2"]["Filling type"] == -1
    assert back["0"]["Container capacity"] == pytest.approx(rows[0]["Container capacity"], abs=1e-3) or \
        rows[0]["Container capacity"] == -1


@pytest.mark.parametrize("mutate, message", [
    (lambda t: t.replace("Filling level,", "Level,"), "missing column"),
    (lambda t: t.replace("\n0,", "\nzero,", 1), "not a number"),
    (lambda t: t.replace("\n1,", "\n0,", 1), "appears twice"),
])
def test_bad_submissions_are_refused_naming_the_file(tmp_path, mutate, message):
    path = write_submission(tmp_path / "s.csv", _random_submission(_annotation(3), np.random.default_rng(0)))
    path.write_text(mutate(path.read_text()))
    with pytest.raises(SubmissionError, match=message) as e:
        read_submission(path)
    assert str(path) in str(e.value)


def test_out_of_range_cells_are_refused(tmp_path):
    path = tmp_path / "s.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUBMISSION_COLUMNS)
        w.writerow([0, 100, -1, -1, 1.5, 0, 0, 0, 0, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, 3])
    with pytest.raises(SubmissionError, match="probability 1.5"):
        read_submission(path)
    path.write_text(path.read_text().replace(",1.5,", ",0.5,").replace("0,100,", "0,-5,"))
    with pytest.raises(SubmissionError, match="must be -1 or >= 0"):
        read_submission(path)


def test_score_command_prints_a_table_and_writes_json(tmp_path, capsys):
    ann = _annotation(6)
    ann_path = tmp_path / "annotation.csv"
    from fusion.ccm import write_annotations

    write_annotations(ann_path, ann.values())
    sub = write_submission(tmp_path / "sub.csv", _random_submission(ann, np.random.default_rng(2)))
    assert main(["score", str(sub), "--annotation", str(ann_path), "--out", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "filling type (weighted F1)" in out and "s8" in out
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["n"] == 6 and set(doc["scores"]) >= {"s1", "s2", "s3", "s8", "s11", "s12", "overall"}
    assert main(["score", str(tmp_path / "nope.csv"), "--annotation", str(ann_path)]) == 2
    assert "nope.csv" in capsys.readouterr().err
