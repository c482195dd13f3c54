"""Synthetic CCM recordings with exact ground truth, written in the CCM 2021 layout.

Each recording is drawn from its own random stream ``default_rng([seed, index])``, so recording
``k`` of a set is the same whatever ``n`` is. The estimators read only what a real CCM root holds
(frames, calibrations, audio, ``annotation.csv``); the ground truth that no estimator may read
(masks, meshes, poses, scene parameters) goes to ``OUT/_gt/``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from audio.synthesis import ContainerAcoustics, ccm_filling_combinations, synthesize_clip
from calib.calibfile import read_ccm_calibration
from calib.camera import Intrinsics, Rig, View
from recon.synthetic.containers import CCM_CONTAINERS, BoxContainer, Container, random_container
from recon.synthetic.render import render_recording, set_ray_casting_threads
from recon.synthetic.scene import random_board_frame, random_rig, random_scene, rig_in_frame
from recon.synthetic.sensor import SensorConfig

from .ccm import write_annotations, write_recording
from .mass import FILLING_DENSITIES, FILLING_TYPES, LEVEL_FRACTIONS, filling_mass

__all__ = [
    "SynthConfig",
    "MATERIAL_DENSITIES",
    "container_acoustics",
    "container_material_density",
    "ccm_like_rig",
    "median_rig",
    "load_rig",
    "synthesize_recordings",
]

MATERIAL_DENSITIES: dict[str, float] = {
    "paper or plastic cup": 900.0,
    "clear plastic": 1200.0,
    "glass": 2500.0,
    "cardboard": 700.0,
}
"""kg/m^3, for the container mass of the annotation (approximate, as such materials vary)."""


@dataclass(frozen=True)
class SynthConfig:
    """What ``fillmass synth`` generates."""

    n: int = 8
    """Number of recordings."""
    seed: int = 0
    """Seed of the whole set; recording k uses the stream (seed, k)."""
    n_frames: int = 10
    """Frames per view."""
    scale: float = 1.0
    """Fraction of the calibrated resolution (1.0: 1280x720)."""
    calib: Path | None = None
    """Folder with c1..c4 CCM calibration pickles to use as the base rig; default: a built-in CCM-like rig."""
    rig_jitter: float = 0.5
    """Share of recordings whose rig is moved randomly (a few degrees, a few cm) around the base."""
    containers: Literal["ccm", "random", "mixed"] = "mixed"
    """CCM presets 1..9 in turn, random shapes of the same families, or half and half."""
    video: Literal["mp4", "png"] = "mp4"
    """RGB and IR as mp4 (as CCM) or lossless PNG folders."""
    audio_duration: tuple[float, float] | None = None
    """Range of clip durations (s); default: the synthesiser's own."""
    sensor: Literal["realistic", "ideal"] = "realistic"
    """Sensor model: ``SensorConfig()`` (fitted to the real CCM frames: correlated depth error,
    depth scale error, edge ramps, registration offset, dot lattice, coarse noise) or
    ``SensorConfig.ideal()`` (the clean sensor, for exact answers)."""
    calibration: Literal["realistic", "exact"] = "realistic"
    """``realistic``: the written rig's world is a calibration board frame 4-6 cm below the table
    top and tilted 1-2.2 degrees from it (as in the real CCM calibrations), and each fixed view's
    written extrinsics are off by up to 0.4 degrees and 4 mm from the cameras that rendered it;
    ``exact``: the table top is the written world's z = 0 and the extrinsics are exact.
    ``_gt/<id>/scene.json`` records both (and the poses are in the written world's frame)."""
    first_id: int = 0
    """Id of the first recording."""


def container_material_density(container: Container) -> float:
    """kg/m^3 of the container's walls, from its family and transparency."""
    if isinstance(container, BoxContainer):
        return MATERIAL_DENSITIES["cardboard"]
    if container.kind == "cup":
        return MATERIAL_DENSITIES["clear plastic" if container.transparent else "paper or plastic cup"]
    return MATERIAL_DENSITIES["glass"]


