"""``fillmass audio train|eval|predict``: filling type and level from audio or VGGish embeddings.

ROOT may be

- a CCM root (2021 split folder or 2020 root, read by :mod:`fusion.ccm`; labels and container
  ids from its annotation), predictions keyed by ``Configuration ID``;
- a folder of VGGish ``.npy`` files named as in CCM (``s{s}_fi{t}_fu{l}_b{b}_l{l}...npy``; any
  sub-folders, an integer-named one giving the container id, as ``ccm_vggish/<container>/``),
  predictions keyed by ``file`` (the path relative to ROOT);
- a folder of audio files (``.wav``, ``.flac``) named the same way (container id from an
  integer-named folder or an ``id<N>_`` prefix), keyed by ``file``;
- ``synthetic:SEED[:N]``: N (default 24) synthetic clips per CCM container 1..9 made by
  :func:`audio.synthesis.synthesize_ccm_like_set` with that seed, keyed by ``file``
  (``synthetic/<container>/<index>``).

Bad recordings (unreadable, silent or too-short audio, empty embeddings) are reported and
skipped; an unusable ROOT is an error (exit code 2).
"""

from __future__ import annotations

import csv
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Callable, Literal, Union

import numpy as np
import tyro

__all__ = [
    "AudioTrain",
    "AudioEval",
    "AudioPredict",
    "AudioCommands",
    "main",
    "AudioSource",
    "SourceError",
    "open_audio_source",
    "PREDICTION_COLUMNS",
    "write_predictions",
]

PREDICTION_COLUMNS: tuple[str, ...] = ("None", "Pasta", "Rice", "Water", "Filling type",
                                       "Empty", "Half-full", "Full", "Filling level")
"""CORSMAL submission columns of the audio tasks, after the id column."""

_AUDIO_EXTS = (".wav", ".flac", ".ogg")
_SYNTHETIC = "synthetic:"


class SourceError(ValueError):
    """ROOT is not a CCM root, a folder of embeddings or audio files, or a synthetic spec."""


@dataclass
class _Item:
    id: str
    load: Callable[[], object]
    filling_type: int | None = None
    filling_level: int | None = None
    container_id: int | None = None
    scenario: int | None = None


@dataclass
class AudioSource:
    """What a ROOT holds: items to load one at a time, their labels, and the bad ones."""

    root: str
    kind: Literal["ccm", "embeddings", "audio files", "synthetic"]
    input: Literal["audio", "embedding"]
    id_column: str
    items: list[_Item]
    errors: list[str] = field(default_factory=list)

    def describe(self) -> str:
        n_lab = sum(i.filling_type is not None for i in self.items)
        return (f"{self.root}: {self.kind}, {len(self.items)} recording(s), {n_lab} labelled"
                + (f", {len(self.errors)} bad (skipped)" if self.errors else ""))


def _container_from_path(rel: Path, root_name: str) -> int | None:
    m = re.match(r"id(\d+)_", rel.name)
    if m:
        return int(m[1])
    for part in reversed((root_name,) + rel.parent.parts):
        if part.isdigit():
            return int(part)
    return None


