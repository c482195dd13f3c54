"""Filling type and level classes of CCM, shared by the classifiers, the nets and the model files."""

from __future__ import annotations

__all__ = ["TYPE_NAMES", "LEVEL_NAMES", "JOINT_CLASSES", "label_maps"]

TYPE_NAMES: tuple[str, ...] = ("none", "pasta", "rice", "water")
"""Filling type classes, CCM codes 0..3."""
LEVEL_NAMES: tuple[str, ...] = ("empty", "half-full", "full")
"""Filling level classes, CCM codes 0..2 (0, 50, 90 %)."""
JOINT_CLASSES: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2))
"""The (type, level) pairs CCM has: the joint 7-class labels, in this order."""


def label_maps() -> dict:
    """The label maps as stored in model files (JSON-able)."""
    return {"type": list(TYPE_NAMES), "level": list(LEVEL_NAMES), "joint": [list(p) for p in JOINT_CLASSES]}
