"""Every case of the bad-input corpus (tests/corpus/build.py) through every command that reads it.

Each run must end with the exit code and message its case states, without a traceback (an
exception escaping ``fusion.cli.main`` is one), within the time limit, and leave no half-written
output: no temporary file, and every CSV / JSON / PNG in the output folder reads whole.
"""

from __future__ import annotations

import builtins
import csv
import errno
import io
import json
import os
import re
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tests.corpus.build import CASES, Inputs, build_corpus

pytestmark = pytest.mark.timeout(60)

RUNS = [(c, cmd) for c in CASES for cmd in c.commands]


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> dict[str, Inputs]:
    # the libraries the commands load on first use, loaded before any case measures its memory
    import fusion.fuse  # noqa: F401 - Open3D, recon
    import fusion.pipeline  # noqa: F401
    from audio.ensemble import load_ensemble
    from fusion.audio_commands import _loaded_ensemble
    from tests.corpus.build import MODEL

    _loaded_ensemble(MODEL, load_ensemble)  # torch, skops; the shipped model
    return build_corpus(tmp_path_factory.mktemp("corpus"))


def _argv(cmd: str, inp: Inputs, out: Path) -> list[str]:
    root = str(inp.root)
    if cmd == "info":
        return ["info", root]
    if cmd == "estimate":
        a = ["estimate", root, "--out", str(out / "sub.csv"), "--no-progress", "--audio-model", str(inp.model)]
        if inp.masks is not None:
            a += ["--masks", "given", "--mask-dir", str(inp.masks)]
        return a
    if cmd == "fuse":
        a = ["fuse", root, "--out", str(out / "fused")]
        if inp.masks is not None:
            a += ["--masks", "given", "--masks-dir", str(inp.masks)]
        return a
    if cmd == "score":
        return ["score", str(inp.submission), "--annotation", str(inp.annotation), "--out", str(out / "scores.json")]
    if cmd == "audio_predict":
        return ["audio", "predict", root, "--model", str(inp.model), "--out", str(out / "pred.csv"), "--no-progress"]
    if cmd == "export":
        return ["export", root, "--id", inp.extra.get("id", "0"), "--format", "obj", "--out", str(out / "export"),
                "--results", str(inp.results)]
    if cmd == "synth":
        return ["synth", str(out / "synth"), "--n", "1", "--calib", str(inp.calib), "--scale", "0.25",
                "--n-frames", "1", "--workers", "1"]
    raise AssertionError(cmd)


def view_data(root: Path, results: Path | None) -> int:
    """What ``fillmass view`` loads before and while it serves (no server): the listing, then
    per recording its results, truth, every stream's first frame with its mask, and the cloud."""
    import sys

    from fusion.ccm import RecordingError
    from fusion.viewer import readable_recordings
    from fusion.viewer_data import display_image, fused_cloud, read_results, read_truth, recording_masks

    try:
        listing = readable_recordings(root)
    except RecordingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"recordings: {len(listing.recordings)}")
    for rec in listing.recordings:
        res = read_results(results, rec.id)
        for p in res.problems:
            print(f"problem: {p}")
        truth = read_truth(root, rec.id)
        for n in (truth.notes if truth else ()):
            print(f"note: {n}")
        for v in rec.views:
            for s in rec.streams(v):
                try:
                    display_image(rec.frame(v, s, 0), s)
                except RecordingError as e:
                    print(f"note: {v} {s}: {e.reason} ({e.path})")
            recording_masks(rec.id, v, "rgb", 0, root=root, results=results)
        cloud = fused_cloud(rec, 0)
        for n in cloud.notes:
            print(f"note: {n}")
    return 0