def container_acoustics(container: Container) -> ContainerAcoustics:
    """The cavity of a container as the audio synthesiser sees it."""
    if isinstance(container, BoxContainer):
        w = container.width - 2 * container.wall
        d = container.depth - 2 * container.wall
        h = container.height - 2 * container.wall
        r = float(np.sqrt(w * d / np.pi))
        return ContainerAcoustics(height=h, radius_top=r, radius_bottom=r, kind="box",
                                  capacity=container.capacity)
    profile = container.cavity_profile()  # (k, 2): radius, height of the inner wall
    z = profile[:, 1]
    floor = container.cavity_floor
    height = float(z.max() - floor)
    r_top = float(profile[np.argmax(z), 0])
    # The frustum with the cavity's height, rim radius and volume: its bottom radius solves
    # V = pi h / 3 (rt^2 + rt rb + rb^2).
    c = r_top**2 - 3 * container.capacity / (np.pi * height)
    rb = (-r_top + np.sqrt(max(r_top**2 - 4 * c, 0.0))) / 2
    return ContainerAcoustics(height=height, radius_top=r_top, radius_bottom=float(max(rb, 1e-3)),
                              kind="cup" if container.kind == "cup" else "glass",
                              capacity=container.capacity)


# ---------------------------------------------------------------------------------------------
# Rigs


# Per fixed view and imager: the world-to-camera rotation (Rodrigues vector), the camera centre
# in the world (m) and fx, fy, cx, cy (px, 1280x720) that median_rig gives for the six real CCM
# calibrations in ../shared/data (ccm_id12_0000/calib; ccm_calibrations id10_0000, id10_0041,
# id11_0000, id11_0083, id12_0059: two distinct set-ups, three each), rounded (1e-5 rad, 0.1 mm,
# 0.1 px). tests/fusion/test_synth.py recomputes them from the files.
_CCM_MEDIAN_RIG: dict[str, dict[str, tuple[tuple[float, float, float], tuple[float, float, float],
                                         tuple[float, float, float, float]]]] = {
    "c1": {
        "rgb": ((0.39967, 2.21055, -1.82897), (0.8737, 1.3559, 0.6720), (923.6, 923.5, 649.8, 361.2)),
        "ir1": ((0.40298, 2.21242, -1.83762), (0.8597, 1.3613, 0.6718), (638.8, 638.8, 632.0, 342.3)),
        "ir2": ((0.40298, 2.21242, -1.83762), (0.8132, 1.3791, 0.6721), (638.8, 638.8, 632.0, 342.3)),
    },
    "c2": {
        "rgb": ((0.30386, -2.27329, 1.90047), (-0.3442, 1.3601, 0.6364), (925.4, 925.8, 649.7, 359.5)),
        "ir1": ((0.28697, -2.27273, 1.90908), (-0.3584, 1.3559, 0.6360), (633.8, 633.8, 627.1, 343.9)),
        "ir2": ((0.28697, -2.27273, 1.90908), (-0.4067, 1.3435, 0.6361), (633.8, 633.8, 627.1, 343.9)),
    },
    "c3": {
        "rgb": ((0.06427, 2.31880, -2.05104), (0.3063, 0.8015, 0.2734), (922.8, 922.7, 640.1, 354.5)),
        "ir1": ((0.06248, 2.31249, -2.04452), (0.2917, 0.8020, 0.2733), (642.2, 642.2, 639.8, 342.6)),
        "ir2": ((0.06248, 2.31249, -2.04452), (0.2418, 0.8053, 0.2740), (642.2, 642.2, 639.8, 342.6)),
    },
}


def _rodrigues(r) -> np.ndarray:
    r = np.asarray(r, float)
    a = float(np.linalg.norm(r))
    if a < 1e-12:
        return np.eye(3)
    k = r / a
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    a = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    if a < 1e-12:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(a))
    return w * a


def median_rig(rigs) -> Rig:
    """The representative rig of several calibrations of one set-up.

    Each posed view and imager gets the chordal mean of the rotations (the nearest rotation to
    their sum), the median of the camera centres and the median intrinsic matrix; views posed
    in none of ``rigs`` keep the first rig's intrinsics without extrinsics.

    Parameters
    ----------
    rigs : sequence of Rig
        With the same view names and imagers.
    """
    rigs = list(rigs)
    views = {}
    for v0 in rigs[0]:
        posed = [r[v0.name] for r in rigs if v0.name in r.names and r[v0.name].has_extrinsics]
        if not posed:
            views[v0.name] = View(v0.name, v0.intrinsics)
            continue
        intr, extr = {}, {}
        for imager in v0.imagers:
            cams = [v.camera(imager) for v in posed]
            U, _, Vt = np.linalg.svd(sum(c.R for c in cams))
            R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
            C = np.median([c.center for c in cams], axis=0)
            i0 = v0.intrinsics[imager]
            intr[imager] = Intrinsics(K=np.median([c.K for c in cams], axis=0), width=i0.width, height=i0.height)
            extr[imager] = (R, -R @ C)
        views[v0.name] = View(v0.name, intr, extr)
    return Rig(views)


