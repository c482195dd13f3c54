"""Convert a format-1 audio model folder (joblib and torch pickles) to format 2 (skops, safetensors).

    python bench/convert_audio_model_v1.py OLD_FOLDER NEW_FOLDER [--check AUDIO ...]

Format 1 stored the scikit-learn members as joblib pickles, and a pickle runs whatever code it
names when it is loaded. So this script UNPICKLES THE OLD FILES: run it only on a folder you made
yourself (or otherwise trust). fillmass itself refuses format-1 folders. The weights are copied
as they are, nothing is retrained: ``--check`` (audio files) compares every member's and the
ensemble's probabilities before and after and prints the largest difference.

This is how the shipped ``assets/audio_model`` was converted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from audio.classifiers import VectorClassifier, _vector_config_from_dict  # noqa: E402
from audio.ensemble import ENSEMBLE_FILE, Ensemble, load_ensemble  # noqa: E402
from audio.features import MelConfig  # noqa: E402
from audio.labels import label_maps  # noqa: E402
from audio.nets import CNNConfig, EmbeddingGRU, GRUConfig, MelCNN  # noqa: E402


def _old_vector(path: Path) -> VectorClassifier:
    import joblib  # the trusted old file only: see the module docs
    import sklearn

    p = joblib.load(path)
    assert p.get("format") == "fillmass-audio-model" and p.get("format_version") == 1 and p["kind"] == "vector", path
    assert p["labels"] == label_maps(), path
    if p["sklearn_version"] != sklearn.__version__:
        raise SystemExit(f"{path}: written by scikit-learn {p['sklearn_version']}, this is {sklearn.__version__}")
    m = VectorClassifier(_vector_config_from_dict(p["config"]), name=p["name"])
    m.models_, m.chosen_ = p["models"], p["chosen"]
    return m


def _old_net(path: Path):
    import torch

    p = torch.load(path, map_location="cpu", weights_only=True)
    assert p.get("format") == "fillmass-audio-model" and p.get("format_version") == 1, path
    assert p["labels"] == label_maps(), path
    cfg = dict(p["config"])
    if p["kind"] == "gru":
        cfg["seeds"] = tuple(cfg["seeds"])
        m = EmbeddingGRU(GRUConfig(**cfg), name=p["name"])
    else:
        cfg["seeds"], cfg["channels"] = tuple(cfg["seeds"]), tuple(cfg["channels"])
        cfg["mel"] = MelConfig(**cfg["mel"])
        m = MelCNN(CNNConfig(**cfg), name=p["name"])
    heads = m._head_groups()
    m.nets_ = []
    for states in p["state"]:
        nets = []
        for hsizes, state in zip(heads, states, strict=True):
            net = m._build(hsizes)
            net.load_state_dict(state)
            net.eval()
            nets.append(net)
        m.nets_.append(nets)
    m.norm_ = None if p["norm"] is None else (p["norm"][0].numpy(), p["norm"][1].numpy())
    return m


def convert(old: Path, new: Path) -> Ensemble:
    meta = json.loads((old / ENSEMBLE_FILE).read_text())
    assert meta.get("format_version") == 1 and meta.get("kind") == "ensemble", old
    members = []
    for e in meta["members"]:
        f = old / e["file"]
        members.append(_old_vector(f) if f.suffix == ".joblib" else _old_net(f))
    ens = Ensemble(members, consistency=meta["consistency"], training=meta.get("training"))
    ens.save(new)
    return ens


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--check", type=Path, nargs="*", default=[], help="audio files to compare predictions on")
    a = ap.parse_args()
    before = convert(a.old, a.new)
    after = load_ensemble(a.new)
    print(f"wrote {a.new}: " + ", ".join(sorted(p.name for p in a.new.iterdir())))
    if a.check:
        from audio.io import read_audio

        clips = [read_audio(f) for f in a.check]
        worst = 0.0
        for m0, m1 in zip(before.members + [before], after.members + [after]):
            p0, p1 = m0.predict(clips), m1.predict(clips)
            d = max(np.abs(p0.type_proba - p1.type_proba).max(), np.abs(p0.level_proba - p1.level_proba).max())
            worst = max(worst, float(d))
            print(f"{m1.name}: largest probability difference on {len(clips)} clip(s) {d:.3g}")
        if worst > 1e-6:
            print("MISMATCH: the converted model predicts differently", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
