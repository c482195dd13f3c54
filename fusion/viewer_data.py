"""What the viewer shows, as arrays: images, masks, the fused cloud, the table, fits and truth.

Nothing here imports viser, so the loading is testable on its own and the scene code in
:mod:`fusion.viewer` only places what this module returns. Every reader reports what it could
not use (a list of notes) instead of raising: the viewer shows what it can and says why the
rest is missing.

Files read, and only these (the viewer serves nothing else):

- the CCM root (through :mod:`fusion.ccm`);
- ``ROOT/_gt/<id>/`` of a synthetic set: ``container_solid.ply`` and ``filling.ply`` (container
  frame, metres), ``container_poses.npy`` ((n_frames, 4, 4) container-to-world), masks
  ``masks/<view>_<imager>_visible_NNNN.png``;
- the results folder given with ``--results``: the pipeline's per-recording JSON
  (``<id>.json``, a cache entry or a bare ``RecordingResult``; also in ``*.cache/`` beside a
  submission CSV), or a run report (``*.report.json`` holding ``recordings``); masks
  ``<id>/masks/<view>_rgb_visible_NNNN.png`` per frame or ``<id>/masks/view<n>_rgb.png`` (as
  ``fillmass fuse`` writes them) and its container points ``<id>/container.ply``; mesh files
  ``<id>/meshes/<estimator>.{ply,obj,stl,glb}``. A file that leaves the results folder (``..``,
  a symlink out) is refused.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.camera import Camera, MissingExtrinsicsError

from .ccm import Recording, RecordingError

__all__ = [
    "IMAGE_STREAMS",
    "EstimatorFit",
    "RecordingResults",
    "Truth",
    "FusedCloud",
    "display_image",
    "overlay_mask",
    "read_mask",
    "recording_masks",
    "fused_cloud",
    "read_results",
    "read_truth",
    "container_points",
    "plane_frame",
    "camera_pose_wxyz",
    "rotation_wxyz",
]

IMAGE_STREAMS: tuple[str, ...] = ("rgb", "ir1", "ir2", "depth")
MESH_EXTS: tuple[str, ...] = (".ply", ".obj", ".stl", ".glb")


# --------------------------------------------------------------------------------------------
# Images


_TURBO: np.ndarray | None = None


def _turbo_lut() -> np.ndarray:
    global _TURBO
    if _TURBO is None:
        from matplotlib import colormaps

        _TURBO = (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255).astype(np.uint8)
    return _TURBO


def display_image(frame: np.ndarray, stream: str) -> np.ndarray:
    """A frame as an (h, w, 3) uint8 picture: rgb as is, IR as grey, depth colour-mapped.

    Depth (metres, NaN invalid) goes through the turbo colour map between its 2nd and 98th
    percentiles (near is blue); invalid pixels are black.
    """
    if stream == "depth":
        d = np.asarray(frame, dtype=np.float32)
        valid = np.isfinite(d) & (d > 0)
        out = np.zeros(d.shape + (3,), dtype=np.uint8)
        if valid.any():
            lo, hi = np.percentile(d[valid], [2.0, 98.0])
            t = np.clip((d[valid] - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
            out[valid] = _turbo_lut()[(t * 255).astype(np.int64)]
        return out
    img = np.asarray(frame)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3].astype(np.uint8, copy=False))


def overlay_mask(image: np.ndarray, mask: np.ndarray | None, *, color=(255, 90, 20), alpha: float = 0.5) -> np.ndarray:
    """The image with the mask's pixels tinted and its outline drawn (a copy); unchanged when the
    mask is missing or of another size."""
    if mask is None or mask.shape != image.shape[:2]:
        return image
    out = image.astype(np.float32)
    c = np.asarray(color, np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * c
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    out[mask & ~inner] = c
    return out.astype(np.uint8)


def read_mask(path: Path) -> np.ndarray | None:
    """A mask PNG (0 / 255, any bit depth) as (h, w) bool, or None when it cannot be read."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if im.width * im.height > 50_000_000:
                return None  # not a camera mask: refuse to decode a bomb
            a = np.asarray(im.convert("L"))
    except (OSError, ValueError, Image.DecompressionBombError):
        return None
    return a > 127


def _inside(base: Path, path: Path) -> bool:
    try:
        return path.resolve().is_relative_to(base.resolve())
    except (OSError, RuntimeError):
        return False