def ccm_like_rig() -> Rig:
    """The built-in rig: the real CCM set-up's two side views (c1, c2), the robot's view (c3)
    and a worn view without extrinsics (c4).

    The poses and intrinsics are the median of the six real CCM calibrations in
    ``../shared/data`` (:func:`median_rig`, rounded; the worn view takes c1's intrinsics), so
    every fixed view looks at the handover region from where the real cameras do: c1 and c2
    high on either side, c3 low, all from ``y ~ +0.8..1.4 m`` looking along ``-y``. Use
    :func:`load_rig` for a real calibration.
    """
    views = {}
    for name, imagers in _CCM_MEDIAN_RIG.items():
        intr, extr = {}, {}
        for imager, (rvec, centre, (fx, fy, cx, cy)) in imagers.items():
            intr[imager] = Intrinsics(K=np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), width=1280, height=720)
            R = _rodrigues(rvec)
            extr[imager] = (R, -R @ np.asarray(centre))
        views[name] = View(name=name, intrinsics=intr, extrinsics=extr)
    views["c4"] = View(name="c4", intrinsics=views["c1"].intrinsics, extrinsics=None)
    return Rig(views)


def load_rig(folder: str | Path) -> Rig:
    """The rig of a folder of CCM calibration pickles named ``*c1*.pickle`` .. ``*c4*.pickle``."""
    folder = Path(folder)
    views = {}
    for i in range(1, 5):
        found = sorted(folder.glob(f"*c{i}_calib.pickle")) or sorted(folder.glob(f"*c{i}*.pickle"))
        if found:
            views[f"c{i}"] = read_ccm_calibration(found[0], name=f"c{i}")
    if not any(v.has_extrinsics for v in views.values()):
        raise FileNotFoundError(f"{folder}: no calibration pickle with extrinsics (expected *c1_calib.pickle ...)")
    return Rig(views)


# ---------------------------------------------------------------------------------------------
# Generation


@dataclass
class _Drawn:
    container: Container
    container_id: int
    filling_type: int
    filling_level: int
    scenario: int
    jittered: bool = False
    notes: dict = field(default_factory=dict)


def _draw(rng: np.random.Generator, index: int, config: SynthConfig) -> _Drawn:
    presets = sorted(CCM_CONTAINERS)
    use_preset = config.containers == "ccm" or (config.containers == "mixed" and rng.random() < 0.5)
    if use_preset:
        cid = presets[index % len(presets)] if config.containers == "ccm" else int(rng.choice(presets))
        container = CCM_CONTAINERS[cid]
    else:
        container = random_container(rng)
        cid = 100 + config.first_id + index  # unique: a drawn shape is a container of its own
    kind = "box" if isinstance(container, BoxContainer) else ("cup" if container.kind == "cup" else "glass")
    combos = ccm_filling_combinations(kind)
    ftype, flevel = combos[int(rng.integers(len(combos)))]
    scenario = int(rng.integers(3))
    return _Drawn(container, cid, int(ftype), int(flevel), scenario)


def _annotation_row(rid: int, d: _Drawn, scene) -> dict:
    c = d.container
    cap = c.capacity
    if isinstance(c, BoxContainer):
        wt = wb = c.width
        depth = c.depth * 1000
    else:
        wt, wb, depth = c.width_top, c.width_bottom, -1
    mass_c = c.material_volume * container_material_density(c)
    mass_f = filling_mass(cap, d.filling_level, d.filling_type)
    return {
        "id": rid,
        "container id": d.container_id,
        "scenario": d.scenario,
        "background": -1,
        "illumination": -1,
        "width at the top": round(wt * 1000, 3),
        "width at the bottom": round(wb * 1000, 3),
        "height": round(c.height * 1000, 3),
        "depth": round(depth, 3) if depth != -1 else -1,
        "container capacity": round(cap * 1e6, 3),
        "container mass": round(mass_c * 1000, 3),
        "filling type": d.filling_type,
        "filling level": d.filling_level,
        "filling density": round(1e-3 * FILLING_DENSITIES[FILLING_TYPES[d.filling_type]], 3),
        "filling mass": round(mass_f * 1000, 3),
        "object mass": round((mass_c + mass_f) * 1000, 3),
        "handover starting frame": -1,
        "handover start timestamp": -1,
        "handover hand": -1,
    }


