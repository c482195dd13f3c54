"""Synthetic CCM-like audio: closed forms, physics of the clips, array geometry, no label leaks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from audio.io import Audio
from audio.synthesis import (
    LEVEL_FRACTIONS,
    MIC_ARRAY_RADIUS,
    SPEED_OF_SOUND,
    ContainerAcoustics,
    SyntheticClip,
    air_column_frequency,
    bubble_damping,
    cavity_resonance,
    ccm_container_acoustics,
    ccm_filling_combinations,
    fill_height,
    fractional_delay,
    mic_array_positions,
    minnaert_frequency,
    propagation_delays,
    random_container_acoustics,
    synthesize_ccm_like_set,
    synthesize_clip,
    synthesize_labelled_clip,
)

RATE = 44100
FOLDS = ({3, 6, 9}, {2, 5, 8}, {1, 4, 7})  # the seed's 3-fold split: one cup, glass, box each


# ---------------------------------------------------------------------------------------------
# Helpers that recompute the physics independently of the module


def frustum_section_volume(c: ContainerAcoustics, z: float, steps: int = 20001) -> float:
    """Volume below height z by numerical integration of pi r(z)^2."""
    zz = np.linspace(0.0, z, steps)
    r = c.radius_bottom + (c.radius_top - c.radius_bottom) * zz / c.height
    return float(np.trapezoid(np.pi * r**2, zz))


def level_frequency(c: ContainerAcoustics, fraction: float) -> float:
    """c / (4 (L + 0.62 r)) with the liquid height found by bisection on the integrated volume."""
    total = frustum_section_volume(c, c.height)
    lo, hi = 0.0, c.height
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if frustum_section_volume(c, mid, 2001) < fraction * total else (lo, mid)
    return 343.0 / (4.0 * (c.height - lo + 0.62 * c.radius_top))


def peak_track(samples: np.ndarray, rate: int):
    """Strongest frequency (300-8000 Hz) of the mean channel power per ~93 ms frame."""
    f, t, s = signal.spectrogram(samples.T, rate, nperseg=4096, noverlap=3072)
    band = (f >= 300.0) & (f <= 8000.0)
    sb = signal.medfilt2d(s.mean(axis=0)[band], (1, 5))
    return f[band][np.argmax(sb, axis=0)], t


def gcc_phat_lag(a: np.ndarray, b: np.ndarray, max_lag: int) -> float:
    """Lag (samples) by which b trails a: GCC-PHAT peak, refined by the cross-spectrum's phase slope."""
    n = len(a) + len(b)
    cross = np.fft.rfft(b, n) * np.conj(np.fft.rfft(a, n))
    cc = np.fft.irfft(cross / (np.abs(cross) + 1e-12), n)
    cc = np.concatenate([cc[-max_lag:], cc[: max_lag + 1]])
    lag = int(np.argmax(cc)) - max_lag
    # What is left after removing the integer lag is a small phase ramp: fit it (weighted by power).
    w = 2 * np.pi * np.fft.rfftfreq(n)
    residual = np.angle(cross * np.exp(1j * w * lag))
    band = (w > 0.01) & (w < 0.6 * np.pi)
    weight = np.abs(cross[band])
    return lag - np.sum(weight * w[band] * residual[band]) / np.sum(weight * w[band] ** 2)


# ---------------------------------------------------------------------------------------------
# Closed forms and containers


def test_closed_forms():
    assert minnaert_frequency(1e-3) == pytest.approx(3290.0)
    assert minnaert_frequency(np.array([2e-3]))[0] == pytest.approx(1645.0)
    assert bubble_damping(1000.0) == pytest.approx(0.043 * 1000 + 0.0014 * 1000**1.5)
    assert air_column_frequency(0.1, 0.03) == pytest.approx(343.0 / (4 * (0.1 + 0.62 * 0.03)))
    c = ccm_container_acoustics(7)
    air = c.height - 0.5 * c.height  # a prism: half the volume is half the height
    assert cavity_resonance(c, 0.5, closed=True) == pytest.approx(SPEED_OF_SOUND / (2 * air))
    assert cavity_resonance(c, 0.5) == pytest.approx(343.0 / (4 * (air + 0.62 * c.radius_top)))


