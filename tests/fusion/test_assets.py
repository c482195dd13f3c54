"""The committed demo sample is what the generator writes for its recorded configuration, on this
CPU and on another x86-64 CPU (issue 9)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from fusion.ccm import list_recordings
from fusion.synth import SynthConfig, synthesize_recordings

from ..conftest import REPO
from . import another_cpu

SAMPLE = REPO / "assets" / "sample"

# Bounds on the pixels a CPU may change, per frame and over the whole sample (3 recordings x 4
# views x 2 frames of 640x360). Measured by bench/bench_cpu_portability.py, worst frame / sample,
# for the sample regenerated as another CPU would (tests/fusion/another_cpu.py), with the
# generator of 2bbe60f and with its sensor rework (fitted to CCM id12):
#   depth 0.67 % / 0.14 % and 0.22 % / 0.06 %, rgb values 0.15 % / 0.03 % and 0.10 % / 0.01 %,
#   ir1 0.08 % / 0.01 % and 0.11 % / 0.01 %, ir2 0.04 % / 0.002 % and 0.05 % / 0.01 %; with the
#   sensor refit of issue 11 (no random invalid edge pixels, dropout 1e-4, subpixel 0.028): depth
#   0.23 % / 0.03 % (99 lost, 78 gained), rgb 0.07 % / 0.007 %, ir1 0.10 % / 0.015 %, ir2 0.12 % / 0.013 %.
# The AMD EPYC of issue 9 adds its own differences to the emulated ones when it runs that test,
# hence the margin. A changed model changes far more (the same two generators): 5 % more
# disparity noise 51 % / 32 % and 18 % / 10 % of the depth pixels, 5 % more rgb noise 46 % / 25 %
# and 46 % / 33 % of rgb's values, 4-5 % more IR noise 49 % / 41 % and 57 % / 44 % of ir1's, another
# render seed 97 % / 86 % and 98 % / 91 % of the depth. What the bounds cannot see: a change of a
# rate as small as what a CPU moves, e.g. flying pixels 0.50 -> 0.45 at 2bbe60f (0.07 % of a
# frame, flips balanced) or a quarter more of the rework's 5e-5 dropouts (31 pixels of the
# sample); test_render's statistics own those. Rerun the bench after a change of the generator.
CHANGED_PER_FRAME = 0.03
CHANGED_IN_SAMPLE = 0.01
STREAMS = ("depth", "rgb", "ir1", "ir2")


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _assert_json_close(a, b, where: str) -> None:
    """Same structure, strings and integers; floats to 1e-9 relative (1e-12 absolute near 0),
    angles (``*_deg``) to 1e-6 degrees: float64 inputs that differ in their last bit, amplified
    in derived values (measured: 3e-12 relative for the rig's centre errors). An angle from an
    arccos near 1 resolves only sqrt(2 eps) = 1.5e-8 rad = 8.5e-7 degrees (measured between CPUs:
    1.3e-10 degrees, 7.6e-9 relative, for a rotation error of 0.017 degrees)."""
    assert type(a) is type(b) or {type(a), type(b)} <= {int, float}, where
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            _assert_json_close(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_json_close(x, y, f"{where}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        close = math.isclose(a, b, abs_tol=1e-6) if where.endswith("_deg") else \
            math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
        assert close, (where, a, b)
    else:
        assert a == b, (where, a, b)


def _assert_ground_truth(fresh: Path) -> None:
    import trimesh

    for gt in sorted(p for p in (SAMPLE / "_gt").iterdir() if p.is_dir()):
        new = fresh / "_gt" / gt.name
        for m in sorted((gt / "masks").iterdir()):
            assert (new / "masks" / m.name).read_bytes() == m.read_bytes(), f"{gt.name}/masks/{m.name}"
        a, b = np.load(gt / "container_poses.npy"), np.load(new / "container_poses.npy")
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12, err_msg=f"{gt.name}/container_poses.npy")
        _assert_json_close(json.loads((gt / "scene.json").read_text()),
                           json.loads((new / "scene.json").read_text()), f"{gt.name}/scene.json")
        for ply in sorted(gt.glob("*.ply")):
            ma, mb = (trimesh.load(p, process=False) for p in (ply, new / ply.name))
            np.testing.assert_array_equal(mb.faces, ma.faces, err_msg=f"{gt.name}/{ply.name}")
            # float32 vertices: one or two ulps, from float64 inputs that may differ in their last bit
            np.testing.assert_allclose(mb.vertices, ma.vertices, rtol=2**-22, atol=1e-12,
                                       err_msg=f"{gt.name}/{ply.name}")


def _assert_exact(fresh: Path) -> None:
    """Everything but the image streams' pixels: equal, or within float64 rounding."""
    cfg = another_cpu.sample_config()
    assert _files(fresh) == _files(SAMPLE)
    assert (fresh / "annotation.csv").read_text() == (SAMPLE / "annotation.csv").read_text()
    _assert_ground_truth(fresh)
    committed, new = list_recordings(SAMPLE), list_recordings(fresh)
    assert not committed.errors and not new.errors and len(committed) == len(new) == cfg["n"]
    for a, b in zip(committed.recordings, new.recordings):
        assert a.id == b.id and a.views == b.views
        sa, sb = a.audio(), b.audio()
        assert sa.rate == sb.rate
        np.testing.assert_array_equal(sb.samples, sa.samples, err_msg=f"{a.id} audio")
        for view in a.views:
            va, vb = a.rig[view], b.rig[view]
            assert va.has_extrinsics == vb.has_extrinsics
            for imager, ia in va.intrinsics.items():
                ib = vb.intrinsics[imager]
                assert (ia.width, ia.height) == (ib.width, ib.height)
                np.testing.assert_allclose(ib.K, ia.K, rtol=1e-12, atol=0)
                np.testing.assert_allclose(ib.dist, ia.dist, rtol=1e-12, atol=1e-15)
                if va.has_extrinsics:
                    for x, y in zip(va.extrinsics[imager], vb.extrinsics[imager]):
                        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12)
            for stream in STREAMS:
                assert a.frame_count(view, stream) == b.frame_count(view, stream) == cfg["n_frames"]


