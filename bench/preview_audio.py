"""Spectrograms and timings of the synthetic CCM-like audio (audio/synthesis.py).

Writes one spectrogram PNG per filling type/level (and scenario) of a CCM container to a folder,
with the closed-form air-column frequency of the level drawn over it, and prints a table of
synthesis times per 10 s of audio. ``--stats`` also prints the water peak-frequency errors and the
trivial-feature classifier scores that tests/audio/test_synthesis.py checks, on a bigger set, with a
spectral control (the same forest on band energies) to show that the labels are in the physics.

    python bench/preview_audio.py OUT_DIR [--container 1] [--seed 0] [--scenarios 0 2] [--stats]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from audio.synthesis import (  # noqa: E402
    LEVEL_FRACTIONS,
    cavity_resonance,
    ccm_container_acoustics,
    ccm_filling_combinations,
    synthesize_ccm_like_set,
    synthesize_clip,
    synthesize_labelled_clip,
)

TYPE_NAMES = {0: "none", 1: "pasta", 2: "rice", 3: "water"}
SCENARIO_NAMES = {0: "pour on table", 1: "pour held", 2: "shake/slosh"}


def spectrogram_png(path: Path, samples: np.ndarray, rate: int, title: str, lines: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import signal

    mono = samples.mean(axis=1)
    # Mean of the channels' power: the source's spectrum, without the comb that mixing the
    # delayed channels down to mono puts on it.
    f, t, s = signal.spectrogram(samples.T, rate, nperseg=2048, noverlap=1536)
    s = s.mean(axis=0)
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(11, 6.5), height_ratios=[3, 1], sharex=True)
    db = 10 * np.log10(s + 1e-20)
    ax.pcolormesh(t, f, db, shading="auto", cmap="magma", vmin=db.max() - 80, vmax=db.max())
    for name, hz in lines.items():
        ax.axhline(hz, color="cyan", lw=0.8, ls="--")
        ax.text(t[-1], hz, f" {name} {hz:.0f} Hz", color="cyan", fontsize=7, va="bottom", ha="right")
    ax.set_ylim(0, 12000)
    ax.set_ylabel("Hz")
    ax.set_title(title, fontsize=9)
    tt = np.arange(len(mono)) / rate
    ax2.plot(tt, mono, lw=0.3, color="k")
    ax2.plot(tt, samples[:, 0], lw=0.3, color="tab:red", alpha=0.4)
    ax2.set_xlabel("s")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def timing_table(reps: int = 3) -> None:
    print("\nSynthesis time per 10 s clip (8 channels, 44.1 kHz, one process), container 1 / 7; wall clock and")
    print("CPU time of this process (the CPU time does not count waiting for a core on a loaded machine)")
    print(f"{'type':>6} {'level':>5} {'scen':>4} {'container':>9} {'min s':>7} {'median s':>9} {'cpu s':>6}")
    rows, cpus = [], []
    for cid in (1, 7):
        c = ccm_container_acoustics(cid)
        for ft, lv in ccm_filling_combinations(c.kind):
            for sc in (0, 2):
                ts, cs = [], []
                for k in range(reps):
                    t0, c0 = time.perf_counter(), time.process_time()
                    rng = np.random.default_rng(k)
                    synthesize_clip(filling_type=ft, filling_level=lv, container=c, rng=rng, scenario=sc,
                                    duration=10.0)
                    ts.append(time.perf_counter() - t0)
                    cs.append(time.process_time() - c0)
                rows.append(ts)
                cpus.append(cs)
                print(f"{TYPE_NAMES[ft]:>6} {lv:>5} {sc:>4} {cid:>9} {min(ts):7.3f} {np.median(ts):9.3f} "
                      f"{np.median(cs):6.3f}")
    allt, allc = np.concatenate(rows), np.concatenate(cpus)
    print(f"all: wall median {np.median(allt):.3f} s, max {allt.max():.3f} s; CPU median {np.median(allc):.3f} s, "
          f"max {allc.max():.3f} s per 10 s clip")
    if os.getloadavg()[0] > (os.cpu_count() or 1):
        print(f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores: wall times are inflated)")


def peak_track(samples: np.ndarray, rate: int, lo: float = 300.0, hi: float = 8000.0):
    """Per-frame frequency (Hz) of the strongest bin in lo..hi of the mean channel power; frame times (s)."""
    from scipy import signal

    f, t, s = signal.spectrogram(samples.T, rate, nperseg=4096, noverlap=3072)
    band = (f >= lo) & (f <= hi)
    sb = signal.medfilt2d(s.mean(axis=0)[band], (1, 5))  # 5 frames (~0.4 s): bubbles come and go
    return f[band][np.argmax(sb, axis=0)], t


def spectral_bands(samples: np.ndarray, rate: int, n_bands: int = 30) -> np.ndarray:
    """A physics-aware control: log power in 30 log-spaced bands (100 Hz - 16 kHz) of the mean channel
    power over the louder half of the frames, level-normalised, and its 90th-percentile band per frame."""
    from scipy import signal

    f, t, s = signal.spectrogram(samples.T, rate, nperseg=2048, noverlap=1024)
    s = s.mean(axis=0)
    edges = np.geomspace(100.0, 16000.0, n_bands + 1)
    b = np.stack([s[(f >= lo) & (f < hi)].sum(axis=0) for lo, hi in zip(edges[:-1], edges[1:])])
    loud = b.sum(axis=0) >= np.median(b.sum(axis=0))
    spec = np.log(b[:, loud].mean(axis=1) + 1e-20)
    peak_band = np.argmax(b[:, loud], axis=0)
    return np.r_[spec - spec.mean(), np.percentile(peak_band, [50, 90])]


def stats(seed: int) -> None:
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.metrics import f1_score

    print("\nWater pours (scenario 0/1, natural durations): peak frequency over the last 0.4 s of the pour")
    print(f"{'cont':>4} {'level':>5} {'clip':>4} {'predicted Hz':>12} {'measured Hz':>11} {'error %':>8} "
          f"{'rise x':>6}")
    errs = []
    for cid in (1, 2, 3, 4, 5, 6):
        c = ccm_container_acoustics(cid)
        for lv in (1, 2):
            for k in range(4):
                clip = synthesize_labelled_clip(filling_type=3, filling_level=lv, container=c,
                                                rng=np.random.default_rng([seed, cid, lv, k]), scenario=k % 2)
                start, stop = clip.action
                pf, t = peak_track(clip.audio.samples, clip.audio.rate)
                final = float(np.median(pf[(t > stop - 0.4) & (t < stop)]))
                early = float(np.median(pf[(t > start + 0.3) & (t < start + 0.3 + 0.25 * (stop - start))]))
                pred = cavity_resonance(c, LEVEL_FRACTIONS[lv])
                errs.append(final / pred - 1)
                print(f"{cid:>4} {lv:>5} {k:>4} {pred:12.0f} {final:11.0f} {100 * (final / pred - 1):8.1f} "
                      f"{final / early:6.2f}")
    errs = np.array(errs)
    abs_errs = np.abs(errs)
    print(f"error: median {100 * np.median(errs):+.1f} %, |error| median {100 * np.median(abs_errs):.1f} %, "
          f"max {100 * abs_errs.max():.1f} %, within 10 %: {np.mean(abs_errs < 0.1) * 100:.0f} % "
          f"of {len(errs)}")

    for rng_label, dr in (("clamped to 5-20 s (default)", (5.0, 20.0)), ("natural durations", None)):
        t0 = time.perf_counter()
        clips = synthesize_ccm_like_set(seed=seed, recordings_per_container=21, duration_range=dr)
        dt = time.perf_counter() - t0
        x = np.array([[c.audio.duration, np.sqrt(np.mean(c.audio.mono() ** 2)), np.abs(c.audio.mono()).max()]
                      for c in clips])
        x = np.c_[x[:, 0], np.log(x[:, 1]), np.log(x[:, 2])]
        cid = np.array([c.container_id for c in clips])
        folds = [{3, 6, 9}, {2, 5, 8}, {1, 4, 7}]
        audio_s = sum(c.audio.duration for c in clips)
        print(f"\nTrivial features (duration, log RMS, log peak of the mono mix), {len(clips)} clips of "
              f"synthesize_ccm_like_set(seed={seed}, 21 per container), {rng_label}; "
              f"made in {dt:.0f} s ({dt / audio_s * 10:.3f} s per 10 s)")
        bands = np.array([spectral_bands(c.audio.samples, c.audio.rate) for c in clips])
        for target, feats in (("level", x), ("type", x), ("type from duration", x[:, :1]),
                              ("level from duration", x[:, :1]), ("level from spectra", bands),
                              ("type from spectra", bands)):
            y = np.array([c.filling_level if target.startswith("level") else c.filling_type for c in clips])
            pred = np.empty_like(y)
            for hold in folds:
                test = np.isin(cid, list(hold))
                clf = RandomForestClassifier(n_estimators=200, min_samples_leaf=3, random_state=0)
                clf.fit(feats[~test], y[~test])
                pred[test] = clf.predict(feats[test])
            print(f"  {target:>20}: weighted F1 {f1_score(y, pred, average='weighted'):.3f} "
                  f"(3-fold by container, random forest)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--container", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--stats", action="store_true")
    ap.add_argument("--no-timing", action="store_true")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    c = ccm_container_acoustics(args.container)
    for ft, lv in ccm_filling_combinations(c.kind):
        for sc in args.scenarios:
            rng = np.random.default_rng([args.seed, ft, lv, sc])
            a = synthesize_clip(filling_type=ft, filling_level=lv, container=c, rng=rng, scenario=sc)
            closed = sc == 2 and c.kind == "box" and ft in (1, 2)
            level_hz = cavity_resonance(c, LEVEL_FRACTIONS[lv], closed=closed)
            lines = {"empty": cavity_resonance(c, 0.0), f"level {lv}": level_hz}
            percent = int(100 * LEVEL_FRACTIONS[lv])
            name = f"c{args.container}_{TYPE_NAMES[ft]}_{percent}_s{sc}.png"
            title = (f"container {args.container} ({c.kind}), {TYPE_NAMES[ft]} {percent} %, "
                     f"s{sc} {SCENARIO_NAMES[sc]}, {a.duration:.1f} s, mean channel power")
            spectrogram_png(args.out / name, a.samples, a.rate, title, lines)
            print("wrote", args.out / name)
    if not args.no_timing:
        timing_table()
    if args.stats:
        stats(args.seed)


if __name__ == "__main__":
    main()
