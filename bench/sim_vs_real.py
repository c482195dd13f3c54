"""How messy the synthetic sensors are next to the real CCM frames: the same statistics, by the
same code, for the real id12 frames and for a synthetic set made with the same rig.

Usage: python bench/sim_vs_real.py [--n 4] [--seed 5] [--frames 4] [--sensor realistic]
       [--calibration realistic] [--synth DIR]

Real: ``../shared/data/ccm_id12_0000`` (view c1, frames 1 and 20: 16-bit depth in mm registered
to rgb, IR stored as 8-bit RGB, the recording's calibration). Synthetic: ``fillmass synth
--calib ../shared/data/ccm_id12_0000/calib --n N --seed S`` (made here in a temporary folder, or
read from ``--synth``), view c1, its first and last frames. Prints a markdown table: the real
value, the synthetic median over recordings (and the range), and their ratio.

Definitions (``depth`` in metres, NaN where invalid, on the rgb grid):

- table plane: the largest near-horizontal plane (normal within 15 degrees of the calibration's
  z) among the back-projected points with |z| < 0.3 m, by RANSAC (1.5 cm inliers) and a least
  squares refit on the inliers (1 cm); its height is the plane's z at the inliers' centroid,
  its tilt the angle of its normal to z. Nothing assumes the table at z = 0.
- residual std / MAD: signed distances to the plane of the table pixels (within 3 cm) seen at
  1.3-1.5 m; MAD is 1.4826 times the median absolute deviation (a std for Gaussian noise).
  High-pass: the same after subtracting each pixel's 9 x 9 local mean of the residuals, at the
  pixels whose whole 9 x 9 window is on the table (pixel noise, not the edges' ramps).
- holes: connected components of invalid pixels inside the table's region (its inlier mask,
  closed and eroded by 5 px) that do not reach within 4 px of a depth edge (see below: those
  are occluders' shadows and edge bands), per megapixel of that region, and their median area
  (over the frames that have holes).
- mixed pixels: among valid pixels whose 5 x 5 window of valid depths spans > 10 cm, the share
  more than 3 cm from both the window's nearest and farthest depth (a ramp, not a step).
- invalid near edges: depth edges are valid pixels whose 3 x 3 valid depths span > 10 cm; the
  share of invalid pixels within 4 px of them.
- flying pixels: valid pixels whose four neighbours are valid and all > 5 cm away, per million
  valid pixels.
- valid depth on the person: the share of valid depth in the person region: pixels of the
  largest connected region whose (hole-filled) points lie in the box where CCM's subjects stand
  (:data:`PERSON_BOX`, calibration frame, above the table plane by > 10 cm), eroded by 3 px.
  Frames without a person (real frame 1) are skipped.
- depth vs rgb edges: the shift (dx, dy) of the depth edge map (above) that best overlaps the
  rgb Canny edges (both blurred by 1 px), searched over +-6 px; reported as its length.
- IR p1 / p99: percentiles of ir1.
- IR dots: connected components of the white top-hat (5 x 5 ellipse) of ir1 above 10 DN, per
  10 k px.
- frame-to-frame noise: 1.4826 MAD of the difference of the two frames divided by sqrt(2)
  (IR: ir1; rgb: all channels), so that moving parts hardly count.
- rgb identical: share of pixels with all three channels equal in the two frames.
- rgb RMS contrast: the standard deviation of the grey image in [0, 1].
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "ccm_id12_0000"

PERSON_BOX = ((-0.6, 1.0), (-0.4, 0.4), (0.1, 1.2))
"""x, y ranges (m) in the calibration frame, and z above the table plane, of CCM's subjects."""


# -- geometry --------------------------------------------------------------------------------


