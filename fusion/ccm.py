"""CCM recordings on disk: list, read lazily, write (the 2021 layout).

Two layouts are read (see ``../shared/reference/NOTES.md``):

- 2021 (CCM v2.0): ``ROOT/audio/XXXXXX.wav``, ``ROOT/view{1..4}/{rgb,infrared1,infrared2}/XXXXXX.mp4``
  (or a folder ``XXXXXX/`` of numbered PNGs), ``ROOT/view{1..4}/depth/XXXXXX/NNNN.png``,
  ``ROOT/view{1..4}/calib/XXXXXX.pickle``; an annotation CSV beside (``annotation.csv`` or
  ``ccm_*annotation*.csv`` in ROOT or its parent), rows keyed by ``id``.
- 2020: ``ROOT/<container>/rgb/<f>_c{1..4}.mp4``, ``ir/<f>_c{1..4}_ir{1,2}.mp4``,
  ``depth/<f>/c{1..4}/NNNN.png``, ``audio/<f>_audio.wav``, ``calib/<f>_c{1..4}_calib.pickle``.

Inside fillmass a recording's views are named ``c1`` ... ``c4`` and its imagers ``rgb``, ``ir1``,
``ir2``; streams are ``rgb``, ``ir1``, ``ir2`` (8-bit images) and ``depth`` (metres, NaN where the
sensor gave no depth). Depth is registered to the **rgb** imager (:data:`DEPTH_IMAGER`): that is
what the real CCM files hold (back-projected with the rgb camera the real table is a horizontal
plane; with ir1 it is tilted by ~20 degrees — see ``tests/fusion/test_ccm.py``), as librealsense's
align-to-colour writes it.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from audio.io import Audio, AudioFileError, read_audio, write_audio
from calib.calibfile import CalibrationFileError, read_ccm_calibration, write_ccm_calibration
from calib.camera import Intrinsics, Rig, View

__all__ = [
    "ANNOTATION_COLUMNS",
    "STREAMS",
    "DEPTH_IMAGER",
    "RecordingError",
    "ImageFileError",
    "MAX_IMAGE_PIXELS",
    "png_size",
    "read_png",
    "FrameSource",
    "Recording",
    "RecordingListing",
    "list_recordings",
    "open_recording",
    "write_recording",
    "write_annotations",
    "read_annotations",
    "labels_from_name",
]

Stream = Literal["rgb", "ir1", "ir2", "depth"]
DEPTH_IMAGER = "rgb"
"""The imager whose pixel grid and frame the depth stream is registered to."""
STREAMS: tuple[str, ...] = ("rgb", "ir1", "ir2", "depth")

ANNOTATION_COLUMNS: tuple[str, ...] = (
    "id",
    "container id",
    "scenario",
    "background",
    "illumination",
    "width at the top",
    "width at the bottom",
    "height",
    "depth",
    "container capacity",
    "container mass",
    "filling type",
    "filling level",
    "filling density",
    "filling mass",
    "object mass",
    "handover starting frame",
    "handover start timestamp",
    "handover hand",
)
"""The official CCM 2021 annotation columns (mm, mL, g; -1 = unknown)."""

_STREAM_DIRS_2021 = {"rgb": "rgb", "ir1": "infrared1", "ir2": "infrared2", "depth": "depth"}
_VIDEO_EXTS = (".mp4", ".avi", ".mkv")
_IMAGE_EXTS = (".png",)


class RecordingError(Exception):
    """A recording is incomplete or one of its files is bad.

    Attributes
    ----------
    recording : str
        Recording id.
    path : Path or None
        The offending file or folder.
    reason : str
    """

    def __init__(self, recording: str, path: str | Path | None, reason: str):
        self.recording = recording
        self.path = None if path is None else Path(path)
        self.reason = reason
        where = f" ({self.path})" if self.path is not None else ""
        super().__init__(f"recording {recording}{where}: {reason}")


# --------------------------------------------------------------------------------------------
# Frame sources


MAX_IMAGE_PIXELS = 4096 * 4096
"""Most pixels an image file may claim in its header before it is decoded (a CCM frame has
1280 x 720 = 0.9 M): a PNG of a few bytes can claim 10^10 pixels and decode to tens of GB."""


class ImageFileError(ValueError):
    """An image file is missing, not a PNG, claims too many pixels, or cannot be decoded.

    Attributes
    ----------
    path : Path
    reason : str
    """

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def png_size(path: str | Path, *, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(width, height) from a PNG's header, checked before anything is decoded.

    Raises
    ------
    ImageFileError
        When the file cannot be read, is not a PNG, or claims more than ``max_pixels``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as e:
        raise ImageFileError(path, f"cannot read ({e.strerror or e})") from e
    if not head:
        raise ImageFileError(path, "empty file (0 bytes), not a PNG")
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        if head.startswith(b"\x89PNG"):
            raise ImageFileError(path, "unreadable or truncated image (its PNG header is incomplete)")
        raise ImageFileError(path, "not a PNG file")
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if w <= 0 or h <= 0:
        raise ImageFileError(path, f"PNG header claims {w}x{h} pixels")
    if w * h > max_pixels:
        raise ImageFileError(path, f"PNG header claims {w}x{h} pixels, more than the {max_pixels} an image "
                                   "here may have: refused, not decoded")
    return w, h


def read_png(path: str | Path, flags: int | None = None, *, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode a PNG with OpenCV (``cv2.IMREAD_UNCHANGED`` by default) after :func:`png_size`
    checked its header; raises :class:`ImageFileError` naming the file and what is wrong."""
    import cv2

    png_size(path, max_pixels=max_pixels)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if flags is None else flags)
    if img is None:
        raise ImageFileError(path, "unreadable or truncated image")
    return img


