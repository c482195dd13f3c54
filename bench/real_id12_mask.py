"""The ``depth`` segmenter on the real CCM id12 frame 20, view 1: writes the rgb frame beside the
mask (green) to assets/figures/real_id12_c1_mask.png and prints the table plane and the cluster.

    python bench/real_id12_mask.py [--data ../shared/data] [--out assets/figures/real_id12_c1_mask.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from calib.calibfile import read_ccm_calibration  # noqa: E402
from recon.clouds import CloudConfig, ViewFrame, fit_table_plane, view_cloud  # noqa: E402
from recon.masks import segment_depth  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=REPO / "assets" / "figures" / "real_id12_c1_mask.png")
    ap.add_argument("--frame", default="frame_0020")
    a = ap.parse_args()
    src = a.data / "ccm_id12_0000"
    view = read_ccm_calibration(src / "calib" / "c1_calib.pickle", name="c1")
    rgb = cv2.imread(str(src / a.frame / "c1_rgb.png"))[..., ::-1].copy()
    raw = cv2.imread(str(src / a.frame / "c1_depth.png"), cv2.IMREAD_UNCHANGED)
    depth = raw.astype(np.float32) / 1000.0
    depth[raw == 0] = np.nan
    ir1 = cv2.imread(str(src / a.frame / "c1_ir1_ir.png"))[..., 0]
    fr = ViewFrame("c1", view.camera("rgb"), rgb, depth, ir1, view.camera("ir1"))
    c = view_cloud(fr, config=CloudConfig(stride=2))
    pl = fit_table_plane(c.points, c.normals)
    inl = np.abs(pl.height(c.points)) < 0.01
    print(f"table plane: tilt {pl.tilt_deg:.2f} deg to the calibration's z, offset {pl.offset * 100:.1f} cm, "
          f"height above z = 0 at the table's inliers {c.points[inl, 2].mean() * 100:.1f} cm, "
          f"inlier RMS {pl.inlier_rms * 1000:.1f} mm ({pl.n_inliers} points)")
    m = segment_depth({"c1": fr}, pl)["c1"]
    if m.status != "ok":
        print(f"depth segmenter failed: {m.reason}")
        return 1
    ys, xs = np.nonzero(m.mask)
    dm = m.mask if m.depth_mask is None else m.depth_mask  # where the box's depth lies
    dy, dx = np.nonzero(dm)
    pts = fr.camera.back_project(np.column_stack([dx, dy]).astype(float), depth[dy, dx])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = np.percentile(pts, [5, 95], axis=0)
    print(f"mask: {m.reason or 'no note'}")
    print(f"cluster: {m.area} px, columns {xs.min()}-{xs.max()}, rows {ys.min()}-{ys.max()}, "
          f"3D extent {np.round((hi - lo) * 100, 1).tolist()} cm, {np.median(pl.height(pts)) * 100:.1f} cm above the table")
    bgr = rgb[..., ::-1].copy()
    over = bgr.copy()
    over[m.mask] = (0.45 * over[m.mask] + np.array([0, 140, 0])).astype(np.uint8)
    cnt, _ = cv2.findContours(m.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(over, cnt, -1, (0, 255, 0), 2)
    side = np.hstack([bgr, over])
    side = cv2.resize(side, None, fx=0.375, fy=0.375, interpolation=cv2.INTER_AREA)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(a.out), side, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {a.out} ({a.out.stat().st_size // 1024} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
