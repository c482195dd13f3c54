"""Shared fixtures. The real CORSMAL samples live in ../shared/data beside the repository."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; CI has it, so its absence is a failure, not a skip."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.fail(f"real data not found at {SHARED_DATA} (expected ../shared/data beside the repo)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def ccm_train_containers(shared_data) -> dict[int, dict[str, str]]:
    """The official annotation's first row of each CCM training container 1..9 (as text)."""
    import csv

    with open(shared_data / "ccm_annotations" / "ccm_train_annotation.csv", newline="") as f:
        seen: dict[int, dict[str, str]] = {}
        for r in csv.DictReader(f):
            seen.setdefault(int(r["container id"]), r)
    assert sorted(seen) == list(range(1, 10))
    return seen