def world_points(depth: np.ndarray, cam) -> np.ndarray:
    """(h, w, 3) world points of a depth image registered to ``cam`` (NaN where invalid)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    pts = cam.back_project(np.column_stack([u.ravel(), v.ravel()]).astype(float), depth.ravel())
    return pts.reshape(h, w, 3)


def fit_table_plane(pts: np.ndarray, rng: np.random.Generator, *, iters: int = 1500):
    """(normal (3,), offset d, inlier mask (h, w)) of the largest near-horizontal plane
    ``n . p + d = 0`` (n_z > 0) among the points with |z| < 0.3 m; None if there is none."""
    ok = np.isfinite(pts[..., 2]) & (np.abs(pts[..., 2]) < 0.3)
    idx = np.flatnonzero(ok)
    if idx.size < 500:
        return None
    P = pts.reshape(-1, 3)[idx]
    sub = P[rng.choice(len(P), min(len(P), 20000), replace=False)]
    best, best_n = None, 0
    for _ in range(iters):
        a, b, c = sub[rng.choice(len(sub), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        if n[2] < 0:
            n = -n
        if n[2] < np.cos(np.radians(15)):
            continue
        d = -n @ a
        cnt = int(np.sum(np.abs(sub @ n + d) < 0.015))
        if cnt > best_n:
            best, best_n = (n, d), cnt
    if best is None:
        return None
    n, d = best
    flat = pts.reshape(-1, 3)
    mask = np.zeros(pts.shape[:2], bool)
    for tol in (0.015, 0.01, 0.01):
        # The table is one region of the image: its largest connected piece of inliers (other
        # surfaces at that height, an arm, a box, are not the table).
        with np.errstate(invalid="ignore"):
            near = ok & (np.abs(pts @ n + d) < tol)
        k, lab, st, _ = cv2.connectedComponentsWithStats(near.astype(np.uint8), connectivity=8)
        if k < 2:
            return None
        mask = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
        inl = flat[mask.reshape(-1)]
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        n = vt[2] if vt[2, 2] > 0 else -vt[2]
        d = -n @ c
    with np.errstate(invalid="ignore"):
        region = ok & (np.abs(pts @ n + d) < 0.03)
    k, lab, st, _ = cv2.connectedComponentsWithStats(region.astype(np.uint8), connectivity=8)
    mask = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
    return n, d, mask


def _local_mean(x: np.ndarray, valid: np.ndarray, k: int) -> np.ndarray:
    num = cv2.boxFilter(np.where(valid, x, 0).astype(np.float32), -1, (k, k), normalize=False)
    den = cv2.boxFilter(valid.astype(np.float32), -1, (k, k), normalize=False)
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def _mad(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _window(depth: np.ndarray, k: int):
    kern = np.ones((k, k), np.uint8)
    lo = cv2.erode(np.where(np.isfinite(depth), depth, 1e3).astype(np.float32), kern)
    hi = cv2.dilate(np.where(np.isfinite(depth), depth, -1e3).astype(np.float32), kern)
    return lo, hi


def depth_edges(depth: np.ndarray) -> np.ndarray:
    lo, hi = _window(depth, 3)
    return np.isfinite(depth) & (hi - lo > 0.10)


# -- statistics of one frame -----------------------------------------------------------------


def frame_stats(rgb: np.ndarray, ir: np.ndarray, depth: np.ndarray, cam, rng) -> dict:
    """Statistics of one frame: rgb (h, w, 3) uint8 RGB, ir (h', w') uint8, depth (h, w) m."""
    s: dict[str, float] = {}
    valid = np.isfinite(depth)
    pts = world_points(depth, cam)
    plane = fit_table_plane(pts, rng)
    if plane is not None:
        n, d, inl = plane
        c = pts[inl].mean(axis=0)
        s["table_height_mm"] = 1000 * float(-(d + n[0] * c[0] + n[1] * c[1]) / n[2])
        s["table_tilt_deg"] = float(np.degrees(np.arccos(min(n[2], 1.0))))
        res = np.where(inl, pts @ n + d, np.nan)
        rng_m = np.linalg.norm(pts - cam.center, axis=2)
        near = inl & (rng_m > 1.3) & (rng_m < 1.5)
        if near.sum() > 200:
            r = res[near]
            s["residual_std_mm"] = 1000 * float(np.std(r))
            s["residual_mad_mm"] = 1000 * _mad(r)
            # Pixel noise: only where the whole 9 x 9 window is on the table. Within 4 px of the
            # table region's outline the window is partial and the pixel carries the edge's ramp
            # (the mixed-pixel rows measure those), which made this row read the objects
            # standing on the synthetic tables (1.3-1.5 m away, within 3 cm of the plane).
            whole = cv2.erode(inl.astype(np.uint8), np.ones((9, 9), np.uint8),
                              borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)
            hp = (res - _local_mean(res, inl, 9))[near & whole]
            hp = hp[np.isfinite(hp)]
            s["highpass_std_mm"] = 1000 * float(np.std(hp))
            s["highpass_mad_mm"] = 1000 * _mad(hp)
        region = cv2.morphologyEx(inl.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
        region = cv2.erode(region, np.ones((11, 11), np.uint8)).astype(bool)
        if region.sum() > 5000:
            # Holes of the surface itself: not the invalid bands along depth edges (occluders'
            # shadows, ramps), which the edge statistic counts.
            band = cv2.dilate(depth_edges(depth).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
            holes = (region & ~valid).astype(np.uint8)
            k, lab = cv2.connectedComponents(holes, connectivity=8)
            touch = np.unique(lab[band & (lab > 0)])
            holes[np.isin(lab, touch)] = 0
            k, lab, st, _ = cv2.connectedComponentsWithStats(holes, connectivity=8)
            areas = st[1:, cv2.CC_STAT_AREA]
            s["holes_per_mpx"] = float(len(areas) / region.sum() * 1e6)
            if len(areas):  # a frame without holes has no hole size (not a size of 0)
                s["hole_median_px"] = float(np.median(areas))
        # The person: in the box where subjects stand, above the table.
        filled = _filled(depth)
        fp = world_points(filled, cam)
        hgt = fp @ n + d
        (x0, x1), (y0, y1), (z0, z1) = PERSON_BOX
        box = ((fp[..., 0] > x0) & (fp[..., 0] < x1) & (fp[..., 1] > y0) & (fp[..., 1] < y1)
               & (hgt > z0) & (hgt < z1))
        k, lab, st, _ = cv2.connectedComponentsWithStats(box.astype(np.uint8), connectivity=4)
        if k > 1:
            big = 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
            person = cv2.erode((lab == big).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
            if person.sum() > 0.02 * person.size:
                s["person_valid"] = float(valid[person].mean())
    lo5, hi5 = _window(depth, 5)
    span = valid & (hi5 - lo5 > 0.10)
    if span.sum():
        mixed = span & (depth - lo5 > 0.03) & (hi5 - depth > 0.03)
        s["mixed"] = float(mixed.sum() / span.sum())
    edges = depth_edges(depth)
    band = cv2.dilate(edges.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    s["invalid_near_edges"] = float((~valid[band]).mean()) if band.any() else float("nan")
    z = np.where(valid, depth, np.nan)
    pad = np.pad(z, 1, constant_values=np.nan)
    nbs = [pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
    with np.errstate(invalid="ignore"):
        fly = valid & np.all([np.isfinite(q) & (np.abs(q - z) > 0.05) for q in nbs], axis=0)
    s["flying_per_m"] = float(fly.sum() / max(valid.sum(), 1) * 1e6)
    s["edge_offset_px"], s["edge_dx"], s["edge_dy"] = _edge_offset(rgb, edges, depth)
    s["ir_p1"], s["ir_p99"] = (float(x) for x in np.percentile(ir, [1, 99]))
    th = cv2.morphologyEx(ir, cv2.MORPH_TOPHAT, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    k, *_ = cv2.connectedComponentsWithStats((th > 10).astype(np.uint8), connectivity=8)
    s["ir_dots_per_10k"] = float((k - 1) / ir.size * 1e4)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255
    s["rgb_rms_contrast"] = float(grey.std())
    return s


def _filled(depth: np.ndarray) -> np.ndarray:
    """Holes filled from the valid neighbours (growing 8 times by 3 x 3 means)."""
    z = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    w = np.isfinite(depth).astype(np.float32)
    out = z.copy()
    for _ in range(8):
        num = cv2.blur(out * w, (3, 3))
        den = cv2.blur(w, (3, 3))
        grow = (w == 0) & (den > 0)
        out[grow] = num[grow] / den[grow]
        w = np.maximum(w, grow.astype(np.float32))
    out[w == 0] = np.nan
    return out


def _edge_offset(rgb: np.ndarray, edges: np.ndarray, depth: np.ndarray, r: int = 6):
    """Registration offset (length, dx, dy) of depth against rgb: along each depth edge
    pixel's depth gradient, the signed distance to the strongest rgb gradient within ``r`` px;
    (dx, dy) is the least-squares shift that explains those distances (twice, dropping
    distances > 2 px from the first fit)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    f = _filled(depth)
    f = np.where(np.isfinite(f), f, np.nanmax(f)).astype(np.float32)
    gx, gy = cv2.Sobel(f, cv2.CV_32F, 1, 0), cv2.Sobel(f, cv2.CV_32F, 0, 1)
    v, u = np.nonzero(edges)
    if u.size < 50:
        return float("nan"), float("nan"), float("nan")
    sel = np.random.default_rng(0).choice(u.size, min(u.size, 20000), replace=False)
    u, v = u[sel], v[sel]
    nx, ny = gx[v, u], gy[v, u]
    norm = np.hypot(nx, ny)
    keep = norm > 0
    u, v, nx, ny = u[keep], v[keep], nx[keep] / norm[keep], ny[keep] / norm[keep]
    h, w = g.shape
    steps = np.arange(-r, r + 1)
    su = np.clip(np.rint(u[:, None] + steps * nx[:, None]).astype(int), 0, w - 1)
    sv = np.clip(np.rint(v[:, None] + steps * ny[:, None]).astype(int), 0, h - 1)
    prof = g[sv, su]
    strong = prof.max(axis=1) > 60
    s = steps[np.argmax(prof, axis=1)][strong].astype(float)
    A = np.column_stack([nx, ny])[strong]
    if len(s) < 50:
        return float("nan"), float("nan"), float("nan")
    # The rgb edge lies at depth-edge + s n: the depth is shifted by -(dx, dy) from the rgb.
    x = np.linalg.lstsq(A, s, rcond=None)[0]
    ok = np.abs(A @ x - s) <= 2
    x = np.linalg.lstsq(A[ok], s[ok], rcond=None)[0]
    return float(np.hypot(*x)), float(-x[0]), float(-x[1])


