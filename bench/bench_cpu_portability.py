"""How much the committed demo sample changes on another x86-64 CPU and under deliberate model
changes: the measurements behind the tolerances of tests/fusion/test_assets.py (issue 9).

Usage: python bench/bench_cpu_portability.py [--regressions]
(from the repository root, ../shared/data beside it). Regenerates assets/sample's configuration
here, and as another CPU would (tests/fusion/another_cpu.py, in a subprocess); with
--regressions also with 5 % more disparity, rgb or IR noise, a quarter more dropouts, a tenth
fewer invalid edge pixels, and another render seed. Prints, per case and stream, the worst frame's and
the whole sample's fraction of changed pixels (rgb / IR: channel values), the depth pixels that
became invalid / valid, and the test's verdict. Run it after a change of the generator that
regenerates the sample: the "another CPU" row must stay well inside the bounds, the
regressions well outside.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from tests.fusion import another_cpu  # noqa: E402
from tests.fusion.test_assets import (  # noqa: E402
    CHANGED_IN_SAMPLE,
    CHANGED_PER_FRAME,
    STREAMS,
    changed_pixels,
    compare_with_committed,
)

# Deliberate model changes, relative to the sensor the generator uses: (label, field, factor).
REGRESSIONS = (
    ("disparity noise x 1.05", "subpixel", 1.05),
    ("rgb noise x 1.05", "rgb_noise", 1.05),
    ("IR noise x 1.05", "ir_noise", 1.05),
    ("dropouts x 1.25", "dropout", 1.25),
    ("edge invalid x 0.9", "edge_invalid", 0.9),
)


def _here(out: Path, change: tuple[str, float] | None | str = "none") -> None:
    """The sample's configuration in this process (one worker); ``change``: (sensor field,
    factor), or None for another render seed."""
    import fusion.synth as fs
    from recon.synthetic.sensor import SensorConfig

    render = fs.render_recording
    if change is None:
        fs.render_recording = lambda scene, rig, *, rng, **kw: render(
            scene, rig, rng=np.random.default_rng([12345, 6789]), **kw)
    elif change != "none":
        def changed(scene, rig, **kw):  # the recording's own sensor, if the generator passes one
            sensor = kw.get("sensor") or SensorConfig()
            field, factor = change
            kw["sensor"] = dataclasses.replace(sensor, **{field: getattr(sensor, field) * factor})
            return render(scene, rig, **kw)

        fs.render_recording = changed
    try:
        fs.synthesize_recordings(out, fs.SynthConfig(**another_cpu.sample_config()), progress=False, workers=1)
    finally:
        fs.render_recording = render


def _row(name: str, out: Path) -> None:
    try:
        compare_with_committed(out)
        verdict = "pass"
    except AssertionError as e:
        verdict = "FAIL: " + (str(e).strip().splitlines() or ["(exact part)"])[0][:60]
    st = changed_pixels(out)
    cells = "".join(f" {100 * max(st[s]['frames'].values()):6.2f} {100 * st[s]['sample']:6.3f} |" for s in STREAMS)
    print(f"| {name:<24} |{cells} {st['depth']['lost']:5d} / {st['depth']['gained']:<5d} | {verdict} |", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--regressions", action="store_true")
    args = p.parse_args()
    print(f"bounds: {100 * CHANGED_PER_FRAME:.1f} % of a frame, {100 * CHANGED_IN_SAMPLE:.1f} % of the sample\n")
    head = "".join(f" {s} frame % / sample % |" for s in STREAMS)
    print(f"| case                     |{head} depth lost / gained | test |")
    print("|---|" + "---|" * len(STREAMS) + "---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "here"
        _here(out)
        _row("this CPU", out)
        out = Path(tmp) / "other"
        subprocess.run([sys.executable, "-m", "tests.fusion.another_cpu", str(out), str(Path(tmp) / "cpu.json")],
                       cwd=REPO, env=another_cpu.environment(dict(os.environ)), check=True)
        _row("another CPU (emulated)", out)
        if args.regressions:
            for i, (name, field, factor) in enumerate(REGRESSIONS):
                out = Path(tmp) / f"r{i}"
                _here(out, (field, factor))
                _row(name, out)
            out = Path(tmp) / "seed"
            _here(out, None)
            _row("another render seed", out)


if __name__ == "__main__":
    main()
