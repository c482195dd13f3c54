"""Regenerate the committed demo sample as another x86-64 CPU would (issue 9).

``python -m tests.fusion.another_cpu OUT REPORT.json``, started by
``tests/fusion/test_assets.py`` with :func:`environment` applied, writes the sample's
configuration to ``OUT`` and, to ``REPORT.json``, what the process actually ran with.

"Another CPU" is the union of what differs from one x86-64 machine to the next, as far as this
machine can pretend:

- numba kernels compiled for ``NUMBA_CPU_NAME=generic`` (SSE2, no FMA; numba then leaves the
  feature list empty, so nothing of the host's AVX-512 is used). numba's on-disk cache keys its
  entries by CPU name and feature list, so this neither loads nor replaces the host's entries.
- numpy with its AVX-512 dispatch targets disabled (``NPY_DISABLE_CPU_FEATURES``), OpenBLAS on
  its Haswell kernels (what an AVX2 machine such as an AMD Zen gets) and OpenCV without its
  AVX-512 code paths (``OPENCV_CPU_DISABLE``).
- Open3D's ray casting: its Embree is built with AVX and AVX2 kernels only (no AVX-512), so
  both kinds of machine run the same AVX2 code, but that code takes reciprocals with the
  hardware's approximate ``rcp`` refined once by Newton's step, and the approximation differs
  between vendors: the same ray meets the same triangle at a distance and barycentrics that may
  differ in the last bit. No switch selects another vendor's ``rcp``, so :func:`nudge_open3d_hits`
  moves half of the hits' distances and barycentrics by one unit in the last place (chosen by a
  hash of the value: deterministic, thread-safe). On the sample of 2bbe60f this flips the
  validity of 87 depth pixels of the first frame (a random half nudged: 142); the AMD EPYC of
  issue 9 flipped 144 there.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "assets" / "sample"


def sample_config() -> dict:
    """The keyword arguments of ``SynthConfig`` recorded in the committed sample's manifest."""
    manifest = json.loads((SAMPLE / "_gt" / "manifest.json").read_text())
    cfg = dict(manifest["config"])
    cfg["calib"] = REPO / cfg["calib"]
    cfg["audio_duration"] = tuple(cfg["audio_duration"])
    return cfg


def environment(base: dict[str, str]) -> dict[str, str]:
    """``base`` plus the variables that make numba, numpy, OpenBLAS and OpenCV take the code
    paths of an x86-64 CPU without AVX-512 (only those this machine has are switched off: numpy
    refuses to disable what it does not know)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    env = dict(base)
    env["NUMBA_CPU_NAME"] = "generic"
    env.pop("NUMBA_CPU_FEATURES", None)  # generic then means no features at all
    wide = [f for f in __cpu_dispatch__ if __cpu_features__.get(f) and ("AVX512" in f or f == "X86_V4")]
    if wide:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(wide)
    if __cpu_features__.get("AVX2") and __cpu_features__.get("FMA3"):
        env["OPENBLAS_CORETYPE"] = "Haswell"
    env["OPENCV_CPU_DISABLE"] = "AVX512F,AVX512CD,AVX512BW,AVX512DQ,AVX512VL,AVX512-SKX"
    return env


def _nudged(a, hit):
    """``a`` with half of its entries at ``hit`` moved by one ulp up or down (float32)."""
    import numpy as np

    a = np.array(a, dtype=np.float32, copy=True)
    h = (a.view(np.uint32) * np.uint32(2654435761)) >> np.uint32(30)  # Knuth's multiplicative hash
    hit = np.broadcast_to(hit.reshape(hit.shape + (1,) * (a.ndim - hit.ndim)), a.shape)
    up, down = hit & (h == 0), hit & (h == 1)
    a[up] = np.nextafter(a[up], np.float32(np.inf))
    a[down] = np.nextafter(a[down], np.float32(-np.inf))
    return a


def nudge_open3d_hits() -> dict[str, int]:
    """Replace ``open3d.t.geometry.RaycastingScene`` by a subclass whose ``cast_rays`` returns
    the hit distances and barycentrics of another vendor's ``rcp`` (see the module docstring).
    Returns live counters of the rays cast and the hits nudged."""
    import numpy as np
    import open3d as o3d

    counts = {"rays": 0, "hits": 0}
    base = o3d.t.geometry.RaycastingScene

    class OtherVendorRaycastingScene(base):
        def cast_rays(self, rays, *args, **kwargs):
            r = super().cast_rays(rays, *args, **kwargs)
            out = dict(r)
            t = r["t_hit"].numpy()
            hit = np.isfinite(t)
            counts["rays"] += int(t.size)
            counts["hits"] += int(hit.sum())
            out["t_hit"] = o3d.core.Tensor(_nudged(t, hit))
            out["primitive_uvs"] = o3d.core.Tensor(_nudged(r["primitive_uvs"].numpy(), hit))
            return out

    o3d.t.geometry.RaycastingScene = OtherVendorRaycastingScene
    return counts


def _openblas_kernels() -> list[str]:
    try:  # scikit-learn's dependency, not one of ours
        from threadpoolctl import threadpool_info
    except ImportError:
        return []
    return sorted({i.get("architecture", "?") for i in threadpool_info() if i.get("internal_api") == "openblas"})


def main(out: Path, report: Path) -> None:
    counts = nudge_open3d_hits()  # before the renderer is imported: it may bind the class early
    import numba
    import numpy as np
    from numpy._core._multiarray_umath import __cpu_features__

    from fusion.synth import SynthConfig, synthesize_recordings
    from recon.synthetic import _kernels

    # One process (views in two threads): the nudge lives in this process only.
    synthesize_recordings(out, SynthConfig(**sample_config()), progress=False, workers=1)
    kernel = next(v for v in vars(_kernels).values() if isinstance(v, numba.core.registry.CPUDispatcher))
    enabled = {k for k, v in __cpu_features__.items() if v}
    report.write_text(json.dumps({
        "numba_codegen": list(kernel.targetctx.codegen().magic_tuple()[1:]),
        "numpy_avx512_dispatch": sorted(f for f in np._core._multiarray_umath.__cpu_dispatch__
                                        if f in enabled and ("AVX512" in f or f == "X86_V4")),
        "openblas": _openblas_kernels(),
        "open3d": counts,
    }))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