def _synthetic_source(spec: str) -> AudioSource:
    parts = spec[len(_SYNTHETIC):].split(":")
    try:
        seed = int(parts[0])
        per = int(parts[1]) if len(parts) > 1 and parts[1] else 24
        if len(parts) > 2 or per < 1:
            raise ValueError
    except ValueError:
        raise SourceError(f"{spec}: expected synthetic:SEED or synthetic:SEED:N (N >= 1 clips per container)") from None
    from audio.synthesis import ccm_container_acoustics, ccm_filling_combinations

    cache: dict[int, list] = {}

    def loader(cid: int, i: int):
        def load():
            if cid not in cache:
                from audio.synthesis import synthesize_ccm_like_set

                cache.clear()  # one container in memory at a time
                cache[cid] = synthesize_ccm_like_set(seed=seed, recordings_per_container=per, container_ids=[cid])
            return cache[cid][i].audio
        return load

    items = []
    for cid in range(1, 10):
        combos = ccm_filling_combinations(ccm_container_acoustics(cid).kind)
        for i in range(per):
            t, lv = combos[(i + cid) % len(combos)]  # as synthesize_ccm_like_set assigns them
            items.append(_Item(f"synthetic/{cid}/{i}", loader(cid, i), t, lv, cid, (i // len(combos)) % 3))
    return AudioSource(spec, "synthetic", "audio", "file", items)


def open_audio_source(root: str | Path) -> AudioSource:
    """Find out what ROOT is (see the module docs) and list its items without loading them.

    Raises
    ------
    SourceError
        If ROOT is missing or none of the accepted kinds.
    """
    spec = str(root)
    if spec.startswith(_SYNTHETIC):
        return _synthetic_source(spec)
    root = Path(root)
    if not root.exists():
        raise SourceError(f"{root}: not found")
    if not root.is_dir():
        raise SourceError(f"{root}: not a folder")
    from .ccm import RecordingError, list_recordings

    try:
        listing = list_recordings(root)
    except RecordingError:
        listing = None
    if listing is not None:
        items = []
        for rec in listing.recordings:
            a = rec.annotation or {}
            ft, fl, cid, sc = (a.get(k) for k in ("filling type", "filling level", "container id", "scenario"))
            ok = ft is not None and fl is not None and ft >= 0 and fl >= 0
            items.append(_Item(rec.id, rec.audio, int(ft) if ok else None, int(fl) if ok else None,
                               int(cid) if cid is not None and cid >= 0 else None,
                               int(sc) if sc is not None and sc >= 0 else None))
        errors = [str(e) for e in listing.errors]
        return AudioSource(str(root), "ccm", "audio", "Configuration ID", items, errors)
    if any(root.rglob("*.npy")):
        from audio.embeddings import read_embedding_folder

        folder = read_embedding_folder(root)
        items = [_Item(c.relative, (lambda e=c.embedding: e), c.filling_type, c.filling_level, c.container_id,
                       c.scenario) for c in folder.clips]
        return AudioSource(str(root), "embeddings", "embedding", "file", items, [str(e) for e in folder.errors])
    files = sorted((p for p in root.rglob("*") if p.suffix.lower() in _AUDIO_EXTS and p.is_file()),
                   key=lambda p: [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", str(p))])
    if files:
        from audio.embeddings import parse_ccm_name
        from audio.io import read_audio

        items, errors = [], []
        for p in files:
            rel = p.relative_to(root)
            try:
                labels = parse_ccm_name(p.stem)
            except ValueError as e:
                errors.append(str(e))
                continue
            items.append(_Item(rel.as_posix(), (lambda p=p: read_audio(p)),
                               None if labels is None else labels["filling type"],
                               None if labels is None else labels["filling level"],
                               _container_from_path(rel, root.resolve().name),
                               None if labels is None else labels["scenario"]))
        return AudioSource(str(root), "audio files", "audio", "file", items, errors)
    raise SourceError(f"{root}: not a CCM root (view1..4/, audio/ or <container>/audio/), "
                      "and holds no .npy embeddings or audio files")


def _load_errors():
    from audio.classifiers import EmbeddingError
    from audio.features import FeatureError
    from audio.io import AudioFileError

    from .ccm import RecordingError

    return (RecordingError, AudioFileError, FeatureError, EmbeddingError)


def featurize_source(source: AudioSource, members, *, progress: bool = True, labelled_only: bool = False):
    """Load each item once and featurise it for every member; bad items are reported, skipped.

    Returns
    -------
    features : list
        Per member, the features of the kept items (``member.featurize`` output).
    kept : list[_Item]
    errors : list[str]
    seconds : float
    """
    from tqdm import tqdm

    bad = _load_errors()
    per_member: list[list] = [[] for _ in members]
    kept, errors = [], list(source.errors)
    items = [i for i in source.items if i.filling_type is not None] if labelled_only else source.items
    t0 = time.perf_counter()
    for item in tqdm(items, desc="reading + features", unit="clip", file=sys.stderr,
                     disable=not progress or len(items) < 5):
        try:
            x = item.load()
            feats = [m.featurize([x], sources=[item.id]) for m in members]
        except bad as e:
            errors.append(str(e))
            continue
        for acc, f in zip(per_member, feats):
            acc.append(f)
        kept.append(item)
    # vector features come as (1, d) arrays: stack them; sequences stay lists
    out = [np.concatenate(acc) if acc and isinstance(acc[0], np.ndarray) else [f[0] for f in acc]
           for acc in per_member]
    return out, kept, errors, time.perf_counter() - t0


def _report(errors: list[str], *, limit: int = 20) -> None:
    for e in errors[:limit]:
        print(f"skipped: {e}", file=sys.stderr)
    if len(errors) > limit:
        print(f"skipped: ... and {len(errors) - limit} more", file=sys.stderr)


def _members(cmd, input: str):
    from audio.ensemble import DEFAULT_MEMBERS, build_members

    return build_members(cmd.models or DEFAULT_MEMBERS[input], input=input, seed=cmd.seed, epochs=cmd.epochs,
                         grid=cmd.grid, threads=cmd.threads)


def _open_labelled(cmd):
    """Open ``cmd.root``, build ``cmd``'s members and featurise the labelled recordings (reporting
    those skipped): ``(source, members, feats, kept, errors, seconds)``, or None once the error
    is printed."""
    try:
        source = open_audio_source(cmd.root)
        members = _members(cmd, source.input)
    except (SourceError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return None
    print(source.describe())
    feats, kept, errors, secs = featurize_source(source, members, progress=cmd.progress, labelled_only=True)
    _report(errors)
    return source, members, feats, kept, errors, secs


def _labels(kept):
    ft = np.array([i.filling_type for i in kept], int)
    fl = np.array([i.filling_level for i in kept], int)
    cid = np.array([-1 if i.container_id is None else i.container_id for i in kept], int)
    sc = np.array([-1 if i.scenario is None else i.scenario for i in kept], int)
    return ft, fl, cid, sc


def write_predictions(path: str | Path, ids: list[str], pred, *, id_column: str) -> Path:
    """Write the CORSMAL audio columns (probabilities to 4 decimals, codes as integers), whole or
    not at all (:func:`fusion.atomic.write_atomic`)."""
    from .atomic import write_atomic

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([id_column, *PREDICTION_COLUMNS])
            for rid, tp, t, lp, lv in zip(ids, pred.type_proba, pred.filling_type, pred.level_proba,
                                          pred.filling_level):
                w.writerow([rid, *(f"{v:.4f}" for v in tp), int(t), *(f"{v:.4f}" for v in lp), int(lv)])

    return write_atomic(path, write)


@dataclass(frozen=True)
class _ModelOptions:
    """What `fillmass audio train` and `eval` share: the data and the models."""

    root: tyro.conf.Positional[Path]
    """CCM root (labelled), folder of VGGish .npy files or audio files named as in CCM, or synthetic:SEED[:N]."""
    models: tuple[str, ...] = ()
    """Members (rf, et, logreg, gru, cnn; a repeat is another seed); default: rf cnn for audio, gru gru rf et logreg for embeddings."""
    seed: int = 0
    """Seed of every model (results repeat for a seed)."""
    epochs: int | None = None
    """Override the nets' training epochs (quick runs)."""
    grid: tuple[float, ...] = ()
    """Override the grid the forests (trees) and logreg (C) tune on; one value: no tuning."""
    consistency: Literal["project", "none"] = "project"
    """Make type none <=> level empty by projecting the averaged probabilities, or not."""
    threads: int = 2
    """CPU threads of torch and the forests."""
    progress: bool = True
    """Show progress bars."""


@dataclass(frozen=True)
class AudioTrain(_ModelOptions):
    """Train the filling type and level models on ROOT and save them to a model folder."""

    out: Path = Path("audio_model")
    """Model folder to write (ensemble.json and one file per model)."""

    def run(self) -> int:
        from audio.ensemble import Ensemble

        opened = _open_labelled(self)
        if opened is None:
            return 2
        source, members, feats, kept, errors, secs = opened
        if len(kept) < 2:
            print(f"error: {self.root}: {len(kept)} usable labelled recording(s); need labels to train",
                  file=sys.stderr)
            return 2
        ft, fl, cid, sc = _labels(kept)
        t0 = time.perf_counter()
        for m, f in zip(members, feats):
            t = time.perf_counter()
            m.fit_features(f, ft, fl, cid if (cid >= 0).all() else None, scenario=sc)
            print(f"trained {m.name} in {time.perf_counter() - t:.1f} s"
                  + (f" (chose {m.chosen_})" if getattr(m, "chosen_", None) else ""))
        training = {"root": str(self.root), "recordings": len(kept), "seed": self.seed, "epochs": self.epochs,
                    "models": [m.name for m in members], "skipped": len(errors)}
        Ensemble(members, consistency=self.consistency, training=training).save(self.out)
        print(f"wrote {self.out} ({len(members)} model(s), features {secs:.1f} s, training "
              f"{time.perf_counter() - t0:.1f} s)")
        return 0


@dataclass(frozen=True)
class AudioEval(_ModelOptions):
    """3-fold cross-validation by container (the seed's folds) of each model and the ensemble."""

    out: Path | None = None
    """Folder for the table (cv.md), out-of-fold predictions (oof.csv) and confusion-matrix PNGs."""

    def run(self) -> int:
        from audio.classifiers import LEVEL_NAMES, TYPE_NAMES
        from audio.ensemble import combine_predictions
        from audio.protocol import CCM_FOLDS, cross_validate, format_cv_table, save_confusion_matrix, score_predictions

        opened = _open_labelled(self)
        if opened is None:
            return 2
        source, members, feats, kept, errors, secs = opened
        ft, fl, cid, sc = _labels(kept)
        missing = [c for fold in CCM_FOLDS for c in fold if c not in set(cid.tolist())]
        if missing:
            print(f"error: {self.root}: no labelled recording of container(s) {missing}; the folds need 1..9",
                  file=sys.stderr)
            return 2
        results = []
        for k, (m, f) in enumerate(zip(members, feats)):
            def make(i=k):  # a fresh member, same name, config and seed, for every fold
                return _members(self, source.input)[i]

            results.append(cross_validate(make, f, ft, fl, cid, name=m.name, progress=self.progress,
                                          featurize_seconds=secs / len(members), scenario=sc))
        if len(results) > 1 or self.consistency == "project":
            ens = combine_predictions([r.prediction for r in results], consistency=self.consistency)
            label = "ensemble" if len(results) > 1 else f"{results[0].name} + consistency"
            results.append(score_predictions(label, ens, ft, fl, cid, seconds=sum(r.seconds for r in results)))
        table = format_cv_table(results)
        print(f"weighted F1, 3-fold CV by container (validation {', '.join(str(set(f)) for f in CCM_FOLDS)}), "
              f"{len(kept)} recordings of {self.root}")
        print(table)
        if self.out is not None:
            out = Path(self.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "cv.md").write_text(table + "\n")
            final = results[-1]
            save_confusion_matrix(ft, final.prediction.filling_type, TYPE_NAMES, out / "confusion_type.png",
                                  title=f"{final.name}: filling type (CV)")
            save_confusion_matrix(fl, final.prediction.filling_level, LEVEL_NAMES, out / "confusion_level.png",
                                  title=f"{final.name}: filling level (CV)")
            write_predictions(out / "oof.csv", [i.id for i in kept], final.prediction, id_column=source.id_column)
            print(f"wrote {out}/cv.md, confusion_type.png, confusion_level.png, oof.csv")
        return 0


_ENSEMBLES: dict[tuple, object] = {}


def _loaded_ensemble(folder: Path, load):
    """``load(folder)``, once per process for the same files (name, size, mtime): reading the
    skops forests checks every node (~1-3 s), and ``fillmass demo`` (or a test session) predicts
    with the same folder again and again. Predicting does not change an ensemble."""
    folder = Path(folder)
    try:
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        key = (str(folder.resolve()), tuple((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files))
    except OSError:
        return load(folder)  # let the loader name what is wrong
    if key not in _ENSEMBLES:
        _ENSEMBLES.clear()
        _ENSEMBLES[key] = load(folder)
    return _ENSEMBLES[key]


@dataclass(frozen=True)
class AudioPredict:
    """Predict filling type and level of every recording of ROOT with a trained model folder."""

    root: tyro.conf.Positional[Path]
    """CCM root, folder of VGGish .npy files or of audio files, or synthetic:SEED[:N]."""
    model: Path = Path("audio_model")
    """Model folder written by `fillmass audio train` (e.g. assets/audio_model)."""
    out: Path = Path("predictions.csv")
    """CSV to write: the id column, then None, Pasta, Rice, Water, Filling type, Empty, Half-full, Full, Filling level."""
    progress: bool = True
    """Show a progress bar."""

    def run(self) -> int:
        from audio.classifiers import ModelFileError
        from audio.ensemble import load_ensemble

        try:
            ens = _loaded_ensemble(self.model, load_ensemble)
            source = open_audio_source(self.root)
        except (ModelFileError, SourceError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if source.input != ens.input:
            print(f"error: {self.model} reads {ens.input} but {self.root} holds {source.input}", file=sys.stderr)
            return 2
        print(source.describe())
        feats, kept, errors, _ = featurize_source(source, ens.members, progress=self.progress)
        _report(errors)
        if not kept:
            print(f"error: {self.root}: no recording could be read", file=sys.stderr)
            return 2
        from audio.ensemble import combine_predictions

        pred = combine_predictions([m.predict_features(f) for m, f in zip(ens.members, feats)],
                                   consistency=ens.consistency)
        try:
            write_predictions(self.out, [i.id for i in kept], pred, id_column=source.id_column)
        except OSError as e:
            print(f"error: cannot write {self.out} ({e.strerror or e}); nothing written", file=sys.stderr)
            return 2
        print(f"wrote {self.out}: {len(kept)} prediction(s)" + (f", {len(errors)} skipped" if errors else ""))
        return 0


@dataclass(frozen=True)
class AudioCommands:
    """Filling type and level from audio or VGGish embeddings: train, eval (cross-validation), predict."""

    cmd: tyro.conf.OmitSubcommandPrefixes[tyro.conf.OmitArgPrefixes[Union[
        Annotated[AudioTrain, tyro.conf.subcommand("train")],
        Annotated[AudioEval, tyro.conf.subcommand("eval")],
        Annotated[AudioPredict, tyro.conf.subcommand("predict")],
    ]]]
    """The audio subcommand."""

    def run(self) -> int:
        return self.cmd.run()


def main(args: list[str] | None = None) -> int:
    """``python -m fusion.audio_commands train|eval|predict ...`` (the same as ``fillmass audio ...``)."""
    return tyro.cli(AudioCommands, args=args, prog="python -m fusion.audio_commands").run()


if __name__ == "__main__":
    sys.exit(main())
