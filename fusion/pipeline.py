"""From CCM recordings to the official submission: capacity, filling type and level, masses.

Per recording (:func:`process_recording`): the capacity from the views (``recon.capacity``, fed
by ``recon.masks`` and ``recon.clouds``; where those modules are not there, the capacity is -1
with the reason, never a prior), the filling type and level from the sound (the shipped audio
model by default, the VGGish-embedding model when the root has embeddings and one is given), the
filling mass from both (:mod:`fusion.mass`), and the submission row in the official units.

:func:`run_pipeline` does that for a whole root, serially or on a Dask cluster (local processes
or an existing scheduler), with a per-recording cache:

- an entry is keyed by the content of the files the estimators read for that recording (the
  audio, the video files, the depth PNGs of the frames used, the calibration as read), the
  options, the model folders' content and the estimators' source code, so a re-run redoes
  nothing and a change of any of them redoes what it touches;
- an entry is written atomically (temporary file, fsync, rename) as soon as its recording is
  done, so a run killed at any point (SIGKILL included) loses at most the recordings in flight;
- an entry carries a digest of its payload: a corrupt one is reported and recomputed;
- the CSV is written once, atomically, at the end; a lock file (``flock``) stops a second run on
  the same output with a clear message (the kernel drops the lock when a run dies).

Bad recordings are reported and get a row of -1 (not estimated), and each recording is opened
afresh, so nothing of one leaks into the next.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from .atomic import write_atomic
from .mass import DensityTable, density_table, mass_from_probabilities
from .scores import SUBMISSION_COLUMNS, write_submission

__all__ = [
    "PipelineConfig",
    "PipelineError",
    "PipelineLockError",
    "RecordingResult",
    "PipelineReport",
    "ResultCache",
    "process_recording",
    "recording_inputs",
    "recording_frames",
    "cache_key",
    "code_state",
    "capacity_observation",
    "run_pipeline",
    "local_cluster",
    "CACHE_FORMAT",
]

REPO = Path(__file__).resolve().parents[1]
ASSETS = REPO / "assets"
CACHE_FORMAT = "fillmass-pipeline-cache"
_CACHE_VERSION = 1


class PipelineError(RuntimeError):
    """The run cannot start: a bad root, model, option or output."""


class PipelineLockError(PipelineError):
    """Another run holds the output's lock."""


@dataclass(frozen=True)
class PipelineConfig:
    """What a run estimates and with which models (every field enters the cache key).

    Attributes
    ----------
    estimators : tuple[str, ...]
        Capacity estimators (``recon.capacity.ESTIMATORS``); the first one that succeeds fills
        the submission.
    masks : {"depth", "given", "maskrcnn"}
        Container masks for the capacity (see ``recon.masks``).
    frames : tuple[int, ...]
        Frame indices the capacity is estimated on (each fitted alone, the median kept); only
        these frames are decoded. Three by default: a single frame's masks are wrong often
        enough (the forearm taken along, the torso behind a box) that the median of three
        scored 0.553 against 0.444 for frame 0 alone (capacity score, depth masks, dev sets
        of seeds 501 and 502), for about twice the time of a recording. Past a short
        recording's end the last frame is used once.
    frame_spread : int
        N > 0: instead of ``frames``, N frames spread evenly inside each recording (at 1/(N+1),
        ..., N/(N+1) of its shortest rgb stream; :func:`recording_frames`). A CCM recording has
        hundreds of frames: frames 0, 1, 2 are 33 ms apart and nearly alike, and at the start the
        container may still stand on the table.
    mask_dir : Path or None
        For ``masks="given"``: ``<mask_dir>/<id>/masks/<view>_rgb_visible_NNNN.png`` (the layout
        of a synthetic set's ``_gt``).
    audio_model : Path or None
        Model folder for raw audio (``fillmass audio train``); None: no type and level.
    embedding_model : Path or None
        Model folder trained on VGGish embeddings; used when the recording has one in
        ``embeddings``.
    embeddings : Path or None
        Folder of ``<id>.npy`` (T, 128) embeddings (default: ``ROOT/embeddings`` if it exists).
    densities : {"ccm2021", "seed", "ccm2020"}
        Density table (:func:`fusion.mass.density_table`).
    mass : {"argmax", "expectation"}
        Filling mass from the decided type and level, or their expectation.
    threads : int
        CPU threads of every pool (torch, OpenCV, BLAS, OpenMP) inside one recording, the same in
        every worker, so that serial and parallel runs compute alike and N workers on N cores do
        not oversubscribe them (:class:`_ThreadLimits`).
    """

    estimators: tuple[str, ...] = ("auto",)
    masks: Literal["depth", "given", "maskrcnn"] = "depth"
    frames: tuple[int, ...] = (0, 1, 2)
    frame_spread: int = 0
    mask_dir: Path | None = None
    audio_model: Path | None = ASSETS / "audio_model"
    embedding_model: Path | None = None
    embeddings: Path | None = None
    densities: Literal["ccm2021", "seed", "ccm2020"] = "ccm2021"
    mass: Literal["argmax", "expectation"] = "argmax"
    threads: int = 1


