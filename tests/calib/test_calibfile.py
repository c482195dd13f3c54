import pickle

import numpy as np
import pytest

from calib import CCM_IMAGERS, CalibrationFileError, read_ccm_calibration, write_ccm_calibration


def _all_real_pickles(shared_data):
    files = sorted((shared_data / "ccm_calibrations").glob("*.pickle"))
    files += sorted((shared_data / "ccm_id12_0000" / "calib").glob("*.pickle"))
    files += sorted((shared_data / "lode_id15" / "calibration").glob("*.pickle"))
    assert len(files) == 26
    return files


def _raw(path):
    with open(path, "rb") as f:
        u = pickle._Unpickler(f)
        u.encoding = "latin1"
        return u.load()


def test_every_real_pickle_reads_and_projection_matrix_is_K_R_t(shared_data):
    n_posed = 0
    for path in _all_real_pickles(shared_data):
        view = read_ccm_calibration(path)
        raw = _raw(path)
        assert set(view.imagers) == set(CCM_IMAGERS)
        if raw[1] is None:
            assert not view.has_extrinsics, path
            continue
        n_posed += 1
        for k in CCM_IMAGERS:
            cam = view.camera(k)
            np.testing.assert_allclose(cam.projection_matrix, raw[1][k]["projMatrix"], rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(cam.K, raw[0][k])
        # The stereo pair shares a rotation; ir2 sits ~50 mm from ir1 (the D435 baseline).
        np.testing.assert_allclose(view.camera("ir1").R, view.camera("ir2").R, atol=1e-6)
        baseline = np.linalg.norm(view.camera("ir1").center - view.camera("ir2").center)
        assert 0.045 < baseline < 0.055, (path, baseline)
    assert n_posed == 20  # none of the six c4 files has extrinsics


def test_real_rig_looks_at_the_table(shared_data):
    """The world origin (the board on the table) projects inside every fixed view, in front of it,
    and the cameras stand above the table at 0.5-2 m from the origin."""
    for i in (1, 2, 3):
        view = read_ccm_calibration(shared_data / "ccm_id12_0000" / "calib" / f"c{i}_calib.pickle")
        assert view.name == f"c{i}"
        for k in CCM_IMAGERS:
            cam = view.camera(k)
            uv, z = cam.project(np.zeros((1, 3)))
            assert cam.in_image(uv)[0], (i, k, uv)
            assert 0.5 < z[0] < 2.0
            assert 0.2 < cam.center[2] < 1.0  # above the table (z up)
    c4 = read_ccm_calibration(shared_data / "ccm_id12_0000" / "calib" / "c4_calib.pickle")
    assert not c4.has_extrinsics


def test_write_read_roundtrip(shared_data, tmp_path):
    view = read_ccm_calibration(shared_data / "ccm_id12_0000" / "calib" / "c2_calib.pickle")
    write_ccm_calibration(tmp_path / "x_c2_calib.pickle", view)
    back = read_ccm_calibration(tmp_path / "x_c2_calib.pickle")
    assert back.name == "c2"
    for k in CCM_IMAGERS:
        np.testing.assert_allclose(back.camera(k).projection_matrix, view.camera(k).projection_matrix)
    c4 = read_ccm_calibration(shared_data / "ccm_id12_0000" / "calib" / "c4_calib.pickle")
    write_ccm_calibration(tmp_path / "c4.pickle", c4)
    assert not read_ccm_calibration(tmp_path / "c4.pickle").has_extrinsics


@pytest.mark.parametrize(
    "content, message",
    [
        (b"not a pickle at all", "not a readable pickle"),
        (pickle.dumps({"rgb": 1}), "expected a list of 2 or 4 items"),
        (pickle.dumps([{"rgb": np.eye(3), "ir1": np.eye(3)}, None]), "item 0 must map"),
        (pickle.dumps([{k: np.eye(2) for k in CCM_IMAGERS}, None]), r"K\[rgb\] has shape"),
        (
            pickle.dumps([{k: np.eye(3) for k in CCM_IMAGERS}, {k: {"rvec": np.ones((3, 3)), "tvec": np.zeros(3)} for k in CCM_IMAGERS}]),
            "not a rotation",
        ),
    ],
)
def test_bad_files_name_the_file(tmp_path, content, message):
    path = tmp_path / "bad_c1_calib.pickle"
    path.write_bytes(content)
    with pytest.raises(CalibrationFileError, match=message) as err:
        read_ccm_calibration(path)
    assert err.value.path == path
    assert str(path) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(CalibrationFileError, match="cannot read"):
        read_ccm_calibration(tmp_path / "nope.pickle")


def test_projection_mismatch_is_detected(shared_data, tmp_path):
    raw = _raw(shared_data / "ccm_id12_0000" / "calib" / "c1_calib.pickle")
    raw[1]["rgb"]["projMatrix"] = raw[1]["rgb"]["projMatrix"] * 1.1
    path = tmp_path / "c1.pickle"
    path.write_bytes(pickle.dumps(raw))
    with pytest.raises(CalibrationFileError, match="projMatrix"):
        read_ccm_calibration(path)


# --------------------------------------------------------------------------------------------
# Untrusted files: a calibration pickle must not run code


def _payloads(target):
    """Pickles that create ``target`` when loaded by a plain unpickler, each naming another global."""
    cmd = f"touch {target}"
    code = f"open({str(target)!r}, 'w').close()"
    return {
        "os.system": f"cos\nsystem\n(V{cmd}\ntR.".encode(),
        "posix.system": f"cposix\nsystem\n(V{cmd}\ntR.".encode(),
        "builtins.exec": f"cbuiltins\nexec\n(V{code}\ntR.".encode(),
        "builtins.eval": f"cbuiltins\neval\n(V{code}\ntR.".encode(),
        "subprocess.Popen": f"csubprocess\nPopen\n((Vtouch\nV{target}\nltR.".encode(),
        # functools.partial(os.system, cmd)(): the partial itself is refused first
        "functools.partial": f"cfunctools\npartial\n(cos\nsystem\nV{cmd}\ntR(tR.".encode(),
        # protocol 4 STACK_GLOBAL, hidden inside an otherwise valid-looking calibration list
        "os.system (protocol 4)": pickle.dumps([{k: np.eye(3) for k in CCM_IMAGERS}, None, _Touch(cmd)], protocol=4),
    }


class _Touch:
    def __init__(self, cmd):
        self.cmd = cmd

    def __reduce__(self):
        import os

        return (os.system, (self.cmd,))


def test_the_malicious_payloads_are_live(tmp_path):
    """Control: a plain unpickler runs them (so the refusal tests below can fail)."""
    target = tmp_path / "ran"
    for what, payload in _payloads(target).items():
        try:
            result = pickle.loads(payload)
        except Exception:
            result = None
        if hasattr(result, "wait"):  # subprocess.Popen runs touch asynchronously
            result.wait()
        assert target.exists(), what
        target.unlink()


def test_malicious_pickles_are_refused_and_run_nothing(tmp_path):
    target = tmp_path / "ran"
    for what, payload in _payloads(target).items():
        path = tmp_path / "evil_c1_calib.pickle"
        path.write_bytes(payload)
        with pytest.raises(CalibrationFileError, match="refused global") as err:
            read_ccm_calibration(path)
        refused = what.split()[0]
        assert f"refused global {refused}" in str(err.value) or (
            refused == "os.system" and "refused global posix.system" in str(err.value)), (what, err.value)
        assert err.value.path == path and str(path) in str(err.value)
        assert not target.exists(), what


def test_restricted_unpickler_globals_are_those_of_the_real_files(shared_data, tmp_path):
    """Every real file (protocol 0, numpy 1.x names) and this package's own writer (protocol 2,
    numpy 2 names) loads, and each uses only globals of the allowlist."""
    import io

    from calib.calibfile import PICKLE_GLOBALS

    class Recorder(pickle._Unpickler):
        def find_class(self, module, name):
            seen.add((module, name))
            return super().find_class(module, name)

    files = _all_real_pickles(shared_data)
    write_ccm_calibration(tmp_path / "own_c1_calib.pickle", read_ccm_calibration(files[0]))
    for path in files + [tmp_path / "own_c1_calib.pickle"]:
        seen: set = set()
        Recorder(io.BytesIO(path.read_bytes()), encoding="latin1").load()
        assert seen and seen <= set(PICKLE_GLOBALS), (path, seen - set(PICKLE_GLOBALS))
        read_ccm_calibration(path)


def test_codecs_encode_only_latin1(tmp_path):
    path = tmp_path / "c1.pickle"
    path.write_bytes(b"c_codecs\nencode\n(Vx\nVrot13\ntR.")
    with pytest.raises(CalibrationFileError, match="refused global _codecs.encode with encoding 'rot13'"):
        read_ccm_calibration(path)
