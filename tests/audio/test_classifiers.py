"""Label maps, consistency, the sklearn and torch classifiers, files, ensembles and the CV protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest

from audio.classifiers import (
    JOINT_CLASSES,
    EmbeddingError,
    FillingPrediction,
    ModelFileError,
    PackedForest,
    VectorClassifier,
    VectorModelConfig,
    check_embedding,
    consistent_probabilities,
    joint_labels,
    joint_to_type_level,
    pool_embedding,
)
from audio.embeddings import parse_ccm_name, read_embedding, read_embedding_folder
from audio.ensemble import Ensemble, combine_predictions, load_ensemble, load_model
from audio.features import MelConfig
from audio.io import Audio
from audio.nets import CNNConfig, EmbeddingGRU, GRUConfig, MelCNN, count_parameters
from audio.protocol import CCM_FOLDS, cross_validate, fold_masks, save_confusion_matrix, score_predictions

# ---------------------------------------------------------------------------------------------
# toy data: 9 containers, the CCM combinations, a feature that encodes the label plus noise


def toy_labels(per_container: int = 14):
    ft, fl, cid = [], [], []
    for c in range(1, 10):
        for i in range(per_container):
            t, lv = JOINT_CLASSES[(i + c) % 7]
            ft.append(t)
            fl.append(lv)
            cid.append(c)
    return np.array(ft), np.array(fl), np.array(cid)


def toy_vectors(ft, fl, *, noise=0.15, seed=0, dim=6):
    rng = np.random.default_rng(seed)
    x = rng.normal(0, noise, (len(ft), dim))
    x[:, 0] += ft
    x[:, 1] += 2 * fl
    return x


def toy_sequences(ft, fl, *, seed=0):
    """(T, 128) sequences whose first dims carry the labels; T from 1 to 6."""
    rng = np.random.default_rng(seed)
    seqs = []
    for i, (t, lv) in enumerate(zip(ft, fl)):
        T = 1 + i % 6
        s = rng.normal(0, 0.2, (T, 128)).astype(np.float32)
        s[:, t] += 1.5
        s[:, 4 + lv] += 1.5
        seqs.append(s)
    return seqs


# ---------------------------------------------------------------------------------------------
# labels


def test_joint_labels_round_trip():
    ft = np.array([t for t, _ in JOINT_CLASSES])
    fl = np.array([lv for _, lv in JOINT_CLASSES])
    j = joint_labels(ft, fl)
    np.testing.assert_array_equal(j, np.arange(7))
    pred = joint_to_type_level(np.eye(7))
    np.testing.assert_array_equal(pred.filling_type, ft)
    np.testing.assert_array_equal(pred.filling_level, fl)
    with pytest.raises(ValueError, match="not a CCM combination"):
        joint_labels([0], [1])
    with pytest.raises(ValueError, match="not a CCM combination"):
        joint_labels([3], [0])


def test_consistent_probabilities_closed_form():
    pred = FillingPrediction(np.array([[0.6, 0.4, 0.0, 0.0]]), np.array([[0.3, 0.7, 0.0]]))
    out = consistent_probabilities(pred)
    # joint: (none, empty) 0.6 * 0.3 = 0.18, (pasta, half) 0.4 * 0.7 = 0.28, the rest 0
    np.testing.assert_allclose(out.type_proba, [[0.18 / 0.46, 0.28 / 0.46, 0, 0]])
    np.testing.assert_allclose(out.level_proba, [[0.18 / 0.46, 0.28 / 0.46, 0]])
    assert out.filling_type.tolist() == [1] and out.filling_level.tolist() == [1]
    # independent argmaxes said (none, half): inconsistent; projected decisions always agree
    rng = np.random.default_rng(0)
    pt = rng.dirichlet(np.ones(4), 2000)
    pl = rng.dirichlet(np.ones(3), 2000)
    out = consistent_probabilities(FillingPrediction(pt, pl))
    np.testing.assert_allclose(out.type_proba.sum(1), 1)
    np.testing.assert_allclose(out.level_proba.sum(1), 1)
    np.testing.assert_array_equal(out.filling_type == 0, out.filling_level == 0)
    np.testing.assert_array_equal(out.filling_type, out.type_proba.argmax(1))  # type first
    np.testing.assert_allclose(out.type_proba[:, 0], out.level_proba[:, 0])
    # certain, incompatible experts: still a distribution
    odd = consistent_probabilities(FillingPrediction(np.array([[1.0, 0, 0, 0]]), np.array([[0, 0, 1.0]])))
    np.testing.assert_allclose(odd.type_proba.sum(), 1)


def test_parse_ccm_name():
    assert parse_ccm_name("s2_fi1_fu2_b0_l1_audio_vggish.npy") == {
        "scenario": 2, "filling type": 1, "filling level": 2, "background": 0, "illumination": 1}
    assert parse_ccm_name("id9_s2_fi1_fu2_b0_l1_audio.wav")["filling type"] == 1
    assert parse_ccm_name("0004_audio_vggish.npy") is None
    with pytest.raises(ValueError, match="not a CCM combination"):
        parse_ccm_name("s0_fi0_fu2_b0_l0")


# ---------------------------------------------------------------------------------------------
# embeddings


def test_check_and_pool_embedding():
    with pytest.raises(EmbeddingError, match="a.npy: empty embedding"):
        check_embedding(np.zeros((0, 128)), source="a.npy")
    with pytest.raises(EmbeddingError, match="expected 128 values"):
        check_embedding(np.zeros((3, 64)))
    assert check_embedding(np.ones(128)).shape == (1, 128)
    # a ramp x_t = a + b t over normalised time t in [-1, 1]: slope b, mean a, max a + b
    T = 5
    t = np.linspace(-1, 1, T)
    a, b = np.linspace(0, 1, 128), np.linspace(-2, 2, 128)
    seq = a[None, :] + b[None, :] * t[:, None]
    p = pool_embedding(seq)
    assert p.shape == (4 * 128 + 1,)
    np.testing.assert_allclose(p[:128], a, atol=1e-12)
    np.testing.assert_allclose(p[128:256], np.abs(b) * np.std(t), atol=1e-12)
    np.testing.assert_allclose(p[256:384], a + np.abs(b), atol=1e-12)
    np.testing.assert_allclose(p[384:512], b, atol=1e-12)
    assert p[-1] == pytest.approx(np.log(T))
    one = pool_embedding(seq[:1])
    np.testing.assert_array_equal(one[384:512], 0.0)
    assert one[-1] == 0.0


def test_real_vggish_folder(shared_data, tmp_path):
    folder = read_embedding_folder(shared_data / "ccm_vggish" / "9")
    assert len(folder.clips) == 60 and not folder.errors
    c = folder.clips[0]
    assert c.container_id == 9 and c.labelled and c.embedding.shape[1] == 128
    assert c.relative == c.path.name
    test = read_embedding_folder(shared_data / "ccm_vggish" / "10")
    assert len(test.clips) == 84 and not any(x.labelled for x in test.clips)
    # bad files are reported and skipped, naming the file
    (tmp_path / "3").mkdir()
    np.save(tmp_path / "3" / "s0_fi1_fu1_b0_l0_audio_vggish.npy", np.zeros((0, 128), np.float32))
    np.save(tmp_path / "3" / "s0_fi1_fu2_b0_l0_audio_vggish.npy", np.ones((2, 128), np.float32))
    (tmp_path / "3" / "broken_audio_vggish.npy").write_bytes(b"not numpy")
    got = read_embedding_folder(tmp_path)
    assert [x.relative for x in got.clips] == ["3/s0_fi1_fu2_b0_l0_audio_vggish.npy"]
    assert got.clips[0].container_id == 3
    msgs = sorted(str(e) for e in got.errors)
    assert len(msgs) == 2 and "broken_audio_vggish.npy: not a readable" in msgs[0]
    assert "s0_fi1_fu1_b0_l0_audio_vggish.npy: empty embedding" in msgs[1]
    with pytest.raises(EmbeddingError, match="empty embedding"):
        read_embedding(tmp_path / "3" / "s0_fi1_fu1_b0_l0_audio_vggish.npy")


# ---------------------------------------------------------------------------------------------
# sklearn models


@pytest.mark.parametrize("estimator,targets", [("random_forest", "separate"), ("extra_trees", "joint"),
                                               ("logistic", "separate")])
def test_vector_classifier_learns_and_round_trips(estimator, targets, tmp_path):
    ft, fl, cid = toy_labels()
    x = toy_vectors(ft, fl)
    grid = (5, 20) if estimator != "logistic" else (0.01, 1.0)
    cfg = VectorModelConfig(estimator=estimator, targets=targets, input="embedding", grid=grid, n_jobs=1)
    train = cid <= 6
    m = VectorClassifier(cfg).fit_features(x[train], ft[train], fl[train], cid[train])
    pred = m.predict_features(x[~train])
    assert pred.type_proba.shape == (int((~train).sum()), 4) and pred.level_proba.shape[1] == 3
    np.testing.assert_allclose(pred.type_proba.sum(1), 1)
    assert (pred.filling_type == ft[~train]).mean() > 0.9
    assert (pred.filling_level == fl[~train]).mean() > 0.9
    assert set(m.chosen_) == ({"joint"} if targets == "joint" else {"type", "level"})
    assert all(v in grid for v in m.chosen_.values())
    path = m.save(tmp_path / "m.skops")
    again = load_model(path)
    np.testing.assert_array_equal(again.predict_features(x[~train]).type_proba, pred.type_proba)
    assert again.config == cfg


@pytest.mark.parametrize("kind", ["random_forest", "extra_trees"])
def test_packed_forest_equals_scikit_learn(kind):
    from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier

    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 8))
    y = (x[:, 0] + x[:, 1] * x[:, 2] > 0).astype(int) + (x[:, 3] > 1)
    cls = RandomForestClassifier if kind == "random_forest" else ExtraTreesClassifier
    forest = cls(n_estimators=30, random_state=0).fit(x, y)
    xt = rng.normal(size=(40, 8)).astype(np.float64)
    np.testing.assert_array_equal(PackedForest(forest).predict_proba(xt), forest.predict_proba(xt))


def test_model_files_fail_clearly(tmp_path):
    import skops.io

    bad = tmp_path / "bad.skops"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError, match="bad.skops: not a readable skops file"):
        load_model(bad)
    other = tmp_path / "other.skops"
    skops.io.dump({"some": "dict"}, other)
    with pytest.raises(ModelFileError, match="not a fillmass audio model"):
        load_model(other)
    ft, fl, cid = toy_labels(7)
    m = VectorClassifier(VectorModelConfig(grid=(3,), n_jobs=1, input="embedding")).fit_features(
        toy_vectors(ft, fl), ft, fl)
    p = m.save(tmp_path / "m.skops")
    assert VectorClassifier.load(p).name == m.name
    from audio.modelfile import SKOPS_TYPES

    payload = skops.io.load(p, trusted=list(SKOPS_TYPES))
    payload["sklearn_version"] = "0.1"
    skops.io.dump(payload, p)
    with pytest.raises(ModelFileError, match="scikit-learn 0.1"):
        load_model(p)
    payload["format_version"] = 1
    skops.io.dump(payload, p)
    with pytest.raises(ModelFileError, match="m.skops: model format version 1, expected 2: re-create"):
        load_model(p)
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.skops")
    (tmp_path / "x.safetensors").write_bytes(b"PK\x03\x04 not safetensors")
    with pytest.raises(ModelFileError, match="x.safetensors: not a readable safetensors file"):
        load_model(tmp_path / "x.safetensors")
    with pytest.raises(ModelFileError, match="unknown model file type"):
        load_model(bad.rename(tmp_path / "bad.txt"))


def test_forest_tuning_is_nested_and_seeded():
    ft, fl, cid = toy_labels()
    x = toy_vectors(ft, fl, noise=1.0)
    cfg = VectorModelConfig(estimator="random_forest", input="embedding", grid=(2, 8, 32), n_jobs=1)
    a = cross_validate(lambda: VectorClassifier(cfg), x, ft, fl, cid)
    b = cross_validate(lambda: VectorClassifier(cfg), x, ft, fl, cid)
    np.testing.assert_array_equal(a.prediction.type_proba, b.prediction.type_proba)  # seeds fixed
    assert a.type_f1 == b.type_f1 and len(a.chosen) == 3
    assert all(set(c) == {"type", "level"} for c in a.chosen)


# ---------------------------------------------------------------------------------------------
# protocol


def test_fold_masks_and_scores(tmp_path):
    ft, fl, cid = toy_labels(7)
    masks = fold_masks(cid)
    assert [sorted(set(cid[m])) for m in masks] == [list(f) for f in CCM_FOLDS]
    assert np.sum(masks, axis=0).max() == 1
    with pytest.raises(ValueError, match="no clip of these containers"):
        fold_masks(cid[cid != 2], folds=((2,), (1,)))
    # perfect probabilities on folds 1-2, all-"none"/"empty" on fold 3
    tp, lp = np.eye(4)[ft], np.eye(3)[fl]
    tp[masks[2]], lp[masks[2]] = np.eye(4)[0], np.eye(3)[0]
    r = score_predictions("x", FillingPrediction(tp, lp), ft, fl, cid)
    assert r.type_f1[:2] == (1.0, 1.0) and r.level_f1[:2] == (1.0, 1.0)
    from sklearn.metrics import f1_score

    expected = f1_score(ft[masks[2]], np.zeros(masks[2].sum(), int), average="weighted")
    assert r.type_f1[2] == pytest.approx(expected)
    assert r.type_mean == pytest.approx((2 + expected) / 3)
    png = save_confusion_matrix(ft, r.prediction.filling_type, ["none", "pasta", "rice", "water"],
                                tmp_path / "cm" / "type.png", title="toy")
    from PIL import Image

    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 100


# ---------------------------------------------------------------------------------------------
# nets


def test_gru_handles_t1_refuses_empty_and_round_trips(tmp_path):
    ft, fl, cid = toy_labels(8)
    seqs = toy_sequences(ft, fl)
    assert min(len(s) for s in seqs) == 1
    cfg = GRUConfig(hidden=32, layers=1, epochs=12, lr=2e-2, batch=16, threads=1)
    m = EmbeddingGRU(cfg).fit(seqs, ft, fl)
    pred = m.predict(seqs)
    assert (pred.filling_type == ft).mean() > 0.9 and (pred.filling_level == fl).mean() > 0.9
    path = m.save(tmp_path / "gru.safetensors")
    again = load_model(path)
    np.testing.assert_allclose(again.predict(seqs).level_proba, pred.level_proba, rtol=1e-6, atol=1e-7)
    with pytest.raises(EmbeddingError, match="clip_0.npy: empty embedding"):
        m.predict([np.zeros((0, 128), np.float32)], sources=["clip_0.npy"])
    # joint and separate heads train too, and give proper distributions
    for targets in ("joint", "separate"):
        p = EmbeddingGRU(GRUConfig(hidden=8, layers=1, epochs=1, targets=targets, threads=1)).fit(seqs, ft, fl).predict(seqs[:5])
        np.testing.assert_allclose(p.type_proba.sum(1), 1, rtol=1e-5)
        np.testing.assert_allclose(p.level_proba.sum(1), 1, rtol=1e-5)


def test_gru_file_with_wrong_weights_fails(tmp_path):
    from audio.modelfile import read_safetensors, write_safetensors

    ft, fl, _ = toy_labels(2)
    m = EmbeddingGRU(GRUConfig(hidden=8, layers=1, epochs=1, threads=1)).fit(toy_sequences(ft, fl), ft, fl)
    path = m.save(tmp_path / "g.safetensors")
    header, arrays = read_safetensors(path)
    header["config"]["hidden"] = 16
    write_safetensors(path, header, arrays)
    with pytest.raises(ModelFileError, match="g.safetensors: inconsistent model file"):
        load_model(path)
    header["config"]["hidden"] = 8
    write_safetensors(path, header, {**arrays, "net.1.0.gru.weight": np.zeros(3, np.float32)})
    with pytest.raises(ModelFileError, match="tensors no net reads"):
        load_model(path)
    header["kind"] = "vector"
    write_safetensors(path, header, arrays)
    with pytest.raises(ModelFileError, match="holds a 'vector' model, not a net"):
        load_model(path)


def test_cnn_default_size_and_round_trip(tmp_path):
    import torch

    from audio.nets import _heads_for, _torch_modules

    _, _, _, CNNNet = _torch_modules()
    c = CNNConfig()
    net = CNNNet(c.mel.n_mels, c.channels, c.dropout, _heads_for(c.targets)[0], c.rnn, c.freq_pools)
    assert count_parameters(net) <= 500_000
    rng = np.random.default_rng(0)
    clips = [Audio(rng.standard_normal((int(16000 * d), 2)).astype(np.float32) * 0.1, 16000)
             for d in (0.5, 1.0, 0.7, 0.9)]
    cfg = CNNConfig(mel=MelConfig(n_mels=32), channels=(4, 8), rnn=8, epochs=1, batch=2, threads=1)
    m = MelCNN(cfg).fit(clips, [0, 1, 2, 3], [0, 1, 2, 1])
    pred = m.predict(clips)
    np.testing.assert_allclose(pred.type_proba.sum(1), 1, rtol=1e-5)
    again = load_model(m.save(tmp_path / "cnn.safetensors"))
    np.testing.assert_allclose(again.predict(clips).type_proba, pred.type_proba, rtol=1e-5, atol=1e-6)
    assert isinstance(again, MelCNN) and again.config == cfg
    assert torch.get_num_threads() >= 1


# ---------------------------------------------------------------------------------------------
# ensembles

def test_cnn_frequency_shift_moves_bands_and_keeps_padding():
    import torch

    x = torch.zeros((3, 5, 8))
    x[:, :4, 3] = 1.0  # one lit band; the last frame is padding (zeros)
    cnn = MelCNN(CNNConfig(freq_shift=2))
    rng = np.random.default_rng(1)
    y = cnn._augment(x, rng)
    shifts = np.random.default_rng(1).integers(-2, 3, size=3)
    assert y.shape == x.shape
    for i, s in enumerate(shifts):
        lit = np.flatnonzero(y[i, 0].numpy())
        assert list(lit) == [3 + s]  # the band moved by the clip's shift, nothing else lit
        assert not y[i, 4].any()  # padding stays silent
    assert MelCNN(CNNConfig(freq_shift=0))._augment(x, rng) is x



def test_ensemble_average_and_files(tmp_path):
    a = FillingPrediction(np.array([[1.0, 0, 0, 0]]), np.array([[1.0, 0, 0]]))
    b = FillingPrediction(np.array([[0, 0, 1.0, 0]]), np.array([[0, 0, 1.0]]))
    raw = combine_predictions([a, b], consistency="none")
    np.testing.assert_allclose(raw.type_proba, [[0.5, 0, 0.5, 0]])
    proj = combine_predictions([a, b])
    # joint: (none, empty) .25, (rice, full) .25, normalised
    np.testing.assert_allclose(proj.type_proba, [[0.5, 0, 0.5, 0]])
    np.testing.assert_allclose(proj.level_proba, [[0.5, 0, 0.5]])

    ft, fl, cid = toy_labels(7)
    seqs = toy_sequences(ft, fl)
    m1 = VectorClassifier(VectorModelConfig(estimator="logistic", input="embedding", grid=(1.0,)))
    m1.fit(seqs, ft, fl)
    m2 = EmbeddingGRU(GRUConfig(hidden=8, layers=1, epochs=2, threads=1)).fit(seqs, ft, fl)
    ens = Ensemble([m1, m2])
    pred = ens.predict(seqs)
    expected = combine_predictions([m1.predict(seqs), m2.predict(seqs)])
    np.testing.assert_allclose(pred.type_proba, expected.type_proba)
    folder = ens.save(tmp_path / "model")
    meta = json.loads((folder / "ensemble.json").read_text())
    assert [e["file"] for e in meta["members"]] == ["logistic-embedding.skops", "gru-multitask.safetensors"]
    again = load_ensemble(folder)
    np.testing.assert_allclose(again.predict(seqs).type_proba, pred.type_proba, rtol=1e-6)
    (folder / "gru-multitask.safetensors").write_bytes(b"corrupt")
    with pytest.raises(ModelFileError, match="gru-multitask.safetensors"):
        load_ensemble(folder)
    (folder / "ensemble.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="ensemble.json: not valid JSON"):
        load_ensemble(folder)
    with pytest.raises(ModelFileError, match="not found"):
        load_ensemble(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="different inputs"):
        Ensemble([m1, MelCNN()])