def pair_stats(a: dict, b: dict) -> dict:
    """Frame-to-frame statistics of two frames (dicts with rgb, ir)."""
    s = {}
    for key, name in (("ir", "ir_temporal_dn"), ("rgb", "rgb_temporal_dn")):
        diff = a[key].astype(np.int16) - b[key].astype(np.int16)
        s[name] = _mad(diff.ravel()) / np.sqrt(2)
    s["rgb_identical"] = float(np.all(a["rgb"] == b["rgb"], axis=2).mean())
    return s


# -- inputs ----------------------------------------------------------------------------------


def real_frames(view: str = "c1") -> tuple[list[dict], object]:
    from fusion.synth import load_rig

    rig = load_rig(REAL / "calib")
    out = []
    for f in ("frame_0001", "frame_0020"):
        d = REAL / f
        rgb = cv2.cvtColor(cv2.imread(str(d / f"{view}_rgb.png")), cv2.COLOR_BGR2RGB)
        ir = cv2.imread(str(d / f"{view}_ir1_ir.png"), cv2.IMREAD_GRAYSCALE)
        raw = cv2.imread(str(d / f"{view}_depth.png"), cv2.IMREAD_UNCHANGED)
        depth = np.where(raw > 0, raw.astype(np.float32) / 1000, np.nan)
        out.append({"rgb": rgb, "ir": ir, "depth": depth})
    return out, rig[view].camera("rgb")


