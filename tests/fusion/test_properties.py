"""Property tests (hypothesis): the CORSMAL score functions against their definitions, and the
submission and annotation CSVs written then read back. Derandomized, no example database."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion.ccm import ANNOTATION_COLUMNS, RecordingError, read_annotations, write_annotations
from fusion.scores import (SUBMISSION_COLUMNS, SubmissionError, joint_type_level, read_submission, score_type1,
                           score_type2, score_type3, weighted_f1, write_submission)

PROPS = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

positive = st.floats(0.01, 5000)
estimate = st.one_of(st.just(-1.0), st.floats(0, 10000))


@st.composite
def pairs(draw, *, gt=positive, est=estimate, min_size=1):
    n = draw(st.integers(min_size, 12))
    return (np.array(draw(st.lists(gt, min_size=n, max_size=n))),
            np.array(draw(st.lists(est, min_size=n, max_size=n))))


@PROPS
@given(pairs())
def test_score_type1_is_its_definition(ge):
    g, e = ge
    expect = sum(0.0 if ei == -1 else math.exp(-abs(ei - gi) / gi) for gi, ei in zip(g, e)) / len(g)
    assert score_type1(g, e) == pytest.approx(expect, rel=1e-12, abs=1e-15)


@PROPS
@given(pairs())
def test_score_type2_is_its_definition(ge):
    g, e = ge
    expect = sum(0.0 if ei == -1 or abs(ei - gi) >= gi else 1 - abs(ei - gi) / gi for gi, ei in zip(g, e)) / len(g)
    assert score_type2(g, e) == pytest.approx(expect, rel=1e-12, abs=1e-15)


@PROPS
@given(pairs(gt=st.one_of(st.just(0.0), positive)))
def test_score_type3_is_its_definition(ge):
    g, e = ge

    def eps(gi, ei):
        if gi == 0:
            return 0.0 if ei == 0 else abs(ei)
        return abs(ei - gi) / gi

    expect = sum(0.0 if ei == -1 else math.exp(-eps(gi, ei)) for gi, ei in zip(g, e)) / len(g)
    assert score_type3(g, e) == pytest.approx(expect, rel=1e-12, abs=1e-15)


@PROPS
@given(pairs(gt=st.one_of(st.just(0.0), positive)))
def test_scores_are_fractions_and_perfect_estimates_score_one(ge):
    g, e = ge
    for fn in (score_type1, score_type2, score_type3):
        assert 0.0 <= fn(g, e) <= 1.0
    gp = np.where(g == 0, 1.0, g)
    assert score_type1(gp, gp) == pytest.approx(1.0)
    assert score_type2(gp, gp) == pytest.approx(1.0)
    assert score_type3(g, g) == pytest.approx(1.0)
    for fn in (score_type1, score_type2, score_type3):
        assert fn(gp, np.full_like(gp, -1.0)) == 0.0


@PROPS
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=1, max_size=20), st.randoms())
def test_weighted_f1(labels, rnd):
    gt = np.array([a for a, _ in labels])
    est = np.array([b for _, b in labels])
    f = weighted_f1(gt, est)
    assert 0.0 <= f <= 1.0
    assert weighted_f1(gt, gt) == pytest.approx(1.0)
    assert weighted_f1(gt, np.full_like(gt, -1)) == 0.0
    order = list(range(len(gt)))
    rnd.shuffle(order)
    assert weighted_f1(gt[order], est[order]) == pytest.approx(f)


@PROPS
@given(st.integers(-1, 4), st.integers(-1, 3))
def test_joint_labels(t, lv):
    j = int(joint_type_level([t], [lv])[0])
    valid = (t == 0 and lv == 0) or (t in (1, 2, 3) and lv in (1, 2))
    assert (j >= 0) == valid
    if valid:
        assert j == (0 if t == 0 else 2 * t - 2 + lv)


_DECIMALS = {"Container capacity": 3, "Container mass": 3, "Filling mass": 3, "Width at the top": 2,
             "Width at the bottom": 2, "Height": 2, "Distance": 2, "Angle difference": 2, "Execution time": 1}
_PROBA = ("None", "Pasta", "Rice", "Water", "Empty", "Half-full", "Full", "Object safety")


@st.composite
def submission_rows(draw):
    ids = draw(st.lists(st.integers(0, 10**6), min_size=1, max_size=6, unique=True))
    rows = []
    for i in ids:
        row = {"Configuration ID": i}
        for c in SUBMISSION_COLUMNS[1:]:
            if c == "Filling type":
                row[c] = draw(st.integers(-1, 3))
            elif c == "Filling level":
                row[c] = draw(st.integers(-1, 2))
            elif c in _PROBA:
                row[c] = draw(st.one_of(st.just(-1), st.floats(0, 1)))
            else:
                row[c] = draw(st.one_of(st.just(-1), st.floats(0, 1e6), st.just(float("nan"))))
        rows.append(row)
    return rows


@PROPS
@given(submission_rows())
def test_submission_round_trip(tmp_path_factory, rows):
    p = tmp_path_factory.mktemp("sub") / "s.csv"
    write_submission(p, rows)
    back = read_submission(p)
    assert list(back) == [str(i) for i in sorted(r["Configuration ID"] for r in rows)]
    for r in rows:
        b = back[str(r["Configuration ID"])]
        for c in SUBMISSION_COLUMNS[1:]:
            v = r[c]
            if isinstance(v, float) and math.isnan(v):
                assert b[c] == -1  # not finite: written as "not estimated"
            elif v == -1 or c in ("Filling type", "Filling level"):
                assert b[c] == v
            else:
                assert b[c] == pytest.approx(v, abs=0.5 * 10 ** -(4 if c in _PROBA else _DECIMALS[c]) + 1e-9)


@PROPS
@given(submission_rows(), st.sampled_from(SUBMISSION_COLUMNS),
       st.sampled_from(["nan", "inf", "-inf", "x", "", "1e999", "--1", "-2"]))
def test_a_bad_submission_cell_is_named(tmp_path_factory, rows, column, text):
    import csv

    p = tmp_path_factory.mktemp("sub") / "s.csv"
    write_submission(p, rows)
    with open(p, newline="") as f:
        table = list(csv.reader(f))
    table[1][SUBMISSION_COLUMNS.index(column)] = text
    with open(p, "w", newline="") as f:
        csv.writer(f).writerows(table)
    try:
        read_submission(p)
    except SubmissionError as e:
        assert str(p) in str(e) and "line 2" in str(e)
        return
    # the only bad texts that may read: an id or a code column where -2 is refused too
    raise AssertionError(f"{column}={text!r} was read")


annotation_value = st.one_of(st.integers(-1, 10**6), st.floats(-1, 1e5, allow_nan=False))


@PROPS
@given(st.lists(st.dictionaries(st.sampled_from(ANNOTATION_COLUMNS[1:]), annotation_value, max_size=8),
                min_size=1, max_size=5))
def test_annotation_round_trip(tmp_path_factory, rows):
    rows = [dict(r, id=i) for i, r in enumerate(rows)]
    p = tmp_path_factory.mktemp("ann") / "annotation.csv"
    write_annotations(p, rows)
    back = read_annotations(p)
    assert list(back) == [str(i) for i in range(len(rows))]
    for r in rows:
        b = back[str(r["id"])]
        assert set(b) == set(ANNOTATION_COLUMNS)
        for c in ANNOTATION_COLUMNS:
            assert b[c] == r.get(c, -1)
            assert type(b[c]) is type(r.get(c, -1)) or float(b[c]).is_integer()


@PROPS
@given(st.sampled_from(ANNOTATION_COLUMNS), st.sampled_from(["nan", "inf", "-inf", "abc", "1,5", "0x10"]))
def test_a_bad_annotation_cell_is_named(tmp_path_factory, column, text):
    import csv

    p = tmp_path_factory.mktemp("ann") / "annotation.csv"
    write_annotations(p, [{"id": 0, "container capacity": 200.0}])
    with open(p, newline="") as f:
        table = list(csv.reader(f))
    table[1][ANNOTATION_COLUMNS.index(column)] = text
    with open(p, "w", newline="") as f:
        csv.writer(f).writerows(table)
    with pytest.raises(RecordingError) as e:
        read_annotations(p)
    assert str(p) in str(e.value) and "line 2" in str(e.value) and column in str(e.value)
