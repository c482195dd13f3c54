"""The ``fillmass`` command line: one entry point, subcommands as typed dataclasses (tyro)."""

from __future__ import annotations

import sys
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from .audio_commands import AudioEval, AudioPredict, AudioTrain
from .ccm import STREAMS, Recording, RecordingError, list_recordings
from .export_command import Export
from .estimate import Estimate, Score
from .viewer import View
from .fuse_command import Fuse
from .fit_command import Compare, Fit

__all__ = ["Info", "Synth", "Demo", "main", "describe_recording"]

ASSETS = Path(__file__).resolve().parents[1] / "assets"


def describe_recording(rec: Recording, *, check: bool = True) -> tuple[list[str], list[str]]:
    """Lines describing one recording, and the problems found in it.

    Parameters
    ----------
    rec : Recording
    check : bool
        Decode the first and last frame of every stream and the audio, to find broken files.

    Returns
    -------
    lines : list[str]
    problems : list[str]
    """
    lines: list[str] = []
    problems: list[str] = list(f"missing {m}" for m in rec.missing)
    for view in rec.views:
        has_calib = view in rec.rig.views
        pose = "no calibration"
        if has_calib:
            pose = "extrinsics" if rec.rig[view].has_extrinsics else "intrinsics only (no extrinsics)"
        parts = []
        for stream in STREAMS:
            if stream not in rec.sources.get(view, {}):
                continue
            src = rec.sources[view][stream]
            try:
                n = len(src)
                detail = f"{stream} {n} frames"
                if check and n:
                    first = src.read(0)
                    src.read(n - 1)
                    h, w = first.shape[:2]
                    detail += f" {w}x{h}"
                    if stream == "depth":
                        import numpy as np

                        valid = np.isfinite(first)
                        if valid.any():
                            detail += f" {np.nanmin(first):.2f}-{np.nanmax(first):.2f} m"
                        else:
                            problems.append(f"{view} depth: no valid depth in frame 0 (all zeros) ({src.path})")
                        # depth is registered to the rgb imager: another size cannot be
                        rgb = rec.sources.get(view, {}).get("rgb")
                        try:
                            rgb_size = rgb.size if rgb is not None else None
                        except RecordingError:
                            rgb_size = None
                        if rgb_size is not None and rgb_size != (w, h):
                            problems.append(f"{view} depth: frames of {w}x{h} beside rgb frames of "
                                            f"{rgb_size[0]}x{rgb_size[1]}; depth must be registered to the rgb "
                                            f"imager ({src.path})")
            except RecordingError as e:
                detail = f"{stream} BROKEN"
                problems.append(f"{view} {stream}: {e.reason} ({e.path})")
            parts.append(detail)
        lines.append(f"  {view}: {pose}; " + (", ".join(parts) if parts else "no frames"))
    if rec.audio_path is not None:
        try:
            a = rec.audio() if check else None
            if a is not None:
                lines.append(f"  audio: {a.duration:.2f} s, {a.channels} channels, {a.rate} Hz")
            else:
                lines.append(f"  audio: {rec.audio_path.name}")
        except RecordingError as e:
            lines.append("  audio: BROKEN")
            problems.append(f"audio: {e.reason} ({e.path})")
    if rec.annotation is not None:
        a = rec.annotation
        keys = ("container id", "filling type", "filling level", "container capacity")
        lines.append("  annotation: " + ", ".join(f"{k} {a[k]}" for k in keys if k in a))
    return lines, problems


