"""The bad-input corpus: every case built into a folder from the committed sample (no binaries).

:func:`build_corpus` writes, under one folder, a small good recording (``base/``: recording
000000 of ``assets/sample`` at a quarter size, 160x90, 2 frames, PNG frames) and one folder per case of
:data:`CASES`, each a copy of the good inputs with one thing broken. Each case says which commands
read it and what each must do: exit with one of the codes given, and print a message matching a
regular expression (a clear error naming the file and what is wrong, or the recording skipped and
reported). ``tests/test_bad_input_corpus.py`` runs every case through every command it names.

Run it alone to look at the files: ``python -m tests.corpus.build OUT``.
"""

from __future__ import annotations

import csv
import json
import os
import pickle
import shutil
import struct
import sys
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "assets" / "sample"
MODEL = REPO / "assets" / "audio_model"
RID = "000000"
SCALE = 4
"""The base recording is the sample's (640x360) at 1 / SCALE: small, so that the commands that
run the whole pipeline on it stay quick."""
W, H = 640 // SCALE, 360 // SCALE

COMMANDS = ("info", "estimate", "fuse", "score", "audio_predict", "export", "view", "synth")
"""What the corpus runs: the ``fillmass`` subcommands (``audio_predict`` is ``audio predict``,
``view`` is the viewer's data loading without its server, ``synth`` is ``synth --calib``)."""


@dataclass(frozen=True)
class Expect:
    """What one command must do on one case."""

    codes: tuple[int, ...]
    """Allowed exit codes."""
    pattern: str | tuple[str, ...]
    """Regular expression(s) (case-insensitive, across lines) that stdout + stderr must all match."""

    @property
    def patterns(self) -> tuple[str, ...]:
        return (self.pattern,) if isinstance(self.pattern, str) else self.pattern


@dataclass
class Inputs:
    """The files of one case; commands read what they need."""

    dir: Path
    root: Path
    annotation: Path
    submission: Path
    model: Path
    results: Path
    calib: Path
    masks: Path | None = None
    out: Path | None = None
    fault: str | None = None
    """``"EACCES"`` / ``"ENOSPC"``: writes under ``out`` fail with that error (see the test)."""
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Case:
    id: str
    what: str
    expect: dict[str, Expect]
    make: Callable[[Inputs], None]

    @property
    def commands(self) -> tuple[str, ...]:
        return tuple(self.expect)


# --------------------------------------------------------------------------------------------
# Raw file makers