def changed_pixels(fresh: Path, committed: Path = SAMPLE) -> dict[str, dict]:
    """Per stream: ``frames`` (``(recording, view, frame)`` -> fraction of the frame's pixels, or
    of rgb / IR channel values, that differ), ``sample`` (the fraction over all frames), and for
    depth the pixels that became invalid (``lost``) and valid (``gained``). A depth pixel
    differs when its validity or its value does."""
    stats = {s: {"frames": {}, "changed": 0, "pixels": 0} for s in STREAMS}
    for a, b in zip(list_recordings(committed).recordings, list_recordings(fresh).recordings):
        for view in a.views:
            for stream, st in stats.items():
                for k in range(a.frame_count(view, stream)):
                    x, y = a.frame(view, stream, k), b.frame(view, stream, k)
                    assert x.shape == y.shape and x.dtype == y.dtype, (a.id, view, stream, k)
                    if stream == "depth":
                        nx, ny = np.isnan(x), np.isnan(y)
                        st["lost"] = st.get("lost", 0) + int((~nx & ny).sum())
                        st["gained"] = st.get("gained", 0) + int((nx & ~ny).sum())
                        changed = int(((nx != ny) | (~nx & ~ny & (x != y))).sum())
                    else:
                        changed = int((x != y).sum())
                    st["frames"][(a.id, view, k)] = changed / x.size
                    st["changed"] += changed
                    st["pixels"] += x.size
    for st in stats.values():
        st["sample"] = st["changed"] / st["pixels"]
    return stats