@contextmanager
def failing_writes(folder: Path, code: int):
    """Every write under ``folder`` fails with ``code`` (EACCES: a read-only folder even for root;
    ENOSPC: a full disk), at open or mkdir as the kernel would report it."""
    folder = str(folder)
    real_open, real_io_open, real_os_open, real_mkdir = builtins.open, io.open, os.open, os.mkdir

    def under(p) -> bool:
        try:
            return os.path.abspath(os.fsdecode(p)).startswith(folder)
        except TypeError:
            return False

    def fail(p):
        raise OSError(code, os.strerror(code), os.fsdecode(p))

    def open_(file, mode="r", *a, **k):
        if under(file) and any(c in mode for c in "wax+"):
            fail(file)
        return real_open(file, mode, *a, **k)

    def os_open(path, flags, *a, **k):
        if under(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            fail(path)
        return real_os_open(path, flags, *a, **k)

    def mkdir(path, *a, **k):
        if under(path) and code == errno.EACCES:
            fail(path)
        return real_mkdir(path, *a, **k)

    builtins.open, io.open, os.open, os.mkdir = open_, open_, os_open, mkdir
    try:
        yield
    finally:
        builtins.open, io.open, os.open, os.mkdir = real_open, real_io_open, real_os_open, real_mkdir


def _check_outputs(out: Path) -> list[str]:
    """What is half-written under ``out``."""
    bad = []
    import cv2

    for p in out.rglob("*"):
        if not p.is_file():
            continue
        if p.name.endswith(".tmp") or p.name.startswith("."):
            bad.append(f"temporary file left: {p}")
        elif p.suffix == ".csv":
            with open(p, newline="") as f:
                rows = list(csv.reader(f))
            if not rows or any(len(r) != len(rows[0]) for r in rows):
                bad.append(f"ragged or empty CSV: {p}")
        elif p.suffix == ".json":
            try:
                json.loads(p.read_text())
            except ValueError as e:
                bad.append(f"unreadable JSON {p}: {e}")
        elif p.suffix == ".png" and cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None:
            bad.append(f"unreadable PNG {p}")
    return bad


@pytest.mark.parametrize("case,cmd", RUNS, ids=[f"{c.id}:{cmd}" for c, cmd in RUNS])
def test_case(case, cmd, corpus, tmp_path, capsys, monkeypatch):
    from fusion.cli import DEBUG_ENV, main

    monkeypatch.setenv(DEBUG_ENV, "1")  # an unexpected exception escapes main: a traceback, a failure here

    inp = corpus[case.id]
    out = tmp_path / "out"
    out.mkdir()
    exp = case.expect[cmd]
    fault = {"EACCES": errno.EACCES, "ENOSPC": errno.ENOSPC}.get(inp.fault or "")
    if fault == errno.EACCES:
        out.chmod(0o555)
    rss0 = _reset_peak()
    try:
        with failing_writes(out, fault) if fault else _nothing():
            try:
                code = view_data(inp.root, inp.results) if cmd == "view" else main(_argv(cmd, inp, out))
            except SystemExit as e:  # tyro's usage errors
                code = e.code
    finally:
        out.chmod(0o755)
    text = "\n".join(capsys.readouterr())
    assert code in exp.codes, f"exit code {code}, expected {exp.codes}; output:\n{text[-3000:]}"
    for pattern in exp.patterns:
        assert re.search(pattern, text, re.I | re.S), f"no match for {pattern!r} in:\n{text[-3000:]}"
    assert "Traceback" not in text
    assert not _check_outputs(out), _check_outputs(out)
    assert not (inp.dir / "ran").exists(), "a pickle ran code"
    # nothing exhausted the memory (see MEMORY_CASES)
    grew = _peak_kb() - rss0
    peaks = os.environ.get("FILLMASS_CORPUS_PEAKS")
    if peaks:
        with open(peaks, "a") as f:
            f.write(f"{case.id}:{cmd} {grew}\n")
    limit = MEMORY_CASE_LIMIT_KB if any(w in case.id for w in MEMORY_CASES) else PEAK_LIMIT_KB
    assert grew < limit, f"peak RSS grew by {grew / 1024:.0f} MB while the case ran (limit {limit / 1024:.0f} MB)"


@contextmanager
def _nothing():
    yield


PEAK_LIMIT_KB = 1024 * 1024
"""Most the resident memory may grow while one case runs: the visual hull of ``fuse`` takes
~200 MB, and the first run of a command loads its libraries (torch, Open3D) and models."""

MEMORY_CASES = ("bomb", "huge", "10-minutes")
MEMORY_CASE_LIMIT_KB = 300 * 1024
"""The cases made to exhaust memory (PNG bombs of 10^10 pixels, 20-60 GB decoded; a 0.16 MB PNG
of 162 MB decoded, 486 MB as float32 depth; 10 minutes of 8-channel audio, 850 MB as float32) must
stay under this
(what the same command takes on a good recording: up to ~210 MB for ``fuse``)."""


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


def _reset_peak() -> int:
    """Reset the kernel's peak-RSS mark of this process (``/proc/self/clear_refs``); the RSS now, KB."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return _status_kb("VmRSS")


def _peak_kb() -> int:
    return _status_kb("VmHWM")


def test_corpus_size():
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES)
    readers = {cmd for c in CASES for cmd in c.commands}
    assert readers == {"info", "estimate", "fuse", "score", "audio_predict", "export", "view", "synth"}


def test_an_unexpected_error_is_one_line_naming_the_command(tmp_path, capsys, monkeypatch):
    """The last resort of ``fusion.cli.main``: no traceback unless FILLMASS_DEBUG is set."""
    import fusion.cli as cli

    def boom(*a, **k):
        raise RuntimeError("something nobody foresaw")

    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    monkeypatch.setattr(cli, "list_recordings", boom)
    assert cli.main(["info", str(tmp_path)]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"error: fillmass info {tmp_path}: unexpected RuntimeError: something nobody foresaw" in err
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(RuntimeError):
        cli.main(["info", str(tmp_path)])


def test_an_unexpected_audio_error_names_the_subcommand(tmp_path, capsys, monkeypatch):
    import fusion.audio_commands as ac
    import fusion.cli as cli

    def boom(*a, **k):
        raise KeyError("weights")

    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    monkeypatch.setattr(ac, "open_audio_source", boom)
    model = Path(__file__).resolve().parents[1] / "assets" / "audio_model"
    assert cli.main(["audio", "predict", str(tmp_path), "--model", str(model), "--out", str(tmp_path / "p.csv")]) == 3
    assert f"error: fillmass audio predict {tmp_path}: unexpected KeyError: 'weights'" in capsys.readouterr().err
