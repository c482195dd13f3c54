"""CCM calibration pickles: one file per view, read into a :class:`~calib.camera.View`.

Format (as found in the real CCM files): a list whose item 0 maps ``rgb``, ``ir1``, ``ir2`` to a
3x3 camera matrix, and item 1 maps the same keys to ``{"rvec": 3x3 rotation matrix (despite the
name), "tvec": 3x1 translation (m), "projMatrix": K [R|t]}``, world to camera, or is ``None`` when
the view has no extrinsics. Some files carry two more items (pixel coordinates) that nothing
reads. The files were written by Python 2, hence latin1 unpickling. No distortion is stored.

Calibration files come with datasets from elsewhere, and a pickle can name any Python callable:
they are read by a restricted unpickler that builds only lists, dicts, strings, numbers and numpy
arrays (:data:`PICKLE_GLOBALS`); any other global is refused, before anything is called.
"""

from __future__ import annotations

import _codecs
import io
import pickle
from pathlib import Path

import numpy as np

from .camera import Intrinsics, View

__all__ = [
    "CalibrationFileError",
    "read_ccm_calibration",
    "write_ccm_calibration",
    "CCM_IMAGERS",
    "CCM_IMAGE_SIZE",
    "PICKLE_GLOBALS",
]

CCM_IMAGERS = ("rgb", "ir1", "ir2")
"""Imager names of a CCM view."""

CCM_IMAGE_SIZE = (1280, 720)
"""(width, height) of every CCM imager; the pickles do not store it."""


