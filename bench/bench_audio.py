"""Filling type and level benchmarks: real VGGish embeddings, synthetic audio, the real clips, timing.

    python bench/bench_audio.py real        # 684 real CCM recordings (VGGish), the seed's 3 folds
    python bench/bench_audio.py synthetic   # synthetic audio of fresh seeds, the same folds
    python bench/bench_audio.py clips       # the shipped model on the three real CCM clips
    python bench/bench_audio.py timing      # prediction time per clip
    python bench/bench_audio.py all

Every number printed names its data. Weighted F1 (the official score), 3-fold cross-validation
by container: validation containers {3,6,9}, {2,5,8}, {1,4,7}; every model is refitted on each
fold's six training containers with fixed seeds; the forests' trees and logreg's C are chosen by
an inner cross-validation by container inside those six (nested), nets have fixed settings.
Confusion matrices go to bench/out/audio/.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from audio.classifiers import LEVEL_NAMES, TYPE_NAMES, VectorClassifier, VectorModelConfig  # noqa: E402
from audio.ensemble import DEFAULT_MEMBERS, build_members, combine_predictions, load_ensemble  # noqa: E402
from audio.nets import EmbeddingGRU, GRUConfig  # noqa: E402
from audio.protocol import (  # noqa: E402
    CCM_FOLDS,
    cross_validate,
    format_cv_table,
    save_confusion_matrix,
    score_predictions,
)

SHARED = REPO.parent / "shared" / "data"
OUT = REPO / "bench" / "out" / "audio"
SHIPPED = REPO / "assets" / "audio_model"


def _cv_members(makers: dict, features_of, ft, fl, cid, *, scenario=None, progress=True):
    results = {}
    for name, make in makers.items():
        t = time.perf_counter()
        feats = make().featurize(features_of) if features_of is not None else None
        t_feat = time.perf_counter() - t
        results[name] = cross_validate(make, feats, ft, fl, cid, name=name, featurize_seconds=t_feat,
                                       progress=progress, scenario=scenario)
        r = results[name]
        print(f"  {name}: type {r.type_mean:.3f}, level {r.level_mean:.3f} ({r.seconds:.1f} s)", file=sys.stderr)
    return results


def _ensemble_rows(results: dict, groups: dict, ft, fl, cid):
    rows = []
    for label, names in groups.items():
        for consistency in ("none", "project"):
            p = combine_predictions([results[n].prediction for n in names], consistency=consistency)
            rows.append(score_predictions(f"{label} [{consistency}]", p, ft, fl, cid,
                                          seconds=sum(results[n].seconds for n in names)))
    return rows


def _confusions(result, ft, fl, folder: Path, tag: str) -> None:
    save_confusion_matrix(ft, result.prediction.filling_type, TYPE_NAMES, folder / f"{tag}_type.png",
                          title=f"{tag}: filling type, CV")
    save_confusion_matrix(fl, result.prediction.filling_level, LEVEL_NAMES, folder / f"{tag}_level.png",
                          title=f"{tag}: filling level, CV")


def _consistency_rate(pred) -> float:
    return float(np.mean((pred.filling_type == 0) == (pred.filling_level == 0)))


def bench_real(args) -> None:
    from audio.embeddings import read_embedding_folder

    folder = read_embedding_folder(SHARED / "ccm_vggish")
    clips = folder.labelled()
    X = [c.embedding for c in clips]
    ft = np.array([c.filling_type for c in clips])
    fl = np.array([c.filling_level for c in clips])
    cid = np.array([c.container_id for c in clips])
    scenario = np.array([c.scenario for c in clips])
    print(f"real: {len(clips)} labelled VGGish recordings of CCM containers 1..9 "
          f"({len(folder.clips) - len(clips)} unlabelled test ones not used)")
    default_names = DEFAULT_MEMBERS["embedding"]
    probe = build_members(default_names, input="embedding", seed=args.seed, threads=args.threads)
    makers = {m.name: (lambda k=k: build_members(default_names, input="embedding", seed=args.seed,
                                                 threads=args.threads)[k])
              for k, m in enumerate(probe)}
    if not args.quick:
        makers |= {
            "gru-joint": lambda: EmbeddingGRU(GRUConfig(targets="joint", seeds=(args.seed,), threads=args.threads),
                                              name="gru-joint"),
            "et-joint": lambda: VectorClassifier(VectorModelConfig(estimator="extra_trees", input="embedding",
                                                                   targets="joint", seed=args.seed, n_jobs=args.threads),
                                                 name="et-joint"),
            "rf-joint": lambda: VectorClassifier(VectorModelConfig(estimator="random_forest", input="embedding",
                                                                   targets="joint", seed=args.seed, n_jobs=args.threads),
                                                 name="rf-joint"),
            "logreg-joint": lambda: VectorClassifier(VectorModelConfig(estimator="logistic", input="embedding",
                                                                       targets="joint", seed=args.seed),
                                                     name="logreg-joint"),
        }
    results = _cv_members(makers, X, ft, fl, cid, scenario=scenario)
    default = [m.name for m in probe]
    groups = {f"ensemble {'+'.join(default)} (default)": default}
    if not args.quick:
        joint = ["gru-joint", "et-joint", "rf-joint", "logreg-joint"]
        groups |= {"ensemble of the joint models": joint, "ensemble of all": default + joint}
    rows = list(results.values()) + _ensemble_rows(results, groups, ft, fl, cid)
    print(f"\nweighted F1, real VGGish embeddings, {len(clips)} recordings, 3-fold CV by container "
          f"(validation {', '.join(str(set(f)) for f in CCM_FOLDS)}), seed {args.seed}")
    print(format_cv_table(rows))
    default_row = rows[len(results) + 1]  # default ensemble, projected
    print(f"\nconsistency (type none <=> level empty) of the default ensemble's decisions: "
          f"{_consistency_rate(rows[len(results)].prediction):.3f} unprojected, "
          f"{_consistency_rate(default_row.prediction):.3f} projected")
    t_default = sum(results[n].seconds for n in default)
    print(f"time of the whole CV of the default members (features + 3 folds of fits): {t_default:.1f} s "
          f"({args.threads} threads)")
    for n in default:
        if results[n].chosen and results[n].chosen[0]:
            print(f"  {n} chose per fold: {list(results[n].chosen)}")
    print("seed's VGGish-GRU (paper): type 0.913, level 0.755; classical+RF ~0.933 / ~0.699")
    _confusions(default_row, ft, fl, OUT / "real", "ensemble")
    print(f"confusion matrices: {OUT / 'real'}")


def _synthetic_set(seed: int, per_container: int):
    from audio.synthesis import synthesize_ccm_like_set

    t = time.perf_counter()
    clips = []
    for c in range(1, 10):
        clips += synthesize_ccm_like_set(seed=seed, recordings_per_container=per_container, container_ids=[c])
    print(f"  synthesised {len(clips)} clips (seed {seed}) in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    return clips


def bench_synthetic(args) -> None:
    for seed in args.synthetic_seeds:
        names = DEFAULT_MEMBERS["audio"]
        makers = {m.name: (lambda k=k: build_members(names, input="audio", seed=0, threads=args.threads)[k])
                  for k, m in enumerate(build_members(names, input="audio", seed=0))}
        # features of each clip for each member, one container's audio in memory at a time
        from audio.synthesis import synthesize_ccm_like_set

        feats = {n: [] for n in makers}
        probe = {n: m() for n, m in makers.items()}
        ft, fl, cid, scenario = [], [], [], []
        t0 = time.perf_counter()
        for c in range(1, 10):
            for clip in synthesize_ccm_like_set(seed=seed, recordings_per_container=args.per_container,
                                                container_ids=[c]):
                for n, m in probe.items():
                    feats[n].append(m.featurize([clip.audio])[0])
                ft.append(clip.filling_type)
                fl.append(clip.filling_level)
                cid.append(clip.container_id)
                scenario.append(clip.scenario)
        ft, fl, cid, scenario = np.array(ft), np.array(fl), np.array(cid), np.array(scenario)
        t_make = time.perf_counter() - t0
        print(f"\nsynthetic: seed {seed}, {len(ft)} clips ({args.per_container} per CCM container 1..9), "
              f"synthesis + features {t_make:.0f} s")
        results = {}
        for n, make in makers.items():
            f = np.asarray(feats[n]) if isinstance(feats[n][0], np.ndarray) and feats[n][0].ndim == 1 else feats[n]
            results[n] = cross_validate(make, f, ft, fl, cid, name=n, progress=True, scenario=scenario)
            print(f"  {n}: type {results[n].type_mean:.3f}, level {results[n].level_mean:.3f}", file=sys.stderr)
        groups = {f"ensemble {'+'.join(makers)} (default)": list(makers)}
        if len(makers) > 2:
            groups[f"ensemble {'+'.join(list(makers)[:2])}"] = list(makers)[:2]
        rows = list(results.values()) + _ensemble_rows(results, groups, ft, fl, cid)
        print(f"weighted F1, synthetic audio seed {seed}, 3-fold CV by container")
        print(format_cv_table(rows))
        _confusions(rows[len(results) + 1], ft, fl, OUT / f"synthetic_{seed}", "ensemble")


def bench_clips(args) -> None:
    from audio.embeddings import parse_ccm_name
    from audio.io import read_audio

    ens = load_ensemble(args.model)
    files = sorted((SHARED / "ccm_audio").glob("*.wav"))
    print(f"\nthe shipped model ({args.model}, trained on synthetic audio: {ens.training}) on the "
          f"{len(files)} real CCM clips in shared/data/ccm_audio")
    header = "| clip | s | ch | truth (type, level) | " + " | ".join(TYPE_NAMES) + " | " + " | ".join(LEVEL_NAMES) + " | predicted |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    hits_t = hits_l = 0
    for f in files:
        audio = read_audio(f)
        pred = ens.predict([audio], sources=[f.name])
        lab = parse_ccm_name(f.stem)
        truth = (TYPE_NAMES[lab["filling type"]], LEVEL_NAMES[lab["filling level"]])
        got = (TYPE_NAMES[pred.filling_type[0]], LEVEL_NAMES[pred.filling_level[0]])
        hits_t += got[0] == truth[0]
        hits_l += got[1] == truth[1]
        print(f"| {f.name} | {audio.duration:.2f} | {audio.channels} | {truth[0]}, {truth[1]} | "
              + " | ".join(f"{p:.2f}" for p in pred.type_proba[0]) + " | "
              + " | ".join(f"{p:.2f}" for p in pred.level_proba[0]) + f" | {got[0]}, {got[1]} |")
        for name, p in ens.predict_members([audio], sources=[f.name]).items():
            print(f"|   {name} | | | | " + " | ".join(f"{v:.2f}" for v in p.type_proba[0]) + " | "
                  + " | ".join(f"{v:.2f}" for v in p.level_proba[0]) + " | |")
    print(f"correct: type {hits_t}/{len(files)}, level {hits_l}/{len(files)} (3 clips: anecdotal, "
          "a measure of the synthetic-to-real gap, not an accuracy)")


def bench_timing(args) -> None:
    from audio.embeddings import read_embedding_folder
    from audio.io import read_audio

    ens = load_ensemble(args.model)
    audio = read_audio(SHARED / "ccm_audio" / "id9_s2_fi1_fu2_b0_l1_audio.wav")
    ens.predict([audio])  # warm up (imports, lazy init)
    n = 10
    t = time.perf_counter()
    for _ in range(n):
        ens.predict([audio])
    dt = (time.perf_counter() - t) / n
    print(f"\nprediction time, shipped audio model ({'+'.join(m.name for m in ens.members)}), one real "
          f"{audio.duration:.2f} s 8-channel clip, features included: {1000 * dt:.1f} ms per clip")
    from audio.io import Audio

    # Real CCM recordings last 6.7 s (median) and 14.4 s (90th percentile), from the frame
    # counts of their VGGish embeddings (0.96 s a frame): the clip repeated to those lengths.
    for reps, label in ((2, "about the median real CCM length"), (4, "about the 90th percentile"), (6, "longer")):
        long = Audio(np.tile(audio.samples, (reps, 1)), audio.rate)
        ens.predict([long])
        t = time.perf_counter()
        for _ in range(5):
            ens.predict([long])
        print(f"  the same clip {reps} times, {long.duration:.1f} s ({label}): "
              f"{1000 * (time.perf_counter() - t) / 5:.1f} ms")
    # the embedding ensemble: train once on containers 1..9, time predictions of the test set
    folder = read_embedding_folder(SHARED / "ccm_vggish")
    lab = folder.labelled()
    test = [c for c in folder.clips if not c.labelled]
    X = [c.embedding for c in lab]
    ft = np.array([c.filling_type for c in lab])
    fl = np.array([c.filling_level for c in lab])
    cid = np.array([c.container_id for c in lab])
    scenario = np.array([c.scenario for c in lab])
    from audio.ensemble import Ensemble

    t = time.perf_counter()
    members = [m.fit(X, ft, fl, cid, scenario=scenario)
               for m in build_members(DEFAULT_MEMBERS["embedding"], input="embedding", seed=args.seed,
                                      threads=args.threads)]
    t_fit = time.perf_counter() - t
    emb = Ensemble(members)
    emb.predict([test[0].embedding])
    t = time.perf_counter()
    for c in test[:50]:
        emb.predict([c.embedding])
    dt = (time.perf_counter() - t) / 50
    print(f"embedding ensemble ({'+'.join(m.name for m in members)}): fit on the 684 real recordings "
          f"{t_fit:.1f} s; prediction one clip at a time over 50 real test clips: {1000 * dt:.1f} ms per clip")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["real", "synthetic", "clips", "timing", "all"])
    p.add_argument("--seed", type=int, default=0, help="seed of the models")
    p.add_argument("--synthetic-seeds", type=int, nargs="+", default=[101, 102],
                   help="fresh synthesis seeds (the shipped model is trained on seed 0)")
    p.add_argument("--per-container", type=int, default=76, help="synthetic clips per container (76: CCM-sized)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--model", type=Path, default=SHIPPED)
    p.add_argument("--quick", action="store_true", help="real: default members only")
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    todo = ["real", "synthetic", "clips", "timing"] if args.what == "all" else [args.what]
    for w in todo:
        {"real": bench_real, "synthetic": bench_synthetic, "clips": bench_clips, "timing": bench_timing}[w](args)


if __name__ == "__main__":
    main()
