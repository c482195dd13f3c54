"""Filling mass = capacity x level fraction x density of the filling type."""

from __future__ import annotations

from typing import Literal

__all__ = [
    "FILLING_TYPES",
    "FILLING_LEVELS",
    "LEVEL_FRACTIONS",
    "FILLING_DENSITIES",
    "filling_mass",
]

FillingType = Literal["none", "pasta", "rice", "water"]

FILLING_TYPES: tuple[str, ...] = ("none", "pasta", "rice", "water")
"""CCM filling-type codes 0..3."""

FILLING_LEVELS: tuple[str, ...] = ("empty", "half-full", "full")
"""CCM filling-level codes 0..2."""

LEVEL_FRACTIONS: tuple[float, ...] = (0.0, 0.5, 0.9)
"""Fraction of the capacity for each CCM level code."""

FILLING_DENSITIES: dict[str, float] = {"none": 0.0, "pasta": 340.0, "rice": 820.0, "water": 1000.0}
"""kg/m^3: the densities of the CCM 2021 annotation (0.34, 0.82, 1.0 g/mL)."""


def filling_mass(capacity: float, level: int, filling_type: int) -> float:
    """Filling mass of a container.

    Parameters
    ----------
    capacity : float
        m^3.
    level : int
        CCM level code 0..2.
    filling_type : int
        CCM type code 0..3.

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
    return capacity * LEVEL_FRACTIONS[level] * FILLING_DENSITIES[FILLING_TYPES[filling_type]]
