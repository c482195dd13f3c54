"""The ``fillmass fuse`` subcommand (kept light: :mod:`fusion.fuse` is imported when it runs)."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

__all__ = ["Fuse"]


@dataclass(frozen=True)
class Fuse:
    """Fuse each recording's views: DIR/<id>/scene.ply (fused cloud), container.ply (world frame,
    metres), masks/view{n}_rgb.png and report.json. Bad recordings are reported and skipped."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root."""
    out: Path
    """Output folder (one sub-folder per recording)."""
    id: tuple[str, ...] = ()
    """Recording ids to fuse (default: all)."""
    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    """Container segmenter: from depth (default, no learned weights), masks given in --masks-dir,
    or torchvision's Mask R-CNN (COCO weights from torchvision's cache or --maskrcnn-weights)."""
    masks_dir: Path | None = None
    """Folder of given masks, laid out as this command writes them: DIR/<id>/masks/view{n}_rgb.png."""
    frame: str = "middle"
    """Frame to fuse: middle (default: the container is held in the handover region, seen by the
    fixed views; at the start it may still stand on the table, at the end the gripper covers it),
    first, last, or a frame index."""
    register_c4: bool = False
    """Register the worn view 4 to the fixed views' cloud (FPFH + RANSAC + ICP) and fuse it when
    trusted. Off by default: 30-130 s a recording on 2 cores, and on the synthetic set of seed
    71001 only 2 of 6 poses were right (the others turned by 180 degrees)."""
    maskrcnn_weights: Path | None = None
    """Mask R-CNN state-dict file (default: torchvision's cache)."""
    stride: int = 2
    """Use every stride-th depth pixel."""

    def run(self) -> int:
        from .fuse import FuseConfig, run_fuse

        frame: str | int = self.frame
        if frame not in ("middle", "first", "last"):
            try:
                frame = int(frame)
            except ValueError:
                print(f"error: --frame must be middle, first, last or an index, got {self.frame!r}", file=sys.stderr)
                return 2
        if self.masks == "given" and self.masks_dir is None:
            print("error: --masks given needs --masks-dir DIR", file=sys.stderr)
            return 2
        if not self.root.is_dir():
            print(f"error: {self.root} is not a folder", file=sys.stderr)
            return 2
        config = FuseConfig(masks=self.masks, register_c4=self.register_c4, maskrcnn_weights=self.maskrcnn_weights,
                            stride=self.stride)
        from .ccm import RecordingError

        try:
            statuses = run_fuse(self.root, self.out, ids=self.id or None, frame=frame, config=config,
                                masks_dir=self.masks_dir)
        except RecordingError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except OSError as e:  # a read-only --out, a full disk: each file is written whole or not at all
            print(f"error: cannot write {e.filename or self.out} ({e.strerror or e}); the recordings "
                  "written before it are complete", file=sys.stderr)
            return 2
        n_ok = sum(s == "ok" for s in statuses.values())
        print(f"fused {n_ok} of {len(statuses)} recording(s) into {self.out}")
        return 0 if n_ok or not statuses else 1