def _numbered_pngs(folder: Path) -> list[tuple[int, Path]]:
    """Numbered images of a folder, sorted by their number (never by listing order)."""
    items = []
    for p in folder.iterdir():
        if p.suffix.lower() in _IMAGE_EXTS:
            m = re.search(r"(\d+)$", p.stem)
            if m:
                items.append((int(m.group(1)), p))
    items.sort()
    return items


def _open_video(path: Path, *, threads: int):
    """An OpenCV capture whose FFmpeg decoder runs ``threads`` threads: 1 to read a header
    (a decoder's thread pool costs more to start and join than the header read), and for frames
    OpenCV's own setting (``cv2.setNumThreads``, which the pipeline holds at its ``threads`` per
    worker; FFmpeg would otherwise start one thread per core in every worker)."""
    import cv2

    return cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, max(1, int(threads))])


_DECODE_AHEAD = 16
"""A frame at most this many past the last one read is reached by decoding the frames between,
farther ones (or earlier ones) by a seek."""


@dataclass
class FrameSource:
    """Lazy access to the frames of one stream of one view.

    Parameters
    ----------
    recording : str
    stream : str
        ``rgb``, ``ir1``, ``ir2`` or ``depth``.
    path : Path
        A video file, or a folder of numbered PNGs.
    """

    recording: str
    stream: str
    path: Path
    _pngs: list[tuple[int, Path]] | None = field(default=None, init=False, repr=False)
    _count: int | None = field(default=None, init=False, repr=False)
    # The video stays open between reads (until close()): frames read in increasing order are
    # decoded on from the last one instead of each opening the file and seeking again.
    _cap: object | None = field(default=None, init=False, repr=False, compare=False)
    _next: int = field(default=0, init=False, repr=False, compare=False)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_cap": None, "_next": 0}  # an open capture does not pickle

    def close(self) -> None:
        """Release the open video, if any (a later read opens it again)."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def is_video(self) -> bool:
        return self.path.is_file()

    def _error(self, reason: str, path: Path | None = None) -> RecordingError:
        return RecordingError(self.recording, path or self.path, f"{self.stream}: {reason}")

    def _png_list(self) -> list[tuple[int, Path]]:
        if self._pngs is None:
            self._pngs = _numbered_pngs(self.path)
        return self._pngs

    def __len__(self) -> int:
        if self._count is None:
            if self.is_video:
                import cv2

                cap = _open_video(self.path, threads=1)
                if not cap.isOpened():
                    raise self._error("video cannot be opened")
                n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
                cap.release()
                if n <= 0:
                    raise self._error("video has no frames")
                self._count = n
            else:
                self._count = len(self._png_list())
        return self._count

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames, from the file headers (no decoding)."""
        if self.is_video:
            import cv2

            cap = _open_video(self.path, threads=1)
            w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if self._count is None and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) > 0:
                self._count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))  # spares len() an open
            cap.release()
            if w <= 0 or h <= 0:
                raise self._error("video cannot be opened")
            return w, h
        pngs = self._png_list()
        if not pngs:
            raise self._error("no frames")
        try:
            return png_size(pngs[0][1])
        except ImageFileError as e:
            raise self._error(e.reason, e.path) from None

    @property
    def frame_numbers(self) -> list[int]:
        """Frame numbers from the file names (PNG folders) or ``0..n-1`` (videos)."""
        if self.is_video:
            return list(range(len(self)))
        return [n for n, _ in self._png_list()]

    def __getitem__(self, index: int) -> np.ndarray:
        return self.read(index)

    def read(self, index: int) -> np.ndarray:
        """The ``index``-th frame in sorted order.

        Returns
        -------
        frame : (h, w, 3) uint8 RGB for ``rgb``; (h, w) uint8 for ``ir1``/``ir2``;
            (h, w) float32 metres for ``depth`` (NaN = no depth), on the grid of
            :data:`DEPTH_IMAGER`.
        """
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"recording {self.recording} {self.stream}: frame {index} of {n}")
        index %= n
        if self.is_video:
            img = self._read_video(index)
        else:
            img = self._read_png(self._png_list()[index][1])
        return self._convert(img, self.path if self.is_video else self._png_list()[index][1])

    def _read_video(self, index: int) -> np.ndarray:
        import cv2

        if self._cap is None:
            self._cap, self._next = _open_video(self.path, threads=cv2.getNumThreads()), 0
        cap = self._cap
        ahead = index - self._next
        ok, img = True, None
        if 0 <= ahead <= _DECODE_AHEAD:
            for _ in range(ahead):  # nearer than a key frame is, probably: decode on
                ok = ok and cap.grab()
        else:  # a seek: FFmpeg decodes from the key frame before the frame, not from the start
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        if ok:
            ok, img = cap.read()
        if not ok or img is None:
            self.close()
            raise self._error(f"cannot decode frame {index} (truncated or corrupt video?)")
        self._next = index + 1
        return img

    def _read_png(self, path: Path) -> np.ndarray:
        try:
            return read_png(path)
        except ImageFileError as e:
            raise self._error(e.reason, e.path) from None

    def _convert(self, img: np.ndarray, path: Path) -> np.ndarray:
        import cv2

        if self.stream == "depth":
            if img.dtype != np.uint16 or img.ndim != 2:
                raise self._error(
                    f"depth must be a 16-bit single-channel PNG (mm), got {img.dtype} "
                    f"with {1 if img.ndim == 2 else img.shape[2]} channel(s)",
                    path,
                )
            depth = img.astype(np.float32) / 1000.0
            depth[img == 0] = np.nan
            return depth
        if img.dtype != np.uint8:
            raise self._error(f"expected an 8-bit image, got {img.dtype}", path)
        if self.stream == "rgb":
            if img.ndim == 2:
                return np.repeat(img[:, :, None], 3, axis=2)
            return cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)
        # IR: CCM stores the single IR channel as 3 equal channels.
        return img if img.ndim == 2 else np.ascontiguousarray(img[:, :, 0])