@dataclass
class RecordingResult:
    """What the pipeline found for one recording (JSON-able, picklable).

    ``row`` holds the submission columns in the official units; ``tasks`` per task
    (capacity, audio, filling mass, container mass) ``{"status": "ok" | "failed", "reason": ...}``.
    """

    id: str
    row: dict[str, float]
    tasks: dict[str, dict[str, str]] = field(default_factory=dict)
    capacity: dict[str, dict] = field(default_factory=dict)
    audio: dict = field(default_factory=dict)
    seconds: float = 0.0
    error: str | None = None
    code: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "RecordingResult":
        return cls(**d)


@dataclass
class PipelineReport:
    """What a run did."""

    out: Path
    n: int
    computed: list[str]
    cached: list[str]
    bad: dict[str, str]
    corrupt: list[str]
    seconds: float
    results: dict[str, RecordingResult]

    def summary(self) -> str:
        per = self.seconds / len(self.computed) if self.computed else float("nan")
        return (f"{self.n} recording(s): {len(self.computed)} computed, {len(self.cached)} from the cache, "
                f"{len(self.bad)} bad" + (f", {len(self.corrupt)} corrupt cache entries recomputed" if self.corrupt else "")
                + f"; {self.seconds:.1f} s" + (f" ({per:.2f} s per computed recording)" if self.computed else ""))


# --------------------------------------------------------------------------------------------
# Hashing


def _hash_file(h, path: Path) -> None:
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


_SAMPLED_ABOVE = 8 << 20  # bytes; videos above this are fingerprinted, not read whole
_SAMPLE_HEAD, _SAMPLE_TAIL, _SAMPLE_BLOCK, _SAMPLE_BLOCKS = 4 << 20, 1 << 20, 64 << 10, 32