def png_bytes(width: int, height: int, *, bit_depth: int = 8, color_type: int = 0, body: bytes = b"") -> bytes:
    """A PNG whose header claims ``width x height``; its image data is ``body`` compressed (a
    bomb when the claim is large and the body small)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(body or b"\0" * 4096, 9))
            + chunk(b"IEND", b""))


def png_bomb(width: int, height: int, *, bit_depth: int = 16) -> bytes:
    """A valid grey PNG of zeros: ~1000 times smaller than what it decodes to."""
    row = b"\0" * (1 + width * bit_depth // 8)  # filter byte + zeros
    z = zlib.compressobj(9)
    block = row * 256
    body = b"".join(z.compress(block) for _ in range(height // 256)) + z.compress(row * (height % 256)) + z.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


def wav_header(frames: int, *, channels: int = 8, rate: int = 44100, bits: int = 16) -> bytes:
    data = frames * channels * bits // 8
    return (b"RIFF" + struct.pack("<I", 36 + data) + b"WAVE" + b"fmt " + struct.pack("<IHHIIHH", 16, 1, channels, rate,
            rate * channels * bits // 8, channels * bits // 8, bits) + b"data" + struct.pack("<I", data))


def write_long_wav(path: Path, seconds: float, *, channels: int = 8, rate: int = 44100) -> None:
    """A WAV of ``seconds`` whose first second is noise and the rest a sparse hole (cheap on disk)."""
    frames = int(seconds * rate)
    noise = (np.random.default_rng(0).normal(0, 3000, (rate, channels))).astype("<i2")
    with open(path, "wb") as f:
        f.write(wav_header(frames, channels=channels, rate=rate))
        f.write(noise.tobytes())
        f.truncate(44 + frames * channels * 2)


def calib_payload(view) -> list:
    """``[intrinsics, extrinsics]`` of a view as a CCM pickle holds them (see calib.calibfile)."""
    intr = {k: np.array(view.intrinsics[k].K) for k in ("rgb", "ir1", "ir2")}
    extr = None
    if view.extrinsics is not None:
        extr = {}
        for k in ("rgb", "ir1", "ir2"):
            cam = view.camera(k)
            extr[k] = {"rvec": np.array(cam.R), "tvec": np.array(cam.t).reshape(3, 1), "projMatrix": cam.projection_matrix}
    return [intr, extr]


def read_view(path: Path, name: str = "c1"):
    from calib.calibfile import read_ccm_calibration

    return read_ccm_calibration(path, name=name)


def dump(path: Path, obj, protocol: int = 2) -> None:
    path.unlink(missing_ok=True)
    path.write_bytes(pickle.dumps(obj, protocol=protocol))


def replace(path: Path, data: bytes | str) -> None:
    """Write a file anew (the case folders are hard-linked to the base: never write in place)."""
    path.unlink(missing_ok=True)
    if isinstance(data, str):
        path.write_text(data)
    else:
        path.write_bytes(data)


# --------------------------------------------------------------------------------------------
# The good inputs


def build_base(base: Path) -> None:
    """``base/root``: recording 000000 of the sample at a quarter size (160x90 PNG frames, 2 frames, c1..c4),
    its annotation and audio; ``base/submission.csv``; ``base/results`` (a result with a fitted
    cylinder); ``base/calib`` (c1..c4 calibration pickles, for ``synth --calib``)."""
    import cv2

    from calib.camera import Intrinsics, Rig, View
    from fusion.ccm import open_recording, write_recording

    rec = open_recording(SAMPLE, 0)
    S = np.diag([1 / SCALE, 1 / SCALE, 1.0])
    views, frames = {}, {}
    for name in rec.views:
        v = rec.rig[name]
        intr = {k: Intrinsics(K=S @ i.K, width=i.width // SCALE, height=i.height // SCALE)
                for k, i in v.intrinsics.items()}
        views[name] = View(name, intr, v.extrinsics)
        frames[name] = {}
        for s in rec.streams(name):
            seq = []
            for k in range(rec.frame_count(name, s)):
                img = rec.frame(name, s, k)
                if s == "depth":
                    img = img[::SCALE, ::SCALE]  # nearest: depth must not be blended across edges
                else:
                    img = cv2.resize(img, (img.shape[1] // SCALE, img.shape[0] // SCALE), interpolation=cv2.INTER_AREA)
                seq.append(img)
            frames[name][s] = seq
    root = base / "root"
    write_recording(root, 0, rig=Rig(views), frames=frames, audio=rec.audio(), video="png")
    with open(SAMPLE / "annotation.csv", newline="") as f:
        rows = list(csv.reader(f))
    with open(root / "annotation.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows[:2])
    # a submission for recording 0
    from fusion.scores import write_submission

    write_submission(base / "submission.csv", [{"Configuration ID": 0, "Container capacity": 250.0,
                                                 "Filling mass": 100.0, "None": 0.1, "Pasta": 0.1, "Rice": 0.1,
                                                 "Water": 0.7, "Filling type": 3, "Empty": 0.1, "Half-full": 0.8,
                                                 "Full": 0.1, "Filling level": 1, "Width at the top": 70,
                                                 "Width at the bottom": 40, "Height": 85, "Execution time": 10}])
    # a pipeline result with a fitted cylinder, as `fillmass estimate` leaves in its cache
    from recon.primitives import Cylinder
    from recon.simexport import primitive_to_dict

    pose = np.eye(4)
    pose[:3, 3] = (0.0, 0.0, 0.05)
    prim = primitive_to_dict(Cylinder(radius=0.03, height=0.09, pose=pose))
    result = {"id": RID, "row": {"Configuration ID": 0}, "tasks": {"capacity": {"status": "ok", "reason": ""}},
              "capacity": {"auto": {"status": "ok", "reason": "", "capacity": 2.2e-4, "width_top": 0.06,
                                    "width_bottom": 0.06, "height": 0.09, "estimator": "auto", "kind": "cup",
                                    "primitive": prim}},
              "audio": {"filling_type": 3, "filling_level": 1}, "seconds": 1.0, "error": None, "code": {}}
    (base / "results").mkdir(parents=True)
    (base / "results" / f"{RID}.json").write_text(json.dumps(result))
    (base / "calib").mkdir()
    for i in range(1, 5):
        shutil.copy(root / f"view{i}" / "calib" / f"{RID}.pickle", base / "calib" / f"c{i}_calib.pickle")


def _copy_base(base: Path, dest: Path) -> Inputs:
    """Hard links of the base (cheap); makers replace the files they break, never edit them."""
    shutil.copytree(base, dest, copy_function=os.link)
    return Inputs(dir=dest, root=dest / "root", annotation=dest / "root" / "annotation.csv",
                  submission=dest / "submission.csv", model=MODEL, results=dest / "results", calib=dest / "calib")


# --------------------------------------------------------------------------------------------
# Case makers


def _calib(inp: Inputs, view: int = 1) -> Path:
    return inp.root / f"view{view}" / "calib" / f"{RID}.pickle"


def _depth(inp: Inputs, view: int = 1, k: int = 0) -> Path:
    return inp.root / f"view{view}" / "depth" / RID / f"{k:04d}.png"


def _edit_calib(inp: Inputs, edit, view: int = 1) -> None:
    p = _calib(inp, view)
    payload = calib_payload(read_view(p))
    edit(payload)
    dump(p, payload)


def _edit_csv(path: Path, edit) -> None:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    edit(rows)
    path.unlink()
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)


def _set_cell(path: Path, column: str, value: str, row: int = 1):
    def edit(rows):
        rows[row][rows[0].index(column)] = value
    _edit_csv(path, edit)


def _edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    replace(path, json.dumps(doc))


def _to_2020(inp: Inputs) -> None:
    """Lay the good recording out as CCM 2020: ROOT/<container>/{rgb,ir,depth,audio,calib}."""
    src = inp.root
    new = inp.dir / "root2020"
    c = new / "3"
    f = "s0_fi3_fu1_b0_l0"
    for i in range(1, 5):
        v = src / f"view{i}"
        for stream, (sub, stem) in {"rgb": ("rgb", f"{f}_c{i}"), "infrared1": ("ir", f"{f}_c{i}_ir1"),
                                    "infrared2": ("ir", f"{f}_c{i}_ir2")}.items():
            shutil.copytree(v / stream / RID, c / sub / stem, copy_function=os.link)
        shutil.copytree(v / "depth" / RID, c / "depth" / f / f"c{i}", copy_function=os.link)
        (c / "calib").mkdir(parents=True, exist_ok=True)
        os.link(v / "calib" / f"{RID}.pickle", c / "calib" / f"{f}_c{i}_calib.pickle")
    (c / "audio").mkdir(parents=True)
    os.link(src / "audio" / f"{RID}.wav", c / "audio" / f"{f}_audio.wav")
    inp.root = new
    inp.extra["id"] = f"3/{f}"


def _mp4(inp: Inputs, view: int = 1, stream: str = "rgb") -> Path:
    """Replace a stream's PNG folder by an mp4 of the same frames; returns the mp4."""
    import cv2

    folder = inp.root / f"view{view}" / stream / RID
    imgs = [cv2.imread(str(p)) for p in sorted(folder.glob("*.png"))]
    shutil.rmtree(folder)
    path = folder.with_suffix(".mp4")
    h, w = imgs[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    for im in imgs:
        wr.write(im)
    wr.release()
    return path


def _audio_only(inp: Inputs) -> None:
    """Only the audio and annotation of the recording (the commands that read frames fail fast
    on it; the audio readers read it)."""
    for i in range(1, 5):
        shutil.rmtree(inp.root / f"view{i}")


def _audio(inp: Inputs) -> Path:
    return inp.root / "audio" / f"{RID}.wav"


def _write_audio(path: Path, samples: np.ndarray, rate: int, subtype: str = "PCM_16") -> None:
    import soundfile as sf

    path.unlink(missing_ok=True)
    sf.write(str(path), samples, rate, subtype=subtype)


def _noise(seconds: float, channels: int, rate: int) -> np.ndarray:
    return np.random.default_rng(1).normal(0, 0.1, (int(seconds * rate), channels)).astype(np.float32)


def _masks(inp: Inputs, make_mask) -> None:
    """A masks folder in both layouts the commands read: ``fuse`` (``<id>/masks/view{n}_rgb.png``)
    and ``estimate --masks given`` (``<id>/masks/c{n}_rgb_visible_NNNN.png``)."""
    import cv2

    d = inp.dir / "masks" / RID / "masks"
    d.mkdir(parents=True)
    for i in range(1, 5):
        m = make_mask(i)
        if m is None:
            continue
        for name in (f"view{i}_rgb.png", f"c{i}_rgb_visible_0000.png", f"c{i}_rgb_visible_0001.png"):
            cv2.imwrite(str(d / name), m)
    inp.masks = inp.dir / "masks"


def _good_mask(i: int) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    m[H // 3 : 2 * H // 3, 2 * W // 5 : 3 * W // 5] = 255
    return m


# --------------------------------------------------------------------------------------------
# Expectations shared by many cases

ERR = (2,)
SKIPPED = r"recording 000000.*(BAD, skipped|bad)"


CALIB_FILE = r"view1/calib/000000\.pickle"


def _recording_bad(reason: str, file: str = CALIB_FILE) -> dict[str, Expect]:
    """A recording that cannot be opened: skipped and reported (its file and what is wrong) by
    every command; ``estimate`` writes its row as -1 (not estimated) and exits 0."""
    both = (reason, file)
    return {
        "info": Expect((1,), (r"recording 000000: BAD, skipped: ", *both)),
        "estimate": Expect((0,), (r"skipped: recording 000000", *both, r"1 bad")),
        "fuse": Expect((1,), (r"recording 000000: BAD, skipped: ", *both)),
        "audio_predict": Expect(ERR, (r"skipped: recording 000000", *both, r"no recording could be read")),
        "view": Expect(ERR, (r"no readable recording", *both)),
        "export": Expect(ERR, (r"error: recording 0 of", *both, r"nothing written")),
    }


def _stream_broken(reason: str, *, stream: str = "rgb", file: str | None = None) -> dict[str, Expect]:
    """A broken frame stream: the recording opens, each reader reports the file and what is wrong
    and goes on with the other views."""
    file = file or (r"view1/depth/000000/0000\.png" if stream == "depth" else r"view1/rgb/000000")
    return {"info": Expect((0,), (rf"problem: c1 {stream}: .*(?:{reason})", file)),
            "estimate": Expect((0,), r"wrote .*sub\.csv"),
            "fuse": Expect((0, 1), r"recording 000000: "),
            "view": Expect((0,), (rf"note: c1 {stream}: .*(?:{reason})", file))}


# --------------------------------------------------------------------------------------------
# The cases


def _cases() -> list[Case]:
    C: list[Case] = []

    def case(id, what, expect, make=lambda inp: None):
        C.append(Case(id, what, expect, make))

    # ---- roots
    def missing_root(inp):
        inp.root = inp.dir / "no such root"
    case("root-missing", "ROOT does not exist",
         {c: Expect(ERR, r"no such root.*not found|not found.*no such root|no such root.*not a folder")
          for c in ("info", "estimate", "fuse", "audio_predict", "view", "export")}, missing_root)

    def not_ccm(inp):
        inp.root = inp.dir / "notccm"
        inp.root.mkdir()
        (inp.root / "readme.txt").write_text("hello")
    case("root-not-ccm", "ROOT is a folder with neither CCM layout",
         {c: Expect(ERR, r"notccm.*not a CCM root") for c in ("info", "estimate", "fuse", "audio_predict", "view", "export")},
         not_ccm)

    def empty_views(inp):
        inp.root = inp.dir / "emptyviews"
        for i in range(1, 5):
            (inp.root / f"view{i}" / "rgb").mkdir(parents=True)
        (inp.root / "audio").mkdir()
    case("root-2021-empty", "CCM 2021 folders without any file",
         {"info": Expect((0, 1), r"0 recording"), "estimate": Expect(ERR, r"emptyviews.*no recording"),
          "fuse": Expect((0, 1), r"fused 0 of 0"), "audio_predict": Expect(ERR, r"emptyviews.*no recording"),
          "view": Expect(ERR, r"no readable recording")}, empty_views)

    case("root-2020-good", "the good recording in the CCM 2020 layout",
         {"info": Expect((0,), r"CCM 2020 layout, 1 recording.*c4: .*depth 2 frames"),
          "view": Expect((0,), r"recordings: 1")}, _to_2020)

    def bad_2020(inp):
        _to_2020(inp)
        p = next((inp.root / "3" / "calib").glob("*_c1_calib.pickle"))
        replace(p, b"\x80\x02garbage")
    case("root-2020-bad-calib", "CCM 2020 layout, a corrupt calibration pickle",
         {"info": Expect((1,), (r"recording 3/s0_fi3_fu1_b0_l0: BAD, skipped: not a readable pickle",
                                 r"3/calib/s0_fi3_fu1_b0_l0_c1_calib\.pickle")),
          "estimate": Expect(ERR, (r"skipped: recording 3/s0_fi3_fu1_b0_l0", r"not a readable pickle",
                                   r"no recording could be estimated")),
          "fuse": Expect((1,), r"BAD, skipped: not a readable pickle"),
          "view": Expect(ERR, (r"not a readable pickle", r"_c1_calib\.pickle"))}, bad_2020)

    # ---- calibrations
    def calib_missing(inp):
        _calib(inp).unlink()
    case("calib-missing", "view 1 has frames but no calibration file",
         {"info": Expect((0,), r"problem: missing c1: calibration"),
          "estimate": Expect((0,), r"wrote .*sub\.csv"),
          "fuse": Expect((0, 1), r"recording 000000: "), "view": Expect((0,), r"recordings: 1")}, calib_missing)

    case("calib-zero-bytes", "an empty calibration file",
         _recording_bad(r"not a readable pickle"), lambda inp: replace(_calib(inp), b""))
    case("calib-corrupt", "random bytes as a calibration pickle",
         _recording_bad(r"not a readable pickle"),
         lambda inp: replace(_calib(inp), np.random.default_rng(3).bytes(300)))
    case("calib-refused-global", "a pickle that would run os.system",
         _recording_bad(r"refused global .*system"),
         lambda inp: replace(_calib(inp), f"cos\nsystem\n(Vtouch {inp.dir}/ran\ntR.".encode()))
    case("calib-dict", "a pickle holding a dict instead of a list",
         _recording_bad(r"expected a list of 2 or 4 items"), lambda inp: dump(_calib(inp), {"K": [1, 2, 3]}))

    def wrong_shape(p):
        p[0]["rgb"] = np.eye(2)
    case("calib-wrong-shape", "a 2x2 camera matrix",
         _recording_bad(r"K\[rgb\] has shape"), lambda inp: _edit_calib(inp, wrong_shape))

    def nan_k(p):
        p[0]["rgb"][0, 0] = np.nan
    case("calib-nan", "NaN in a camera matrix", _recording_bad(r"K\[rgb\] has non-finite"),
         lambda inp: _edit_calib(inp, nan_k))

    def inf_t(p):
        p[1]["rgb"]["tvec"][2, 0] = np.inf
    case("calib-inf", "inf in a translation", _recording_bad(r"tvec\[rgb\] has non-finite"),
         lambda inp: _edit_calib(inp, inf_t))

    def not_rot(p):
        p[1]["rgb"]["rvec"] = p[1]["rgb"]["rvec"] * 2.0
    case("calib-not-rotation", "a scaled rotation matrix", _recording_bad(r"rvec\[rgb\] is not a rotation"),
         lambda inp: _edit_calib(inp, not_rot))

    def behind(p):
        # rotate the world 180 degrees about x for view 1 only: its camera centre goes below the table
        M = np.diag([1.0, -1.0, -1.0])
        for k in ("rgb", "ir1", "ir2"):
            e = p[1][k]
            e["rvec"] = e["rvec"] @ M
            K = p[0][k]
            e["projMatrix"] = K @ np.column_stack([e["rvec"], e["tvec"].ravel()])
    case("calib-behind-table", "view 1's camera placed below the table (looking up through it)",
         {"info": Expect((0,), r"c1: extrinsics"),
          "fuse": Expect((0, 1), r"c1: not used: extrinsics put the camera .* below the table plane"),
          "estimate": Expect((0,), r"wrote .*sub\.csv"), "view": Expect((0,), r"recordings: 1")},
         lambda inp: _edit_calib(inp, behind))

    # ---- depth PNGs
    def depth_u8(inp):
        import cv2
        for k in range(2):
            p = _depth(inp, 1, k)
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            p.unlink()
            cv2.imwrite(str(p), (img // 256).astype(np.uint8))
    case("depth-uint8", "8-bit depth PNGs", _stream_broken(r"16-bit single-channel", stream="depth"), depth_u8)

    def depth_rgb16(inp):
        import cv2
        for k in range(2):
            p = _depth(inp, 1, k)
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            p.unlink()
            cv2.imwrite(str(p), np.dstack([img] * 3))
    case("depth-3-channels", "16-bit colour depth PNGs", _stream_broken(r"16-bit single-channel", stream="depth"),
         depth_rgb16)

    def depth_size(inp):
        import cv2
        for k in range(2):
            p = _depth(inp, 1, k)
            p.unlink()
            cv2.imwrite(str(p), np.full((50, 100), 1000, np.uint16))
    case("depth-wrong-size", "depth frames of 100x50 beside rgb frames of another size",
         {"info": Expect((0,), rf"problem: c1 depth: frames of 100x50 beside rgb frames of {W}x{H}"),
          "estimate": Expect((0,), r"wrote .*sub\.csv"), "fuse": Expect((0, 1), r"recording 000000: "),
          "view": Expect((0,), r"c1: depth \(100, 50\) / rgb .* differ in size")}, depth_size)

    def depth_zero(inp):
        import cv2
        for i in range(1, 5):
            for k in range(2):
                p = _depth(inp, i, k)
                p.unlink()
                cv2.imwrite(str(p), np.zeros((H, W), np.uint16))
    case("depth-all-zero", "every depth frame all zeros (no depth anywhere)",
         {"info": Expect((0,), r"problem: c1 depth: .*no valid depth"),
          "estimate": Expect((0,), r"not estimated in 1 recording.*capacity"),
          "fuse": Expect((0, 1), r"recording 000000: failed"), "view": Expect((0,), r"recordings: 1")}, depth_zero)

    case("depth-bomb", "a depth PNG whose header claims 100000 x 100000 pixels",
         _stream_broken(r"100000x100000.*(too large|refused)", stream="depth"),
         lambda inp: replace(_depth(inp), png_bytes(100000, 100000, bit_depth=16)))
    case("depth-huge", "a valid 9000 x 9000 16-bit depth PNG of 0.16 MB (a decompression bomb under OpenCV's "
         "own 2^30-pixel limit: 162 MB decoded, 486 MB with the float32 depth)",
         _stream_broken(r"9000x9000.*refused", stream="depth"),
         lambda inp: replace(_depth(inp), png_bomb(9000, 9000)))
    case("depth-zero-bytes", "a zero-byte depth PNG", _stream_broken(r"not a PNG|unreadable|empty", stream="depth"),
         lambda inp: replace(_depth(inp), b""))
    case("depth-truncated", "a depth PNG cut in half",
         _stream_broken(r"unreadable or truncated", stream="depth"),
         lambda inp: replace(_depth(inp), _depth(inp).read_bytes()[: _depth(inp).stat().st_size // 2]))

    # ---- videos and rgb frames
    def mp4_truncated(inp):
        p = _mp4(inp)
        data = p.read_bytes()
        replace(p, data[: len(data) // 3])
    case("rgb-mp4-truncated", "an rgb mp4 cut to a third", _stream_broken(r"video cannot be opened|truncated|corrupt", file=r"view1/rgb/000000\.mp4"),
         mp4_truncated)

    def mp4_zero(inp):
        replace(_mp4(inp), b"")
    case("rgb-mp4-zero-bytes", "a zero-byte rgb mp4", _stream_broken(r"video cannot be opened|empty", file=r"view1/rgb/000000\.mp4"),
         mp4_zero)

    case("rgb-png-bomb", "an rgb PNG whose header claims 100000 x 100000 RGB pixels",
         _stream_broken(r"100000x100000.*(too large|refused)"),
         lambda inp: replace(inp.root / "view1" / "rgb" / RID / "0000.png", png_bytes(100000, 100000, color_type=2)))
    case("rgb-not-png", "a text file named 0000.png in an rgb folder", _stream_broken(r"not a PNG|unreadable"),
         lambda inp: replace(inp.root / "view1" / "rgb" / RID / "0000.png", "not an image\n"))

    # ---- audio
    aud = ("info", "estimate", "audio_predict")

    def audio_case(id, what, make, *, info, estimate, predict):
        def mk(inp):
            _audio_only(inp)
            make(inp)
        case(id, what, {"info": info, "estimate": estimate, "audio_predict": predict}, mk)

    audio_case("audio-zero-length", "a WAV with a header and no samples",
               lambda inp: replace(_audio(inp), wav_header(0)),
               info=Expect((0,), r"problem: audio: holds no samples.*000000\.wav"),
               estimate=Expect((0,), r"not estimated in 1 recording.*audio: .*holds no samples"),
               predict=Expect(ERR, r"holds no samples.*no recording could be read"))
    audio_case("audio-one-channel", "a one-channel WAV (CCM has 8)",
               lambda inp: _write_audio(_audio(inp), _noise(3, 1, 44100), 44100),
               info=Expect((0,), r"audio: 3\.00 s, 1 channels"), estimate=Expect((0,), r"wrote .*sub\.csv"),
               predict=Expect((0,), r"wrote .*1 prediction"))
    audio_case("audio-96khz", "a 96 kHz WAV (CCM: 44.1 kHz)",
               lambda inp: _write_audio(_audio(inp), _noise(2, 8, 96000), 96000),
               info=Expect((0,), r"96000 Hz"), estimate=Expect((0,), r"wrote .*sub\.csv"),
               predict=Expect((0,), r"wrote .*1 prediction"))
    audio_case("audio-10-minutes", "a 10-minute 8-channel WAV (a sparse file: 423 MB claimed)",
               lambda inp: write_long_wav(_audio(inp).with_suffix(".tmpwav"), 600) or os.replace(
                   _audio(inp).with_suffix(".tmpwav"), _audio(inp)),
               info=Expect((0,), r"problem: audio: .*600.*s.*000000\.wav"),
               estimate=Expect((0,), r"not estimated in 1 recording.*audio: .*600"),
               predict=Expect(ERR, r"600.*no recording could be read"))
    audio_case("audio-silent", "a WAV of zeros",
               lambda inp: _write_audio(_audio(inp), np.zeros((44100 * 2, 8), np.float32), 44100),
               info=Expect((0,), r"audio: 2\.00 s"),
               estimate=Expect((0,), r"not estimated in 1 recording.*audio: .*silent"),
               predict=Expect(ERR, r"silent.*no recording could be read"))

    def nan_audio(inp):
        x = _noise(2, 8, 44100)
        x[1000:2000] = np.nan
        _write_audio(_audio(inp), x, 44100, subtype="FLOAT")
    audio_case("audio-nan", "a float WAV with NaN samples", nan_audio,
               info=Expect((0,), r"problem: audio: .*(NaN|non-finite|not finite)"),
               estimate=Expect((0,), r"not estimated in 1 recording.*audio: .*(NaN|non-finite|not finite)"),
               predict=Expect(ERR, r"(NaN|non-finite|not finite).*no recording could be read"))
    audio_case("audio-corrupt", "random bytes named .wav",
               lambda inp: replace(_audio(inp), np.random.default_rng(5).bytes(5000)),
               info=Expect((0,), r"problem: audio: not a readable sound file.*000000\.wav"),
               estimate=Expect((0,), r"not estimated in 1 recording.*audio: .*not a readable sound file"),
               predict=Expect(ERR, r"not a readable sound file.*no recording could be read"))

    # ---- annotation CSVs (info, estimate read them through the root; score through --annotation)
    ann_cmds = ("info", "score", "estimate")

    def ann_case(id, what, make, pattern, codes_info=(2,)):
        exp = {"info": Expect(codes_info, pattern), "score": Expect(ERR, pattern), "estimate": Expect(ERR, pattern)}
        case(id, what, exp, make)

    def drop_columns(inp):
        def edit(rows):
            keep = [i for i, c in enumerate(rows[0]) if c not in ("filling type", "filling level", "container capacity")]
            rows[:] = [[r[i] for i in keep] for r in rows]
        _edit_csv(inp.annotation, edit)
    case("annotation-missing-columns", "an annotation CSV without filling type, level and capacity",
         {"info": Expect((0,), r"annotation: container id 3"),
          "score": Expect(ERR, r"annotation\.csv.*lacks the column.*filling type"),
          "estimate": Expect((0,), r"wrote .*sub\.csv")}, drop_columns)
    ann_case("annotation-non-numeric", "'abc' as a capacity",
             lambda inp: _set_cell(inp.annotation, "container capacity", "abc"),
             r"annotation\.csv.*line 2.*container capacity.*abc")
    ann_case("annotation-nan", "'nan' as a capacity", lambda inp: _set_cell(inp.annotation, "container capacity", "nan"),
             r"annotation\.csv.*line 2.*container capacity.*not finite")
    ann_case("annotation-inf", "'inf' as a filling mass", lambda inp: _set_cell(inp.annotation, "filling mass", "inf"),
             r"annotation\.csv.*line 2.*filling mass.*not finite")

    def no_id(inp):
        _edit_csv(inp.annotation, lambda rows: rows[0].__setitem__(0, "ident"))
    ann_case("annotation-no-id", "an annotation CSV without the id column", no_id, r"annotation\.csv.*no 'id' column")
    ann_case("annotation-binary", "random bytes as the annotation CSV",
             lambda inp: replace(inp.annotation, np.random.default_rng(7).bytes(2000)),
             r"annotation\.csv.*(not a text|not a CSV|no 'id')")

    # ---- submission CSVs (score)
    def sub_case(id, what, make, pattern):
        case(id, what, {"score": Expect(ERR, r"submission\.csv.*" + pattern)}, make)

    sub_case("submission-nan", "NaN as a capacity", lambda inp: _set_cell(inp.submission, "Container capacity", "nan"),
             r"line 2, column 'Container capacity': not finite")
    sub_case("submission-inf", "inf as a probability", lambda inp: _set_cell(inp.submission, "Water", "inf"),
             r"line 2, column 'Water': not finite")
    sub_case("submission-missing-column", "no Filling level column",
             lambda inp: _edit_csv(inp.submission, lambda rows: rows.__setitem__(
                 slice(None), [r[:12] + r[13:] for r in rows])), r"missing column.*Filling level")
    sub_case("submission-non-numeric", "'full' as a filling level",
             lambda inp: _set_cell(inp.submission, "Filling level", "full"), r"'Filling level': not a number")
    sub_case("submission-binary", "random bytes as the submission",
             lambda inp: replace(inp.submission, np.random.default_rng(8).bytes(3000)),
             r"(not a text|not a CSV|missing column)")
    sub_case("submission-empty", "a zero-byte submission", lambda inp: replace(inp.submission, b""),
             r"missing column")

    # ---- model folders (audio predict, estimate's --audio-model)
    def model_copy(inp) -> Path:
        d = inp.dir / "model"
        shutil.copytree(MODEL, d, copy_function=os.link)
        inp.model = d
        return d

    def model_case(id, what, make, pattern):
        def mk(inp):
            _audio_only(inp)
            make(inp, model_copy(inp))
        case(id, what, {"audio_predict": Expect(ERR, pattern), "estimate": Expect(ERR, pattern)}, mk)

    model_case("model-missing-file", "the CNN's weights file removed",
               lambda inp, d: (d / "cnn.safetensors").unlink(), r"cnn\.safetensors")
    model_case("model-corrupt-weights", "random bytes as the CNN's safetensors",
               lambda inp, d: replace(d / "cnn.safetensors", np.random.default_rng(9).bytes(4000)),
               r"cnn\.safetensors.*(not|corrupt|unreadable|invalid)")
    model_case("model-foreign-json", "ensemble.json from another program",
               lambda inp, d: replace(d / "ensemble.json", json.dumps({"name": "something else", "layers": [1, 2]})),
               r"ensemble\.json")
    model_case("model-pickle", "ensemble.json pointing at a joblib pickle (format 1)",
               lambda inp, d: (replace(d / "rf-audio.joblib", pickle.dumps({"a": 1})),
                               _edit_json(d / "ensemble.json", lambda doc: (doc.update(format_version=1),
                                          doc["members"][0].update(file="rf-audio.joblib")))),
               r"ensemble\.json.*format version 1")

    def model_nan(inp, d):
        text = (d / "ensemble.json").read_text()
        doc = json.loads(text)
        _nanify(doc)
        replace(d / "ensemble.json", json.dumps(doc))
    model_case("model-json-nan", "NaN in every number of ensemble.json", model_nan,
               r"ensemble\.json.*(NaN|non-finite|not finite|must be)")
    model_case("model-missing-folder", "a model folder that does not exist",
               lambda inp, d: shutil.rmtree(d), r"model.*(not found|no such|missing)")

    # ---- mask folders (fuse --masks given, estimate --masks given)
    def mask_case(id, what, make_mask, pattern_fuse, pattern_est):
        def mk(inp):
            _masks(inp, make_mask)
        case(id, what, {"fuse": Expect((0, 1), pattern_fuse), "estimate": Expect((0,), pattern_est)}, mk)

    mask_case("masks-missing", "no mask file for view 1",
              lambda i: None if i == 1 else _good_mask(i), r"recording 000000: ", r"wrote .*sub\.csv")
    mask_case("masks-wrong-size", "masks of 100x50 for a recording of another size",
              lambda i: np.full((50, 100), 255, np.uint8), r"recording 000000: ", r"wrote .*sub\.csv")
    mask_case("masks-not-bilevel", "grey-level masks (a gradient)",
              lambda i: np.tile(np.linspace(0, 255, W).astype(np.uint8), (H, 1)), r"recording 000000: ",
              r"wrote .*sub\.csv")
    mask_case("masks-bomb", "a mask PNG claiming 100000 x 100000 pixels",
              lambda i: None, r"recording 000000: ", r"wrote .*sub\.csv")

    # ---- results folders (export, view)
    def res_case(id, what, make, export_pattern, view_pattern=None):
        exp = {"export": Expect(ERR, export_pattern + r".*nothing written")}
        exp["view"] = Expect((0,), view_pattern or export_pattern)
        case(id, what, exp, make)

    res_case("results-missing", "--results names a folder that does not exist",
             lambda inp: shutil.rmtree(inp.results), r"results folder .* not found")
    res_case("results-corrupt-json", "a truncated result JSON",
             lambda inp: replace(inp.results / f"{RID}.json", (inp.results / f"{RID}.json").read_text()[:100]),
             r"000000\.json: unreadable")
    res_case("results-foreign-json", "a JSON list where a result should be",
             lambda inp: replace(inp.results / f"{RID}.json", "[1, 2, 3]"), r"000000\.json: not a")

    def res_nan(inp):
        def edit(doc):
            doc["capacity"]["auto"]["primitive"]["radius"] = float("nan")
            doc["capacity"]["auto"]["capacity"] = float("nan")
        _edit_json(inp.results / f"{RID}.json", edit)
    res_case("results-nan", "NaN as the fitted cylinder's radius", res_nan, r"radius.*(NaN|non-finite|not finite|finite)",
             r"recordings: 1")

    def res_wrong_id(inp):
        _edit_json(inp.results / f"{RID}.json", lambda doc: doc.update(id="000007"))
    res_case("results-other-recording", "a result file holding another recording", res_wrong_id,
             r"holds recording '000007'")

    # ---- paths
    def odd_path(inp):
        new = inp.dir / "my data" / "récolte ünï 日本"
        new.parent.mkdir()
        inp.root.rename(new)
        inp.root = new
        inp.annotation = new / "annotation.csv"
    case("path-spaces-unicode", "a root whose path has spaces and non-ASCII letters",
         {"info": Expect((0,), r"récolte ünï 日本: CCM 2021 layout, 1 recording"),
          "estimate": Expect((0,), r"wrote .*sub\.csv"), "fuse": Expect((0,), r"fused 1 of 1"),
          "audio_predict": Expect((0,), r"wrote .*1 prediction"), "view": Expect((0,), r"recordings: 1"),
          "export": Expect((0,), r"wrote \d+ file"), "score": Expect((0,), r"wrote .*scores\.json")}, odd_path)

    def loops(inp):
        # a file that is a symlink to itself, and a folder link back to the root
        os.symlink("000000.wav", inp.root / "audio" / "loop.wav")
        (inp.root / "audio" / "000001.wav").symlink_to("000001.wav")
        os.symlink("../..", inp.root / "view1" / "depth" / "up")
        os.symlink("view2", inp.root / "view9")
    case("symlink-loops", "symlink loops in the root (a self link, a link to an ancestor)",
         {"info": Expect((0,), r"recording 000000\n.*recording 000001: BAD, skipped|1 recording"),
          "estimate": Expect((0,), r"wrote .*sub\.csv"), "fuse": Expect((0, 1), r"recording 000000: "),
          "audio_predict": Expect((0,), r"wrote .*prediction"), "view": Expect((0,), r"recordings: ")}, loops)

    def calib_loop(inp):
        p = _calib(inp)
        p.unlink()
        p.symlink_to(p.name)
    case("calib-symlink-loop", "a calibration file that is a symlink to itself",
         {"info": Expect((0, 1), r"000000\.pickle.*(loop|symbolic|cannot read|not found)|missing c1: calibration")},
         calib_loop)

    # ---- outputs that cannot be written
    out_cmds = {"estimate": Expect(ERR, r"cannot write|Permission denied|read-only"),
                "fuse": Expect(ERR, r"cannot write|Permission denied"),
                "score": Expect(ERR, r"cannot write|Permission denied"),
                "audio_predict": Expect(ERR, r"cannot write|Permission denied"),
                "export": Expect(ERR, r"cannot write|Permission denied")}

    def readonly(inp):
        inp.fault = "EACCES"
    case("output-read-only", "every output under a read-only folder", out_cmds, readonly)
    full = {k: Expect(ERR, r"No space left on device") for k in out_cmds}

    def enospc(inp):
        inp.fault = "ENOSPC"
    case("output-disk-full", "every write under the output folder fails with ENOSPC", full, enospc)

    # ---- synth --calib
    def synth_case(id, what, make, pattern):
        case(id, what, {"synth": Expect(ERR, pattern)}, make)

    synth_case("synth-calib-missing", "--calib names a folder that does not exist",
               lambda inp: shutil.rmtree(inp.calib), r"calib.*(not found|no calibration)")
    synth_case("synth-calib-empty", "--calib names an empty folder",
               lambda inp: [p.unlink() for p in inp.calib.iterdir()], r"calib.*no calibration pickle")
    synth_case("synth-calib-corrupt", "a corrupt c1 pickle in --calib",
               lambda inp: replace(inp.calib / "c1_calib.pickle", b"garbage"), r"c1_calib\.pickle.*not a readable pickle")

    def synth_nan(inp):
        p = inp.calib / "c2_calib.pickle"
        payload = calib_payload(read_view(p, "c2"))
        payload[1]["rgb"]["tvec"][0, 0] = np.nan
        dump(p, payload)
    synth_case("synth-calib-nan", "NaN in c2's translation", synth_nan, r"c2_calib\.pickle.*tvec\[rgb\] has non-finite")
    synth_case("synth-calib-evil", "a c1 pickle that would run os.system",
               lambda inp: replace(inp.calib / "c1_calib.pickle", f"cos\nsystem\n(Vtouch {inp.dir}/ran\ntR.".encode()),
               r"c1_calib\.pickle.*refused global")
    return C


def _nanify(doc):
    """Every number of a JSON document made NaN (in place)."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in list(items):
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            doc[k] = float("nan")
        else:
            _nanify(v)


CASES: list[Case] = _cases()
"""Every case, in order."""


def build_corpus(folder: str | Path) -> dict[str, Inputs]:
    """Build the base and every case of :data:`CASES` under ``folder``; returns the inputs by case id."""
    folder = Path(folder)
    base = folder / "base"
    build_base(base)
    out: dict[str, Inputs] = {}
    for c in CASES:
        inp = _copy_base(base, folder / c.id)
        c.make(inp)
        out[c.id] = inp
    # a mask bomb needs the masks folder made first
    import cv2  # noqa: F401

    bomb = out.get("masks-bomb")
    if bomb is not None:
        d = bomb.masks / RID / "masks"
        for name in ("view1_rgb.png", "c1_rgb_visible_0000.png", "c1_rgb_visible_0001.png"):
            replace(d / name, png_bytes(100000, 100000))
    return out


def table() -> str:
    """The cases as a Markdown table (id, what, commands)."""
    lines = ["| case | what | read by |", "|---|---|---|"]
    for c in CASES:
        lines.append(f"| `{c.id}` | {c.what} | {', '.join(c.commands)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    dest = Path(sys.argv[1] if len(sys.argv) > 1 else "corpus")
    build_corpus(dest)
    print(table())
    print(f"{len(CASES)} cases in {dest}")