# --------------------------------------------------------------------------------------------
# Recordings


@dataclass
class Recording:
    """One CCM recording: its rig, lazy frames, audio and annotation.

    Use :func:`list_recordings` or :func:`open_recording` rather than building one by hand.

    Attributes
    ----------
    id : str
        6-digit id (2021) or ``<container>/<f>`` (2020).
    layout : {"ccm2021", "ccm2020"}
    rig : Rig
        Views with a calibration file, ``c1`` ... ``c4``.
    sources : dict[str, dict[str, FrameSource]]
        Per view, the streams found.
    audio_path : Path or None
    annotation : dict or None
        The row of the annotation CSV (official columns), if any.
    missing : list[str]
        Human-readable notes on streams that are absent.
    """

    id: str
    layout: Literal["ccm2021", "ccm2020"]
    rig: Rig
    sources: dict[str, dict[str, FrameSource]]
    audio_path: Path | None
    annotation: dict[str, float | int] | None = None
    missing: list[str] = field(default_factory=list)

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(sorted(set(self.rig.names) | set(self.sources)))

    def streams(self, view: str) -> tuple[str, ...]:
        return tuple(s for s in STREAMS if s in self.sources.get(view, {}))

    def source(self, view: str, stream: str) -> FrameSource:
        try:
            return self.sources[view][stream]
        except KeyError:
            raise RecordingError(self.id, None, f"view {view} has no {stream} stream") from None

    def frame(self, view: str, stream: str, index: int) -> np.ndarray:
        """One frame; see :meth:`FrameSource.read` for types and units."""
        return self.source(view, stream).read(index)

    def frame_count(self, view: str, stream: str) -> int:
        return len(self.source(view, stream))

    def close(self) -> None:
        """Release the videos left open by :meth:`frame` (reading again reopens them)."""
        for streams in self.sources.values():
            for src in streams.values():
                src.close()

    def audio(self) -> Audio:
        """The recording's sound.

        Raises
        ------
        RecordingError
            If the recording has no audio file or it cannot be read.
        """
        if self.audio_path is None:
            raise RecordingError(self.id, None, "no audio file")
        try:
            return read_audio(self.audio_path)
        except AudioFileError as e:
            raise RecordingError(self.id, e.path, e.reason) from e


