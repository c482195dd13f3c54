"""Build a CCM 2021-layout root from the real id12 sample in ../shared/data (in a temp folder)."""

from __future__ import annotations

import shutil
from pathlib import Path


def build_real_ccm_root(shared_data: Path, out: Path) -> Path:
    """Lay the real id12 frames, calibrations and one real audio clip out as CCM 2021.

    View 1 gets rgb/ir1/ir2 as PNG folders and depth as 16-bit PNGs (frames 1 and 20); views
    1..4 get the real calibration pickles (view 4's has no extrinsics); recording 000000.
    """
    src = shared_data / "ccm_id12_0000"
    rid = "000000"
    names = {"rgb": ("rgb", "c1_rgb.png"), "ir1": ("infrared1", "c1_ir1_ir.png"),
             "ir2": ("infrared2", "c1_ir2_ir.png"), "depth": ("depth", "c1_depth.png")}
    for frame in ("frame_0001", "frame_0020"):
        number = frame.split("_")[1]
        for folder, fname in names.values():
            d = out / "view1" / folder / rid
            d.mkdir(parents=True, exist_ok=True)
            shutil.copy(src / frame / fname, d / f"{number}.png")
    for i in range(1, 5):
        d = out / f"view{i}" / "calib"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / "calib" / f"c{i}_calib.pickle", d / f"{rid}.pickle")
    (out / "audio").mkdir(parents=True, exist_ok=True)
    shutil.copy(shared_data / "ccm_audio" / "id1_s0_fi0_fu0_b0_l0_audio.wav", out / "audio" / f"{rid}.wav")
    return out