def _write_ground_truth(gt: Path, rid: str, d: _Drawn, scene, frames, p: "Prepared") -> None:
    import cv2

    out = gt / rid
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for view, seq in frames.items():
        for fr in seq:
            for imager in ("rgb", "ir1"):
                for amodal in (False, True):
                    m = fr.mask(imager, amodal=amodal)
                    tag = "amodal" if amodal else "visible"
                    cv2.imwrite(str(out / "masks" / f"{view}_{imager}_{tag}_{fr.frame:04d}.png"),
                                m.astype(np.uint8) * 255, [cv2.IMWRITE_PNG_BILEVEL, 1])  # 1-bit PNG
    d.container.solid_mesh().export(out / "container_solid.ply")
    d.container.cavity_mesh().export(out / "container_cavity.ply")
    fill = d.container.filling_mesh(scene.filling_fraction)
    if fill is not None:
        fill.export(out / "filling.ply")
    # Poses in the written rig's world (the board frame): estimators and ground truth share it.
    B = p.board_from_table
    np.save(out / "container_poses.npy", B @ np.asarray(scene.poses))
    info = {
        "container": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(d.container).items()},
        "container class": type(d.container).__name__,
        "container id": d.container_id,
        "capacity_m3": d.container.capacity,
        "filling_type": FILLING_TYPES[d.filling_type],
        "filling_fraction": scene.filling_fraction,
        "filling_height_m": scene.filling_height,
        "scenario": d.scenario,
        "held": bool(scene.held),
        "rig_jittered": d.jittered,
        "head_pose_ir1_to_world": (B @ np.asarray(scene.head_pose)).tolist(),
        "frame": "the written calibration's world (the board); the scene was built with the table top "
                 "at z = 0 and moved there by calibration.board_from_table",
        "calibration": _calibration_record(p),
        "sensor": {"preset": "ideal" if p.sensor == SensorConfig.ideal() else
                   ("realistic" if p.sensor == SensorConfig() else "custom"),
                   "views": {view: seq[0].sensor_state for view, seq in frames.items() if seq}},
    }
    (out / "scene.json").write_text(json.dumps(info, indent=1))


_BASE_RIGS: dict[str, Rig] = {}


def _base_rig(calib: Path | None) -> Rig:
    """The set's base rig, read once per process (worker processes read it themselves)."""
    key = str(calib)
    if key not in _BASE_RIGS:
        _BASE_RIGS[key] = ccm_like_rig() if calib is None else load_rig(calib)
    return _BASE_RIGS[key]


CALIBRATION_ERROR = {"angle_deg": 0.4, "shift_m": 0.004}
"""Largest error of each fixed view's written extrinsics (``calibration="realistic"``): a rigid
move of the device about its ir1 centre, as :func:`~recon.synthetic.scene.random_rig` draws it."""


@dataclass
class Prepared:
    """One recording of a set, drawn but not rendered (:func:`prepare_recording`).

    Attributes
    ----------
    drawn : _Drawn
    scene : Scene
        Built with the table top at z = 0 (the scene's own frame).
    written_rig : Rig
        What the recording's calibration files say (the board's world frame), at full size.
    render_rig : Rig
        The cameras that really made the images, in the scene's frame.
    board_from_table : (4, 4) float
        Scene (table) frame to the written world.
    true_rig : Rig
        The cameras that made the images, in the written world.
    sensor : SensorConfig
    rng : numpy Generator
        The recording's stream, where rendering goes on.
    """

    drawn: "_Drawn"
    scene: object
    written_rig: Rig
    render_rig: Rig
    board_from_table: np.ndarray
    true_rig: Rig
    sensor: SensorConfig
    rng: np.random.Generator