@dataclass
class RecordingListing:
    """What :func:`list_recordings` found: good recordings and the errors of bad ones."""

    root: Path
    layout: Literal["ccm2021", "ccm2020"]
    recordings: list[Recording]
    errors: list[RecordingError]

    def __iter__(self):
        return iter(self.recordings)

    def __len__(self) -> int:
        return len(self.recordings)


def _detect_layout(root: Path) -> Literal["ccm2021", "ccm2020"]:
    if any((root / f"view{i}").is_dir() for i in range(1, 5)) or (root / "audio").is_dir():
        return "ccm2021"
    for sub in root.iterdir():
        if sub.is_dir() and any((sub / d).is_dir() for d in ("rgb", "calib", "audio", "depth")):
            return "ccm2020"
    raise RecordingError(
        "-", root, "not a CCM root: expected view1..view4/ and audio/ (2021) or <container>/rgb|calib|audio (2020)"
    )


def list_recordings(
    root: str | Path, *, annotations: str | Path | None = None
) -> RecordingListing:
    """List the recordings of a CCM root; bad recordings are reported, not raised.

    Parameters
    ----------
    root : str or Path
        A 2021 split folder (holding ``view1``..``view4``, ``audio``) or a 2020 root (holding
        container folders).
    annotations : str or Path, optional
        Annotation CSV (2021 columns); by default ``annotation.csv`` or ``*annotation*.csv`` in
        ``root`` or its parent, if one exists.

    Returns
    -------
    listing : RecordingListing

    Raises
    ------
    RecordingError
        If ``root`` is missing or is not a CCM root at all.
    """
    root = Path(root)
    if not root.is_dir():
        raise RecordingError("-", root, "root folder not found")
    layout = _detect_layout(root)
    recordings: list[Recording] = []
    errors: list[RecordingError] = []
    if layout == "ccm2021":
        table = read_annotations(annotations) if annotations else _find_annotations(root)
        for rid in _ids_2021(root):
            try:
                recordings.append(_open_2021(root, rid, table))
            except RecordingError as e:
                errors.append(e)
    else:
        for container_dir in sorted((p for p in root.iterdir() if p.is_dir()), key=_natural):
            for f in _names_2020(container_dir):
                rid = f"{container_dir.name}/{f}"
                try:
                    recordings.append(_open_2020(container_dir, f, rid))
                except RecordingError as e:
                    errors.append(e)
    return RecordingListing(root=root, layout=layout, recordings=recordings, errors=errors)