@pytest.mark.parametrize("cid", [1, 5, 6, 7])
def test_fill_height_holds_the_volume_fraction(cid):
    c = ccm_container_acoustics(cid)
    total = frustum_section_volume(c, c.height)
    assert total == pytest.approx(c.capacity, rel=1e-6)
    for fraction in (0.1, 0.5, 0.9):
        h = fill_height(c, fraction)
        assert frustum_section_volume(c, h) / total == pytest.approx(fraction, abs=1e-6)
    assert level_frequency(c, 0.9) == pytest.approx(cavity_resonance(c, 0.9), rel=1e-6)


def test_ccm_presets_match_the_official_annotation(ccm_train_containers):
    for cid, r in ccm_train_containers.items():
        c = ccm_container_acoustics(cid)
        assert c.kind == ("cup" if cid <= 3 else "glass" if cid <= 6 else "box")
        assert c.capacity == pytest.approx(float(r["container capacity"]) * 1e-6, rel=1e-9)
        assert c.height <= float(r["height"]) * 1e-3 + 1e-12  # the cavity fits in the container
        if c.kind == "box":
            area = float(r["width at the top"]) * float(r["depth"]) * 1e-6
            assert math.pi * c.radius_top**2 == pytest.approx(area, rel=1e-9)
            assert c.height == pytest.approx(float(r["height"]) * 1e-3)
        else:
            assert c.radius_top == pytest.approx(float(r["width at the top"]) / 2e3, rel=0.03)
    with pytest.raises(ValueError, match="1..9"):
        ccm_container_acoustics(10)


def test_random_containers_are_consistent():
    rng = np.random.default_rng(3)
    for kind in ("cup", "glass", "box", None):
        c = random_container_acoustics(rng, kind=kind)
        assert kind is None or c.kind == kind
        assert 5e-5 < c.capacity < 5e-3
        assert frustum_section_volume(c, c.height) == pytest.approx(c.capacity, rel=1e-6)


def test_combinations_and_invalid_labels():
    assert ccm_filling_combinations("cup") == ((0, 0), (1, 1), (1, 2), (2, 1), (2, 2), (3, 1), (3, 2))
    assert ccm_filling_combinations("box") == ((0, 0), (1, 1), (1, 2), (2, 1), (2, 2))
    cup, box = ccm_container_acoustics(1), ccm_container_acoustics(8)
    rng = np.random.default_rng(0)
    for kw, msg in (
        (dict(filling_type=3, filling_level=1, container=box), "no water in boxes"),
        (dict(filling_type=0, filling_level=2, container=cup), "level 0 only"),
        (dict(filling_type=2, filling_level=0, container=cup), "level 0 only"),
        (dict(filling_type=4, filling_level=1, container=cup), "filling_type"),
        (dict(filling_type=1, filling_level=1, container=cup, scenario=3), "scenario"),
        (dict(filling_type=1, filling_level=1, container=cup, duration=1.0), "1.5 s"),
    ):
        with pytest.raises(ValueError, match=msg):
            synthesize_clip(rng=rng, **kw)


# ---------------------------------------------------------------------------------------------
# Physics of the clips


def test_clip_format_and_determinism():
    c = ccm_container_acoustics(3)
    kw = dict(filling_type=2, filling_level=1, container=c, duration=4.0)
    a = synthesize_clip(rng=np.random.default_rng(5), **kw)
    b = synthesize_clip(rng=np.random.default_rng(5), **kw)
    d = synthesize_clip(rng=np.random.default_rng(6), **kw)
    assert isinstance(a, Audio) and a.rate == RATE
    assert a.samples.shape == (4 * RATE, 8) and a.samples.dtype == np.float32
    assert np.all(np.isfinite(a.samples)) and np.abs(a.samples).max() <= 0.95 + 1e-6
    assert np.array_equal(a.samples, b.samples)
    assert not np.allclose(a.samples, d.samples)
    mono_rms_db = 20 * np.log10(np.sqrt(np.mean(a.mono() ** 2)))
    assert -55.5 < mono_rms_db < -34.5