@dataclass(frozen=True)
class Info:
    """Describe the recordings of a CCM root: views, streams, frame counts, audio, problems."""

    root: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="ROOT")]
    """CCM root (a 2021 split folder with view1..view4/ and audio/, or a 2020 root)."""
    check: bool = True
    """Decode the first and last frame of each stream and the audio to find broken files."""

    def run(self) -> int:
        from tqdm import tqdm

        try:
            listing = list_recordings(self.root)
        except RecordingError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"{listing.root}: CCM {listing.layout[3:]} layout, {len(listing)} recording(s)"
              + (f", {len(listing.errors)} bad" if listing.errors else ""))
        n_problems = 0
        for rec in tqdm(listing.recordings, desc="recordings", unit="rec", file=sys.stderr,
                        disable=len(listing) < 5):
            lines, problems = describe_recording(rec, check=self.check)
            print(f"recording {rec.id}")
            print("\n".join(lines))
            for p in problems:
                print(f"  problem: {p}")
            n_problems += bool(problems)
        for e in listing.errors:
            print(f"recording {e.recording}: BAD, skipped: {e.reason}" + (f" ({e.path})" if e.path else ""))
        return 1 if (listing.errors or n_problems) and not listing.recordings else 0


@dataclass(frozen=True)
class Demo:
    """Run the demo on the sample in assets/: describe it, then predict filling type and level
    from its audio with the shipped model and compare with its annotation."""

    root: Path = ASSETS / "sample"
    """Sample CCM root."""
    model: Path = ASSETS / "audio_model"
    """Audio model folder."""
    out: Path = Path(tempfile.gettempdir()) / "fillmass-demo"
    """Folder for the submission CSV, the comparison report, the scores and the fitted meshes
    (its cache makes a second demo instant)."""

    def run(self) -> int:
        import csv
        import tempfile

        from .ccm import read_annotations
        from .mass import FILLING_LEVELS, FILLING_TYPES

        if not self.root.is_dir():
            print(f"error: demo sample not found at {self.root}", file=sys.stderr)
            return 2
        code = Info(root=self.root).run()
        if code:
            return code
        print(f"\nfilling type and level from the sound ({self.model}):")
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "predictions.csv"
            code = AudioPredict(root=self.root, model=self.model, out=out, progress=False).run()
            if code:
                return code
            with open(out, newline="") as f:
                predictions = list(csv.DictReader(f))
        truth = read_annotations(self.root / "annotation.csv")
        print(f"{'recording':>9}  {'type (annotated)':<22}{'level (annotated)':<24}")
        hits = 0
        for row in predictions:
            rid = row["Configuration ID"]
            gt = truth[str(int(rid))]
            t_est, l_est = int(row["Filling type"]), int(row["Filling level"])
            t_gt, l_gt = int(gt["filling type"]), int(gt["filling level"])
            hits += (t_est == t_gt) + (l_est == l_gt)
            print(f"{rid:>9}  {FILLING_TYPES[t_est] + ' (' + FILLING_TYPES[t_gt] + ')':<22}"
                  f"{FILLING_LEVELS[l_est] + ' (' + FILLING_LEVELS[l_gt] + ')':<24}")
        print(f"{hits} of {2 * len(predictions)} labels right on this {len(predictions)}-recording sample "
              "(too few to measure accuracy: see the README's benchmark tables)")
        from .estimate import run_demo

        return run_demo(self.root, self.out, model=self.model)


