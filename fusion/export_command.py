"""``fillmass export``: a recording's fitted container and filling, written for simulators.

The fit comes from the pipeline's per-recording results (``--results DIR``: the JSON files of
``fusion.pipeline``'s cache, ``DIR/<id>.json``) or, without it, from running
``fusion.pipeline.process_recording`` on the recording. A fit is an estimator's
``recon.primitives`` shape (``"primitive"`` in its capacity summary, see
:func:`recon.simexport.primitive_to_dict`) with the wall and bottom thickness it assumed; the
filling's level and type come from the sound (the result's ``audio``) unless given. Geometry,
mass properties and writers are :mod:`recon.simexport` (its docstring documents units and frames).

A recording without a fit fails with the reason and writes nothing.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

__all__ = ["Export", "ExportFit", "fit_from_result", "read_result", "export_recording"]

FillingName = Literal["none", "pasta", "rice", "water"]

FILLING_RGBA = {"none": (0.0, 0.0, 0.0, 0.0), "pasta": (0.93, 0.78, 0.35, 1.0),
                "rice": (0.95, 0.93, 0.86, 1.0), "water": (0.25, 0.45, 0.9, 0.7)}
"""Display colours of the fillings in the exported files."""


@dataclass(frozen=True)
class ExportFit:
    """The fit chosen for export.

    Attributes
    ----------
    primitive : recon.primitives shape (posed in the world)
    estimator : str
    wall, bottom : float
        Wall and bottom thickness, m.
    fill_fraction : float or None
        From the sound's level (CCM fractions), None when the result has no audio estimate.
    filling_type : str or None
    """

    primitive: Any
    estimator: str
    wall: float
    bottom: float
    fill_fraction: float | None
    filling_type: str | None
    lid: bool = False


class NoFitError(ValueError):
    """The recording has no fit to export; the message is the reason."""


def read_result(results: Path, rid: str) -> dict:
    """The pipeline's result for recording ``rid`` from a results folder (a cache entry or a bare
    ``RecordingResult`` JSON). Raises :class:`NoFitError` naming the file and what is wrong."""
    results = Path(results)
    if not results.is_dir():
        raise NoFitError(f"results folder {results} not found")
    path = results / (rid.replace("/", "__") + ".json")
    if not path.is_file():
        have = sorted(p.name for p in results.glob("*.json"))[:5]
        raise NoFitError(f"no result for recording {rid} in {results} (expected {path.name}; "
                         f"found {', '.join(have) if have else 'no JSON files'})")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise NoFitError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    if isinstance(doc, dict) and "format" in doc:
        from .pipeline import _CACHE_VERSION, CACHE_FORMAT

        if doc.get("format") != CACHE_FORMAT or not isinstance(doc.get("result"), dict):
            raise NoFitError(f"{path}: not a fillmass pipeline result (format {doc.get('format')!r})")
        if doc.get("version") != _CACHE_VERSION:
            raise NoFitError(f"{path}: pipeline result version {doc.get('version')!r}, this fillmass "
                             f"reads {_CACHE_VERSION} (re-run the pipeline)")
        doc = doc["result"]
    if not isinstance(doc, dict) or "capacity" not in doc:
        raise NoFitError(f"{path}: not a pipeline result (no 'capacity')")
    if str(doc.get("id", rid)) != rid:
        raise NoFitError(f"{path}: holds recording {doc.get('id')!r}, not {rid}")
    return doc


def _walls(est: dict, prim: Any, wall: float, bottom: float, lid: bool) -> tuple[float, float, bool]:
    """(wall, bottom, lid) of a fit: the summary's own, else those ``recon.capacity`` assumed for
    its ``kind`` (its boxes are closed, the lid as thick as the walls), else the defaults given."""
    if "wall" in est and "bottom" in est:
        return float(est["wall"]), float(est["bottom"]), bool(est.get("lid", lid))
    kind = est.get("kind")
    if kind:
        try:
            from recon.capacity import DEFAULT_WALLS
        except ImportError:
            DEFAULT_WALLS = {}
        if type(prim).__name__ == "Box" and "box" in DEFAULT_WALLS:
            w, b = DEFAULT_WALLS["box"]
            return float(w), float(b), True
        key = kind if kind in DEFAULT_WALLS else "round"
        if key in DEFAULT_WALLS:
            w, b = DEFAULT_WALLS[key]
            return float(w), float(b), lid
    return wall, bottom, lid


def fit_from_result(result: dict, *, estimator: str | None = None, wall: float = 0.002,
                    bottom: float = 0.005, lid: bool = False) -> ExportFit:
    """The fit to export from a pipeline result (``RecordingResult.to_json()``).

    Parameters
    ----------
    result : dict
    estimator : str, optional
        Which estimator's fit; by default the first that succeeded with a primitive.
    wall, bottom : float
        Thickness, m, where the estimator's summary records neither its own nor its ``kind``
        (then ``recon.capacity.DEFAULT_WALLS`` of that kind, what its capacity assumed).
    lid : bool
        Boxes: closed at the top, where the summary does not say.

    Raises
    ------
    NoFitError
        With the reason: the recording failed, the capacity was not estimated, or no estimator
        recorded a fitted primitive.
    """
    from recon.simexport import ExportError, primitive_from_dict

    from .mass import FILLING_DENSITIES, FILLING_TYPES, LEVEL_FRACTIONS

    if result.get("error"):
        raise NoFitError(f"the pipeline could not process the recording: {result['error']}")
    caps = result.get("capacity") or {}
    if not isinstance(caps, dict):
        raise NoFitError("malformed result: 'capacity' is not a mapping")
    if estimator is not None:
        if estimator not in caps:
            raise NoFitError(f"no estimate by {estimator!r} (have: {', '.join(caps) or 'none'})")
        candidates = {estimator: caps[estimator]}
    else:
        candidates = caps
    reasons = []
    for name, est in candidates.items():
        if not isinstance(est, dict):
            reasons.append(f"{name}: malformed summary")
            continue
        if est.get("status") != "ok":
            reasons.append(f"{name}: {est.get('reason') or 'failed'}")
            continue
        if not est.get("primitive"):
            reasons.append(f"{name}: no fitted primitive recorded (a pipeline result without primitives)")
            continue
        try:
            prim = primitive_from_dict(est["primitive"])
        except ExportError as e:
            reasons.append(f"{name}: {e}")
            continue
        audio = result.get("audio") or {}
        frac = ftype = None
        if "filling_level" in audio and "filling_type" in audio:
            level, code = int(audio["filling_level"]), int(audio["filling_type"])
            if 0 <= level < len(LEVEL_FRACTIONS) and 0 <= code < len(FILLING_TYPES):
                ftype = FILLING_TYPES[code]
                frac = LEVEL_FRACTIONS[level] if FILLING_DENSITIES[ftype] > 0 else 0.0
        w, b, closed = _walls(est, prim, wall, bottom, lid)
        return ExportFit(prim, str(est.get("estimator", name)), w, b, frac, ftype, closed)
    if not candidates:
        task = (result.get("tasks") or {}).get("capacity") or {}
        raise NoFitError(f"no capacity estimate: {task.get('reason') or 'the result holds none'}")
    raise NoFitError("no fitted container (" + "; ".join(reasons) + ")")


def export_recording(
    fit: ExportFit,
    out: Path,
    *,
    format: str,
    name: str = "container",
    level: float | None = None,
    filling: str | None = None,
    material_density: float = 1000.0,
    container_mass: float | None = None,
    frame: Literal["container", "world"] = "container",
    max_hulls: int = 16,
    coacd_threshold: float = 0.08,
    overwrite: bool = False,
    source: dict | None = None,
):
    """Build and write one fit (see :class:`Export` for the options); returns (SimContainer, files)."""
    from recon.simexport import build_sim_container, shell_from_primitive, write_sim_container

    from .mass import FILLING_DENSITIES

    ftype = filling if filling is not None else (fit.filling_type or "none")
    frac = level if level is not None else (fit.fill_fraction or 0.0)
    if ftype == "none":
        frac = 0.0
    shell = shell_from_primitive(fit.primitive, wall=fit.wall, bottom=fit.bottom, lid=fit.lid)
    sc = build_sim_container(
        shell, pose=fit.primitive.pose, fill_fraction=frac, filling_density=FILLING_DENSITIES[ftype],
        material_density=material_density, container_mass=container_mass, max_hulls=max_hulls,
        collision="coacd" if format in ("urdf", "mjcf", "sdf") else "none",
        coacd_threshold=coacd_threshold, name=name, filling_rgba=FILLING_RGBA[ftype],
        source=dict(source or {}, estimator=fit.estimator, wall=fit.wall, bottom=fit.bottom,
                    filling_type=ftype),
    )
    files = write_sim_container(sc, out, format=format, frame=frame, overwrite=overwrite)  # type: ignore[arg-type]
    return sc, files


@dataclass(frozen=True)
class Export:
    """Write a recording's fitted container (solid walls) and filling for a simulator or a mesh tool."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root holding the recording."""
    id: str
    """Recording id (e.g. 3 or 000003; CCM 2020: <container>/<name>)."""
    out: Path
    """Folder to write (must not exist or be empty, unless --overwrite)."""
    format: Literal["obj", "stl", "glb", "ply", "urdf", "mjcf", "sdf"] = "mjcf"
    """Mesh files (obj, stl, glb, ply) or a simulator model with collision hulls (urdf, mjcf, sdf)."""
    results: Path | None = None
    """The pipeline's per-recording results folder (its cache: <id>.json); without it the
    pipeline runs on the recording."""
    estimator: str | None = None
    """Whose fit to export (default: the first estimator that succeeded)."""
    wall: float = 0.002
    """Wall thickness, m, where the fit does not record one."""
    bottom: float = 0.005
    """Bottom thickness, m, where the fit does not record one."""
    lid: bool = False
    """Boxes: closed by a lid as thick as the walls, where the fit does not say."""
    level: float | None = None
    """Filling volume as a fraction of the capacity (default: the sound's level, 0 / 0.5 / 0.9)."""
    filling: FillingName | None = None
    """Filling type (default: the sound's); sets the density."""
    material_density: float = 1000.0
    """Density of the container's material, kg/m^3 (unless --container-mass)."""
    container_mass: float | None = None
    """Mass of the empty container, kg."""
    frame: Literal["container", "world"] = "container"
    """Mesh formats: vertices in the container frame (base centre, z up) or the world (the fit's pose)."""
    max_hulls: int = 16
    """Most collision hulls of the convex decomposition."""
    overwrite: bool = False
    """Replace a non-empty --out."""

    def run(self) -> int:
        from recon.simexport import ExportError

        from .ccm import RecordingError, open_recording

        t0 = time.perf_counter()
        try:
            rec = open_recording(self.root, self.id)
        except (RecordingError, ValueError) as e:
            print(f"error: recording {self.id} of {self.root}: {e}; nothing written", file=sys.stderr)
            return 2
        try:
            if self.results is not None:
                result = read_result(self.results, rec.id)
                origin = str(self.results)
            else:
                try:
                    from .pipeline import PipelineConfig, process_recording
                except ImportError as e:
                    raise NoFitError(f"no --results given and the pipeline is not available ({e})") from None
                result = process_recording(self.root, rec.id, PipelineConfig()).to_json()
                origin = "fusion.pipeline.process_recording"
            fit = fit_from_result(result, estimator=self.estimator, wall=self.wall, bottom=self.bottom,
                                  lid=self.lid)
            sc, files = export_recording(
                fit, self.out, format=self.format, level=self.level, filling=self.filling,
                material_density=self.material_density, container_mass=self.container_mass,
                frame=self.frame, max_hulls=self.max_hulls, overwrite=self.overwrite,
                source={"root": str(self.root), "recording": rec.id, "results": origin},
            )
        except (NoFitError, ExportError) as e:
            print(f"error: cannot export recording {rec.id}: {e}; nothing written", file=sys.stderr)
            return 2
        except OSError as e:  # a read-only --out, a full disk: the files appear together or not at all
            print(f"error: cannot write {e.filename or self.out} ({e.strerror or e}); nothing written",
                  file=sys.stderr)
            return 2
        tot = sc.total
        print(f"recording {rec.id}: {fit.estimator} fit, {type(fit.primitive).__name__}, capacity "
              f"{sc.capacity * 1e6:.1f} mL, filling {sc.fill_fraction:.2f} "
              f"({sc.source.get('filling_type')}), {len(sc.hulls)} collision hulls")
        print(f"  mass {tot.mass * 1e3:.1f} g (container {sc.container.mass * 1e3:.1f} g"
              + (f", filling {sc.filling_inertia.mass * 1e3:.1f} g" if sc.filling_inertia else "")
              + f"), centre of mass {', '.join(f'{v * 1e3:.1f}' for v in tot.com)} mm (container frame)")
        print(f"  wrote {len(files)} file(s) to {self.out} in {time.perf_counter() - t0:.1f} s")
        return 0