def test_set_is_deterministic_and_balanced():
    kw = dict(seed=11, recordings_per_container=5, container_ids=[9], duration_range=(2.0, 2.5))
    s1, s2 = synthesize_ccm_like_set(**kw), synthesize_ccm_like_set(**kw)
    assert all(isinstance(x, SyntheticClip) for x in s1)
    assert [(x.filling_type, x.filling_level, x.scenario) for x in s1] == [
        (x.filling_type, x.filling_level, x.scenario) for x in s2
    ]
    assert all(np.array_equal(x.audio.samples, y.audio.samples) for x, y in zip(s1, s2))
    assert sorted((x.filling_type, x.filling_level) for x in s1) == sorted(ccm_filling_combinations("box"))
    assert [x.scenario for x in s1] == [0, 1, 2, 0, 1]
    assert all(x.container_id == 9 and 2.0 <= x.audio.duration <= 2.5 for x in s1)
    assert all(0.0 < x.action[0] < x.action[1] <= x.audio.duration for x in s1)
    other = synthesize_ccm_like_set(**{**kw, "seed": 12, "recordings_per_container": 1})
    assert not np.allclose(s1[0].audio.samples[:1000], other[0].audio.samples[:1000])


@pytest.mark.parametrize("cid", [1, 4])
def test_water_resonance_rises_to_the_level_frequency(cid):
    """The spectral peak follows the air column up and ends at c / (4 (L + 0.62 r)) for the level."""
    c = ccm_container_acoustics(cid)
    for level in (1, 2):
        predicted = level_frequency(c, LEVEL_FRACTIONS[level])
        for scenario in (0, 1):
            rng = np.random.default_rng([cid, level, scenario])
            clip = synthesize_labelled_clip(
                filling_type=3, filling_level=level, container=c, scenario=scenario, rng=rng, duration=8.0
            )
            start, stop = clip.action
            pf, t = peak_track(clip.audio.samples, clip.audio.rate)
            final = np.median(pf[(t > stop - 0.4) & (t < stop)])
            assert abs(final / predicted - 1) < 0.10, (cid, level, scenario, final, predicted)
            # Rising: the first quarter of the pour (after the jet has hit the bare bottom) is lower.
            early = np.median(pf[(t > start + 0.5) & (t < start + 0.5 + 0.25 * (stop - start))])
            assert final > 1.25 * early, (cid, level, scenario, early, final)


def test_granular_rice_is_brighter_and_denser_than_pasta():
    """Rice: many small bright impacts; pasta: fewer, louder, lower ones (poured and shaken)."""
    for cid, scenario in ((1, 0), (8, 0), (2, 2), (9, 2)):
        c = ccm_container_acoustics(cid)
        stats = {}
        for ftype in (1, 2):
            rng = np.random.default_rng([cid, scenario])
            clip = synthesize_labelled_clip(
                filling_type=ftype, filling_level=2, container=c, scenario=scenario, rng=rng, duration=6.0
            )
            start, stop = clip.action
            x = clip.audio.samples[int(start * RATE) : int(stop * RATE)]
            f, p = signal.welch(x.T, RATE, nperseg=2048)
            p = p.mean(axis=0)
            centroid = np.sum(f * p) / np.sum(p)
            hp = signal.sosfilt(signal.butter(4, 1000.0, "highpass", fs=RATE, output="sos"), x[:, 0])
            kurtosis = np.mean(hp**4) / np.mean(hp**2) ** 2
            stats[ftype] = centroid, kurtosis
        (c_pasta, k_pasta), (c_rice, k_rice) = stats[1], stats[2]
        assert c_rice > 1.3 * c_pasta, (cid, scenario, c_rice, c_pasta)
        if scenario == 0:  # a steady stream (a shake's bursts would dominate the kurtosis)
            assert k_pasta > 1.5 * k_rice, (cid, scenario, k_pasta, k_rice)  # sparse, big impacts


def test_shaking_gives_bursts_at_the_stroke_rate():
    """Granular content hits the walls twice per 2-4 Hz shake cycle: an envelope line at 4-8 Hz."""
    for cid, ftype in ((7, 2), (3, 1)):
        c = ccm_container_acoustics(cid)
        rng = np.random.default_rng(cid)
        clip = synthesize_labelled_clip(
            filling_type=ftype, filling_level=1, container=c, scenario=2, rng=rng, duration=8.0
        )
        start, stop = clip.action
        x = clip.audio.samples[int(start * RATE) : int(stop * RATE), 0].astype(float)
        hp = signal.sosfilt(signal.butter(4, 500.0, "highpass", fs=RATE, output="sos"), x)
        env = np.abs(signal.hilbert(hp))
        env = signal.decimate(signal.decimate(env, 10), 10)  # 441 Hz
        f, p = signal.periodogram(env - env.mean(), RATE / 100)
        keep = (f > 1.0) & (f < 20.0)
        assert 3.8 < f[keep][np.argmax(p[keep])] < 8.2


