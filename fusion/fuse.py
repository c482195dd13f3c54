"""``fillmass fuse``: fused clouds, container points, masks and a report per recording.

Per recording ``OUT/<id>/``: ``scene.ply`` (the fused cloud of the posed views, plus view 4 when
its registration is trusted), ``container.ply`` (the container's points, world frame, metres),
``masks/view{n}_rgb.png`` (0/255) and ``report.json``. Each file is written under a temporary
name and renamed, so an interrupted run leaves no half file; a recording that fails is
reported (``report.json`` with its status and reason when possible) and the others go on.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from calib.camera import MissingExtrinsicsError
from recon.clouds import CloudConfig, Plane, PlaneNotFoundError, ViewCloud, ViewFrame, fit_table_plane, view_cloud

from .atomic import write_atomic
from .ccm import Recording, RecordingError

__all__ = [
    "FrameChoice",
    "FuseConfig",
    "FuseResult",
    "view_frames",
    "choose_frame",
    "fuse_frame",
    "read_mask_folder",
    "write_fuse_outputs",
    "run_fuse",
]

FrameChoice = Literal["middle", "first", "last"]
FIXED_VIEWS = ("c1", "c2", "c3")


def view_frames(rec: Recording, k: int, *, views: Sequence[str] | None = None, ir1: bool = True,
                posed_only: bool = False) -> tuple[dict[str, ViewFrame], dict[str, str]]:
    """The :class:`ViewFrame` of every view at frame ``k``, and the views that could not be read.

    Parameters
    ----------
    rec : Recording
    k : int
        Frame index (clamped to each stream's last frame).
    views : sequence of str, optional
        Only these views (default: all).
    ir1 : bool
        Decode the ir1 frame too. It only lowers the confidence of cloud points on dark or
        saturated IR (:func:`recon.clouds.view_cloud`); a caller that never reads the
        confidence (the capacity) saves its decoding and its projection into the IR imager.
    posed_only : bool
        Skip the views without extrinsics (the worn view c4) before anything is decoded: only
        posed views give world-frame clouds and masks.

    Returns
    -------
    frames : dict view -> ViewFrame
        ``camera`` is ``None`` for a view without extrinsics; ``depth`` is ``None`` for a view
        without a depth stream.
    problems : dict view -> str
    """
    frames: dict[str, ViewFrame] = {}
    problems: dict[str, str] = {}
    for v in views or rec.views:
        if v not in rec.rig.views:
            problems[v] = "no calibration"
            continue
        view = rec.rig[v]
        if posed_only and not view.has_extrinsics:
            continue
        if "rgb" not in rec.streams(v):
            problems[v] = "no rgb stream"
            continue
        try:
            n = rec.frame_count(v, "rgb")
            kk = min(k, n - 1)
            rgb = rec.frame(v, "rgb", kk)
            depth = rec.frame(v, "depth", min(kk, rec.frame_count(v, "depth") - 1)) if "depth" in rec.streams(v) else None
            ir = (rec.frame(v, "ir1", min(kk, rec.frame_count(v, "ir1") - 1))
                  if ir1 and "ir1" in rec.streams(v) else None)
        except RecordingError as e:
            problems[v] = f"{e.reason} ({e.path})"
            continue
        try:
            cam = view.camera("rgb")
        except MissingExtrinsicsError:
            cam = None
        ir1_cam = None
        rgb_to_ir1 = None
        if "ir1" in view.intrinsics:
            if cam is not None:
                ir1_cam = view.camera("ir1")
        try:
            fr = ViewFrame(v, cam, rgb, depth, ir, ir1_cam, intrinsics=view.intrinsics["rgb"], rgb_to_ir1=rgb_to_ir1)
        except ValueError as e:
            problems[v] = str(e)
            continue
        frames[v] = fr
    return frames, problems


def choose_frame(n: int, choice: FrameChoice | int) -> int:
    """Index of the frame to fuse among ``n``.

    ``middle`` (the default): CCM containers move; at the start the container may still stand on
    the table or be out of view, at the end the robot's gripper covers it, while in the middle
    of a recording the person holds it in the handover region, seen by all fixed views.
    """
    if isinstance(choice, int):
        if not 0 <= choice < n:
            raise ValueError(f"frame {choice} out of range (recording has {n} frames)")
        return choice
    return {"first": 0, "last": n - 1, "middle": n // 2}[choice]


@dataclass(frozen=True)
class FuseConfig:
    """Options of :func:`fuse_frame` (see ``fillmass fuse --help``)."""

    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    stride: int = 2
    voxel: float = 0.005
    scene_voxel: float = 0.01
    register_c4: bool = False
    maskrcnn_weights: Path | None = None
    roi_margin: float = 0.05


@dataclass
class FuseResult:
    """What :func:`fuse_frame` found for one frame of one recording."""

    report: dict
    scene_points: np.ndarray | None = None
    scene_colors: np.ndarray | None = None
    container: object | None = None  # recon.clouds.ContainerPoints
    masks: dict = field(default_factory=dict)


def _camera_checks(frames: Mapping[str, ViewFrame], plane: Plane) -> dict[str, str]:
    bad = {}
    for n, f in frames.items():
        if f.camera is None:
            continue
        h = float(plane.height(f.camera.center[None])[0])
        if h <= 0.0:
            bad[n] = f"extrinsics put the camera {abs(h):.2f} m below the table plane (behind the table)"
    return bad


def fuse_frame(frames: Mapping[str, ViewFrame], *, config: FuseConfig = FuseConfig(),
               given: Mapping[str, np.ndarray | None] | None = None) -> FuseResult:
    """Clouds, table plane, masks, fused scene, container points and view-4 pose of one frame."""
    from recon.masks import MaskResult, container_points, segment_container, visual_hull
    from recon.pointfusion import FusionConfig, Roi, fuse_clouds

    t0 = time.perf_counter()
    report: dict = {"status": "ok", "reason": "", "views": {}, "timings_s": {}}
    ccfg = CloudConfig(stride=config.stride)
    clouds: dict[str, ViewCloud] = {}
    for n, f in frames.items():
        vr = report["views"].setdefault(n, {})
        vr["extrinsics"] = f.camera is not None
        if f.depth is None:
            vr["status"], vr["reason"] = "failed", "no depth stream"
            continue
        if not np.isfinite(f.depth).any():
            vr["status"], vr["reason"] = "failed", "depth is all invalid"
            continue
        if f.camera is None:
            vr["status"], vr["reason"] = "pending", "no extrinsics: registered below"
            continue
        c = view_cloud(f, config=ccfg)
        vr["rejected_pixels"] = c.rejected
        if len(c) == 0:
            vr["status"], vr["reason"] = "failed", "no valid depth in range"
            continue
        vr["status"], vr["reason"] = "ok", ""
        clouds[n] = c
    report["timings_s"]["clouds"] = round(time.perf_counter() - t0, 3)
    if not clouds:
        report["status"], report["reason"] = "failed", "no posed view with valid depth"
        return FuseResult(report)
    P = np.concatenate([c.points for c in clouds.values()])
    N = np.concatenate([c.normals for c in clouds.values()])
    try:
        plane = fit_table_plane(P, N)
    except PlaneNotFoundError as e:
        report["status"], report["reason"] = "failed", f"table plane: {e}"
        return FuseResult(report)
    bad = _camera_checks(frames, plane)
    for n, why in bad.items():
        report["views"][n].update(status="failed", reason=why)
        clouds.pop(n, None)
    if bad and clouds:
        P = np.concatenate([c.points for c in clouds.values()])
        N = np.concatenate([c.normals for c in clouds.values()])
        plane = fit_table_plane(P, N)
    if not clouds:
        report["status"], report["reason"] = "failed", "no posed view left: " + "; ".join(bad.values())
        return FuseResult(report)
    report["table_plane"] = plane.to_dict()
    inl = np.abs(plane.height(P)) < 0.01
    report["table_plane"]["height_above_z0_at_table_m"] = float(P[inl, 2].mean()) if inl.any() else None
    report["timings_s"]["plane"] = round(time.perf_counter() - t0, 3)

    t1 = time.perf_counter()
    seg_frames = {n: f for n, f in frames.items() if n in clouds or f.camera is None}
    posed = {n: f for n, f in seg_frames.items() if f.camera is not None}
    try:
        masks = segment_container(posed if config.masks == "depth" else seg_frames, method=config.masks,
                                  plane=plane, given=given, maskrcnn_weights=config.maskrcnn_weights,
                                  clouds=clouds)
    except Exception as e:  # a segmenter that cannot run (no weights) fails the masks, not the run
        masks = {n: MaskResult(n, "rgb", None, "failed", f"{type(e).__name__}: {e}") for n in seg_frames}
    for n in frames:
        if n not in masks:
            why = report["views"].get(n, {}).get("reason") or "not segmented"
            masks[n] = MaskResult(n, "rgb", None, "failed", why)
    report["segmenter"] = {"method": config.masks,
                           "views": {n: m.to_dict() for n, m in masks.items()}}
    report["timings_s"]["masks"] = round(time.perf_counter() - t1, 3)

    # Fused scene of the posed views.
    t2 = time.perf_counter()
    scene = fuse_clouds(clouds, config=FusionConfig(voxel=config.scene_voxel, outliers="statistical", normals="grid"))
    report["timings_s"]["scene_fusion"] = round(time.perf_counter() - t2, 3)

    # The worn view: register it to the fused scene.
    reg_report = {}
    for n, f in frames.items():
        if f.camera is not None or f.depth is None or not np.isfinite(f.depth).any():
            continue
        if not config.register_c4:
            reg_report[n] = {"status": "skipped", "reason": "--no-register-c4"}
            continue
        from recon.registration import register_cloud

        t3 = time.perf_counter()
        src = view_cloud(f, config=ccfg)
        # The fixed views' table plane fixes view 4's tilt and height (recon.registration's
        # "gravity" search).
        r = register_cloud(src.points, scene.points, source_colors=src.colors, target_colors=scene.colors,
                           source_depth=f.depth, source_intrinsics=f.intrinsics, plane=plane,
                           target_normals=scene.normals, target_view=scene.view, target_origins=scene.origins)
        reg_report[n] = r.to_dict()
        if r.trusted:
            c = view_cloud(f, config=ccfg, pose=r.pose)
            clouds[n] = c
            report["views"][n].update(status="ok", reason="registered", rejected_pixels=c.rejected)
        else:
            report["views"][n].update(status="failed", reason=r.reason or "registration failed")
        report["timings_s"][f"register_{n}"] = round(time.perf_counter() - t3, 3)
    report["registration"] = reg_report

    # Container points: inside the masks, hand (skin) removed; then the ROI around them.
    t4 = time.perf_counter()
    cp = container_points({n: c for n, c in clouds.items() if n in masks}, masks, voxel=config.voxel,
                          frames={n: f for n, f in frames.items() if n in clouds and f.camera is not None})
    if len(cp):
        roi = Roi.around(cp.points, config.roi_margin)
        report["roi"] = roi.to_dict()
    else:
        report["status"], report["reason"] = "failed", "no container points (no view has a usable mask)"
    # The worn view, when its pose is trusted: the fixed views' container points projected into
    # it (no depth test: as view 4 sees them they lie on the container's far side, hidden by its
    # near side). It then votes in the visual hull below like the fixed views, which flags it
    # when it disagrees.
    worn_cams = {}
    for n, rr in reg_report.items():
        if not rr.get("trusted") or not len(cp) or frames[n].depth is None:
            continue
        from recon.registration import posed_camera, project_points_mask

        pose = np.asarray(rr["pose_camera_to_world"], dtype=np.float64)
        scale = frames[n].intrinsics.width / 640.0  # the disc radius was measured at 640x360
        m4 = project_points_mask(cp.points, pose, frames[n].intrinsics, radius=max(1, round(4 * scale)))
        if m4.sum() >= 50:
            masks[n] = MaskResult(n, "rgb", m4, "ok", "fixed views' container points projected with the registered pose")
            worn_cams[n] = posed_camera(pose, frames[n].intrinsics)
        else:
            masks[n] = MaskResult(n, "rgb", None, "failed", "registered, but the container points project to < 50 px")
        report["segmenter"]["views"][n] = masks[n].to_dict()
    ok_masks = {n: m.mask for n, m in masks.items() if m.status == "ok" and n in clouds}
    cams = {n: (frames[n].camera if frames[n].camera is not None else worn_cams[n]) for n in ok_masks}
    if len(ok_masks) >= 2 and len(cp):
        try:
            hull = visual_hull(ok_masks, cams, voxel=0.005, bounds=(roi.lo - 0.05, roi.hi + 0.05))
            report["visual_hull"] = {"voxels": int(len(hull.centers)), "voxel_m": hull.voxel,
                                     "agreement_iou": {k: round(v, 3) for k, v in hull.agreement.items()},
                                     "inconsistent": list(hull.inconsistent)}
        except ValueError as e:
            report["visual_hull"] = {"status": "failed", "reason": str(e)}
    report["container_points"] = {"total": int(len(cp)), "per_view": cp.per_view()}
    report["points_per_view"] = {n: int(len(c)) for n, c in clouds.items()}
    report["timings_s"]["container_points"] = round(time.perf_counter() - t4, 3)
    report["timings_s"]["total"] = round(time.perf_counter() - t0, 3)
    return FuseResult(report, scene.points, scene.colors, cp, masks)


def read_mask_folder(folder: Path, recording_id: str, views: Sequence[str]) -> tuple[dict[str, np.ndarray | None], dict[str, str]]:
    """Masks laid out as ``fillmass fuse`` writes them: ``FOLDER/<id>/masks/view{n}_rgb.png``.

    Returns
    -------
    masks : dict view -> (h, w) uint8 or None
    problems : dict view -> str (missing or unreadable file, named)
    """
    from .ccm import ImageFileError, read_png

    out: dict[str, np.ndarray | None] = {}
    problems: dict[str, str] = {}
    for v in views:
        p = Path(folder) / recording_id / "masks" / f"view{v.lstrip('c')}_rgb.png"
        if not p.is_file():
            out[v] = None
            problems[v] = f"missing mask file {p}"
            continue
        try:  # the header first: a mask PNG may claim 10^10 pixels
            img = read_png(p)
        except ImageFileError as e:
            out[v] = None
            problems[v] = f"mask file refused: {e}"
            continue
        out[v] = img
    return out, problems


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None, normals: np.ndarray | None = None) -> None:
    """Binary little-endian PLY (float32 xyz, optional float32 normals and uint8 rgb)."""
    n = len(points)
    props = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if normals is not None:
        props += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    arr = np.zeros(n, dtype=props)
    arr["x"], arr["y"], arr["z"] = (points[:, i] for i in range(3))
    if normals is not None:
        arr["nx"], arr["ny"], arr["nz"] = (normals[:, i] for i in range(3))
    if colors is not None:
        arr["red"], arr["green"], arr["blue"] = (colors[:, i] for i in range(3))
    names = {"f4": "float", "u1": "uchar"}
    header = "ply\nformat binary_little_endian 1.0\n" + "comment fillmass fuse, world frame, metres\n"
    header += f"element vertex {n}\n" + "".join(f"property {names[t]} {k}\n" for k, t in props) + "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(arr.tobytes())


def write_fuse_outputs(out_dir: Path, result: FuseResult) -> None:
    """Write ``scene.ply``, ``container.ply``, ``masks/`` and ``report.json`` (each atomically)."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    if result.scene_points is not None:
        write_atomic(out_dir / "scene.ply", lambda p: _write_ply(p, result.scene_points, result.scene_colors))
    cp = result.container
    if cp is not None and len(cp):
        write_atomic(out_dir / "container.ply", lambda p: _write_ply(p, cp.points, None, cp.normals))
    for v, m in result.masks.items():
        if m.mask is None:
            continue
        ok, buf = cv2.imencode(".png", m.mask.astype(np.uint8) * 255)
        if not ok:
            raise OSError(f"cannot encode the mask of view {v}")
        write_atomic(out_dir / "masks" / f"view{v.lstrip('c')}_rgb.png", lambda p, buf=buf: p.write_bytes(buf.tobytes()))
    write_atomic(out_dir / "report.json", lambda p: p.write_text(json.dumps(result.report, indent=1, default=_json_default)))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def run_fuse(
    root: Path,
    out: Path,
    *,
    ids: Sequence[str] | None = None,
    frame: FrameChoice | int = "middle",
    config: FuseConfig = FuseConfig(),
    masks_dir: Path | None = None,
    log=print,
) -> dict[str, str]:
    """``fillmass fuse`` over the recordings of a CCM root; returns the status per recording."""
    from .ccm import list_recordings, open_recording

    statuses: dict[str, str] = {}
    if ids:
        recs = []
        for i in ids:
            try:
                recs.append(open_recording(root, i))
            except RecordingError as e:
                statuses[str(i)] = f"failed: {e}"
                log(f"recording {i}: BAD, skipped: {e}")
    else:
        listing = list_recordings(root)
        recs = listing.recordings
        for e in listing.errors:
            statuses[e.recording] = f"failed: {e.reason}"
            log(f"recording {e.recording}: BAD, skipped: {e.reason}" + (f" ({e.path})" if e.path else ""))
    for rec in recs:
        rid = rec.id.replace("/", "_")
        try:
            n = min(rec.frame_count(v, "rgb") for v in rec.views if "rgb" in rec.streams(v))
            k = choose_frame(n, frame)
            frames, problems = view_frames(rec, k)
            given = None
            if config.masks == "given":
                if masks_dir is None:
                    raise ValueError("--masks given needs --masks-dir")
                given, mproblems = read_mask_folder(masks_dir, rid, list(frames))
            result = fuse_frame(frames, config=config, given=given)
            result.report["recording"] = rec.id
            result.report["frame_index"] = k
            result.report["frame_choice"] = frame if isinstance(frame, str) else "index"
            for v, why in problems.items():
                result.report["views"].setdefault(v, {}).update(status="failed", reason=why)
            if config.masks == "given":
                for v, why in mproblems.items():
                    result.report["segmenter"]["views"].setdefault(v, {}).update(status="failed", reason=why)
        except (RecordingError, ValueError, OSError) as e:
            result = FuseResult({"recording": rec.id, "status": "failed", "reason": f"{type(e).__name__}: {e}"})
        write_fuse_outputs(out / rid, result)
        statuses[rec.id] = result.report["status"] + (f": {result.report['reason']}" if result.report.get("reason") else "")
        log(f"recording {rec.id}: {statuses[rec.id]}")
        for v, d in sorted((result.report.get("views") or {}).items()):
            if isinstance(d, dict) and d.get("status") == "failed":
                log(f"  {v}: not used: {d.get('reason')}")
    return statuses