def open_recording(root: str | Path, recording_id: str | int) -> Recording:
    """Open one recording of a root by id (raises :class:`RecordingError` if it is bad)."""
    root = Path(root)
    if not root.is_dir():
        raise RecordingError(str(recording_id), root, "root folder not found")
    layout = _detect_layout(root)
    if layout == "ccm2021":
        rid = f"{int(recording_id):06d}"
        if rid not in _ROOT_MEMO.ids(root) and rid not in _ROOT_MEMO.ids(root, fresh=True):
            raise RecordingError(rid, root, "no such recording")
        table = _ROOT_MEMO.annotations(root)
        if table is not None and str(int(rid)) in table:
            table = {str(int(rid)): dict(table[str(int(rid))])}  # its own copy of the row
        return _open_2021(root, rid, table)
    container, _, f = str(recording_id).partition("/")
    if not (root / container).is_dir() or not f:
        raise RecordingError(str(recording_id), root, "no such recording (ids are <container>/<f>)")
    return _open_2020(root / container, f, str(recording_id))


class _RootMemo:
    """A root's recording ids and annotation table, kept between :func:`open_recording` calls
    of one process: a Dask worker opens one recording of a 1,140-recording root per task, and
    listing its ~14,000 entries took 0.12 CPU s each time. The ids are kept while the folders'
    modification times stay (an id not found is looked for afresh); the table while its file's
    size and modification time stay."""

    _DIRS = ("audio", *(f"view{i}/{d}" for i in range(1, 5) for d in ("rgb", "calib", "depth")))

    def __init__(self):
        self._ids: dict[str, tuple[tuple, set[str]]] = {}
        self._tables: dict[str, tuple[tuple, dict | None]] = {}

    def ids(self, root: Path, *, fresh: bool = False) -> set[str]:
        stamp = []
        for d in self._DIRS:
            try:
                stamp.append((d, (root / d).stat().st_mtime_ns))
            except OSError:
                stamp.append((d, None))
        key, stamp = str(root.resolve()), tuple(stamp)
        hit = self._ids.get(key)
        if fresh or hit is None or hit[0] != stamp:
            if len(self._ids) > 8:
                self._ids.clear()
            hit = self._ids[key] = (stamp, set(_ids_2021(root)))
        return hit[1]

    def annotations(self, root: Path) -> dict[str, dict] | None:
        path = _annotation_file(root)
        if path is None:
            return None
        st = path.stat()
        stamp = (str(path.resolve()), st.st_size, st.st_mtime_ns)
        hit = self._tables.get(stamp[0])
        if hit is None or hit[0] != stamp:
            if len(self._tables) > 8:
                self._tables.clear()
            hit = self._tables[stamp[0]] = (stamp, read_annotations(path))
        return hit[1]


_ROOT_MEMO = _RootMemo()


def _natural(p: Path):
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _ids_2021(root: Path) -> list[str]:
    ids: set[str] = set()
    candidates: list[Path] = []
    if (root / "audio").is_dir():
        candidates += list((root / "audio").iterdir())
    for i in range(1, 5):
        for d in ("rgb", "calib", "depth"):
            if (root / f"view{i}" / d).is_dir():
                candidates += list((root / f"view{i}" / d).iterdir())
    for p in candidates:
        stem = p.stem if p.is_file() else p.name
        if re.fullmatch(r"\d{6}", stem):
            ids.add(stem)
    return sorted(ids)


def _stream_source(rid: str, stream: str, base: Path, stem: str) -> FrameSource | None:
    """A video ``base/stem.<ext>`` or a PNG folder ``base/stem/``, if present."""
    for ext in _VIDEO_EXTS:
        if (base / f"{stem}{ext}").is_file():
            return FrameSource(rid, stream, base / f"{stem}{ext}")
    if (base / stem).is_dir():
        return FrameSource(rid, stream, base / stem)
    return None


def _read_view_calibration(rid: str, path: Path, name: str) -> View:
    try:
        return read_ccm_calibration(path, name=name)
    except CalibrationFileError as e:
        raise RecordingError(rid, e.path, e.reason) from e


_IMAGER_STREAMS = {"rgb": ("rgb", "depth"), "ir1": ("ir1",), "ir2": ("ir2",)}