def prepare_recording(config: SynthConfig, k: int) -> Prepared:
    """Draw recording ``k`` of the set ``config`` (scene, rigs, calibration errors) from the
    stream ``(seed, k)``, as :func:`synthesize_recordings` does before it renders."""
    base = _base_rig(config.calib)
    rng = np.random.default_rng([config.seed, k])
    d = _draw(rng, k, config)
    scene = random_scene(
        rng,
        container=d.container,
        filling_type=FILLING_TYPES[d.filling_type],  # type: ignore[arg-type]
        filling_fraction=LEVEL_FRACTIONS[d.filling_level],
        n_frames=config.n_frames,
        held=d.scenario != 0,
    )
    rig = base
    if rng.random() < config.rig_jitter:
        rig, d.jittered = random_rig(rng, base), True
    if config.calibration == "realistic":
        board = random_board_frame(rng)
        true_rig = random_rig(rng, rig, max_angle_deg=CALIBRATION_ERROR["angle_deg"],
                              max_shift=CALIBRATION_ERROR["shift_m"])
    elif config.calibration == "exact":
        board, true_rig = np.eye(4), rig
    else:
        raise ValueError(f"SynthConfig.calibration must be 'realistic' or 'exact', got {config.calibration!r}")
    if config.sensor == "realistic":
        sensor = SensorConfig()
    elif config.sensor == "ideal":
        sensor = SensorConfig.ideal()
    else:
        raise ValueError(f"SynthConfig.sensor must be 'realistic' or 'ideal', got {config.sensor!r}")
    return Prepared(d, scene, rig, rig_in_frame(true_rig, board), board, true_rig, sensor, rng)


def _calibration_record(p: Prepared) -> dict:
    """How the written calibration differs from the cameras that made the images."""
    views = {}
    for v in p.written_rig.posed_views():
        w, t = v.camera("ir1"), p.true_rig[v.name].camera("ir1")
        dR = t.R @ w.R.T
        angle = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        views[v.name] = {
            "rotation_error_deg": angle,
            "centre_error_m": (t.center - w.center).tolist(),
            "true_world_to_camera": {im: np.vstack([np.column_stack([c.R, c.t]), [0, 0, 0, 1]]).tolist()
                                     for im in v.imagers for c in [p.true_rig[v.name].camera(im)]},
        }
    B = p.board_from_table
    n = B[:3, :3] @ np.array([0, 0, 1.0])
    return {
        "board_from_table": B.tolist(),
        # n . x + d = 0 for the table top in the written world.
        "table_plane": {"normal": n.tolist(), "d": float(-n @ B[:3, 3]),
                        "tilt_deg": float(np.degrees(np.arccos(np.clip(n[2], -1, 1))))},
        "views": views,
    }


def _synthesize_one(out: Path, config: SynthConfig, k: int, render_threads: int) -> tuple[dict, dict]:
    """Draw, render and write recording ``k`` of the set; returns its annotation row and the
    seconds spent per stage. Everything comes from the stream ``(seed, k)``."""
    t0 = time.perf_counter()
    p = prepare_recording(config, k)
    d, scene, rng, rig = p.drawn, p.scene, p.rng, p.written_rig
    t1 = time.perf_counter()
    frames = render_recording(scene, p.render_rig, rng=rng, sensor=p.sensor, scale=config.scale,
                              workers=render_threads)
    t2 = time.perf_counter()
    # The rig that estimators see: the calibrated views, and c4 without extrinsics as in CCM.
    written_rig = Rig({v.name: (v if v.has_extrinsics else View(v.name, v.intrinsics)) for v in rig})
    if config.scale != 1.0:
        written_rig = Rig({
            v.name: View(v.name, {k2: i.scaled(config.scale) for k2, i in v.intrinsics.items()}, v.extrinsics)
            for v in written_rig
        })
    duration = None
    if config.audio_duration is not None:
        duration = float(rng.uniform(*config.audio_duration))
    audio = synthesize_clip(
        filling_type=d.filling_type,
        filling_level=d.filling_level,
        container=container_acoustics(d.container),
        rng=rng,
        scenario=d.scenario,
        duration=duration,
    )
    t3 = time.perf_counter()
    rid_int = config.first_id + k
    stream_frames = {
        view: {
            "rgb": [f.rgb for f in seq],
            "ir1": [f.ir1 for f in seq],
            "ir2": [f.ir2 for f in seq],
            "depth": [f.depth for f in seq],
        }
        for view, seq in frames.items()
    }
    rid = write_recording(out, rid_int, rig=written_rig, frames=stream_frames,
                          audio=audio, video=config.video)
    _write_ground_truth(out / "_gt", rid, d, scene, frames, p)
    t4 = time.perf_counter()
    seconds = {"scene": t1 - t0, "render": t2 - t1, "audio": t3 - t2, "write": t4 - t3}
    return _annotation_row(rid_int, d, scene), seconds