# ---------------------------------------------------------------------------------------------
# Microphone array


def test_fractional_delays_match_the_geometry():
    mics = mic_array_positions(8)
    assert mics.shape == (8, 3)
    assert np.allclose(np.linalg.norm(mics[:, :2], axis=1), MIC_ARRAY_RADIUS)
    source = np.array([0.7, -0.4, 0.2])
    delays = propagation_delays(source, mics)
    assert np.allclose(delays, np.linalg.norm(mics - source, axis=1) / 343.0)
    x = np.random.default_rng(0).standard_normal(RATE // 2)
    y = fractional_delay(x, delays - delays.min() + 1e-4, RATE)
    assert y.shape == (len(x), 8) and y.dtype == np.float32
    for i, j in ((0, 4), (1, 5), (2, 6), (0, 3), (5, 7)):
        expected = (delays[j] - delays[i]) * RATE
        assert gcc_phat_lag(y[:, i], y[:, j], 60) == pytest.approx(expected, abs=0.02)


def test_clip_lags_are_those_of_a_source_outside_the_array():
    """Cross-correlated mic pairs: lags within 2 r / c and consistent with one direction."""
    bound = 2 * MIC_ARRAY_RADIUS / SPEED_OF_SOUND * RATE  # 38.6 samples
    angles = 2 * np.pi * np.arange(8) / 8
    for cid, ftype, level in ((1, 1, 2), (8, 2, 1), (5, 3, 2)):
        a = synthesize_clip(filling_type=ftype, filling_level=level, container=ccm_container_acoustics(cid),
                            rng=np.random.default_rng(cid), scenario=0, duration=6.0)
        s = a.samples.astype(float)
        lags = np.array([gcc_phat_lag(s[:, k], s[:, k + 4], 80) for k in range(4)])
        assert np.all(np.abs(lags) <= bound + 1.0), lags
        assert np.abs(lags).max() > 10.0  # sources are off-centre: the delays are there
        # Plane wave from direction u: lag(k, k+4) = 2 r / c (u . e_k) per opposite pair.
        e = np.stack([np.cos(angles[:4]), np.sin(angles[:4])], axis=1)
        u, *_ = np.linalg.lstsq(bound * e, lags, rcond=None)
        assert np.sqrt(np.mean((bound * e @ u - lags) ** 2)) < 1.5
        assert 0.5 < np.linalg.norm(u) <= 1.05


# ---------------------------------------------------------------------------------------------
# No label in trivial features


@pytest.fixture(scope="module")
def ccm_like_set():
    return synthesize_ccm_like_set(seed=2024, recordings_per_container=7)


def _cv_f1(x: np.ndarray, y: np.ndarray, cid: np.ndarray) -> float:
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.metrics import f1_score

    pred = np.empty_like(y)
    for hold in FOLDS:
        test = np.isin(cid, list(hold))
        clf = RandomForestClassifier(n_estimators=100, min_samples_leaf=3, random_state=0)
        clf.fit(x[~test], y[~test])
        pred[test] = clf.predict(x[test])
    return f1_score(y, pred, average="weighted")


def test_trivial_features_do_not_give_the_labels_away(ccm_like_set):
    clips = ccm_like_set
    assert len(clips) == 63 and {c.container_id for c in clips} == set(range(1, 10))
    assert {c.scenario for c in clips} == {0, 1, 2}
    mono = [c.audio.mono() for c in clips]
    x = np.array([[c.audio.duration, np.log(np.sqrt(np.mean(m**2))), np.log(np.abs(m).max())]
                  for c, m in zip(clips, mono)])
    level = np.array([c.filling_level for c in clips])
    ftype = np.array([c.filling_type for c in clips])
    cid = np.array([c.container_id for c in clips])
    assert _cv_f1(x, level, cid) < 0.6
    assert _cv_f1(x[:, :1], ftype, cid) < 0.45
    assert set(level) == {0, 1, 2} and set(ftype) == {0, 1, 2, 3}