def synth_recordings(root: Path, view: str = "c1"):
    from fusion.ccm import list_recordings

    for rec in list_recordings(root).recordings:
        n = rec.frame_count(view, "rgb")
        frames = [{"rgb": rec.frame(view, "rgb", k), "ir": rec.frame(view, "ir1", k),
                   "depth": rec.frame(view, "depth", k)} for k in (0, n - 1)]
        yield rec.id, frames, rec.rig[view].camera("rgb")


def stats_of(frames: list[dict], cam, rng) -> list[dict]:
    per = [frame_stats(f["rgb"], f["ir"], f["depth"], cam, rng) for f in frames]
    pair = pair_stats(frames[0], frames[1])
    return [dict(p, **pair) for p in per]


ROWS = [
    ("table plane height above the calibration's z = 0 (mm)", "table_height_mm"),
    ("table plane tilt (deg)", "table_tilt_deg"),
    ("table residual std at 1.3-1.5 m (mm)", "residual_std_mm"),
    ("table residual MAD (mm)", "residual_mad_mm"),
    ("high-pass (minus 9x9 mean) residual std (mm)", "highpass_std_mm"),
    ("high-pass residual MAD (mm)", "highpass_mad_mm"),
    ("table holes per megapixel", "holes_per_mpx"),
    ("table hole median area (px)", "hole_median_px"),
    ("mixed pixels in 5x5 windows spanning > 10 cm", "mixed"),
    ("invalid pixels within 4 px of depth edges", "invalid_near_edges"),
    ("flying pixels per million", "flying_per_m"),
    ("valid depth on the person", "person_valid"),
    ("depth-vs-rgb edge offset (px)", "edge_offset_px"),
    ("IR p1", "ir_p1"),
    ("IR p99", "ir_p99"),
    ("IR dots (top-hat > 10 DN) per 10k px", "ir_dots_per_10k"),
    ("IR frame-to-frame noise (DN)", "ir_temporal_dn"),
    ("RGB frame-to-frame noise (DN)", "rgb_temporal_dn"),
    ("RGB pixels identical between two frames", "rgb_identical"),
    ("RGB RMS contrast", "rgb_rms_contrast"),
]