def _sized_to_frames(rid: str, view: View, streams: Mapping[str, FrameSource]) -> View:
    """The view with each imager's image size taken from its frames.

    CCM pickles store no image size; CCM frames are 1280x720, but a root may hold smaller
    frames (with intrinsics calibrated for them), and projecting with the wrong size would
    silently clip masks.
    """
    intr = dict(view.intrinsics)
    changed = False
    for imager, names in _IMAGER_STREAMS.items():
        src = next((streams[n] for n in names if n in streams), None)
        if src is None or imager not in intr:
            continue
        try:
            w, h = src.size
        except RecordingError:
            continue  # a broken stream is reported when it is read; the other streams stay usable
        if (w, h) != (intr[imager].width, intr[imager].height):
            intr[imager] = Intrinsics(K=intr[imager].K, width=w, height=h, dist=intr[imager].dist)
            changed = True
    return View(view.name, intr, view.extrinsics) if changed else view


def _assemble(
    rid: str,
    layout: Literal["ccm2021", "ccm2020"],
    views: Mapping[str, View],
    sources: dict[str, dict[str, FrameSource]],
    audio_path: Path | None,
    annotation,
    missing: list[str],
) -> Recording:
    if not views and not sources and audio_path is None:
        raise RecordingError(rid, None, "no calibration, frames or audio found")
    views = {k: (_sized_to_frames(rid, v, sources[k]) if k in sources else v) for k, v in views.items()}
    for name, streams in sources.items():
        if name not in views:
            missing.append(f"{name}: calibration")
        for s in STREAMS:
            if s not in streams:
                missing.append(f"{name}: {s}")
    if audio_path is None:
        missing.append("audio")
    return Recording(
        id=rid,
        layout=layout,
        rig=Rig({k: views[k] for k in sorted(views)}),
        sources=sources,
        audio_path=audio_path,
        annotation=annotation,
        missing=missing,
    )


def _open_2021(root: Path, rid: str, table: dict[str, dict] | None) -> Recording:
    views: dict[str, View] = {}
    sources: dict[str, dict[str, FrameSource]] = {}
    missing: list[str] = []
    for i in range(1, 5):
        vdir = root / f"view{i}"
        if not vdir.is_dir():
            continue
        name = f"c{i}"
        calib = vdir / "calib" / f"{rid}.pickle"
        if calib.is_file():
            views[name] = _read_view_calibration(rid, calib, name)
        found = {}
        for stream, d in _STREAM_DIRS_2021.items():
            src = _stream_source(rid, stream, vdir / d, rid)
            if src is not None:
                found[stream] = src
        if found:
            sources[name] = found
        elif name in views:
            missing.append(f"{name}: all frame streams")
    audio_path = root / "audio" / f"{rid}.wav"
    annotation = None if table is None else table.get(str(int(rid)))
    return _assemble(
        rid, "ccm2021", views, sources, audio_path if audio_path.is_file() else None, annotation, missing
    )


def _names_2020(container_dir: Path) -> list[str]:
    names: set[str] = set()
    pat = re.compile(r"^(.*)_c[1-4](?:_ir[12])?$")
    for d in ("rgb", "ir", "calib"):
        if (container_dir / d).is_dir():
            for p in (container_dir / d).iterdir():
                stem = p.stem.removesuffix("_calib")
                m = pat.match(stem)
                if m:
                    names.add(m.group(1))
    if (container_dir / "audio").is_dir():
        names |= {p.stem.removesuffix("_audio") for p in (container_dir / "audio").iterdir()}
    return sorted(names)


def _open_2020(container_dir: Path, f: str, rid: str) -> Recording:
    views: dict[str, View] = {}
    sources: dict[str, dict[str, FrameSource]] = {}
    for i in range(1, 5):
        name = f"c{i}"
        calib = container_dir / "calib" / f"{f}_{name}_calib.pickle"
        if calib.is_file():
            views[name] = _read_view_calibration(rid, calib, name)
        found = {}
        for stream, (sub, stem) in {
            "rgb": ("rgb", f"{f}_{name}"),
            "ir1": ("ir", f"{f}_{name}_ir1"),
            "ir2": ("ir", f"{f}_{name}_ir2"),
        }.items():
            src = _stream_source(rid, stream, container_dir / sub, stem)
            if src is not None:
                found[stream] = src
        depth = container_dir / "depth" / f / name
        if depth.is_dir():
            found["depth"] = FrameSource(rid, "depth", depth)
        if found:
            sources[name] = found
    audio_path = container_dir / "audio" / f"{f}_audio.wav"
    labels = labels_from_name(f)
    annotation = None
    if labels is not None and container_dir.name.isdigit():
        annotation = {"container id": int(container_dir.name), **labels}
    return _assemble(
        rid, "ccm2020", views, sources, audio_path if audio_path.is_file() else None, annotation, []
    )