def _sample_file(h, path: Path) -> None:
    """A video's fingerprint: its size, its first 4 MiB (the container header and the first
    groups of pictures, what a seek to the early frames decodes), its last 1 MiB (where an mp4
    without "faststart" keeps its index) and 32 blocks of 64 KiB spread evenly in between.

    Hashing a whole CCM recording's twelve videos reads hundreds of MB to decode a few frames;
    this reads ~6 MB per video. A re-encoded, trimmed or replaced video changes its size or
    these bytes; only an in-place edit of the same length that misses every sampled byte goes
    unseen (then delete its cache entry, or the cache folder)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        h.update(f"size={size}\0".encode())
        h.update(f.read(_SAMPLE_HEAD))
        inner = size - _SAMPLE_HEAD - _SAMPLE_TAIL
        for i in range(_SAMPLE_BLOCKS):
            f.seek(_SAMPLE_HEAD + (inner - _SAMPLE_BLOCK) * i // (_SAMPLE_BLOCKS - 1))
            h.update(f.read(_SAMPLE_BLOCK))
        f.seek(size - _SAMPLE_TAIL)
        h.update(f.read(_SAMPLE_TAIL))


def _digest_files(paths: Iterable[Path], *, base: Path | None = None, sampled: Iterable[Path] = ()) -> str:
    """Digest of the files' names (relative to ``base``) and contents; the ``sampled`` ones
    larger than 8 MiB by their fingerprint (:func:`_sample_file`)."""
    h = hashlib.blake2b(digest_size=20)
    sampled = set(sampled)
    for p in sorted(paths, key=str):
        # a --mask-dir or --embeddings outside ROOT: named by its absolute path
        name = str(p.relative_to(base)) if base is not None and p.is_relative_to(base) else str(p)
        h.update(name.encode() + b"\0")
        if p in sampled and p.stat().st_size > _SAMPLED_ABOVE:
            h.update(b"sampled\0")
            _sample_file(h, p)
        else:
            _hash_file(h, p)
        h.update(b"\1")
    return h.hexdigest()


def model_digest(folder: Path | None) -> str:
    """Content digest of a model folder (every file in it), or ``"none"``."""
    if folder is None:
        return "none"
    folder = Path(folder)
    if not folder.is_dir():
        return f"missing:{folder}"
    return _digest_files([p for p in folder.rglob("*") if p.is_file()], base=folder)


_CODE_PACKAGES = ("calib", "audio", "recon")
_CODE_FUSION = ("fusion/ccm.py", "fusion/mass.py", "fusion/pipeline.py", "fusion/scores.py")
_CODE_OPTIONAL = ("recon/capacity.py", "recon/masks.py", "recon/clouds.py", "fusion/fuse.py")
_FILE_DIGESTS: dict[tuple[str, int, int], str] = {}
_CODE_FILES: dict = {}  # the imported modules' names, and their source files


def _file_digest(path: Path) -> str:
    try:
        st = path.stat()
    except FileNotFoundError:
        return "absent"
    memo = (str(path), st.st_mtime_ns, st.st_size)
    if memo not in _FILE_DIGESTS:
        h = hashlib.blake2b(digest_size=16)
        _hash_file(h, path)
        _FILE_DIGESTS[memo] = h.hexdigest()
    return _FILE_DIGESTS[memo]


def code_state() -> dict[str, str]:
    """Digest of each source file the estimators ran on (the modules of calib, audio and recon
    this process imported, the fusion modules of the pipeline) and of the capacity modules,
    ``"absent"`` where missing: an entry is redone when one of them changes or appears. Only
    the modules imported count, so an edit elsewhere in the tree keeps the cache."""
    names = frozenset(n for n in sys.modules if n.split(".")[0] in _CODE_PACKAGES)
    if _CODE_FILES.get("names") != names:  # resolving every module's path is the costly part
        files = set(_CODE_FUSION) | set(_CODE_OPTIONAL)
        for name in names:
            f = getattr(sys.modules.get(name), "__file__", None)
            if f:
                try:
                    files.add(Path(f).resolve().relative_to(REPO).as_posix())
                except ValueError:
                    pass
        _CODE_FILES.update(names=names, files=sorted(files))
    return {rel: _file_digest(REPO / rel) for rel in _CODE_FILES["files"]}


def _code_matches(state: dict[str, str]) -> bool:
    return bool(state) and all(_file_digest(REPO / rel) == d for rel, d in state.items())


def _embedding_path(config: PipelineConfig, root: Path, rid: str) -> Path | None:
    folder = config.embeddings if config.embeddings is not None else root / "embeddings"
    if config.embedding_model is None or not Path(folder).is_dir():
        return None
    p = Path(folder) / f"{rid.replace('/', '_')}.npy"
    return p if p.is_file() else None


_CAPACITY_STREAMS = ("rgb", "depth")  # what capacity_observation decodes, of the posed views only


def recording_frames(rec, config: PipelineConfig) -> tuple[int, ...]:
    """The frame indices the capacity is estimated on: ``config.frames``, or with
    ``config.frame_spread = N`` N frames spread evenly inside the recording (its views' shortest
    rgb stream, as :func:`capacity_observation` clamps to)."""
    if config.frame_spread <= 0:
        return tuple(config.frames)
    from .ccm import RecordingError

    counts = []
    for v in rec.views:
        try:
            counts += [rec.frame_count(v, "rgb")] if "rgb" in rec.streams(v) else []
        except RecordingError:
            pass
    n = min(counts) if counts and min(counts) > 0 else 1
    m = int(config.frame_spread)
    return tuple(dict.fromkeys(int(k) for k in np.floor(np.arange(1, m + 1) * n / (m + 1))))


def recording_inputs(rec, config: PipelineConfig, root: Path) -> list[Path]:
    """The files the estimators read for one recording: the audio, the rgb videos and the depth
    (or PNG frame) files of the frames used, of the posed views (the capacity decodes nothing
    else: ``view_frames(ir1=False, posed_only=True)``), and the embedding file if one is used."""
    files: list[Path] = []
    frames = recording_frames(rec, config)
    if rec.audio_path is not None:
        files.append(rec.audio_path)
    for view, streams in rec.sources.items():
        if view not in rec.rig.views or not rec.rig[view].has_extrinsics:
            continue
        for stream, src in streams.items():
            if stream not in _CAPACITY_STREAMS:
                continue
            if src.is_video:
                files.append(src.path)
            else:
                pngs = src._png_list()
                files += [pngs[min(k, len(pngs) - 1)][1] for k in frames if pngs and k >= 0]
        if config.masks == "given":
            files += [p for k in frames if (p := _given_mask(config.mask_dir, rec.id, view, k)) is not None]
    emb = _embedding_path(config, root, rec.id)
    if emb is not None:
        files.append(emb)
    return files


def _rig_text(rig) -> str:
    """The calibration the capacity uses, as read (what the pickles gave), canonically: the rgb
    imager of each posed view (the others' imagers and the worn view's are never used)."""
    parts = []
    for name in sorted(rig.names):
        v = rig[name]
        if not v.has_extrinsics:
            continue
        for imager in sorted(set(v.intrinsics) & {"rgb"}):
            i = v.intrinsics[imager]
            parts.append(f"{name}/{imager}: K={np.asarray(i.K).tolist()} size={i.width}x{i.height} "
                         f"dist={np.asarray(i.dist).tolist()}")
            if v.extrinsics is not None:
                R, t = v.extrinsics[imager]
                parts.append(f"  R={np.asarray(R).tolist()} t={np.asarray(t).tolist()}")
    return "\n".join(parts)


def cache_key(rec, config: PipelineConfig, root: Path, *, models: str) -> str:
    """Digest of one recording's inputs (content; videos by a fingerprint, :func:`_sample_file`),
    calibration, the options and the models (the code is checked per entry, :func:`code_state`)."""
    h = hashlib.blake2b(digest_size=20)
    h.update(f"{CACHE_FORMAT}/{_CACHE_VERSION}\0{rec.id}\0{rec.layout}\0".encode())
    h.update(json.dumps(_config_json(config), sort_keys=True).encode())
    h.update(f"\0models={models}\0".encode())
    h.update(_rig_text(rec.rig).encode())
    h.update(f"\0frame counts={_frame_counts(rec)}\0".encode())
    videos = [src.path for streams in rec.sources.values() for src in streams.values() if src.is_video]
    h.update(b"\0inputs=" + _digest_files(recording_inputs(rec, config, root), base=root, sampled=videos).encode())
    return h.hexdigest()


def _frame_counts(rec) -> str:
    """Each view's rgb frame count (from the headers read when it was opened): the capacity
    clamps the frames asked to the shortest view's, the worn one's included, whose frames it
    never decodes or hashes."""
    from .ccm import RecordingError

    out = []
    for v in rec.views:
        if "rgb" in rec.streams(v):
            try:
                out.append(f"{v}={rec.frame_count(v, 'rgb')}")
            except RecordingError:
                out.append(f"{v}=unreadable")
    return ",".join(out)


def _config_json(config: PipelineConfig) -> dict:
    d = asdict(config)
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}


# --------------------------------------------------------------------------------------------
# The cache


class ResultCache:
    """One JSON file per recording: ``{format, version, id, key, digest, result}``.

    Parameters
    ----------
    folder : Path
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def path(self, rid: str) -> Path:
        return self.folder / (rid.replace("/", "__") + ".json")

    @staticmethod
    def _payload_digest(result: dict) -> str:
        return hashlib.blake2b(json.dumps(result, sort_keys=True).encode(), digest_size=20).hexdigest()

    def get(self, rid: str, key: str) -> tuple[RecordingResult | None, str | None]:
        """``(result, None)`` on a valid entry for ``key``; ``(None, None)`` when there is none or
        it is for other inputs; ``(None, reason)`` when the entry is corrupt."""
        p = self.path(rid)
        if not p.is_file():
            if p.is_symlink() or p.exists():  # a folder, a dangling link, a fifo: never ours
                return None, f"{p}: not a regular file"
            return None, None
        try:
            entry = json.loads(p.read_text())
            if not isinstance(entry, dict) or entry.get("format") != CACHE_FORMAT:
                return None, f"{p}: not a fillmass cache entry"
            if entry.get("version") != _CACHE_VERSION or entry.get("key") != key or entry.get("id") != rid:
                return None, None  # stale: other inputs, options or code
            if entry.get("digest") != self._payload_digest(entry["result"]):
                return None, f"{p}: digest mismatch (corrupt entry)"
            result = RecordingResult.from_json(entry["result"])
            if not _code_matches(result.code):
                return None, None  # stale: the estimators' code changed
            return result, None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
            return None, f"{p}: unreadable ({type(e).__name__}: {e})"

    def put(self, key: str, result: RecordingResult) -> Path:
        payload = result.to_json()
        entry = {"format": CACHE_FORMAT, "version": _CACHE_VERSION, "id": result.id, "key": key,
                 "digest": self._payload_digest(payload), "result": payload}
        p = self.path(result.id)
        if p.is_symlink() or (p.exists() and not p.is_file()):
            # what get() reported as corrupt; a rename cannot replace a folder
            import shutil

            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        return write_atomic(p, lambda tmp: tmp.write_text(json.dumps(entry)))


