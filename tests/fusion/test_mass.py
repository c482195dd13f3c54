import numpy as np
import pytest

from fusion.ccm import read_annotations
from fusion.mass import filling_mass


def test_filling_mass_explains_the_weighed_masses_of_the_real_annotation(shared_data):
    """CCM's filling masses were weighed; capacity x level x density must explain them closely
    (official filling-mass score >= 0.95 on the 684 training recordings) and give 0 for empty."""
    rows = read_annotations(shared_data / "ccm_annotations/ccm_train_annotation.csv")
    scores = []
    for row in rows.values():
        est_g = 1000 * filling_mass(row["container capacity"] * 1e-6, row["filling level"], row["filling type"])
        gt = row["filling mass"]
        if gt == 0:
            assert est_g == 0, row
            scores.append(1.0)
        else:
            scores.append(np.exp(-abs(est_g - gt) / gt))
    assert len(scores) == 684
    assert np.mean(scores) >= 0.95 and np.min(scores) > 0.75


def test_filling_mass_rejects_bad_codes():
    with pytest.raises(ValueError, match="level"):
        filling_mass(1e-4, 3, 1)
    with pytest.raises(ValueError, match="type"):
        filling_mass(1e-4, 1, 4)


def test_density_tables_by_name(shared_data):
    from fusion.mass import DensityTableError, density_table

    assert density_table("ccm2021").default.tolist() == [0.0, 340.0, 820.0, 1000.0]
    assert density_table("seed").default.tolist() == [0.0, 410.0, 850.0, 1000.0]
    t = density_table("ccm2020", path=shared_data / "ccm_annotations/density_average_2020.csv")
    assert sorted(t.per_container) == list(range(1, 10))
    d, note = t.densities(7)
    assert d.tolist() == pytest.approx([0.0, 450.0, 930.0, 1000.0]) and "container 7" in note
    d, note = t.densities(13)  # a test container: the mean of the 9, said so
    assert d[1] == pytest.approx(1000 * np.mean([0.42, 0.38, 0.36, 0.3, 0.39, 0.34, 0.45, 0.43, 0.38]))
    assert "not in the table" in note
    # per container, 2020 densities in a mass
    assert filling_mass(1e-3, 2, 2, densities=t, container_id=8) == pytest.approx(1e-3 * 0.9 * 970.0)
    with pytest.raises(DensityTableError, match="unknown density table"):
        density_table("nope")


def test_bad_density_csv_names_the_file(tmp_path):
    from fusion.mass import DensityTableError, read_density_csv

    p = tmp_path / "d.csv"
    p.write_text("Container ID;Empty;Pasta;Rice;Water\n1;0;abc;0.8;1\n")
    with pytest.raises(DensityTableError, match=r"d\.csv: line 2"):
        read_density_csv(p)
    p.write_text("Container ID;Pasta\n1;0.3\n")
    with pytest.raises(DensityTableError, match="lacks column"):
        read_density_csv(p)


def test_expected_mass_by_hand():
    from fusion.mass import expected_filling_mass, mass_from_probabilities

    cap = 2e-4
    # certain classes: the expectation is the argmax mass
    assert expected_filling_mass(cap, [0, 0, 0, 1], [0, 0, 1]) == pytest.approx(filling_mass(cap, 2, 3))
    assert expected_filling_mass(cap, [1, 0, 0, 0], [1, 0, 0]) == 0.0
    # P(none) = P(empty) = 0.5; filled: water or rice evenly, half or full evenly
    pt, pl = [0.5, 0, 0.25, 0.25], [0.5, 0.25, 0.25]
    want = cap * 0.5 * (820 + 1000) / 2 * (0.5 + 0.9) / 2
    assert expected_filling_mass(cap, pt, pl) == pytest.approx(want)
    assert mass_from_probabilities(cap, pt, pl, 3, 1, method="argmax") == pytest.approx(cap * 0.5 * 1000)
    assert mass_from_probabilities(cap, pt, pl, 3, 1, method="expectation") == pytest.approx(want)


def test_expected_mass_matches_the_joint_of_projected_probabilities():
    """For probabilities projected by the audio ensemble, the formula is the expectation over
    their joint (the product restricted to the CCM combinations)."""
    from audio.classifiers import JOINT_CLASSES, FillingPrediction, consistent_probabilities
    from fusion.mass import LEVEL_FRACTIONS, expected_filling_mass

    rng = np.random.default_rng(0)
    rho = np.array([0.0, 340.0, 820.0, 1000.0])
    for _ in range(20):
        pt, pl = rng.dirichlet(np.ones(4)), rng.dirichlet(np.ones(3))
        joint = np.array([pt[t] * pl[lv] for t, lv in JOINT_CLASSES])
        joint /= joint.sum()
        want = sum(p * rho[t] * LEVEL_FRACTIONS[lv] for p, (t, lv) in zip(joint, JOINT_CLASSES))
        proj = consistent_probabilities(FillingPrediction(pt[None], pl[None]))
        got = expected_filling_mass(1.0, proj.type_proba[0], proj.level_proba[0], densities=rho)
        assert got == pytest.approx(want, rel=1e-9)
