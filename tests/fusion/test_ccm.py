import shutil

import cv2
import numpy as np
import pytest

from audio.io import Audio
from calib import read_ccm_calibration
from fusion.ccm import (
    ANNOTATION_COLUMNS,
    RecordingError,
    list_recordings,
    open_recording,
    read_annotations,
    write_annotations,
    write_recording,
)

from .realsample import build_real_ccm_root


@pytest.fixture()
def real_root(shared_data, tmp_path):
    return build_real_ccm_root(shared_data, tmp_path / "train")


def test_real_recording_reads(real_root, shared_data):
    listing = list_recordings(real_root)
    assert listing.layout == "ccm2021" and not listing.errors
    (rec,) = listing.recordings
    assert rec.id == "000000"
    assert rec.views == ("c1", "c2", "c3", "c4")
    assert rec.streams("c1") == ("rgb", "ir1", "ir2", "depth")
    assert not rec.rig["c4"].has_extrinsics and rec.rig["c1"].has_extrinsics
    assert rec.source("c1", "depth").frame_numbers == [1, 20]
    rgb = rec.frame("c1", "rgb", 0)
    assert rgb.shape == (720, 1280, 3) and rgb.dtype == np.uint8
    # RGB order: the file is BGR on disk; our frame must be its channel reversal.
    disk = cv2.imread(str(shared_data / "ccm_id12_0000/frame_0001/c1_rgb.png"))
    np.testing.assert_array_equal(rgb, disk[:, :, ::-1])
    ir = rec.frame("c1", "ir1", 1)
    assert ir.shape == (720, 1280) and ir.dtype == np.uint8
    depth = rec.frame("c1", "depth", 1)
    assert depth.shape == (720, 1280) and depth.dtype == np.float32
    raw = cv2.imread(str(shared_data / "ccm_id12_0000/frame_0020/c1_depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(depth[raw > 0], raw[raw > 0] / 1000.0, rtol=1e-6)
    assert np.all(np.isnan(depth[raw == 0]))
    valid = depth[np.isfinite(depth)]
    # A room seen by a D435: everything between 0.3 m and 4 m, most of it 1-3 m away.
    assert 0.3 < valid.min() and valid.max() < 4.0
    assert 1.0 < np.median(valid) < 3.0
    assert 0.5 < np.isfinite(depth).mean() < 1.0
    a = rec.audio()
    assert (a.channels, a.rate) == (8, 44100) and 2.0 < a.duration < 3.0


def test_frames_follow_numbers_not_listing_order(real_root):
    folder = real_root / "view1" / "depth" / "000000"
    # Renumber so that lexical and numeric order differ: 9 < 10 numerically, "10" < "9" lexically.
    (folder / "0001.png").rename(folder / "10.png")
    (folder / "0020.png").rename(folder / "9.png")
    rec = open_recording(real_root, 0)
    src = rec.source("c1", "depth")
    assert src.frame_numbers == [9, 10]
    raw9 = cv2.imread(str(folder / "9.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(np.nan_to_num(src.read(0)) * 1000, raw9, atol=0.5)


def test_missing_stream_is_reported_and_raises(real_root):
    shutil.rmtree(real_root / "view1" / "infrared2")
    rec = open_recording(real_root, 0)
    assert "c1: ir2" in rec.missing
    with pytest.raises(RecordingError, match="has no ir2 stream") as e:
        rec.frame("c1", "ir2", 0)
    assert e.value.recording == "000000"


def test_truncated_png_and_8bit_depth_name_the_file(real_root):
    f = real_root / "view1" / "rgb" / "000000" / "0020.png"
    f.write_bytes(f.read_bytes()[:1000])
    rec = open_recording(real_root, 0)
    with pytest.raises(RecordingError, match="unreadable or truncated") as e:
        rec.frame("c1", "rgb", 1)
    assert e.value.path == f
    d = real_root / "view1" / "depth" / "000000" / "0001.png"
    cv2.imwrite(str(d), np.zeros((720, 1280), np.uint8))
    with pytest.raises(RecordingError, match="16-bit") as e:
        rec.frame("c1", "depth", 0)
    assert e.value.path == d


def test_listing_skips_bad_recordings_and_keeps_data_apart(real_root, tmp_path, shared_data):
    # Recording 1: a copy with a calibration pickle of the wrong shape; recording 2: a good copy
    # whose audio differs, so that reusing recording 0's data would show.
    for rid in ("000001", "000002"):
        for i in range(1, 5):
            shutil.copy(real_root / f"view{i}/calib/000000.pickle", real_root / f"view{i}/calib/{rid}.pickle")
        shutil.copytree(real_root / "view1/depth/000000", real_root / f"view1/depth/{rid}")
    (real_root / "view2/calib/000001.pickle").write_bytes(__import__("pickle").dumps([{"rgb": 1}]))
    shutil.copy(shared_data / "ccm_audio/id9_s2_fi1_fu2_b0_l1_audio.wav", real_root / "audio/000002.wav")
    listing = list_recordings(real_root)
    assert [r.id for r in listing.recordings] == ["000000", "000002"]
    (err,) = listing.errors
    assert err.recording == "000001" and err.path.name == "000001.pickle"
    a0, a2 = (r.audio() for r in listing.recordings)
    assert a0.duration != pytest.approx(a2.duration)
    # Recording 2 has no RGB: asking for it fails instead of returning recording 0's frames.
    with pytest.raises(RecordingError, match="recording 000002.*no rgb"):
        listing.recordings[1].frame("c1", "rgb", 0)


def test_not_a_ccm_root(tmp_path):
    with pytest.raises(RecordingError, match="root folder not found"):
        list_recordings(tmp_path / "nothing")
    (tmp_path / "x").mkdir()
    with pytest.raises(RecordingError, match="not a CCM root"):
        list_recordings(tmp_path / "x")


def test_writer_roundtrip_mp4_and_annotations(shared_data, tmp_path):
    rig_views = {f"c{i}": read_ccm_calibration(shared_data / f"ccm_id12_0000/calib/c{i}_calib.pickle") for i in range(1, 5)}
    from calib import Rig

    rig = Rig(rig_views)
    rng = np.random.default_rng(1)
    h, w = 72, 128
    frames = {}
    for v in ("c1", "c2"):
        rgb = [np.full((h, w, 3), (40 * k, 100, 200), np.uint8) for k in range(3)]
        ir = [np.full((h, w), 30 * k + 20, np.uint8) for k in range(3)]
        depth = [np.where(rng.random((h, w)) < 0.1, np.nan, 0.5 + 0.1 * k).astype(np.float32) for k in range(3)]
        frames[v] = {"rgb": rgb, "ir1": ir, "ir2": ir, "depth": depth}
    audio = Audio(samples=0.1 * rng.standard_normal((4410, 8)).astype(np.float32), rate=44100)
    root = tmp_path / "train"
    rid = write_recording(root, 7, rig=rig, frames=frames, audio=audio)
    assert rid == "000007"
    row = {c: -1 for c in ANNOTATION_COLUMNS} | {"id": 7, "container id": 3, "container capacity": 202.0}
    write_annotations(root / "annotation.csv", [row])
    rec = open_recording(root, 7)
    assert rec.annotation["container capacity"] == 202.0 and rec.annotation["container id"] == 3
    assert rec.frame_count("c1", "rgb") == 3 and rec.frame_count("c2", "depth") == 3
    # mp4 is lossy: flat colours survive within a few levels.
    np.testing.assert_allclose(rec.frame("c2", "rgb", 2).mean(axis=(0, 1)), (80, 100, 200), atol=4)
    # mp4v (MPEG-4 part 2) shifts flat grey levels of tiny frames by a few levels.
    np.testing.assert_allclose(rec.frame("c1", "ir1", 1).mean(), 50, atol=6)
    assert rec.frame("c1", "ir1", 2).mean() > rec.frame("c1", "ir1", 1).mean() + 20
    d = rec.frame("c1", "depth", 2)
    np.testing.assert_array_equal(np.isnan(d), np.isnan(frames["c1"]["depth"][2]))
    np.testing.assert_allclose(d[np.isfinite(d)], 0.7, atol=5e-4)
    np.testing.assert_allclose(rec.audio().samples, audio.samples, atol=1 / 32768 + 1e-6)
    for k in ("rgb", "ir1", "ir2"):
        np.testing.assert_allclose(rec.rig["c1"].camera(k).projection_matrix, rig["c1"].camera(k).projection_matrix)
    assert not rec.rig["c4"].has_extrinsics


def test_annotations_parse_real_file(shared_data):
    rows = read_annotations(shared_data / "ccm_annotations/ccm_train_annotation.csv")
    assert len(rows) == 684
    assert rows["1"]["container id"] == 7 and rows["1"]["container capacity"] == pytest.approx(3209.397)
    assert set(rows["0"]) == set(ANNOTATION_COLUMNS)


def test_2020_layout(shared_data, tmp_path):
    root = tmp_path / "ccm2020"
    f = "s2_fi1_fu2_b0_l1"
    c = root / "9"
    for sub in ("rgb", "ir", "calib", "audio"):
        (c / sub).mkdir(parents=True)
    (c / "depth" / f / "c1").mkdir(parents=True)
    src = shared_data / "ccm_id12_0000"
    shutil.copy(src / "frame_0001/c1_depth.png", c / "depth" / f / "c1" / "0000.png")
    for i in (1, 4):
        shutil.copy(src / f"calib/c{i}_calib.pickle", c / "calib" / f"{f}_c{i}_calib.pickle")
    writer = cv2.VideoWriter(str(c / "rgb" / f"{f}_c1.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for k in range(4):
        writer.write(np.full((48, 64, 3), 50 * k, np.uint8))
    writer.release()
    shutil.copy(shared_data / "ccm_audio" / f"id9_{f}_audio.wav", c / "audio" / f"{f}_audio.wav")
    listing = list_recordings(root)
    assert listing.layout == "ccm2020" and not listing.errors
    (rec,) = listing.recordings
    assert rec.id == f"9/{f}"
    assert rec.annotation == {"container id": 9, "scenario": 2, "filling type": 1, "filling level": 2,
                              "background": 0, "illumination": 1}
    assert rec.frame_count("c1", "rgb") == 4 and rec.frame("c1", "rgb", 3).shape == (48, 64, 3)
    assert rec.frame("c1", "depth", 0).shape == (720, 1280)
    assert rec.rig["c1"].has_extrinsics and not rec.rig["c4"].has_extrinsics
    assert "c1: ir1" in rec.missing
    assert rec.audio().channels == 8
    assert open_recording(root, f"9/{f}").id == rec.id


def _plane_fit(points):
    """Least-squares plane z = a x + b y + c: (tilt from horizontal in degrees, mean height, residual std)."""
    A = np.column_stack([points[:, 0], points[:, 1], np.ones(len(points))])
    coef, *_ = np.linalg.lstsq(A, points[:, 2], rcond=None)
    n = np.array([-coef[0], -coef[1], 1.0])
    tilt = np.degrees(np.arccos(1.0 / np.linalg.norm(n)))
    return tilt, points[:, 2].mean(), np.std(points[:, 2] - A @ coef)


def test_real_depth_is_registered_to_the_rgb_imager(real_root):
    """The table top in front of view c1 (rows 600-720, columns 560-860 of the real depth):
    back-projected with the rgb camera it is a flat, near-horizontal plane a few cm above the
    board's z = 0; with the ir1 camera it would lie 16 cm below the board and be less flat.
    CCM depth is aligned to the rgb imager."""
    rec = open_recording(real_root, 0)
    for frame in (0, 1):
        depth = rec.frame("c1", "depth", frame)
        v, u = np.nonzero(np.isfinite(depth[600:720, 560:860]))
        v, u = v + 600, u + 560
        uv = np.column_stack([u, v]).astype(float)
        fits = {im: _plane_fit(rec.rig["c1"].camera(im).back_project(uv, depth[v, u])) for im in ("rgb", "ir1")}
        tilt, height, resid = fits["rgb"]
        assert tilt < 3.5 and 0.0 < height < 0.08 and resid < 0.01, fits
        assert fits["ir1"][1] < -0.1 and fits["ir1"][2] > 1.2 * resid, fits


def test_grey_rgb_png_reads_as_three_equal_channels(real_root):
    f = real_root / "view1" / "rgb" / "000000" / "0001.png"
    grey = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(f), grey)
    rgb = open_recording(real_root, 0).frame("c1", "rgb", 0)
    assert rgb.shape == grey.shape + (3,)
    for c in range(3):
        np.testing.assert_array_equal(rgb[:, :, c], grey)


def test_one_open_video_reads_frames_in_any_order_as_fresh_opens_do(shared_data, tmp_path):
    """A stream keeps its video open between reads: frames asked in increasing order are decoded
    on, earlier or far ones reached by a seek; each is the frame a fresh open and seek gives."""
    import pickle

    from calib import Rig
    from fusion.ccm import FrameSource

    rig = Rig({"c1": read_ccm_calibration(shared_data / "ccm_id12_0000/calib/c1_calib.pickle")})
    rng = np.random.default_rng(3)
    n = 60  # mp4v puts a key frame every 12 frames: reads cross several
    rgb = [np.clip(rng.normal(30 + 3 * k, 25, (48, 64, 3)), 0, 255).astype(np.uint8) for k in range(n)]
    write_recording(tmp_path, 1, rig=rig, frames={"c1": {"rgb": rgb}})
    rec = open_recording(tmp_path, 1)
    src = rec.source("c1", "rgb")
    fresh = {}
    for k in (0, 1, 2, 3, 20, 21, 59, 58, 10, 10, 26, 44, 45, 61 - 2):
        fresh.setdefault(k, FrameSource(rec.id, "rgb", src.path).read(k))
        np.testing.assert_array_equal(rec.frame("c1", "rgb", k), fresh[k], err_msg=f"frame {k}")
        assert src._next == k + 1
    assert not np.array_equal(fresh[20], fresh[21])  # the frames differ: a wrong one would show
    assert pickle.loads(pickle.dumps(src))._cap is None  # the open capture stays behind
    rec.close()
    assert src._cap is None
    np.testing.assert_array_equal(rec.frame("c1", "rgb", 3), fresh[3])  # reopened
    with pytest.raises(IndexError):
        src.read(n)


def test_open_recording_sees_recordings_and_annotations_written_after_a_first_open(shared_data, tmp_path):
    """open_recording keeps a root's ids and annotation table between calls (a worker opens one
    recording per task); a recording or an annotation written meanwhile is still seen."""
    from calib import Rig

    rig = Rig({"c1": read_ccm_calibration(shared_data / "ccm_id12_0000/calib/c1_calib.pickle")})
    rgb = [np.zeros((48, 64, 3), np.uint8)]
    row = {c: -1 for c in ANNOTATION_COLUMNS}
    write_recording(tmp_path, 1, rig=rig, frames={"c1": {"rgb": rgb}})
    write_annotations(tmp_path / "annotation.csv", [row | {"id": 1, "container capacity": 100.0}])
    assert open_recording(tmp_path, 1).annotation["container capacity"] == 100.0
    with pytest.raises(RecordingError, match="no such recording"):
        open_recording(tmp_path, 2)
    write_recording(tmp_path, 2, rig=rig, frames={"c1": {"rgb": rgb}})
    write_annotations(tmp_path / "annotation.csv", [row | {"id": 1, "container capacity": 100.0},
                                                    row | {"id": 2, "container capacity": 250.5}])
    rec = open_recording(tmp_path, 2)
    assert rec.id == "000002" and rec.annotation["container capacity"] == 250.5
    rec.annotation["container capacity"] = 0.0  # a caller's edit stays its own
    assert open_recording(tmp_path, 2).annotation["container capacity"] == 250.5
