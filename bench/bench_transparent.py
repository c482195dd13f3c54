"""Transparent-container masks (``recon/transparent.py``) on synthetic sets: IoU before / after.

    python bench/bench_transparent.py SET [SET ...] [--frame 1] [--limit N] [--ids 000003 ...]
                                      [--only transparent|opaque|all] [--cache DIR]
                                      [--per-recording] [--set KEY=VALUE ...] [--dump DIR]

Each SET is a folder written by ``fillmass synth`` (its ``_gt/`` is read here, never by the
estimators). Per recording: frame ``--frame`` of the posed views, clouds at stride 2, the table
plane from them, the ``depth`` segmenter without the transparent stage ("before") and the
stage on its results ("after"). Printed: median IoU against the ``_gt`` visible masks (views
whose true mask has >= 50 px) per container kind, per view and for opaque / transparent
containers, the share of views with IoU >= 0.5, and the stage's time per frame (wall and CPU,
``time.process_time``). ``--cache DIR`` keeps the "before" masks and the plane (npz) so the
stage can be tuned without re-running the segmenter; ``--set`` overrides
:class:`recon.transparent.TransparentConfig` fields.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from synthetic_truth import container_truth, select_recordings  # noqa: E402 (bench/)


def _med(v) -> float:
    return float(np.median(v)) if len(v) else float("nan")


def _before(posed, plane, clouds):
    """The ``depth`` segmenter without the transparent stage."""
    from recon import masks as M

    return M.segment_depth(posed, plane, clouds=clouds, transparent=None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", type=Path, nargs="+")
    ap.add_argument("--frame", type=int, default=1)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--ids", nargs="*", default=None)
    ap.add_argument("--only", choices=("transparent", "opaque", "all"), default="all")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--per-recording", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], help="TransparentConfig overrides, KEY=VALUE")
    ap.add_argument("--dump", type=Path, default=None)
    a = ap.parse_args()

    import cv2

    from fusion.fuse import view_frames
    from recon.clouds import CloudConfig, Plane, fit_table_plane, view_cloud
    from recon.masks import MaskResult, mask_iou
    from recon.transparent import TransparentConfig, apply_transparent

    kw = {}
    fields = {f.name: f for f in dataclasses.fields(TransparentConfig)}
    for s in a.set:
        k, v = s.split("=")
        t = type(getattr(TransparentConfig(), k))
        kw[k] = (v.lower() in ("1", "true", "yes")) if t is bool else t(v)
        assert k in fields
    cfg = TransparentConfig(**kw)
    print(f"cores: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f}, frame {a.frame}, config {kw or 'default'}")
    for root in a.sets:
        res = defaultdict(lambda: {"before": [], "after": []})
        t_wall, t_cpu, t_seg = [], [], []
        recs = select_recordings(root, ids=a.ids, limit=a.limit)
        for rec in recs:
            gt_dir, _, kind, tr = container_truth(root, rec.id)
            if (a.only == "transparent" and not tr) or (a.only == "opaque" and tr):
                continue
            frames, _ = view_frames(rec, a.frame)
            posed = {n: f for n, f in frames.items() if f.camera is not None and f.depth is not None}
            cache = a.cache / f"{root.name}_{rec.id}_{a.frame}.npz" if a.cache else None
            if cache is not None and cache.exists():
                z = np.load(cache)
                plane = Plane(z["normal"], float(z["offset"]), float(z["rms"]))
                before = {}
                for n in posed:
                    if f"m_{n}" in z:
                        before[n] = MaskResult(n, "rgb", z[f"m_{n}"], "ok", reason=str(z[f"r_{n}"]))
                    else:
                        before[n] = MaskResult(n, "rgb", None, "failed", reason=str(z[f"r_{n}"]))
            else:
                clouds = {n: view_cloud(f, config=CloudConfig(stride=2)) for n, f in posed.items()}
                P = np.concatenate([c.points for c in clouds.values()])
                N = np.concatenate([c.normals for c in clouds.values()])
                try:
                    plane = fit_table_plane(P, N)
                except Exception as e:  # noqa: BLE001 - a bench reports and goes on
                    print(f"  {rec.id}: no table plane ({e})")
                    continue
                t0 = time.perf_counter()
                before = _before(posed, plane, clouds)
                t_seg.append(time.perf_counter() - t0)
                if cache is not None:
                    a.cache.mkdir(parents=True, exist_ok=True)
                    arrs = {"normal": plane.normal, "offset": plane.offset, "rms": plane.inlier_rms}
                    for n, r in before.items():
                        if r.mask is not None:
                            arrs[f"m_{n}"] = r.mask
                        arrs[f"r_{n}"] = np.array(r.reason)
                    np.savez_compressed(cache, **arrs)
            w0, c0 = time.perf_counter(), time.process_time()
            after = apply_transparent(posed, plane, before, config=cfg)
            t_wall.append(time.perf_counter() - w0)
            t_cpu.append(time.process_time() - c0)
            row = []
            for n in sorted(posed):
                g = cv2.imread(str(gt_dir / "masks" / f"{n}_rgb_visible_{a.frame:04d}.png"), 0) > 0
                if g.sum() < 50:
                    continue
                vals = {}
                for key, ms in (("before", before), ("after", after)):
                    m = ms.get(n)
                    v = mask_iou(m.mask, g) if m is not None and m.mask is not None else 0.0
                    vals[key] = v
                    for grp in (("all", tr), (kind, tr), (n, tr)):
                        res[grp][key].append(v)
                tag = "T" if "transparent:" in (after[n].reason or "") else ""
                row.append(f"{n} {vals['before']:.2f}->{vals['after']:.2f}{tag}")
                if a.dump:
                    a.dump.mkdir(parents=True, exist_ok=True)
                    over = np.ascontiguousarray(posed[n].rgb[..., ::-1]).copy()
                    m = after[n].mask
                    if m is not None:
                        over[m] = (0.5 * over[m] + np.array([0, 120, 0])).astype(np.uint8)
                    cnt, _ = cv2.findContours(g.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                    cv2.drawContours(over, cnt, -1, (0, 0, 255), 1)
                    ys, xs = np.nonzero(g)
                    cy, cx = int(np.median(ys)), int(np.median(xs))
                    hh = max(60, int(0.7 * max(np.ptp(ys), np.ptp(xs))))
                    crop = over[max(0, cy - hh): cy + hh, max(0, cx - hh): cx + hh]
                    cv2.imwrite(str(a.dump / f"{root.name}_{rec.id}_{n}.png"), crop)
            if a.per_recording:
                print(f"  {rec.id} {kind:<8}{' T' if tr else '  '}: {', '.join(row)}  "
                      f"({t_wall[-1]:.2f} s wall, {t_cpu[-1]:.2f} s CPU)", flush=True)
        print(f"\n{root} ({len(t_wall)} recordings, frame {a.frame})")
        print("  | containers | views | median IoU before | after | IoU >= 0.5 before | after |")
        print("  |---|---|---|---|---|---|")
        order = sorted(res, key=lambda k: (k[0] not in ("all",), k[0].startswith("c"), str(k)))
        for grp in order:
            b, f = np.asarray(res[grp]["before"]), np.asarray(res[grp]["after"])
            name = ("opaque" if not grp[1] else "transparent") if grp[0] == "all" else \
                f"{grp[0]}{' (transparent)' if grp[1] else ' (opaque)'}"
            print(f"  | {name} | {len(b)} | {_med(b):.3f} | {_med(f):.3f} | {np.mean(b >= 0.5):.2f} | {np.mean(f >= 0.5):.2f} |")
        print(f"  transparent stage per frame: median {_med(t_wall):.3f} s wall, {_med(t_cpu):.3f} s CPU "
              f"(max {max(t_wall, default=float('nan')):.3f} / {max(t_cpu, default=float('nan')):.3f}); "
              f"segmenter before it {_med(t_seg):.3f} s wall ({len(t_seg)} not cached); "
              f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
