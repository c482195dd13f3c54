"""What the benches read of a synthetic set: which recordings, and each one's truth in ``_gt/``.

Benches only: the reconstruction never reads ``_gt/``.
"""

from __future__ import annotations

import json
from pathlib import Path

from fusion.ccm import list_recordings


def select_recordings(root: Path, *, ids: list[str] | None = None, limit: int = 0) -> list:
    """The recordings of ``root`` (``fusion.ccm.list_recordings``), those of ``ids`` or the first
    ``limit`` (0: all)."""
    recs = list_recordings(root).recordings
    if ids:
        return [r for r in recs if r.id in ids]
    return recs[:limit] if limit else recs


def container_truth(root: Path, rid: str) -> tuple[Path, dict, str, bool]:
    """(``_gt`` folder, its ``scene.json``, container kind, transparent) of one synthetic recording."""
    gt_dir = Path(root) / "_gt" / rid
    scene = json.loads((gt_dir / "scene.json").read_text())
    return gt_dir, scene, scene["container"]["kind"], bool(scene["container"]["transparent"])
