"""Filling mass = capacity x level fraction x density of the filling type.

Densities come from a named table (:data:`DENSITY_TABLES`): ``ccm2021`` (the CCM 2021
annotation: pasta 0.34, rice 0.82, water 1.0 g/mL), ``seed`` (what the seed paper used: 0.41,
0.85, 1.0) or ``ccm2020`` (per-container averages of the 2020 challenge, read from
``../shared/data/ccm_annotations/density_average_2020.csv``). Everything inside is SI
(m^3, kg/m^3, kg); g/mL appears only where the 2020 CSV is read.

Two ways to turn class probabilities into a mass (:func:`mass_from_probabilities`):

- ``"argmax"``: the decided type and level (what the submission's type and level columns say);
- ``"expectation"``: the expected mass under the CCM joint of type and level (none <=> empty),
  ``capacity x P(not empty) x E[density | not empty] x E[fraction | not empty]``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

__all__ = [
    "FILLING_TYPES",
    "FILLING_LEVELS",
    "LEVEL_FRACTIONS",
    "FILLING_DENSITIES",
    "SEED_DENSITIES",
    "DENSITY_TABLES",
    "DensityTable",
    "DensityTableError",
    "density_table",
    "read_density_csv",
    "filling_mass",
    "expected_filling_mass",
    "mass_from_probabilities",
    "MassMethod",
]

FillingType = Literal["none", "pasta", "rice", "water"]
MassMethod = Literal["argmax", "expectation"]

FILLING_TYPES: tuple[str, ...] = ("none", "pasta", "rice", "water")
"""CCM filling-type codes 0..3."""

FILLING_LEVELS: tuple[str, ...] = ("empty", "half-full", "full")
"""CCM filling-level codes 0..2."""

LEVEL_FRACTIONS: tuple[float, ...] = (0.0, 0.5, 0.9)
"""Fraction of the capacity for each CCM level code."""

FILLING_DENSITIES: dict[str, float] = {"none": 0.0, "pasta": 340.0, "rice": 820.0, "water": 1000.0}
"""kg/m^3: the densities of the CCM 2021 annotation (0.34, 0.82, 1.0 g/mL)."""

SEED_DENSITIES: dict[str, float] = {"none": 0.0, "pasta": 410.0, "rice": 850.0, "water": 1000.0}
"""kg/m^3: the densities the seed paper used (0.41, 0.85, 1.0 g/mL)."""

DENSITY_TABLES: tuple[str, ...] = ("ccm2021", "seed", "ccm2020")
"""Names accepted by :func:`density_table`."""

_CCM2020_CSV = Path(__file__).resolve().parents[2] / "shared" / "data" / "ccm_annotations" / "density_average_2020.csv"


class DensityTableError(ValueError):
    """A density table cannot be read or has no entry for what was asked."""


@dataclass(frozen=True)
class DensityTable:
    """Densities of the filling types, optionally per container.

    Attributes
    ----------
    name : str
    default : (4,) float
        kg/m^3 over :data:`FILLING_TYPES`, used where no per-container entry applies.
    per_container : dict[int, (4,) float]
        kg/m^3 for the containers the table knows (``ccm2020``); empty otherwise.
    note : str
        How ``default`` was obtained, for reports.
    """

    name: str
    default: np.ndarray
    per_container: dict[int, np.ndarray] = field(default_factory=dict)
    note: str = ""

    def densities(self, container_id: int | None = None) -> tuple[np.ndarray, str]:
        """(4,) kg/m^3 for a container (or the default), and a note saying which were used."""
        if container_id is not None and container_id in self.per_container:
            return self.per_container[container_id], f"{self.name}: container {container_id}"
        if self.per_container:
            why = "container unknown" if container_id is None else f"container {container_id} not in the table"
            return self.default, f"{self.name}: {why}, {self.note}"
        return self.default, self.name


def read_density_csv(path: str | Path) -> dict[int, np.ndarray]:
    """Per-container densities of a 2020-style CSV (``Container ID;Empty;Pasta;Rice;Water``, g/mL).

    Returns
    -------
    table : dict[int, (4,) float]
        kg/m^3 over :data:`FILLING_TYPES`.

    Raises
    ------
    DensityTableError
        Naming the file: missing, without the columns, or with a non-numeric or negative value.
    """
    path = Path(path)
    cols = ("Empty", "Pasta", "Rice", "Water")
    try:
        text = path.read_text()
    except OSError as e:
        raise DensityTableError(f"{path}: cannot read density table ({e.strerror or e})") from e
    delim = ";" if text.count(";") >= text.count(",") else ","
    reader = csv.DictReader(text.splitlines(), delimiter=delim)
    names = [n.strip() for n in (reader.fieldnames or [])]
    missing = [c for c in ("Container ID", *cols) if c not in names]
    if missing:
        raise DensityTableError(f"{path}: density table lacks column(s) {missing}")
    out: dict[int, np.ndarray] = {}
    for line, row in enumerate(reader, start=2):
        row = {k.strip(): v for k, v in row.items() if k is not None}
        try:
            cid = int(row["Container ID"])
            values = np.array([float(row[c]) for c in cols]) * 1000.0  # g/mL -> kg/m^3
        except (TypeError, ValueError) as e:
            raise DensityTableError(f"{path}: line {line}: not a number ({e})") from e
        if not np.all(np.isfinite(values)) or (values < 0).any():
            raise DensityTableError(f"{path}: line {line}: densities must be finite and >= 0")
        out[cid] = values
    if not out:
        raise DensityTableError(f"{path}: density table has no rows")
    return out


def density_table(name: str = "ccm2021", *, path: str | Path | None = None) -> DensityTable:
    """A density table by name (see :data:`DENSITY_TABLES`).

    Parameters
    ----------
    name : {"ccm2021", "seed", "ccm2020"}
    path : str or Path, optional
        For ``ccm2020``: the per-container CSV (default: the one in ``../shared/data``). Its
        ``default`` (for containers it lacks, e.g. the test containers, or when the container is
        unknown, as at estimation time) is the mean over its containers.

    Raises
    ------
    DensityTableError
        An unknown name, or an unreadable ``ccm2020`` CSV.
    """
    if name == "ccm2021":
        return DensityTable(name, np.array([FILLING_DENSITIES[t] for t in FILLING_TYPES]))
    if name == "seed":
        return DensityTable(name, np.array([SEED_DENSITIES[t] for t in FILLING_TYPES]))
    if name == "ccm2020":
        per = read_density_csv(path or _CCM2020_CSV)
        mean = np.mean(list(per.values()), axis=0)
        return DensityTable(name, mean, per, note=f"mean of its {len(per)} containers")
    raise DensityTableError(f"unknown density table {name!r}; choose from {', '.join(DENSITY_TABLES)}")


def _densities(densities: DensityTable | np.ndarray | None, container_id: int | None) -> np.ndarray:
    if densities is None:
        return np.array([FILLING_DENSITIES[t] for t in FILLING_TYPES])
    if isinstance(densities, DensityTable):
        return densities.densities(container_id)[0]
    d = np.asarray(densities, float)
    if d.shape != (len(FILLING_TYPES),):
        raise ValueError(f"densities must be (4,) kg/m^3 over {FILLING_TYPES}, got shape {d.shape}")
    return d


def filling_mass(capacity: float, level: int, filling_type: int, *,
                 densities: DensityTable | np.ndarray | None = None, container_id: int | None = None) -> float:
    """Filling mass of a container.

    Parameters
    ----------
    capacity : float
        m^3.
    level : int
        CCM level code 0..2.
    filling_type : int
        CCM type code 0..3.
    densities : DensityTable or (4,) float, optional
        kg/m^3 per type code; default the CCM 2021 table.
    container_id : int, optional
        For per-container tables.

    Returns
    -------
    mass : float
        kg.
    """
    if not 0 <= level < len(LEVEL_FRACTIONS):
        raise ValueError(f"filling level code must be 0..2, got {level}")
    if not 0 <= filling_type < len(FILLING_TYPES):
        raise ValueError(f"filling type code must be 0..3, got {filling_type}")
    if capacity < 0:
        raise ValueError(f"capacity must be >= 0, got {capacity}")
    return float(capacity * LEVEL_FRACTIONS[level] * _densities(densities, container_id)[filling_type])


def expected_filling_mass(capacity: float, type_proba, level_proba, *,
                          densities: DensityTable | np.ndarray | None = None,
                          container_id: int | None = None) -> float:
    """Expected filling mass under the CCM joint of type and level (none <=> empty).

    With ``p0`` the probability of "no filling" (the mean of P(none) and P(empty), equal for
    probabilities projected by :func:`audio.classifiers.consistent_probabilities`), the mass is
    ``capacity (1 - p0) E[density | filled] E[fraction | filled]``, the conditionals taken from
    the non-empty classes of each task. For projected probabilities this is exactly the
    expectation over their joint.

    Parameters
    ----------
    capacity : float
        m^3.
    type_proba : (4,) float
    level_proba : (3,) float
    densities, container_id
        As :func:`filling_mass`.

    Returns
    -------
    mass : float
        kg.
    """
    pt, pl = np.asarray(type_proba, float), np.asarray(level_proba, float)
    if pt.shape != (4,) or pl.shape != (3,):
        raise ValueError(f"expected (4,) type and (3,) level probabilities, got {pt.shape} and {pl.shape}")
    if not (np.all(np.isfinite(pt)) and np.all(np.isfinite(pl))) or (pt < 0).any() or (pl < 0).any():
        raise ValueError("probabilities must be finite and >= 0")
    if capacity < 0:
        raise ValueError(f"capacity must be >= 0, got {capacity}")
    pt, pl = pt / pt.sum(), pl / pl.sum()
    rho = _densities(densities, container_id)
    filled_t, filled_l = pt[1:].sum(), pl[1:].sum()
    if filled_t <= 0 or filled_l <= 0:
        return 0.0
    p_filled = 1.0 - 0.5 * (pt[0] + pl[0])
    e_rho = float(pt[1:] @ rho[1:]) / filled_t
    e_frac = float(pl[1:] @ np.asarray(LEVEL_FRACTIONS[1:])) / filled_l
    return float(capacity * p_filled * e_rho * e_frac)


def mass_from_probabilities(capacity: float, type_proba, level_proba, filling_type: int, filling_level: int, *,
                            method: MassMethod = "argmax", densities: DensityTable | np.ndarray | None = None,
                            container_id: int | None = None) -> float:
    """Filling mass (kg) from a capacity (m^3) and the audio's probabilities and decisions.

    ``method="argmax"`` uses the decided codes, ``"expectation"`` :func:`expected_filling_mass`.
    """
    if method == "argmax":
        return filling_mass(capacity, int(filling_level), int(filling_type), densities=densities,
                            container_id=container_id)
    if method == "expectation":
        return expected_filling_mass(capacity, type_proba, level_proba, densities=densities,
                                     container_id=container_id)
    raise ValueError(f"unknown mass method {method!r}; choose argmax or expectation")