def _values(stats: list[dict], key: str) -> list[float]:
    return [s[key] for s in stats if key in s and np.isfinite(s[key])]


def table(real: list[dict], synth: list[dict]) -> str:
    lines = ["| statistic | real | synth (median; range) | synth / real |", "|---|---|---|---|"]
    for label, key in ROWS:
        r, s = _values(real, key), _values(synth, key)
        rv = np.median(r) if r else np.nan
        sv = np.median(s) if s else np.nan
        rng_s = f"{min(s):.3g}..{max(s):.3g}" if s else "-"
        real_txt = f"{rv:.3g}" if len(r) < 2 else f"{rv:.3g} ({min(r):.3g}..{max(r):.3g})"
        ratio = sv / rv if rv not in (0, np.nan) and np.isfinite(rv) and rv != 0 else np.nan
        lines.append(f"| {label} | {real_txt} | {sv:.3g} ({rng_s}) | {ratio:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=4)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--sensor", default=None, help="SynthConfig.sensor (default: its default)")
    p.add_argument("--calibration", default=None, help="SynthConfig.calibration (default: its default)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--synth", type=Path, default=None, help="read this synthetic root instead of making one")
    p.add_argument("--out", type=Path, default=None, help="make the synthetic set here (kept) instead of a temporary folder")
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    frames, cam = real_frames()
    real = stats_of(frames, cam, rng)
    synth: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = args.synth
        if root is None:
            from fusion.synth import SynthConfig, synthesize_recordings

            extra = {k: getattr(args, k) for k in ("sensor", "calibration") if getattr(args, k) is not None}
            root = args.out if args.out is not None else Path(tmp) / "synth"
            synthesize_recordings(root, SynthConfig(n=args.n, seed=args.seed, n_frames=args.frames,
                                                    calib=REAL / "calib", **extra),
                                  progress=False, workers=args.workers)
        for rid, fr, c in synth_recordings(root):
            synth += stats_of(fr, c, rng)
    print(f"real: {REAL.name} view c1 frames 1, 20; synth: {args.n} recording(s), seed {args.seed}, view c1, "
          f"first and last of {args.frames} frames" + (f" ({args.synth})" if args.synth else ""), file=sys.stderr)
    print(table(real, synth))


if __name__ == "__main__":
    main()