def recording_masks(rec_id: str, view: str, imager: str, k: int, *, root: Path,
                    results: Path | None) -> tuple[np.ndarray | None, str]:
    """The container mask of one view at frame ``k``, and where it came from.

    The results folder's masks (the pipeline's estimate) come first; a synthetic set's
    ground-truth visible mask otherwise. Returns ``(None, "")`` when there is none.
    """
    name = rec_id.replace("/", "__")
    if results is not None and imager == "rgb":
        n = view[1:] if view.startswith("c") else view
        folder = results / name / "masks"
        for p in (folder / f"{view}_rgb_visible_{k:04d}.png", folder / f"view{n}_rgb.png", folder / f"{view}_rgb.png"):
            if p.is_file() and _inside(results, p):
                m = read_mask(p)
                if m is not None:
                    # fillmass fuse keeps one frame's mask per view: shown on every frame
                    return m, "estimated" if p.name.endswith(f"_{k:04d}.png") else "estimated (one frame)"
    p = root / "_gt" / name / "masks" / f"{view}_{imager}_visible_{k:04d}.png"
    if p.is_file():
        m = read_mask(p)
        if m is not None:
            return m, "ground truth"
    return None, ""


# --------------------------------------------------------------------------------------------
# Geometry


def rotation_wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) float quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return np.array([w, x, y, z])