class _OutputLock:
    """``flock`` on ``<out>.lock``: a second run on the same output is refused; dropped by the
    kernel when the holder dies, so a killed run never blocks the next."""

    def __init__(self, out: Path):
        self.path = out.with_name(out.name + ".lock")
        self.fd: int | None = None

    def __enter__(self):
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise PipelineLockError(f"{self.path}: another `fillmass estimate` (pid {holder}) is writing "
                                    f"{self.path.with_name(self.path.name[:-5])}; wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock; the file stays (removing it would race)
            self.fd = None


# --------------------------------------------------------------------------------------------
# One recording


_MODELS: dict[tuple[str, str], object] = {}


def _ensemble(folder: Path):
    """The model folder's ensemble, loaded once per process (per content)."""
    from audio.ensemble import load_ensemble

    # keyed by the files' identity (size, mtime), not their digest: this runs per recording
    files = sorted(p for p in Path(folder).rglob("*") if p.is_file())
    key = (str(Path(folder).resolve()), str([(p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files]))
    if key not in _MODELS:
        _MODELS.clear()
        _MODELS[key] = load_ensemble(folder)
    return _MODELS[key]


def _failed(reason: str) -> dict[str, str]:
    return {"status": "failed", "reason": reason}


_OK = {"status": "ok", "reason": ""}


def _given_mask(mask_dir: Path | None, rid: str, view: str, k: int) -> Path | None:
    if mask_dir is None:
        return None
    p = Path(mask_dir) / rid.replace("/", "_") / "masks" / f"{view}_rgb_visible_{k:04d}.png"
    return p if p.is_file() else None


def capacity_observation(rec, *, frames: tuple[int, ...] = (0, 1, 2), masks: str = "depth",
                         mask_dir: Path | None = None):
    """A ``recon.capacity.CapacityObservation`` of some frames of a recording.

    Per frame: the views' :class:`recon.clouds.ViewFrame` (``fusion.fuse.view_frames``), their
    clouds (world frame, posed views only; every 2nd pixel of a 1280x720 frame, the masks'
    working grid), the table plane fitted to them (never assumed), the
    container masks (``recon.masks.segment_container``: ``given`` reads
    ``mask_dir/<id>/masks/<view>_rgb_visible_NNNN.png``) and the container points inside them.

    Returns
    -------
    observation : CapacityObservation
    notes : list[str]
        Views or frames that could not be used, and why.

    Raises
    ------
    ImportError
        When ``recon.capacity``, ``recon.masks``, ``recon.clouds`` or ``fusion.fuse`` is not there.
    """
    from recon.capacity import CapacityObservation, FrameObservation
    from recon.clouds import CloudConfig, PlaneNotFoundError, fit_table_plane, view_cloud
    from recon.masks import container_points, segment_container

    from .fuse import view_frames

    notes: list[str] = []
    observed = []
    # A frame past a short recording's end would be read as its last frame again (view_frames
    # clamps): the median over frames would then count that frame twice.
    from .ccm import RecordingError

    counts = []
    for v in rec.views:
        try:
            counts += [rec.frame_count(v, "rgb")] if "rgb" in rec.streams(v) else []
        except RecordingError:
            pass  # view_frames reports the broken stream
    last = min(counts) - 1 if counts and min(counts) > 0 else None
    if last is not None and any(k > last for k in frames):
        kept = tuple(dict.fromkeys(min(k, last) for k in frames))
        notes.append(f"frames {list(frames)} asked, the recording has {last + 1}: using {list(kept)}")
        frames = kept
    for k in frames:
        vfs, problems = view_frames(rec, k, ir1=False, posed_only=True)  # what the cache key hashes
        notes += [f"frame {k} {v}: {why}" for v, why in problems.items()]
        posed = {v: f for v, f in vfs.items() if f.camera is not None}
        if not posed:
            notes.append(f"frame {k}: no view with extrinsics")
            continue
        # The masks' region stages work on a grid ~640 px wide (recon.masks, work_width): clouds
        # at the same stride hold every point they use, a quarter of a 1280x720 frame's.
        stride = {v: max(1, f.shape[1] // 640) for v, f in posed.items()}
        clouds = {v: view_cloud(f, config=CloudConfig(stride=stride[v])) for v, f in posed.items()
                  if f.depth is not None}
        plane = None
        if clouds:
            pts = np.concatenate([c.points for c in clouds.values()])
            nrm = [c.normals for c in clouds.values()]
            nrm = np.concatenate(nrm) if all(n is not None for n in nrm) else None
            try:
                plane = fit_table_plane(pts, nrm)
            except PlaneNotFoundError as e:
                notes.append(f"frame {k}: no table plane ({e})")
        given = None
        if masks == "given":
            import cv2

            from .ccm import ImageFileError, read_png

            given = {}
            for v in posed:
                p = _given_mask(mask_dir, rec.id, v, k)
                try:  # the header is checked first: a mask PNG may claim 10^10 pixels
                    given[v] = None if p is None else read_png(p, cv2.IMREAD_GRAYSCALE)
                except ImageFileError as e:
                    given[v] = None
                    notes.append(f"frame {k} {v}: given mask refused: {e}")
        # The clouds are handed on so that the segmenter does not back-project the depth again.
        results = segment_container(posed, method=masks, plane=plane, given=given, clouds=clouds)
        ok = {v: r for v, r in results.items() if r.status == "ok" and r.mask is not None}
        notes += [f"frame {k} {v}: mask failed ({r.reason})" for v, r in results.items() if v not in ok]
        if not ok:
            continue
        cp = (container_points({v: c for v, c in clouds.items() if v in ok}, ok, frames=posed)
              if clouds else None)
        has_pts = cp is not None and len(cp.points) > 0
        observed.append(FrameObservation(
            cameras={v: posed[v].camera for v in ok}, masks={v: r.mask for v, r in ok.items()},
            points=cp.points if has_pts else None, normals=cp.normals if has_pts else None,
            table=(np.asarray(plane.normal, float), float(plane.offset)) if plane is not None else None,
            point_stride=max((stride[v] for v in ok if v in clouds), default=1)))
    return CapacityObservation(tuple(observed)), notes


def _primitive_json(primitive) -> dict | None:
    """The fitted shape as JSON (``recon.simexport.primitive_to_dict``), for ``fillmass export``."""
    if primitive is None:
        return None
    try:
        from recon.simexport import ExportError, primitive_to_dict
    except ImportError:
        return None
    try:
        return primitive_to_dict(primitive)
    except ExportError:
        return None


def _capacity(rec, config: PipelineConfig) -> tuple[dict[str, str], dict[str, dict], dict | None]:
    """(task status, per-estimator summaries, chosen estimate) for one recording."""
    from .ccm import RecordingError

    try:
        from recon.capacity import estimate_capacity

        obs, notes = capacity_observation(rec, frames=recording_frames(rec, config), masks=config.masks,
                                          mask_dir=config.mask_dir)
    except ImportError as e:
        return _failed(f"no capacity estimator available: {e}"), {}, None
    except RecordingError as e:
        return _failed(f"frames unreadable: {e}"), {}, None
    if not obs.frames:
        return _failed("no frame with a container mask" + (f" ({'; '.join(notes)})" if notes else "")), {}, None
    estimates = estimate_capacity(obs, estimators=tuple(config.estimators))
    out: dict[str, dict] = {}
    chosen = None
    for name, est in estimates.items():
        d = {"capacity": float(est.capacity), "width_top": float(est.width_top),
             "width_bottom": float(est.width_bottom), "height": float(est.height),
             "uncertainty": float(est.uncertainty), "status": est.status, "reason": est.reason,
             "seconds": float(est.seconds), "estimator": est.estimator,
             "kind": str(getattr(est, "kind", "") or ""), "frames_used": int(getattr(est, "frames_used", 0) or 0),
             "primitive": _primitive_json(est.primitive)}
        out[name] = d
        if chosen is None and est.status == "ok" and est.capacity > 0:
            chosen = d
    if chosen is None:
        reasons = "; ".join(f"{k}: {v['reason']}" for k, v in out.items()) or "no estimate returned"
        return _failed(f"capacity not estimated ({reasons})"), out, None
    st = dict(_OK)
    st["reason"] = f"{chosen['estimator']}" + (f"; {'; '.join(notes)}" if notes else "")
    return st, out, chosen


def _audio(rec, config: PipelineConfig, root: Path) -> tuple[dict[str, str], dict]:
    """(task status, {type_proba, level_proba, filling_type, filling_level, model})."""
    from audio.classifiers import EmbeddingError, ModelFileError
    from audio.features import FeatureError
    from audio.io import AudioFileError

    from .ccm import RecordingError

    emb = _embedding_path(config, root, rec.id)
    try:
        if emb is not None:
            from audio.embeddings import read_embedding

            ens, item, model = _ensemble(config.embedding_model), read_embedding(emb), config.embedding_model
        elif config.audio_model is not None:
            ens, item, model = _ensemble(config.audio_model), rec.audio(), config.audio_model
        else:
            return _failed("no audio model given"), {}
        if ens.input != ("embedding" if emb is not None else "audio"):
            return _failed(f"{model} reads {ens.input}, not {'embeddings' if emb is not None else 'audio'}"), {}
        pred = ens.predict([item], sources=[rec.id])
    except (RecordingError, AudioFileError, FeatureError, EmbeddingError, ModelFileError) as e:
        return _failed(str(e)), {}
    return dict(_OK), {"type_proba": [float(v) for v in pred.type_proba[0]],
                       "level_proba": [float(v) for v in pred.level_proba[0]],
                       "filling_type": int(pred.filling_type[0]), "filling_level": int(pred.filling_level[0]),
                       "model": str(model), "input": ens.input}


def _row(rid: str, capacity: dict | None, audio: dict, mass_kg: float | None) -> dict[str, float]:
    row = {c: -1.0 for c in SUBMISSION_COLUMNS}
    row["Configuration ID"] = int(rid) if rid.isdigit() else -1
    if capacity is not None:
        row["Container capacity"] = capacity["capacity"] * 1e6  # m^3 -> mL
        for col, k in (("Width at the top", "width_top"), ("Width at the bottom", "width_bottom"), ("Height", "height")):
            if capacity[k] > 0:
                row[col] = capacity[k] * 1e3  # m -> mm
    if audio:
        for col, p in zip(("None", "Pasta", "Rice", "Water"), audio["type_proba"]):
            row[col] = p
        for col, p in zip(("Empty", "Half-full", "Full"), audio["level_proba"]):
            row[col] = p
        row["Filling type"], row["Filling level"] = audio["filling_type"], audio["filling_level"]
    if mass_kg is not None:
        row["Filling mass"] = mass_kg * 1e3  # kg -> g
    return row


class _ThreadLimits:
    """Every thread pool of the process (torch, OpenCV, OpenBLAS, OpenMP: Open3D's and
    scikit-learn's) held at ``n`` threads while a recording is processed.

    The same in the parent (serial runs) and in each Dask worker: two workers on two cores each
    running pools of two threads would oversubscribe the cores, and a BLAS reduction split over
    another number of threads sums in another order, so serial and parallel runs would not
    compute alike."""

    def __init__(self, n: int):
        self.n = max(1, int(n))
        self._pools = None
        self._undo: list = []

    def __enter__(self):
        try:
            import torch

            self._undo.append((torch.set_num_threads, torch.get_num_threads()))
            torch.set_num_threads(self.n)
        except ImportError:
            pass
        try:
            import cv2

            self._undo.append((cv2.setNumThreads, cv2.getNumThreads()))
            cv2.setNumThreads(self.n)
        except ImportError:
            pass
        try:  # a requirement of scikit-learn
            from threadpoolctl import threadpool_limits

            self._pools = threadpool_limits(limits=self.n)
        except ImportError:
            self._pools = None
        return self

    def __exit__(self, *exc):
        if self._pools is not None:
            self._pools.restore_original_limits()
        for setter, before in reversed(self._undo):
            setter(before)
        self._undo.clear()


def process_recording(root: str | Path, rid: str, config: PipelineConfig) -> RecordingResult:
    """Everything for one recording, opened afresh (never raises for bad input: a recording that
    cannot be opened comes back with ``error`` set and a row of -1); every thread pool is held at
    ``config.threads`` meanwhile (:class:`_ThreadLimits`)."""
    t0 = time.perf_counter()
    with _ThreadLimits(config.threads):
        return _process(Path(root), rid, config, t0)


def _process(root: Path, rid: str, config: PipelineConfig, t0: float) -> RecordingResult:
    from .ccm import RecordingError, open_recording

    try:
        rec = open_recording(root, rid)
    except RecordingError as e:
        return RecordingResult(rid, _row(rid, None, {}, None), error=str(e), seconds=time.perf_counter() - t0)
    try:
        return _estimate(rec, root, config, t0)
    finally:
        rec.close()  # its open videos: a worker holds one recording's decoders at a time


def _estimate(rec, root: Path, config: PipelineConfig, t0: float) -> RecordingResult:
    tasks: dict[str, dict[str, str]] = {}
    # An estimator that breaks on one recording must not stop the others: the failure is that
    # task's status, with the exception named.
    try:
        tasks["capacity"], per_estimator, chosen = _capacity(rec, config)
    except Exception as e:  # noqa: BLE001
        tasks["capacity"], per_estimator, chosen = _failed(f"capacity estimator failed: {type(e).__name__}: {e}"), {}, None
    try:
        tasks["audio"], audio = _audio(rec, config, root)
    except Exception as e:  # noqa: BLE001
        tasks["audio"], audio = _failed(f"audio model failed: {type(e).__name__}: {e}"), {}
    mass = None
    if chosen is not None and audio:
        table: DensityTable = density_table(config.densities)
        mass = mass_from_probabilities(chosen["capacity"], audio["type_proba"], audio["level_proba"],
                                       audio["filling_type"], audio["filling_level"], method=config.mass,
                                       densities=table)
        tasks["filling mass"] = {"status": "ok", "reason": f"{config.mass}, densities {table.densities()[1]}"}
    else:
        missing = [t for t, ok in (("capacity", chosen is not None), ("type and level", bool(audio))) if not ok]
        tasks["filling mass"] = _failed(f"needs the {' and the '.join(missing)}")
    tasks["container mass"] = _failed("no container-mass estimator")
    row = _row(rec.id, chosen, audio, mass)
    seconds = time.perf_counter() - t0
    row["Execution time"] = seconds * 1e3  # the official form's unit: ms
    return RecordingResult(rec.id, row, tasks, per_estimator, audio, seconds, code=code_state())


# --------------------------------------------------------------------------------------------
# A root


def _bad_result(rid: str, reason: str) -> RecordingResult:
    return RecordingResult(rid, _row(rid, None, {}, None), error=reason)


def _check_models(config: PipelineConfig) -> None:
    """Load the model folders once here, so that a bad one stops the run with its message
    instead of failing every recording."""
    from audio.classifiers import ModelFileError

    for m in (config.audio_model, config.embedding_model):
        if m is not None:
            try:
                _ensemble(m)
            except ModelFileError as e:
                raise PipelineError(str(e)) from e


def _execute_serial(jobs, root, config, on_done):
    for rid in jobs:
        on_done(rid, process_recording(root, rid, config))


def local_cluster(workers: int):
    """A ``distributed.LocalCluster`` of ``workers`` processes of one thread each, bound to
    127.0.0.1, as ``fillmass estimate --workers`` runs recordings on.

    distributed starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (to hand freed memory
    back to the system). With it set, glibc's malloc stops raising its mmap threshold, so each
    temporary array above 128 KiB is mapped afresh and its pages faulted in and zeroed: the
    same frame's clouds and masks took 1.4-1.5x the CPU in such a worker (view_cloud 0.51 s
    instead of 0.35 s, the depth masks 1.6 s instead of 1.1 s; 1280x720). These workers run
    without it: each holds one recording at a time, so its memory stays bounded anyway.
    """
    import logging

    import dask
    from distributed import LocalCluster

    # a nanny of an earlier cluster in this process left it in os.environ, which workers inherit
    if os.environ.get("MALLOC_TRIM_THRESHOLD_") == str(dask.config.get(
            "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_", None)):
        del os.environ["MALLOC_TRIM_THRESHOLD_"]
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, scheduler_port=0, silence_logs=logging.ERROR)


def _execute_dask(jobs, root, config, on_done, *, keys: dict[str, str], workers: int, scheduler: str | None):
    from distributed import Client, KilledWorker, as_completed

    cluster = None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as e:
            raise PipelineError(f"cannot reach the Dask scheduler {scheduler}: {e}") from e
    else:
        cluster = local_cluster(workers)
        client = Client(cluster)
    try:
        # the key names the inputs too: a shared scheduler must not hand one run another's result
        futures = {client.submit(process_recording, str(root), rid, config, key=f"fillmass-{rid}-{keys[rid][:16]}",
                                 pure=False): rid for rid in jobs}
        for fut in as_completed(futures):
            rid = futures.pop(fut)  # released once read: a worker keeps a result while a future holds it
            try:
                res = fut.result()
            except KilledWorker as e:
                res = _bad_result(rid, f"its worker died repeatedly ({e})")
            except Exception as e:  # noqa: BLE001 - a task lost to the cluster is that recording's failure
                res = _bad_result(rid, f"the Dask task failed: {type(e).__name__}: {e}")
            on_done(rid, res)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_pipeline(root: str | Path, out: str | Path, config: PipelineConfig = PipelineConfig(), *,
                 workers: int = 0, scheduler: str | None = None, cache: str | Path | None = None,
                 progress: bool = True, log: Callable[[str], None] | None = None) -> PipelineReport:
    """Estimate every recording of a CCM root and write the submission CSV ``out``.

    Parameters
    ----------
    root : Path
        CCM root (see :func:`fusion.ccm.list_recordings`).
    out : Path
        Submission CSV to write (atomically, at the end).
    config : PipelineConfig
    workers : int
        0: in this process; N >= 1: a local Dask cluster of N worker processes.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of an existing Dask scheduler (overrides ``workers``).
    cache : Path, optional
        Cache folder (default ``<out>.cache`` beside the CSV).
    progress : bool
        Progress bar (recordings done, rate, time left) on stderr.
    log : callable, optional
        Where report lines go (default: stderr).

    Raises
    ------
    PipelineError
        The root is not a CCM root, a model folder is unusable, the output is locked.
    """
    from .ccm import RecordingError, list_recordings

    log = log or (lambda s: print(s, file=sys.stderr))
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    if scheduler is not None and not scheduler.startswith("tcp://"):
        raise PipelineError(f"--scheduler must be tcp://HOST:PORT, got {scheduler!r}")
    if workers < 0:
        raise PipelineError("--workers must be >= 0")
    if not config.frames or any(k < 0 for k in config.frames):
        raise PipelineError(f"--frames must be indices >= 0, got {config.frames}")
    if config.frame_spread < 0:
        raise PipelineError(f"--frame-spread must be >= 0, got {config.frame_spread}")
    if config.masks == "given" and config.mask_dir is None:
        raise PipelineError("--masks given needs --mask-dir")
    try:
        density_table(config.densities)
    except ValueError as e:
        raise PipelineError(str(e)) from e
    try:
        listing = list_recordings(root)
    except RecordingError as e:
        raise PipelineError(str(e)) from e
    cache_dir = Path(cache) if cache is not None else out.with_name(out.name + ".cache")
    try:
        with _OutputLock(out):
            store = ResultCache(cache_dir)
            # temporary files of a run that was killed while writing (only lock holders write here)
            for stale in [*cache_dir.glob(".*.tmp"), *out.parent.glob(f".{out.name}.*.tmp")]:
                stale.unlink(missing_ok=True)
            models = model_digest(config.audio_model) + "+" + model_digest(config.embedding_model)
            results: dict[str, RecordingResult] = {}
            bad: dict[str, str] = {}
            for e in listing.errors:
                bad[e.recording] = str(e)
                log(f"skipped: {e}")
                if e.recording.isdigit():
                    results[e.recording] = _bad_result(e.recording, str(e))
            keys: dict[str, str] = {}
            cached, corrupt, todo = [], [], []
            for rec in listing.recordings:
                try:
                    keys[rec.id] = cache_key(rec, config, root, models=models)
                except (OSError, RecordingError) as e:
                    bad[rec.id] = f"recording {rec.id}: cannot read its files ({e})"
                    log(f"skipped: {bad[rec.id]}")
                    results[rec.id] = _bad_result(rec.id, bad[rec.id])
                    continue
                hit, problem = store.get(rec.id, keys[rec.id])
                if problem:
                    corrupt.append(rec.id)
                    log(f"cache: {problem}; recomputing")
                if hit is not None:
                    results[rec.id] = hit
                    cached.append(rec.id)
                else:
                    todo.append(rec.id)
            computed: list[str] = []
            if todo:
                _check_models(config)
                from tqdm import tqdm

                bar = tqdm(total=len(todo), desc="estimate", unit="rec", file=sys.stderr, disable=not progress,
                           dynamic_ncols=True)

                def on_done(rid: str, res: RecordingResult) -> None:
                    results[rid] = res
                    if res.error is None:
                        store.put(keys[rid], res)
                        computed.append(rid)
                    else:
                        bad[rid] = res.error
                        bar.write(f"skipped: {res.error}", file=sys.stderr)
                    bar.update(1)

                try:
                    if scheduler is not None or workers >= 1:
                        _execute_dask(todo, root, config, on_done, keys=keys, workers=max(workers, 1),
                                      scheduler=scheduler)
                    else:
                        _execute_serial(todo, root, config, on_done)
                finally:
                    bar.close()
            rows = [r.row for r in results.values() if r.row["Configuration ID"] >= 0]
            unnumbered = [rid for rid, r in results.items() if r.row["Configuration ID"] < 0]
            if unnumbered:
                log(f"{len(unnumbered)} recording(s) have no numeric id (CCM 2020 names), so no Configuration ID: "
                    f"left out of the CSV, in the report ({', '.join(unnumbered[:3])}{', ...' if len(unnumbered) > 3 else ''})")
            if not rows:
                raise PipelineError(f"{root}: no recording could be estimated")
            write_submission(out, rows)
    except OSError as e:  # a read-only folder, a full disk: nothing half-written, the reason named
        where = e.filename or out
        raise PipelineError(f"{where}: cannot write ({e.strerror or e})") from e
    return PipelineReport(out, len(listing.recordings) + len(listing.errors), computed, cached, bad, corrupt,
                          time.perf_counter() - t0, results)


def write_report(path: str | Path, report: PipelineReport) -> Path:
    """The run's per-recording statuses and timings as JSON (atomically)."""
    path = Path(path)
    doc = {"out": str(report.out), "n": report.n, "computed": report.computed, "cached": report.cached,
           "bad": report.bad, "corrupt": report.corrupt, "seconds": report.seconds,
           "recordings": {k: v.to_json() for k, v in sorted(report.results.items())}}
    return write_atomic(path, lambda tmp: tmp.write_text(json.dumps(doc, indent=1, default=str)))