class CalibrationFileError(ValueError):
    """A calibration file is missing, unreadable or of the wrong layout.

    Attributes
    ----------
    path : Path
        The offending file.
    """

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def _latin1_encode(obj, encoding="latin1", errors="strict"):
    """``_codecs.encode`` as protocol-2 pickles use it for bytes (latin1 only, nothing else)."""
    if not isinstance(obj, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
        raise pickle.UnpicklingError(f"refused global _codecs.encode with encoding {encoding!r}")
    return _codecs.encode(obj, "latin1")


PICKLE_GLOBALS: dict[tuple[str, str], object] = {
    # numpy arrays: _reconstruct(ndarray, shape, dtype) then ndarray.__setstate__; numpy 1.x
    # wrote "numpy.core" (every real CCM file), numpy 2 writes "numpy._core".
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    # numpy arrays in protocol-5 pickles (pickle.HIGHEST_PROTOCOL): the array's bytes, dtype and
    # shape, in band; an object dtype cannot be built from a buffer (numpy refuses it)
    ("numpy.core.numeric", "_frombuffer"): np._core.numeric._frombuffer,
    ("numpy._core.numeric", "_frombuffer"): np._core.numeric._frombuffer,
    # numpy scalars (np.float64 values)
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    # bytes in protocol-2 pickles, as write_ccm_calibration writes them
    ("_codecs", "encode"): _latin1_encode,
}
"""The only globals a calibration pickle may name: what the real CCM files (numpy arrays, protocol
0) and :func:`write_ccm_calibration` (protocol 2) hold, found by listing the globals of every real
file in ../shared/data."""


class _RefusedGlobal(pickle.UnpicklingError):
    pass


class _CalibrationUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        try:
            return PICKLE_GLOBALS[(module, name)]
        except KeyError:
            raise _RefusedGlobal(f"refused global {module}.{name}") from None


def _unpickle(path: Path):
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CalibrationFileError(path, f"cannot read ({e.strerror or e})") from e
    try:
        return _CalibrationUnpickler(io.BytesIO(data), encoding="latin1").load()
    except _RefusedGlobal as e:
        raise CalibrationFileError(
            path, f"{e}: a calibration pickle may hold only lists, dicts, strings, numbers and "
                  "numpy arrays; not loaded (nothing in it was run)") from e
    except Exception as e:  # pickle raises many types on corrupt data
        raise CalibrationFileError(path, f"not a readable pickle ({type(e).__name__}: {e})") from e


def _matrix(path: Path, value, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise CalibrationFileError(path, f"{what} is not numeric") from e
    if arr.size != int(np.prod(shape)):
        raise CalibrationFileError(path, f"{what} has shape {arr.shape}, expected {shape}")
    arr = arr.reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise CalibrationFileError(path, f"{what} has non-finite values")
    return arr


def read_ccm_calibration(
    path: str | Path,
    *,
    name: str | None = None,
    image_size: tuple[int, int] = CCM_IMAGE_SIZE,
    check_projection: bool = True,
) -> View:
    """Read one CCM calibration pickle.

    Parameters
    ----------
    path : str or Path
        ``*_calib.pickle`` file.
    name : str, optional
        View name; by default taken from a ``c<N>`` token of the file name.
    image_size : (int, int)
        (width, height) of the imagers, which the file does not store.
    check_projection : bool
        Check that ``projMatrix`` equals ``K [R|t]`` when present.

    Returns
    -------
    view : View
        With ``extrinsics=None`` when the file has none.

    Raises
    ------
    CalibrationFileError
        Naming the file and what is wrong with it.
    """
    path = Path(path)
    data = _unpickle(path)
    if not isinstance(data, (list, tuple)) or len(data) not in (2, 4):
        kind = type(data).__name__
        n = len(data) if isinstance(data, (list, tuple)) else "-"
        raise CalibrationFileError(path, f"expected a list of 2 or 4 items, got {kind} of {n}")
    intr_raw, extr_raw = data[0], data[1]
    if not isinstance(intr_raw, dict) or not set(CCM_IMAGERS) <= set(intr_raw):
        raise CalibrationFileError(path, f"item 0 must map {CCM_IMAGERS} to 3x3 matrices")
    width, height = image_size
    intrinsics = {
        k: Intrinsics(K=_matrix(path, intr_raw[k], (3, 3), f"K[{k}]"), width=width, height=height)
        for k in CCM_IMAGERS
    }
    extrinsics = None
    if extr_raw is not None:
        if not isinstance(extr_raw, dict) or not set(CCM_IMAGERS) <= set(extr_raw):
            raise CalibrationFileError(path, f"item 1 must be None or map {CCM_IMAGERS} to poses")
        extrinsics = {}
        for k in CCM_IMAGERS:
            e = extr_raw[k]
            if not isinstance(e, dict) or "rvec" not in e or "tvec" not in e:
                raise CalibrationFileError(path, f"extrinsics of {k} lack rvec/tvec")
            R = _matrix(path, e["rvec"], (3, 3), f"rvec[{k}]")
            t = _matrix(path, e["tvec"], (3,), f"tvec[{k}]")
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
                raise CalibrationFileError(path, f"rvec[{k}] is not a rotation matrix")
            # Re-orthonormalise: the files store 8 significant digits.
            U, _, Vt = np.linalg.svd(R)
            R = U @ Vt
            if check_projection and "projMatrix" in e:
                P = _matrix(path, e["projMatrix"], (3, 4), f"projMatrix[{k}]")
                P_exp = intrinsics[k].K @ np.column_stack([R, t])
                if not np.allclose(P, P_exp, rtol=1e-4, atol=1e-3 * np.abs(P).max()):
                    raise CalibrationFileError(path, f"projMatrix[{k}] differs from K[R|t]")
            extrinsics[k] = (R, t)
    if name is None:
        tokens = [s for s in path.stem.split("_") if len(s) >= 2 and s[0] == "c" and s[1:].isdigit()]
        name = tokens[-1] if tokens else path.stem
    try:
        return View(name=name, intrinsics=intrinsics, extrinsics=extrinsics)
    except ValueError as e:
        raise CalibrationFileError(path, str(e)) from e


def write_ccm_calibration(path: str | Path, view: View) -> None:
    """Write a view as a CCM calibration pickle (2 items; latin1-compatible protocol 2).

    Parameters
    ----------
    path : str or Path
    view : View
        Must have the imagers ``rgb``, ``ir1``, ``ir2``.
    """
    missing = set(CCM_IMAGERS) - set(view.intrinsics)
    if missing:
        raise ValueError(f"view {view.name} lacks imagers {sorted(missing)} for a CCM pickle")
    intr = {k: np.array(view.intrinsics[k].K) for k in CCM_IMAGERS}
    extr = None
    if view.extrinsics is not None:
        extr = {}
        for k in CCM_IMAGERS:
            cam = view.camera(k)
            extr[k] = {
                "rvec": np.array(cam.R),
                "tvec": np.array(cam.t).reshape(3, 1),
                "projMatrix": cam.projection_matrix,
            }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump([intr, extr], f, protocol=2)