def camera_pose_wxyz(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world rotation as a (w, x, y, z) quaternion and the camera centre (OpenCV
    axes, as viser's frustums): the inverse of ``x_cam = R x + t``."""
    return rotation_wxyz(camera.R.T), camera.center


def plane_frame(normal: np.ndarray, offset: float, *, near: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A frame on the plane ``normal . x = offset``: (w, x, y, z) rotation taking z to the normal
    (x kept as close to the world x as it can), and the origin, the foot of ``near`` (default
    the world origin) on the plane."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    p = np.zeros(3) if near is None else np.asarray(near, float)
    origin = p - (p @ n - offset) * n
    return rotation_wxyz(np.column_stack([x, y, n])), origin


@dataclass
class FusedCloud:
    """The coloured cloud of one frame's posed views, and the table plane found in it.

    Attributes
    ----------
    points : (n, 3) float32
        World, metres (decimated to at most ``max_points``).
    colors : (n, 3) uint8
    plane : recon.clouds.Plane or None
    n_total : int
        Points before decimation.
    notes : list[str]
    view_index : (n,) int
        Index into ``views`` of the view each point came from.
    views : tuple[str, ...]
    """

    points: np.ndarray
    colors: np.ndarray
    plane: object | None
    n_total: int
    notes: list[str] = field(default_factory=list)
    view_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    views: tuple[str, ...] = ()

    def colored_by(self, how: str) -> np.ndarray:
        """(n, 3) uint8 colours: ``"image"`` (the rgb pixel), ``"view"`` (one hue per camera) or
        ``"height"`` above the table (turbo, 0 to 30 cm; grey without a table)."""
        if how == "view":
            palette = np.array([(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180)], np.uint8)
            return palette[self.view_index % len(palette)]
        if how == "height":
            if self.plane is None:
                return np.full_like(self.colors, 128)
            t = np.clip(self.plane.height(self.points) / 0.3, 0.0, 1.0)
            return _turbo_lut()[(t * 255).astype(np.int64)]
        return self.colors


def _frame_index(rec: Recording, view: str, stream: str, k: int) -> int:
    return min(k, rec.frame_count(view, stream) - 1)


def fused_cloud(rec: Recording, k: int, *, stride: int = 2, max_points: int = 200_000, seed: int = 0) -> FusedCloud:
    """Back-project the depth of every posed view at frame ``k`` into one coloured world cloud.

    With ``recon.clouds`` present its :func:`~recon.clouds.view_cloud` does it (range and
    depth-edge rejection) and :func:`~recon.clouds.fit_table_plane` finds the table; without it
    a plain back-projection through :meth:`calib.camera.Camera.back_project` and no table.
    Views without extrinsics are left out (their points have no world position).
    """
    notes: list[str] = []
    try:
        import recon.clouds as rc
    except ImportError as e:
        rc = None
        notes.append(f"recon.clouds unavailable ({e}): plain back-projection, no table plane")
    pts, cols, nrm, idx, views = [], [], [], [], []
    for v in rec.views:
        if v not in rec.rig.views or "depth" not in rec.streams(v) or "rgb" not in rec.streams(v):
            continue
        try:
            cam = rec.rig[v].camera("rgb")
        except MissingExtrinsicsError:
            notes.append(f"{v}: no extrinsics, its points are not placed")
            continue
        try:
            depth = rec.frame(v, "depth", _frame_index(rec, v, "depth", k))
            rgb = rec.frame(v, "rgb", _frame_index(rec, v, "rgb", k))
        except RecordingError as e:
            notes.append(f"{v}: {e.reason} ({e.path})")
            continue
        if depth.shape != rgb.shape[:2] or (cam.height, cam.width) != depth.shape:
            notes.append(f"{v}: depth {depth.shape[::-1]} / rgb {rgb.shape[1::-1]} / calibration "
                         f"{cam.width}x{cam.height} differ in size: no points")
            continue
        if rc is not None:
            try:
                fr = rc.ViewFrame(v, cam, rgb, depth)
                vc = rc.view_cloud(fr, config=rc.CloudConfig(stride=stride))
            except ValueError as e:
                notes.append(f"{v}: {e}")
                continue
            pts.append(vc.points)
            cols.append(vc.colors)
            nrm.append(vc.normals if vc.normals is not None else np.zeros_like(vc.points))
            idx.append(np.full(len(vc.points), len(views), np.int64))
            views.append(v)
        else:
            vv, uu = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
            z = depth[vv, uu]
            ok = np.isfinite(z) & (z > 0)
            uv = np.column_stack([uu[ok], vv[ok]]).astype(np.float64)
            pts.append(cam.back_project(uv, z[ok]))
            cols.append(rgb[vv[ok], uu[ok]].astype(np.uint8))
            idx.append(np.full(len(uv), len(views), np.int64))
            views.append(v)
    if not pts:
        notes.append("no posed view with depth: no cloud")
        return FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), None, 0, notes)
    P = np.concatenate(pts)
    C = np.concatenate(cols)
    I = np.concatenate(idx)
    plane = None
    if rc is not None:
        N = np.concatenate(nrm)
        rng = np.random.default_rng(seed)
        sel = rng.choice(len(P), size=min(len(P), 300_000), replace=False) if len(P) > 300_000 else slice(None)
        try:
            plane = rc.fit_table_plane(P[sel], N[sel])
        except rc.PlaneNotFoundError as e:
            notes.append(f"table plane not found: {e}")
    n_total = len(P)
    if n_total > max_points:
        keep = np.random.default_rng(seed).choice(n_total, size=max_points, replace=False)
        keep.sort()
        P, C, I = P[keep], C[keep], I[keep]
        notes.append(f"cloud decimated from {n_total} to {max_points} points")
    return FusedCloud(np.ascontiguousarray(P, np.float32), np.ascontiguousarray(C, np.uint8), plane, n_total, notes,
                      view_index=I, views=tuple(views))


# --------------------------------------------------------------------------------------------
# Ground truth (synthetic sets)


@dataclass
class Truth:
    """A synthetic recording's ground truth, when ``ROOT/_gt/<id>`` exists.

    Attributes
    ----------
    container, filling : trimesh.Trimesh or None
        In the container frame, metres.
    poses : (n_frames, 4, 4) float or None
        Container-to-world per frame.
    notes : list[str]
    """

    container: object | None = None
    filling: object | None = None
    poses: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    def pose(self, k: int) -> np.ndarray | None:
        if self.poses is None or not len(self.poses):
            return None
        return self.poses[min(max(k, 0), len(self.poses) - 1)]


def _load_mesh(path: Path, notes: list[str]):
    import trimesh

    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        notes.append(f"{path}: unreadable mesh ({type(e).__name__}: {e})")
        return None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        notes.append(f"{path}: no triangles")
        return None
    return m


def read_truth(root: Path, rec_id: str) -> Truth | None:
    """The ground truth of a synthetic recording, or None for a recording without ``_gt``."""
    d = Path(root) / "_gt" / rec_id.replace("/", "__")
    if not d.is_dir():
        return None
    t = Truth()
    for attr, fname in (("container", "container_solid.ply"), ("filling", "filling.ply")):
        p = d / fname
        if p.is_file():
            setattr(t, attr, _load_mesh(p, t.notes))
        elif attr == "container":
            t.notes.append(f"{p}: missing")
    p = d / "container_poses.npy"
    try:
        poses = np.load(p, allow_pickle=False)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.isfinite(poses).all():
            t.notes.append(f"{p}: expected (n, 4, 4) finite poses, got {poses.shape}")
        else:
            t.poses = poses.astype(float)
    except (OSError, ValueError) as e:
        t.notes.append(f"{p}: {'missing' if not p.exists() else f'unreadable ({e})'}")
    return t


# --------------------------------------------------------------------------------------------
# Pipeline results


@dataclass
class EstimatorFit:
    """One capacity estimator's outcome for a recording.

    Attributes
    ----------
    name : str
    status : str
        ``"ok"`` or ``"failed"`` (or what the file said).
    reason : str
    capacity : float
        m^3, -1 when not estimated.
    mesh : trimesh.Trimesh or None
        The fitted outer solid, world frame.
    mesh_note : str
        Why there is no mesh.
    """

    name: str
    status: str
    reason: str
    capacity: float = -1.0
    width_top: float = -1.0
    width_bottom: float = -1.0
    height: float = -1.0
    mesh: object | None = None
    mesh_note: str = ""


@dataclass
class RecordingResults:
    """The pipeline's results for one recording, read defensively.

    Attributes
    ----------
    source : Path or None
        The file they came from.
    estimators : dict[str, EstimatorFit]
    audio : dict
        ``type_proba`` (4,), ``level_proba`` (3,), ``filling_type``, ``filling_level``.
    row : dict
        The submission row (official units: mL, g, mm).
    tasks : dict[str, dict]
        Per task ``{"status", "reason"}``.
    problems : list[str]
        What could not be read, and why.
    """

    source: Path | None = None
    estimators: dict[str, EstimatorFit] = field(default_factory=dict)
    audio: dict = field(default_factory=dict)
    row: dict = field(default_factory=dict)
    tasks: dict = field(default_factory=dict)
    error: str | None = None
    problems: list[str] = field(default_factory=list)


def _num(d: dict, key: str, default: float = -1.0) -> float:
    try:
        v = float(d.get(key, default))
    except (TypeError, ValueError):
        return default
    return v if np.isfinite(v) else default


def _result_doc(results: Path, rid: str, problems: list[str]) -> tuple[dict | None, Path | None]:
    """The RecordingResult JSON of ``rid`` in a results folder, and its file."""
    try:
        from .pipeline import _CACHE_VERSION, CACHE_FORMAT
    except ImportError:  # the pipeline module is optional for the viewer
        CACHE_FORMAT, _CACHE_VERSION = "fillmass-pipeline-cache", 1
    name = rid.replace("/", "__")
    # The folder itself, or the cache beside a submission CSV (``fillmass estimate --out
    # DIR/submission.csv`` keeps its per-recording results in ``DIR/submission.csv.cache/``).
    candidates = [results / f"{name}.json", *sorted(results.glob(f"*.cache/{name}.json"))]
    candidates += sorted(results.glob("*.report.json"))
    for p in candidates:
        if not p.is_file() or not _inside(results, p):
            continue
        try:
            doc = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            problems.append(f"{p}: unreadable ({type(e).__name__}: {e})")
            continue
        if not isinstance(doc, dict):
            problems.append(f"{p}: not a JSON object")
            continue
        if p.name.endswith(".report.json") and p.parent == results:
            recs = doc.get("recordings")
            if not isinstance(recs, dict):
                problems.append(f"{p}: a report without 'recordings' (another version?)")
                continue
            if rid not in recs:
                continue
            doc = recs[rid]
        elif "format" in doc:
            if doc.get("format") != CACHE_FORMAT:
                problems.append(f"{p}: not a fillmass pipeline result (format {doc.get('format')!r})")
                continue
            if doc.get("version") != _CACHE_VERSION:
                problems.append(f"{p}: written by another version (pipeline result version "
                                f"{doc.get('version')!r}, this viewer reads {_CACHE_VERSION}); "
                                "shown as far as it reads")
            doc = doc.get("result")
        if not isinstance(doc, dict):
            problems.append(f"{p}: no result object for recording {rid}")
            continue
        if str(doc.get("id", rid)) != rid:
            problems.append(f"{p}: holds recording {doc.get('id')!r}, not {rid}")
            continue
        return doc, p
    return None, None


def read_results(results: Path | None, rid: str, *, with_meshes: bool = True) -> RecordingResults:
    """The pipeline's results for recording ``rid`` from a results folder (never raises).

    Estimator meshes come from the primitive recorded in each capacity summary
    (``"primitive"``, :func:`recon.simexport.primitive_from_dict`), or from a mesh file
    ``<id>/<estimator>.{ply,obj,stl,glb}`` inside the folder.
    """
    out = RecordingResults()
    if results is None:
        return out
    results = Path(results)
    if not results.is_dir():
        out.problems.append(f"results folder {results} not found")
        return out
    doc, path = _result_doc(results, rid, out.problems)
    out.source = path
    if doc is None:
        if not out.problems:
            out.problems.append(f"no result for recording {rid} in {results}")
        doc = {}
    out.error = doc.get("error") if isinstance(doc.get("error"), str) else None
    for key in ("audio", "row", "tasks"):
        v = doc.get(key)
        if isinstance(v, dict):
            setattr(out, key, v)
        elif v is not None:
            out.problems.append(f"{path}: '{key}' is not a mapping (another version?)")
    caps = doc.get("capacity", {})
    if not isinstance(caps, dict):
        out.problems.append(f"{path}: 'capacity' is not a mapping (another version?)")
        caps = {}
    name = rid.replace("/", "__")
    mesh_files = {}
    d = results / name / "meshes"
    if d.is_dir():
        for p in sorted(d.iterdir()):
            if p.suffix.lower() in MESH_EXTS and p.is_file():
                if _inside(results, p):
                    mesh_files[p.stem] = p
                else:
                    out.problems.append(f"{p}: leaves the results folder, not read")
    for est_name, est in caps.items():
        if not isinstance(est, dict):
            out.problems.append(f"{path}: estimator {est_name!r}: malformed summary")
            continue
        fit = EstimatorFit(name=str(est_name), status=str(est.get("status", "?")), reason=str(est.get("reason", "")),
                           capacity=_num(est, "capacity"), width_top=_num(est, "width_top"),
                           width_bottom=_num(est, "width_bottom"), height=_num(est, "height"))
        if with_meshes:
            _attach_mesh(fit, est, mesh_files.pop(str(est_name), None), out.problems)
        out.estimators[fit.name] = fit
    for stem, p in mesh_files.items():  # meshes without a summary: still shown
        fit = EstimatorFit(name=stem, status="?", reason=f"mesh file {p.name} without a capacity summary")
        if with_meshes:
            _attach_mesh(fit, {}, p, out.problems)
        out.estimators[stem] = fit
    return out


def container_points(results: Path | None, rid: str) -> tuple[np.ndarray | None, str]:
    """The segmented container points ``fillmass fuse`` wrote (``<id>/container.ply``, world,
    metres) as (n, 3) float32, and a note when they could not be read."""
    if results is None:
        return None, ""
    p = Path(results) / rid.replace("/", "__") / "container.ply"
    if not p.is_file():
        return None, ""
    if not _inside(Path(results), p):
        return None, f"{p}: leaves the results folder, not read"
    import trimesh

    try:
        geom = trimesh.load(p, process=False)
    except Exception as e:  # trimesh raises many kinds on a bad file
        return None, f"{p}: unreadable ({type(e).__name__}: {e})"
    v = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), np.float32).reshape(-1, 3)
    v = v[np.isfinite(v).all(axis=1)]
    return (v, "") if len(v) else (None, f"{p}: no points")


def _attach_mesh(fit: EstimatorFit, est: dict, mesh_file: Path | None, problems: list[str]) -> None:
    prim = est.get("primitive")
    if prim:
        try:
            from recon.simexport import ExportError, primitive_from_dict
        except ImportError as e:
            fit.mesh_note = f"cannot rebuild the primitive ({e})"
        else:
            try:
                fit.mesh = primitive_from_dict(prim).mesh()
                return
            except ExportError as e:
                fit.mesh_note = f"bad primitive: {e}"
            except (TypeError, ValueError) as e:
                fit.mesh_note = f"bad primitive: {e}"
    if mesh_file is not None:
        m = _load_mesh(mesh_file, problems)
        if m is not None:
            fit.mesh = m
            fit.mesh_note = ""
            return
        fit.mesh_note = f"{mesh_file.name}: unreadable"
    if not fit.mesh_note:
        fit.mesh_note = "no fitted primitive recorded" if fit.status == "ok" else "not fitted"
