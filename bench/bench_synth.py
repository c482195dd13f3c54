"""Time `fillmass synth`: seconds per recording, split into rendering, audio and writing.

Usage: python bench/bench_synth.py [--n 3] [--frames 10] [--scale 1.0] [--calib DIR]
Prints a table; the target is <= 5 s per recording (4 views, 1280x720, 10 frames) on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fusion import synth
from fusion.synth import SynthConfig, synthesize_recordings


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=3)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--scale", type=float, default=1.0)
    p.add_argument("--calib", type=Path, default=None)
    args = p.parse_args()

    spent = {"render": 0.0, "audio": 0.0}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
        return wrapper

    synth.render_recording = timed("render", synth.render_recording)
    synth.synthesize_clip = timed("audio", synth.synthesize_clip)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        synthesize_recordings(Path(tmp) / "out", SynthConfig(n=args.n, n_frames=args.frames, scale=args.scale,
                                                             calib=args.calib), progress=False)
        total = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in (Path(tmp) / "out").rglob("*") if f.is_file())
    n = args.n
    w, h = round(1280 * args.scale), round(720 * args.scale)
    print(f"fillmass synth: {n} recordings, 4 views, {w}x{h}, {args.frames} frames")
    print(f"| stage | s / recording |\n|---|---|")
    print(f"| render (ray casting, sensor models) | {spent['render'] / n:.2f} |")
    print(f"| audio synthesis | {spent['audio'] / n:.2f} |")
    print(f"| writing (mp4, PNG, masks, meshes) and the rest | {(total - spent['render'] - spent['audio']) / n:.2f} |")
    print(f"| total | {total / n:.2f} |")
    print(f"set size: {size / 1e6:.1f} MB ({size / 1e6 / n:.1f} MB / recording)")


if __name__ == "__main__":
    main()
