"""``fillmass audio train|eval|predict`` on tiny embedding folders, CCM roots and the real clips."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import tyro

from audio.classifiers import JOINT_CLASSES
from audio.io import Audio, write_audio
from fusion.audio_commands import (
    PREDICTION_COLUMNS,
    AudioCommands,
    AudioEval,
    AudioPredict,
    AudioTrain,
    SourceError,
    open_audio_source,
)

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "assets" / "audio_model"


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def check_rows(rows: list[dict]) -> None:
    for r in rows:
        tp = [float(r[c]) for c in ("None", "Pasta", "Rice", "Water")]
        lp = [float(r[c]) for c in ("Empty", "Half-full", "Full")]
        assert sum(tp) == pytest.approx(1, abs=1e-3) and sum(lp) == pytest.approx(1, abs=1e-3)
        t, lv = int(r["Filling type"]), int(r["Filling level"])
        assert (t, lv) in JOINT_CLASSES  # type none <=> level empty
        assert t == int(np.argmax(tp))


@pytest.fixture(scope="module")
def npy_root(tmp_path_factory) -> Path:
    """Containers 1..9 (labelled, separable toy sequences) + 10 (unlabelled) + one empty file."""
    root = tmp_path_factory.mktemp("vggish")
    rng = np.random.default_rng(0)
    for c in range(1, 10):
        (root / str(c)).mkdir()
        for k in range(14):
            t, lv = JOINT_CLASSES[(k + c) % 7]
            T = 1 + k % 5
            e = rng.normal(0.3, 0.1, (T, 128)).astype(np.float32)
            e[:, t] += 1.0
            e[:, 10 + lv] += 1.0
            np.save(root / str(c) / f"s{k % 3}_fi{t}_fu{lv}_b{k % 2}_l{(k // 2) % 2}_audio_vggish.npy", e)
    (root / "10").mkdir()
    for k in range(3):
        e = rng.normal(0.3, 0.1, (4, 128)).astype(np.float32)
        e[:, 2] += 1.0
        e[:, 11] += 1.0
        np.save(root / "10" / f"{k:04d}_audio_vggish.npy", e)
    np.save(root / "10" / "0003_audio_vggish.npy", np.zeros((0, 128), np.float32))
    return root


def test_train_eval_predict_on_embeddings(npy_root, tmp_path, capsys):
    model = tmp_path / "model"
    rc = AudioTrain(npy_root, out=model, models=("et", "gru"), epochs=3, grid=(20,), threads=1, progress=False).run()
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert (model / "ensemble.json").is_file() and (model / "gru.safetensors").is_file()
    assert (model / "et-embedding.skops").is_file()
    assert "0003_audio_vggish.npy: empty embedding" in out.err  # reported, skipped

    preds = tmp_path / "p.csv"
    assert AudioPredict(npy_root, model=model, out=preds, progress=False).run() == 0
    rows = read_csv(preds)
    assert list(rows[0]) == ["file", *PREDICTION_COLUMNS]
    assert len(rows) == 9 * 14 + 3
    expected = sorted(p.relative_to(npy_root).as_posix() for p in npy_root.rglob("*.npy"))
    assert sorted(r["file"] for r in rows) == [e for e in expected if not e.endswith("0003_audio_vggish.npy")]
    assert rows[0]["file"].startswith("1/s0_")  # natural order: container 1 first, 10 last
    assert [r["file"] for r in rows[-3:]] == [f"10/{k:04d}_audio_vggish.npy" for k in range(3)]
    check_rows(rows)
    # the unlabelled clips were made as (pasta, full)
    assert all((r["Filling type"], r["Filling level"]) == ("2", "1") for r in rows[-3:])

    ev = tmp_path / "eval"
    assert AudioEval(npy_root, out=ev, models=("et",), grid=(10, 30), threads=1, progress=False).run() == 0
    table = capsys.readouterr().out
    assert "| et-embedding |" in table and "| et-embedding + consistency |" in table
    assert (ev / "confusion_type.png").is_file() and (ev / "confusion_level.png").is_file()
    # the table's last row is the weighted F1 of oof.csv on each fold
    from sklearn.metrics import f1_score

    oof = read_csv(ev / "oof.csv")
    assert len(oof) == 9 * 14
    last = (ev / "cv.md").read_text().strip().splitlines()[-1].split("|")[2:-1]
    for k, fold in enumerate([(3, 6, 9), (2, 5, 8), (1, 4, 7)]):
        rows_k = [r for r in oof if int(r["file"].split("/")[0]) in fold]
        truth = [int(Path(r["file"]).name.split("_fi")[1][0]) for r in rows_k]
        f1 = f1_score(truth, [int(r["Filling type"]) for r in rows_k], average="weighted")
        assert float(last[k]) == pytest.approx(f1, abs=5e-4)
    assert float(last[3].strip("* ")) > 0.8  # toy data the trees separate


def test_cli_parsing(npy_root, tmp_path):
    cmd = tyro.cli(AudioTrain, args=[str(npy_root), "--out", str(tmp_path / "m"), "--models", "logreg", "et",
                                     "--epochs", "1", "--consistency", "none"])
    assert cmd.root == npy_root and cmd.models == ("logreg", "et") and cmd.consistency == "none"
    cmd = tyro.cli(AudioPredict, args=[str(npy_root), "--model", "m", "--out", "x.csv"])
    assert cmd.model == Path("m") and cmd.out == Path("x.csv")
    with pytest.raises(SystemExit):
        tyro.cli(AudioEval, args=[str(npy_root), "--consistency", "maybe"])
    # the group the lead wires as `fillmass audio ...`
    group = tyro.cli(AudioCommands, args=["predict", str(npy_root), "--model", "m"])
    assert isinstance(group.cmd, AudioPredict) and group.cmd.model == Path("m")


def test_bad_inputs_are_clear_errors(tmp_path, npy_root, capsys):
    assert AudioTrain(tmp_path / "nowhere", out=tmp_path / "m", progress=False).run() == 2
    assert "nowhere: not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert AudioPredict(tmp_path / "empty", model=SHIPPED, progress=False).run() == 2
    assert "holds no .npy embeddings or audio files" in capsys.readouterr().err
    assert AudioPredict(npy_root, model=tmp_path / "no_model", progress=False).run() == 2
    assert "model folder not found" in capsys.readouterr().err
    assert AudioTrain(npy_root, models=("cnn",), progress=False).run() == 2
    assert "CNN reads audio" in capsys.readouterr().err
    with pytest.raises(SourceError, match="synthetic:SEED"):
        open_audio_source("synthetic:x")
    # the shipped model reads audio, not embeddings
    assert AudioPredict(npy_root, model=SHIPPED, out=tmp_path / "p.csv", progress=False).run() == 2
    assert "reads audio but" in capsys.readouterr().err


def tone_clip(f0: float, seconds: float, rng) -> Audio:
    t = np.arange(int(seconds * 44100)) / 44100
    x = 0.2 * np.sin(2 * np.pi * f0 * t) + 0.01 * rng.standard_normal(len(t))
    return Audio(np.repeat(x[:, None], 2, axis=1).astype(np.float32), 44100)


def test_ccm_root_train_and_predict(tmp_path, capsys):
    from fusion.ccm import write_annotations

    root = tmp_path / "ccm" / "train"
    rng = np.random.default_rng(1)
    rows = []
    for i in range(8):
        t, lv = JOINT_CLASSES[i % 2 * 3]  # (none, empty) or (rice, half)
        write_audio(root / "audio" / f"{i:06d}.wav", tone_clip(300.0 if t == 0 else 2500.0, 1.0, rng))
        rows.append({"id": i, "container id": 1 + i % 4, "filling type": t, "filling level": lv})
    write_audio(root / "audio" / "000008.wav", Audio(np.zeros((44100, 2), np.float32), 44100))  # silent
    rows.append({"id": 8, "container id": 1, "filling type": 0, "filling level": 0})
    write_audio(root / "audio" / "000009.wav", tone_clip(440.0, 0.1, rng))  # too short
    rows.append({"id": 9, "container id": 2, "filling type": 0, "filling level": 0})
    write_annotations(root / "annotation.csv", rows)
    model = tmp_path / "model"
    assert AudioTrain(root, out=model, models=("rf",), grid=(10,), threads=1, progress=False).run() == 0
    err = capsys.readouterr().err
    assert "000008" in err and "silent" in err  # reported, skipped
    assert "000009" in err and "shorter than 0.2 s" in err
    out = tmp_path / "pred.csv"
    assert AudioPredict(root, model=model, out=out, progress=False).run() == 0
    got = read_csv(out)
    assert list(got[0]) == ["Configuration ID", *PREDICTION_COLUMNS]
    assert [r["Configuration ID"] for r in got] == [f"{i:06d}" for i in range(8)]
    assert [(int(r["Filling type"]), int(r["Filling level"])) for r in got] == [
        JOINT_CLASSES[i % 2 * 3] for i in range(8)]
    check_rows(got)


def test_synthetic_source_labels_match_the_synthesiser():
    from audio.synthesis import synthesize_ccm_like_set

    src = open_audio_source("synthetic:5:2")
    assert src.input == "audio" and len(src.items) == 18 and src.id_column == "file"
    clips = synthesize_ccm_like_set(seed=5, recordings_per_container=2, container_ids=[4])
    items = [i for i in src.items if i.container_id == 4]
    assert [(i.filling_type, i.filling_level) for i in items] == [(c.filling_type, c.filling_level) for c in clips]
    np.testing.assert_array_equal(items[1].load().samples, clips[1].audio.samples)


def test_shipped_model_predicts_the_real_clips(shared_data, tmp_path):
    assert (SHIPPED / "ensemble.json").is_file(), "the shipped model is missing (assets/audio_model)"
    out = tmp_path / "real.csv"
    assert AudioPredict(shared_data / "ccm_audio", model=SHIPPED, out=out, progress=False).run() == 0
    rows = read_csv(out)
    assert sorted(r["file"] for r in rows) == sorted(p.name for p in (shared_data / "ccm_audio").glob("*.wav"))
    check_rows(rows)
