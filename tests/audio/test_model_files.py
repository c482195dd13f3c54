"""Model files cannot run code: malicious, old-format and foreign files are refused, unopened."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from audio.ensemble import load_ensemble, load_model
from audio.modelfile import FORMAT_VERSION, SKOPS_TYPES, ModelFileError

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "assets" / "audio_model"


class _Touch:
    """Pickles to ``os.system("touch TARGET")``."""

    def __init__(self, target: Path):
        self.target = str(target)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.target}",))


def _malicious_joblib(path: Path, target: Path) -> Path:
    import joblib

    joblib.dump({"format": "fillmass-audio-model", "format_version": 1, "models": _Touch(target)}, path)
    return path


def _malicious_torch(path: Path, target: Path) -> Path:
    import torch

    torch.save({"format": "fillmass-audio-model", "state": _Touch(target)}, path)
    return path


def test_the_payloads_are_live(tmp_path):
    """Control: the files below do create the target when loaded the old way."""
    import joblib
    import torch

    target = tmp_path / "ran"
    joblib.load(_malicious_joblib(tmp_path / "m.joblib", target))
    assert target.exists()
    target.unlink()
    torch.load(_malicious_torch(tmp_path / "m.pt", target), weights_only=False)
    assert target.exists()


@pytest.mark.parametrize("suffix", [".joblib", ".pt", ".skops", ".safetensors", ".pkl"])
def test_malicious_member_files_are_refused_and_run_nothing(tmp_path, suffix):
    """A pickle payload under any member name: refused by name or by content, never run."""
    target = tmp_path / "ran"
    make = _malicious_torch if suffix in (".pt", ".safetensors") else _malicious_joblib
    path = make(tmp_path / f"member{suffix}", target)
    with pytest.raises(ModelFileError) as err:
        load_model(path)
    assert not target.exists()
    assert err.value.path == path and str(path) in str(err.value)
    assert "pickles can run code when loaded, so it is not loaded" in str(err.value)
    assert "fillmass audio train" in str(err.value)  # says how to re-create it


@pytest.mark.parametrize("member, make", [("rf-audio", _malicious_joblib), ("cnn", _malicious_torch)])
def test_a_model_folder_with_a_malicious_member_is_refused(tmp_path, member, make):
    folder = tmp_path / "model"
    shutil.copytree(SHIPPED, folder)
    target = tmp_path / "ran"
    meta = json.loads((folder / "ensemble.json").read_text())
    for e in meta["members"]:
        if e["name"] == member:
            # the same name the new format uses, and the old format's suffix
            new_name = e["file"]
            make(folder / new_name, target)
    with pytest.raises(ModelFileError, match=f"{new_name}: .*pickles can run code"):
        load_ensemble(folder)
    assert not target.exists()
    old_suffix = ".joblib" if member == "rf-audio" else ".pt"
    for e in meta["members"]:
        if e["name"] == member:
            e["file"] = member + old_suffix
    (folder / "ensemble.json").write_text(json.dumps(meta))
    make(folder / (member + old_suffix), target)
    with pytest.raises(ModelFileError, match="pickles can run code") as err:
        load_ensemble(folder)
    assert not target.exists() and (member + old_suffix) in str(err.value)


def test_a_format_1_folder_is_refused_with_how_to_recreate(tmp_path):
    folder = tmp_path / "old"
    shutil.copytree(SHIPPED, folder)
    meta = json.loads((folder / "ensemble.json").read_text())
    meta["format_version"] = 1
    (folder / "ensemble.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="ensemble.json: format version 1, expected 2 .*joblib and torch pickles"
                       ".*not loaded.*fillmass audio train"):
        load_ensemble(folder)


def test_a_skops_file_with_foreign_types_is_refused_before_building_them(tmp_path):
    import skops.io
    from sklearn.svm import SVC

    x = np.random.default_rng(0).normal(size=(20, 3))
    path = tmp_path / "svc.skops"
    skops.io.dump({"format": "fillmass-audio-model", "models": {"type": SVC().fit(x, np.arange(20) % 2)}}, path)
    assert "sklearn.svm._classes.SVC" not in skops.io.get_untrusted_types(file=path)  # skops would trust it
    with pytest.raises(ModelFileError, match=r"svc.skops: refused: .*sklearn.svm._classes.SVC.* not loaded"):
        load_model(path)
    # a function reference (skops can store some): refused as a loader fillmass files never use
    fn = tmp_path / "fn.skops"
    skops.io.dump({"f": np.sum}, fn)
    with pytest.raises(ModelFileError, match="fn.skops: refused: .*loader"):
        load_model(fn)


def test_shipped_model_is_format_2_and_every_type_it_names_is_listed():
    import zipfile

    from audio.modelfile import _skops_names

    meta = json.loads((SHIPPED / "ensemble.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 2
    files = sorted(p.name for p in SHIPPED.iterdir() if p.suffix != ".md")
    assert files == sorted(["ensemble.json"] + [e["file"] for e in meta["members"]])
    assert not [p for p in SHIPPED.iterdir() if p.suffix in (".joblib", ".pt", ".pkl", ".pickle")]
    types: set[str] = set()
    _skops_names(json.loads(zipfile.ZipFile(SHIPPED / "rf-audio.skops").read("schema.json")), types, set())
    assert types <= set(SKOPS_TYPES)
    ens = load_ensemble(SHIPPED)
    assert [m.name for m in ens.members] == ["rf-audio", "cnn"]


def test_calibration_and_model_loaders_hold_no_unsafe_calls():
    """Package code never unpickles: no pickle.load, joblib.load, unrestricted torch.load or
    np.load(allow_pickle=True) in calib, recon, audio or fusion."""
    import re

    bad = re.compile(r"pickle\.loads?\(|pickle\._Unpickler|joblib\.load\(|allow_pickle\s*=\s*True|"
                     r"torch\.load\((?![^)]*weights_only\s*=\s*True)")
    hits = []
    for layer in ("calib", "recon", "audio", "fusion"):
        for f in sorted((REPO / layer).rglob("*.py")):
            for i, line in enumerate(f.read_text().splitlines(), 1):
                if bad.search(line):
                    hits.append(f"{f.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_pickle_module_is_not_needed_to_read_a_model(tmp_path, monkeypatch):
    """Loading the shipped model never calls an unpickler."""
    calls = []

    class Spy(pickle.Unpickler):
        def __init__(self, *a, **k):
            calls.append(a)
            super().__init__(*a, **k)

    monkeypatch.setattr(pickle, "Unpickler", Spy)
    monkeypatch.setattr(pickle, "load", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: calls.append(a))
    load_ensemble(SHIPPED)
    assert calls == []


def test_audio_modules_import_no_circle():
    """audio/ imports form no cycle (classifiers and nets used to import each other), lazy
    imports inside functions included."""
    import ast

    graph: dict[str, set[str]] = {}
    for f in sorted((REPO / "audio").glob("*.py")):
        deps = graph.setdefault(f.stem, set())
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1 and node.module:
                    deps.add(node.module.split(".")[0])
                elif node.level == 1:
                    deps.update(a.name for a in node.names)
                elif node.module and node.module.startswith("audio."):
                    deps.add(node.module.split(".")[1])
    graph = {k: {d for d in v if d in graph and d != "__init__"} for k, v in graph.items()}

    def reaches(a, b, seen=()):
        return any(d == b or (d not in seen and reaches(d, b, seen + (d,))) for d in graph[a])

    cycles = sorted(m for m in graph if m != "__init__" and reaches(m, m))
    assert not cycles, {m: sorted(graph[m]) for m in cycles}
    assert "nets" not in graph["classifiers"] and "classifiers" in graph["nets"]