def compare_with_committed(fresh: Path) -> dict[str, dict]:
    """Assert that the sample regenerated in ``fresh`` is the committed one, up to what another
    x86-64 CPU may change (see :func:`test_committed_sample_regenerates`); returns
    :func:`changed_pixels`."""
    _assert_exact(fresh)
    stats = changed_pixels(fresh)
    for stream, st in stats.items():
        (rid, view, k), worst = max(st["frames"].items(), key=lambda kv: kv[1])
        assert worst <= CHANGED_PER_FRAME, f"{rid} {view} {stream} frame {k}: {worst:.2%} changed"
        assert st["sample"] <= CHANGED_IN_SAMPLE, f"{stream}: {st['sample']:.3%} of the sample changed"
    # A CPU moves a value across a threshold as often one way as the other: the depth pixels it
    # invalidates and validates balance (measured: 916 and 860 at 2bbe60f, 366 and 368 with the
    # sensor rework). A changed validity model does not (a quarter more dropouts at 2bbe60f: 967
    # lost, none gained; a tenth fewer invalid edge pixels in the rework: 1 lost, 148 gained).
    # Allowed: a 5-sigma imbalance plus a quarter of the flips, for a CPU whose rounding leans
    # one way.
    lost, gained = stats["depth"]["lost"], stats["depth"]["gained"]
    flips = lost + gained
    assert abs(lost - gained) <= 0.25 * flips + 5 * math.sqrt(flips), f"depth validity: {lost} lost, {gained} gained"
    return stats


def test_committed_sample_regenerates(shared_data, tmp_path):
    """What "reproducible" means for the sample: the generator's discrete outcomes are exact on
    any CPU, its continuous ones within what floating point may differ by.

    Exact: the file list, ``annotation.csv``, the audio samples, the masks (which object a ray
    meets, not how far: they came out identical under every emulated CPU, perturbed hit
    distances included), frame counts, image sizes and dtypes. Within rounding: the float64 ground truth and
    calibration (poses, intrinsics, extrinsics to 1e-12, the scene parameters to 1e-9 relative
    and angles to 1e-6 degrees; OpenBLAS's kernels, picked per CPU, change them in the last bit)
    and the float32 mesh vertices (2 ulps).

    Within a tolerance: depth, rgb and IR. A hit distance that differs in its last bit can move
    a depth pixel across a validity threshold (range, depth edge, stereo occlusion) or to another
    1 mm step or, through a flying pixel or the registration to rgb, to another surface's depth:
    on another CPU a few pixels differ, by up to the whole depth range, while the rest are
    identical. So the test bounds how many pixels change (``CHANGED_PER_FRAME`` of any frame,
    ``CHANGED_IN_SAMPLE`` of the sample), not by how much, and asks the validity flips to
    balance; images likewise (a changed pixel also changes the mp4 encoding of its block).

    The sample was written by one process (manifest ``"workers": 1``); two worker processes must
    write the same files. :func:`test_committed_sample_regenerates_on_another_cpu` covers the
    other kind of machine.
    """
    manifest = json.loads((SAMPLE / "_gt" / "manifest.json").read_text())
    assert manifest["config"]["calib"] == "../shared/data/ccm_id12_0000/calib"
    assert manifest["workers"] == 1
    out = tmp_path / "sample"
    synthesize_recordings(out, SynthConfig(**another_cpu.sample_config()), progress=False, workers=2)
    compare_with_committed(out)


def test_committed_sample_regenerates_on_another_cpu(shared_data, tmp_path):
    """The same check for the sample regenerated as an x86-64 CPU without AVX-512 (or of another
    vendor) would write it: numba kernels compiled for a generic CPU, numpy / OpenBLAS / OpenCV
    on their AVX2 code paths, Open3D's hits perturbed as another vendor's ``rcp`` perturbs them
    (``tests/fusion/another_cpu.py``), in a subprocess, so that ``make test`` covers both kinds
    of machine on either."""
    out, report = tmp_path / "sample", tmp_path / "cpu.json"
    env = another_cpu.environment(dict(os.environ))
    proc = subprocess.run([sys.executable, "-m", "tests.fusion.another_cpu", str(out), str(report)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    ran = json.loads(report.read_text())
    assert ran["numba_codegen"] == ["generic", ""], ran  # the cache key too: no host code reused
    assert ran["numpy_avx512_dispatch"] == [], ran
    assert ran["open3d"]["hits"] > 0, ran  # the perturbed ray casting was used
    compare_with_committed(out)
