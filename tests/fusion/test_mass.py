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
