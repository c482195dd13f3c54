"""The README's picture of the viewer: ``fillmass view`` on the demo sample, in headless Chromium.

    python bench/screenshot_viewer.py                       # runs the pipeline on assets/sample first
    python bench/screenshot_viewer.py --results DIR --id 1  # or shows existing results

Without ``--results`` it runs ``fusion.pipeline.run_pipeline`` on the root into a temporary
folder (what ``fillmass estimate`` does) and shows that run's results, so the fitted meshes in
the picture are the estimators' own. It prints what the viewer reported (estimators without a
mesh, notes), the pixel statistics of the 3D canvas, and writes a small palette PNG.

Needs Chromium (Debian: ``apt-get install chromium``). The scene is lit by viser's directional
lights (``lighting="lights"``): software WebGL takes tens of seconds to prefilter its
environment map.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=REPO / "assets" / "sample")
    ap.add_argument("--results", type=Path, default=None, help="results folder (default: run the pipeline)")
    ap.add_argument("--id", default="2", help="recording (the sample's 2 stands on the table)")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "viewer.png")
    ap.add_argument("--size", default="1280x800")
    ap.add_argument("--settle", type=float, default=5.0)
    ap.add_argument("--distance", type=float, default=0.85, help="camera distance from the container, m")
    ap.add_argument("--max-points", type=int, default=120_000)
    ap.add_argument("--colors", type=int, default=128, help="palette size of the PNG (0: full colour)")
    args = ap.parse_args()

    from PIL import Image

    from fusion.viewer import ViewerApp, start_server
    from fusion.viewer_screenshot import png_stats, screenshot

    w, h = (int(x) for x in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory(prefix="fillmass-shot-") as tmp:
        results = args.results
        if results is None:
            from fusion.pipeline import PipelineConfig, PipelineError, run_pipeline

            t0 = time.perf_counter()
            out_csv = Path(tmp) / "submission.csv"
            try:
                rep = run_pipeline(args.root, out_csv, PipelineConfig(), progress=False)
                print(f"pipeline on {args.root}: {rep.summary()} ({time.perf_counter() - t0:.1f} s)")
            except PipelineError as e:
                print(f"pipeline failed ({e}); the viewer shows the recordings only")
            results = Path(tmp)  # the viewer finds submission.csv.cache/<id>.json inside
        server = start_server("127.0.0.1", 0)
        try:
            app = ViewerApp(server, args.root, results=results, recording=args.id, max_points=args.max_points,
                            lighting="lights")
            if args.frame:
                app.gui_frame.value = args.frame
            app._aim_camera(distance=args.distance)
            fits = app.result.estimators if app.result is not None else {}
            print(f"recording {app.rec.id}: nodes {', '.join(sorted(app.node_names()))}")
            print("estimators: " + ("; ".join(f"{n} ({f.status}{': ' + f.reason if f.reason else ''}"
                                               f"{', mesh' if f.mesh is not None else ', no mesh: ' + f.mesh_note})"
                                               for n, f in fits.items()) or "none"))
            for n in app.problems:
                print(f"  note: {n}")
            raw = Path(tmp) / "viewer-raw.png"
            t0 = time.perf_counter()
            screenshot(f"http://127.0.0.1:{server.get_port()}/", raw, size=(w, h), settle=args.settle,
                       ready=f"document.body.innerText.includes('{app.rec.id}')", timeout=120)
            print(f"screenshot in {time.perf_counter() - t0:.1f} s")
            app.close()
        finally:
            server.stop()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with Image.open(raw) as im:
            im = im.convert("RGB")
            if args.colors:
                im = im.quantize(colors=args.colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            im.save(args.out, optimize=True)
        canvas = png_stats(args.out, box=(0, 0, w - 440, h))
        print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")
        print("3D canvas pixels: " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                              for k, v in canvas.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
