"""Time `fillmass synth`: seconds per recording, split into stages, and the set size.

Usage: python bench/bench_synth.py [--n 8] [--frames 10] [--scale 1.0] [--calib DIR] [--workers 2]
Prints a table; the target is <= 5 s per recording (4 views, 1280x720, 10 frames) on 2 cores,
i.e. the wall time of the whole set divided by its size. That includes each worker process's
start-up (~4 s: imports, loading the compiled kernels, first allocations), so a small set reads
higher than a large one (here 4.4-4.6 s for 8, 4.3 s for 16).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from fusion.synth import SynthConfig, synthesize_recordings


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--calib", type=Path, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        synthesize_recordings(out, SynthConfig(n=args.n, seed=args.seed, n_frames=args.frames, scale=args.scale,
                                               calib=args.calib), progress=False, workers=args.workers)
        total = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
        stages = json.loads((out / "_gt" / "manifest.json").read_text())["seconds_per_recording"]
    n = args.n
    w, h = round(1280 * args.scale), round(720 * args.scale)
    print(f"fillmass synth: {n} recordings, 4 views, {w}x{h}, {args.frames} frames, {args.workers} worker process(es), "
          f"{os.cpu_count()} cores, load before {os.getloadavg()[0]:.2f}")
    print("| stage (inside one worker) | s / recording |\n|---|---|")
    for key, label in (("scene", "scene drawing"), ("render", "render (ray casting, sensor models)"),
                       ("audio", "audio synthesis"), ("write", "writing (mp4, PNG, masks, meshes)")):
        print(f"| {label} | {np.mean([s[key] for s in stages]):.2f} |")
    print(f"| one recording in one worker | {np.mean([sum(s.values()) for s in stages]):.2f} |")
    print(f"| **wall time of the set / n** (incl. process start-up) | **{total / n:.2f}** |")
    print(f"set size: {size / 1e6:.1f} MB ({size / 1e6 / n:.1f} MB / recording)")


if __name__ == "__main__":
    main()