def labels_from_name(name: str) -> dict[str, int] | None:
    """Labels coded in a CCM file name ``s{0-2}_fi{0-3}_fu{0-2}_b{0,1}_l{0,1}``.

    Returns
    -------
    labels : dict or None
        ``scenario``, ``filling type``, ``filling level``, ``background``, ``illumination``;
        None when the name carries no labels (test recordings).
    """
    m = re.search(r"s(\d)_fi(\d)_fu(\d)_b(\d)_l(\d)", name)
    if not m:
        return None
    s, fi, fu, b, l = (int(x) for x in m.groups())
    return {"scenario": s, "filling type": fi, "filling level": fu, "background": b, "illumination": l}


# --------------------------------------------------------------------------------------------
# Annotations


def _annotation_file(root: Path) -> Path | None:
    for folder in (root, root.parent):
        if not folder.is_dir():
            continue
        exact = folder / "annotation.csv"
        if exact.is_file():
            return exact
        found = sorted(folder.glob("*annotation*.csv"))
        if len(found) == 1:
            return found[0]
    return None


def _find_annotations(root: Path) -> dict[str, dict] | None:
    path = _annotation_file(root)
    return None if path is None else read_annotations(path)


def read_annotations(path: str | Path, *, required: Iterable[str] = ()) -> dict[str, dict[str, float | int]]:
    """Read a CCM 2021 annotation CSV into rows keyed by ``id`` (as a string, no zero padding).

    Parameters
    ----------
    path : str or Path
    required : iterable of str
        Columns besides ``id`` that must be there (e.g. those a score reads).

    Raises
    ------
    RecordingError
        Naming the file (and the line and column) if it is missing, not a text CSV, lacks the
        ``id`` or a required column, or holds a value that is not a finite number.
    """
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            fields = [k.strip() for k in reader.fieldnames or ()]
            if "id" not in fields:
                raise RecordingError("-", path, "annotation CSV has no 'id' column")
            missing = [c for c in required if c not in fields]
            if missing:
                raise RecordingError("-", path, f"annotation CSV lacks the column(s) {missing}")
            rows = {}
            for line, row in enumerate(reader, start=2):
                parsed = {}
                for k, v in row.items():
                    if k is None:
                        continue
                    try:
                        parsed[k.strip()] = _number(v)
                    except ValueError:
                        raise RecordingError("-", path, f"line {line}, column {k.strip()!r}: not a number ({v!r})") from None
                    if not math.isfinite(parsed[k.strip()]):
                        raise RecordingError("-", path, f"line {line}, column {k.strip()!r}: not finite ({v!r})")
                rid = parsed.get("id", -1)
                if rid < 0 or not float(rid).is_integer():
                    raise RecordingError("-", path, f"line {line}: id must be an integer >= 0, got {row.get('id')!r}")
                rows[str(int(rid))] = parsed
            return rows
    except OSError as e:
        raise RecordingError("-", path, f"cannot read annotation CSV ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise RecordingError("-", path, f"not a text CSV file ({e.reason})") from e
    except csv.Error as e:
        raise RecordingError("-", path, f"not a CSV file ({e})") from e


def _number(v: str | None) -> float | int:
    if v is None or v.strip() == "":
        return -1
    x = float(v)
    return int(x) if x.is_integer() and "." not in v and "e" not in v.lower() else x


def write_annotations(path: str | Path, rows: Iterable[Mapping[str, float | int]]) -> None:
    """Write rows with the official 2021 columns (missing values as -1)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(ANNOTATION_COLUMNS)
        for row in rows:
            unknown = set(row) - set(ANNOTATION_COLUMNS)
            if unknown:
                raise ValueError(f"unknown annotation columns {sorted(unknown)}")
            w.writerow([row.get(c, -1) for c in ANNOTATION_COLUMNS])


# --------------------------------------------------------------------------------------------
# Writer (2021 layout)


def write_recording(
    root: str | Path,
    recording_id: int,
    *,
    rig: Rig,
    frames: Mapping[str, Mapping[str, Sequence[np.ndarray]]],
    audio: Audio | None = None,
    video: Literal["mp4", "png"] = "mp4",
    fps: float = 30.0,
) -> str:
    """Write one recording in the CCM 2021 layout.

    Parameters
    ----------
    root : str or Path
        Split folder; created if needed.
    recording_id : int
        Written as 6 digits.
    rig : Rig
        Views ``c1`` .. ``c4``; each is written to ``view<N>/calib/XXXXXX.pickle``.
    frames : Mapping[str, Mapping[str, Sequence[ndarray]]]
        Per view, per stream: ``rgb`` (h, w, 3) uint8 RGB, ``ir1``/``ir2`` (h, w) uint8,
        ``depth`` (h, w) float metres (NaN or 0 = no depth) or uint16 millimetres.
    audio : Audio, optional
    video : {"mp4", "png"}
        RGB and IR as mp4 videos (as CCM; lossy) or as folders of lossless PNGs.
    fps : float

    Returns
    -------
    recording_id : str
        The 6-digit id.
    """
    import cv2

    root = Path(root)
    rid = f"{int(recording_id):06d}"
    for name in rig.names:
        i = _view_number(name)
        write_ccm_calibration(root / f"view{i}" / "calib" / f"{rid}.pickle", rig[name])
    for name, streams in frames.items():
        vdir = root / f"view{_view_number(name)}"
        for stream, seq in streams.items():
            if stream not in STREAMS:
                raise ValueError(f"unknown stream {stream!r} (streams are {STREAMS})")
            if len(seq) == 0:
                raise ValueError(f"view {name} stream {stream}: no frames")
            d = vdir / _STREAM_DIRS_2021[stream]
            if stream == "depth":
                out = d / rid
                out.mkdir(parents=True, exist_ok=True)
                for k, img in enumerate(seq):
                    # The "up" filter suits depth rows (each much like the one above): 20 % faster
                    # and 11 % smaller than OpenCV's default here.
                    cv2.imwrite(str(out / f"{k:04d}.png"), _depth_to_mm(img),
                                [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP])
                continue
            if video == "png":
                out = d / rid
                out.mkdir(parents=True, exist_ok=True)
                imgs = [_to_bgr(img, stream) for img in seq]  # all checked before any is written
                for k, img in enumerate(imgs):
                    cv2.imwrite(str(out / f"{k:04d}.png"), img)
            else:
                d.mkdir(parents=True, exist_ok=True)
                # IR goes to the encoder as grey (its luma): no colour conversion, 12 % faster.
                imgs = [_to_bgr(img, stream, keep_grey=True) for img in seq]
                h, w = imgs[0].shape[:2]
                writer = cv2.VideoWriter(str(d / f"{rid}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h),
                                         isColor=stream == "rgb")
                if not writer.isOpened():
                    raise RuntimeError(f"OpenCV cannot write mp4 to {d / f'{rid}.mp4'}")
                for img in imgs:
                    writer.write(img)
                writer.release()
    if audio is not None:
        write_audio(root / "audio" / f"{rid}.wav", audio)
    return rid


def _view_number(name: str) -> int:
    m = re.fullmatch(r"c([1-9])", name)
    if not m:
        raise ValueError(f"view names must be c1..c9, got {name!r}")
    return int(m.group(1))


def _depth_to_mm(depth: np.ndarray) -> np.ndarray:
    if depth.dtype == np.uint16:
        return depth
    mm = np.nan_to_num(np.asarray(depth, dtype=np.float64) * 1000.0, nan=0.0)
    return np.clip(np.round(mm), 0, 65535).astype(np.uint16)


def _to_bgr(img: np.ndarray, stream: str, *, keep_grey: bool = False) -> np.ndarray:
    """An rgb or IR frame checked and in OpenCV's channel order; IR as three equal channels
    unless ``keep_grey``."""
    import cv2

    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"{stream} frames must be uint8, got {img.dtype}")
    if stream == "rgb":
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"rgb frames must be (h, w, 3), got {img.shape}")
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if img.ndim != 2:
        raise ValueError(f"{stream} frames must be (h, w), got {img.shape}")
    return img if keep_grey else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