def _init_worker() -> None:
    """A worker process: one ray-casting thread (the processes share the cores), and a heap
    that keeps what it frees. A recording allocates and frees image-sized arrays (1-11 MB)
    hundreds of times; glibc returns such blocks to the system and faults fresh zeroed pages
    in on the next one: half the page faults go and ~5 % of a recording's time here. The cost:
    the worker keeps its peak memory (1.45 GB measured) until it ends."""
    set_ray_casting_threads(1)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: its own allocator
        return
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)  # glibc's largest: blocks below it come from the heap
    libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)  # and the heap's top stays mapped


def synthesize_recordings(out: str | Path, config: SynthConfig = SynthConfig(), *, progress: bool = True,
                          workers: int = 2) -> list[dict]:
    """Write ``config.n`` synthetic recordings to ``out`` (CCM 2021 layout).

    Writes ``out/view{1..4}/...``, ``out/audio/...``, ``out/annotation.csv`` (official columns,
    exact ground truth) and ``out/_gt/<id>/`` (masks, meshes, poses, scene parameters), plus
    ``out/_gt/manifest.json`` with the configuration and the seconds each recording took.

    Parameters
    ----------
    out : path
    config : SynthConfig
    progress : bool
        A progress bar on stderr.
    workers : int
        Recordings made side by side in this many processes (one thread each); with one, the
        views of each recording are rendered in two threads instead. The files do not depend
        on it. The processes are spawned: a script that calls this with ``workers > 1`` needs
        the usual ``if __name__ == "__main__":`` guard.

    Returns
    -------
    rows : list of dict
        The annotation rows, in recording order.

    Raises
    ------
    RuntimeError
        Naming the recording that failed (the set stops there; ``annotation.csv`` lists the
        recordings written so far).
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _base_rig(config.calib)  # a bad calibration folder fails here, before any process starts
    done: dict[int, tuple[dict, dict]] = {}
    bar = tqdm(total=config.n, desc="synth", unit="rec", disable=not progress, file=sys.stderr)
    t_start = time.perf_counter()

    def finished(k: int, result: tuple[dict, dict]) -> None:
        done[k] = result
        # The CSV always lists the recordings written so far, in order: a stopped run leaves a
        # usable root.
        write_annotations(out / "annotation.csv", [done[i][0] for i in sorted(done)])
        bar.update(1)
        bar.set_postfix(s_per_rec=f"{(time.perf_counter() - t_start) / len(done):.1f}")

    def failed(k: int, e: Exception) -> RuntimeError:
        return RuntimeError(f"synthetic recording {config.first_id + k} (seed {config.seed}, index {k}) "
                            f"failed: {type(e).__name__}: {e}")

    workers = max(1, min(workers, config.n))
    try:
        _run_set(out, config, workers, finished, failed)
    finally:
        bar.close()
    rows = [done[k][0] for k in range(config.n)]
    manifest = {
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "seconds_total": time.perf_counter() - t_start,
        "workers": workers,
        "seconds_per_recording": [done[k][1] for k in range(config.n)],
    }
    (out / "_gt" / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return rows


def _run_set(out: Path, config: SynthConfig, workers: int, finished, failed) -> None:
    """Make every recording of the set, here (``workers == 1``) or in worker processes; hand
    each result to ``finished(k, result)`` as it comes, turn an error into ``failed(k, e)``."""
    if workers == 1:
        for k in range(config.n):
            try:
                result = _synthesize_one(out, config, k, 2)
            except Exception as e:
                raise failed(k, e) from e
            finished(k, result)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: Open3D and torch hold threads that a fork would copy mid-state.
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as ex:
            futures = {ex.submit(_synthesize_one, out, config, k, 1): k for k in range(config.n)}
            try:
                for fut in as_completed(futures):
                    k = futures[fut]
                    try:
                        result = fut.result()
                    except Exception as e:
                        raise failed(k, e) from e
                    finished(k, result)
            except BaseException:
                ex.shutdown(cancel_futures=True)  # a failed recording stops the set at once
                raise
