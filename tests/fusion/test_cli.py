import subprocess
import sys

from fusion.cli import main

from .realsample import build_real_ccm_root


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "fusion.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ("info", "synth", "audio", "demo"):
        assert cmd in out.stdout


def test_info_reports_the_real_recording(shared_data, tmp_path, capsys):
    root = build_real_ccm_root(shared_data, tmp_path / "train")
    (root / "view1/infrared2/000000/0020.png").write_bytes(b"\x89PNG broken")
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "CCM 2021 layout, 1 recording(s)" in out
    assert "recording 000000" in out
    assert "c1: extrinsics; rgb 2 frames 1280x720, ir1 2 frames 1280x720, ir2 BROKEN" in out
    assert "depth 2 frames 1280x720" in out
    assert "c4: intrinsics only (no extrinsics)" in out
    assert "audio: 2.65 s, 8 channels, 44100 Hz" in out
    assert "problem: c1 ir2: ir2: unreadable or truncated image" in out
    assert "problem: missing c2: all frame streams" in out


def test_info_on_a_bad_root(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing")]) == 2
    assert "root folder not found" in capsys.readouterr().err


def test_audio_subcommands_are_wired():
    out = subprocess.run([sys.executable, "-m", "fusion.cli", "audio", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ("train", "eval", "predict"):
        assert cmd in out.stdout


def test_demo_predicts_the_sample(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "CCM 2021 layout, 3 recording(s)" in out
    assert "wrote" in out and "3 prediction(s)" in out
    assert "labels right on this 3-recording sample" in out
