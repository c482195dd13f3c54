"""Preview one synthetic recording: PNGs of rgb, IR, depth and mask outlines for every view.

Example::

    .venv/bin/python bench/preview_render.py out/preview --container 4 --filling water --fraction 0.9

Writes, per view and for the first and last frame, ``{view}_f{frame}_rgb.png``, ``_ir1.png``,
``_ir2.png``, ``_depth.png`` (colour-mapped, invalid = black), ``_masks.png`` (rgb with the
visible container mask outlined in green and the amodal one in red) and ``_ir1_masks.png``
(the same on ir1), plus ``overview.png`` with the first frame of every view.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import tyro
from PIL import Image

from calib import Rig, read_ccm_calibration
from recon.synthetic.containers import ccm_container, random_container
from recon.synthetic.render import render_recording
from recon.synthetic.scene import random_scene

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CALIB = REPO.parent / "shared" / "data" / "ccm_id12_0000" / "calib"


def depth_to_color(depth: np.ndarray, *, near: float = 400, far: float = 2600) -> np.ndarray:
    """uint16 mm (h, w) -> (h, w, 3) uint8 with a turbo colour map; 0 (invalid) is black."""
    v = np.clip((depth.astype(np.float32) - near) / (far - near), 0, 1)
    col = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    col[depth == 0] = 0
    return col


def outline(img: np.ndarray, visible: np.ndarray, amodal: np.ndarray) -> np.ndarray:
    """Draw the amodal mask's outline in red and the visible one's in green."""
    out = np.ascontiguousarray(img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)).copy()
    for mask, color in ((amodal, (255, 0, 0)), (visible, (0, 255, 0))):
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, color, 1)
    return out


def main(
    out: Path,
    /,
    container: int | None = None,
    kind: Literal["cup", "glass", "stemmed", "box"] | None = None,
    filling: Literal["none", "pasta", "rice", "water"] = "rice",
    fraction: float = 0.5,
    frames: int = 10,
    seed: int = 0,
    scale: float = 1.0,
    calib: Path = DEFAULT_CALIB,
    held: bool | None = None,
) -> None:
    """Render one recording and write its preview images.

    Args:
        out: Folder for the PNGs (created).
        container: CCM preset 1..9; a random container (of ``kind``) when omitted.
        kind: Family of the random container.
        filling: Filling type.
        fraction: Filling level as a fraction of capacity (0 for none).
        frames: Frames in the recording.
        seed: Random seed of the scene and the sensor noise.
        scale: Render at this fraction of the calibrated 1280x720.
        calib: Folder with the four CCM calibration pickles c1..c4.
        held: Held in the air (True) or picked up from the table (False); random if omitted.
    """
    rng = np.random.default_rng(seed)
    c = ccm_container(container) if container is not None else random_container(rng, kind=kind)
    if filling == "none":
        fraction = 0.0
    scene = random_scene(rng, container=c, filling_type=filling, filling_fraction=fraction,
                         n_frames=frames, held=held)
    rig = Rig({f"c{i}": read_ccm_calibration(calib / f"c{i}_calib.pickle") for i in range(1, 5)})
    rec = render_recording(scene, rig, rng=rng, scale=scale)
    out.mkdir(parents=True, exist_ok=True)
    tiles = []
    for name, frs in rec.items():
        for fr in (frs[0], frs[-1]):
            stem = out / f"{name}_f{fr.frame:02d}"
            Image.fromarray(fr.rgb).save(f"{stem}_rgb.png")
            Image.fromarray(fr.ir1).save(f"{stem}_ir1.png")
            Image.fromarray(fr.ir2).save(f"{stem}_ir2.png")
            Image.fromarray(depth_to_color(fr.depth)).save(f"{stem}_depth.png")
            Image.fromarray(outline(fr.rgb, fr.mask_rgb, fr.amodal_rgb)).save(f"{stem}_masks.png")
            Image.fromarray(outline(fr.ir1, fr.mask_ir1, fr.amodal_ir1)).save(f"{stem}_ir1_masks.png")
        f0 = frs[0]
        row = [outline(f0.rgb, f0.mask_rgb, f0.amodal_rgb), outline(f0.ir1, f0.mask_ir1, f0.amodal_ir1),
               depth_to_color(f0.depth)]
        h = min(t.shape[0] for t in row)
        tiles.append(np.hstack([cv2.resize(t, (t.shape[1] * h // t.shape[0], h)) for t in row]))
    sheet = np.vstack(tiles)
    if sheet.shape[1] > 1920:
        f = 1920 / sheet.shape[1]
        sheet = cv2.resize(sheet, (1920, int(sheet.shape[0] * f)), interpolation=cv2.INTER_AREA)
    Image.fromarray(sheet).save(out / "overview.png")
    print(f"{c.name}: capacity {c.capacity * 1e6:.1f} mL, {filling} at {fraction:.0%} "
          f"(surface at {scene.filling_height * 1000:.1f} mm), held={scene.held}; wrote {out}")


if __name__ == "__main__":
    tyro.cli(main)
