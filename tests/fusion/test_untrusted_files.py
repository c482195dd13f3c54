"""Files from elsewhere never run code: a malicious calibration pickle in a CCM root."""

import pickle

from fusion.cli import main

from .realsample import build_real_ccm_root


class _Touch:
    def __init__(self, target):
        self.target = str(target)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.target}",))


def test_info_refuses_a_malicious_calibration_pickle(shared_data, tmp_path, capsys):
    root = build_real_ccm_root(shared_data, tmp_path / "train")
    target = tmp_path / "ran"
    evil = root / "view1" / "calib" / "000000.pickle"
    for payload in (f"cos\nsystem\n(Vtouch {target}\ntR.".encode(), pickle.dumps(_Touch(target), protocol=2)):
        evil.write_bytes(payload)
        code = main(["info", str(root)])
        out = capsys.readouterr()
        assert not target.exists()
        assert code == 1  # the only recording is bad
        text = out.out + out.err
        assert "recording 000000: BAD, skipped" in text
        assert "refused global" in text and ("os.system" in text or "posix.system" in text)
        assert str(evil) in text