@dataclass(frozen=True)
class Synth:
    """Write synthetic CCM recordings with exact ground truth (CCM 2021 layout + annotation.csv + _gt/)."""

    # The options are SynthConfig's fields, repeated here because importing fusion.synth (Open3D,
    # scipy.signal) would add ~1.5 s to every fillmass command; a test keeps the two in step.
    out: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="OUT")]
    """Output folder (a CCM split root)."""
    n: int = 8
    """Number of recordings."""
    seed: int = 0
    """Seed of the set: the same seed writes the same recordings."""
    n_frames: int = 10
    """Frames per view."""
    scale: float = 1.0
    """Fraction of the 1280x720 resolution."""
    calib: Path | None = None
    """Folder of c1..c4 CCM calibration pickles for the base rig (default: a built-in CCM-like rig)."""
    rig_jitter: float = 0.5
    """Share of recordings whose rig is moved randomly around the base rig."""
    containers: Literal["ccm", "random", "mixed"] = "mixed"
    """CCM presets 1..9 in turn, random shapes of the same families, or half and half."""
    video: Literal["mp4", "png"] = "mp4"
    """RGB and IR as mp4 (as CCM) or lossless PNG folders."""
    audio_duration: tuple[float, float] | None = None
    """Range of clip durations in seconds (default: the synthesiser's own, ~5-20 s)."""
    sensor: Literal["realistic", "ideal"] = "realistic"
    """Sensor model: fitted to the real CCM frames, or the clean one (for exact answers)."""
    calibration: Literal["realistic", "exact"] = "realistic"
    """Calibration world a few cm below and a few degrees off the table, and per-view extrinsic
    errors (recorded in _gt/), or the table at z = 0 and exact extrinsics."""
    workers: int = 2
    """Recordings made side by side in this many processes (the files do not depend on it)."""

    def run(self) -> int:
        from .synth import SynthConfig, synthesize_recordings

        if self.n < 1:
            print("error: --n must be >= 1", file=sys.stderr)
            return 2
        if self.calib is not None and not self.calib.is_dir():
            print(f"error: --calib {self.calib}: folder not found", file=sys.stderr)
            return 2
        config = SynthConfig(**{f.name: getattr(self, f.name) for f in fields(SynthConfig) if hasattr(self, f.name)})
        from calib.calibfile import CalibrationFileError

        try:
            rows = synthesize_recordings(self.out, config, workers=self.workers)
        except CalibrationFileError as e:
            print(f"error: --calib {self.calib}: {e}; nothing written", file=sys.stderr)
            return 2
        except FileNotFoundError as e:  # load_rig: a folder without c1..c4 pickles
            if self.calib is None:
                raise
            print(f"error: --calib {e}", file=sys.stderr)
            return 2
        print(f"wrote {len(rows)} recording(s) to {self.out} (annotation.csv, ground truth in {self.out / '_gt'})")
        return 0


@dataclass(frozen=True)
class AudioCommands:
    """Filling type and level from the sound: train, cross-validate, predict."""

    command: tyro.conf.OmitSubcommandPrefixes[
        Union[
            Annotated[AudioTrain, tyro.conf.subcommand("train")],
            Annotated[AudioEval, tyro.conf.subcommand("eval")],
            Annotated[AudioPredict, tyro.conf.subcommand("predict")],
        ]
    ]

    def run(self) -> int:
        return self.command.run()


Command = Union[
    Annotated[Info, tyro.conf.subcommand("info")],
    Annotated[Synth, tyro.conf.subcommand("synth")],
    Annotated[AudioCommands, tyro.conf.subcommand("audio")],
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Export, tyro.conf.subcommand("export")],
    Annotated[Estimate, tyro.conf.subcommand("estimate")],
    Annotated[Score, tyro.conf.subcommand("score")],
    Annotated[View, tyro.conf.subcommand("view")],
    Annotated[Fuse, tyro.conf.subcommand("fuse")],
    Annotated[Fit, tyro.conf.subcommand("fit")],
    Annotated[Compare, tyro.conf.subcommand("compare")],
]


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``fillmass`` console script."""
    cmd = tyro.cli(Command, args=args, prog="fillmass", description="fillmass: container capacity, filling type, level and mass (CORSMAL).")
    try:
        return cmd.run()
    except Exception as e:  # noqa: BLE001 - the last resort: every known bad input has its own message
        import os

        if os.environ.get(DEBUG_ENV):
            raise
        inner = getattr(cmd, "command", cmd)  # fillmass audio train|eval|predict
        name = type(cmd).__name__.lower()
        if inner is not cmd:
            name = "audio " + type(inner).__name__.removeprefix("Audio").lower()
        inputs = ", ".join(str(getattr(inner, f)) for f in ("root", "submission") if getattr(inner, f, None) is not None)
        print(f"error: fillmass {name}{f' {inputs}' if inputs else ''}: unexpected {type(e).__name__}: {e} "
              f"(a bug: please report it; {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 3


DEBUG_ENV = "FILLMASS_DEBUG"
"""Set (to anything) to get the traceback of an unexpected error instead of its one-line report."""


if __name__ == "__main__":
    sys.exit(main())
