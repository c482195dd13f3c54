"""Classical clip features and log-mel frames against closed forms, and on the real CCM clips."""

from __future__ import annotations

import numpy as np
import pytest

from audio.features import (
    CLIP_FEATURE_NAMES,
    SHORT_TERM_NAMES,
    FeatureConfig,
    FeatureError,
    MelConfig,
    audio_clip_features,
    audio_log_mel,
    clip_features,
    log_mel_spectrogram,
    mel_filter_bank,
    mid_term_features,
    short_term_features,
)
from audio.io import Audio, read_audio

SR = 44100
W = 2205  # 50 ms frames: spectral bins are SR / W = 20 Hz apart
COL = {n: i for i, n in enumerate(SHORT_TERM_NAMES)}


def tone(f0: float, seconds: float = 1.0, *, phase: float = 0.3, amp: float = 0.5) -> np.ndarray:
    t = np.arange(int(seconds * SR)) / SR
    return amp * np.sin(2 * np.pi * f0 * t + phase)


def pitch_class(f: float) -> int:
    """Chroma index (0 = A) of a frequency: nearest semitone above A0 = 27.5 Hz, mod 12."""
    return int(round(12 * np.log2(f / 27.5))) % 12


def test_names_and_shapes():
    assert len(SHORT_TERM_NAMES) == 68 and len(CLIP_FEATURE_NAMES) == 136
    st = short_term_features(tone(440, 1.0), SR)
    assert st.shape == (SR // W, 68)
    assert clip_features(tone(440, 2.0), SR).shape == (136,)


@pytest.mark.parametrize("f0", [440.0, 1000.0, 3000.0, 6020.0])
def test_pure_tone_centroid_rolloff_chroma(f0):
    # on a bin centre (a multiple of 20 Hz) the rectangular-window spectrum is one line
    st = short_term_features(tone(f0, 1.0), SR)
    n_bins = W // 2
    centroid_hz = st[:, COL["spectral_centroid"]] * SR / 2
    np.testing.assert_allclose(centroid_hz, f0, rtol=1e-6)
    np.testing.assert_allclose(st[:, COL["spectral_spread"]] * SR / 2, 0.0, atol=0.5)  # Hz
    np.testing.assert_allclose(st[:, COL["spectral_rolloff"]], (f0 / (SR / W)) / n_bins, atol=1e-12)
    chroma = st[:, COL["chroma_1"] : COL["chroma_12"] + 1]
    expected = np.zeros(12)
    expected[pitch_class(f0)] = 1.0
    np.testing.assert_allclose(chroma, np.broadcast_to(expected, chroma.shape), atol=1e-9)
    # one-hot chroma: std of (1, 0 x 11)
    np.testing.assert_allclose(st[:, COL["chroma_std"]], np.std(expected), rtol=1e-9)


@pytest.mark.parametrize("f0", [440.0, 1234.5, 5000.0])
def test_pure_tone_zero_crossing_rate_and_energy(f0):
    st = short_term_features(tone(f0, 1.0, phase=0.3), SR)
    # a frame of W samples holds 2 f0 W / SR crossings, +-1 at the frame's ends
    expected = 2 * f0 * W / SR / (W - 1)
    assert np.all(np.abs(st[:, COL["zcr"]] - expected) <= 1.0 / (W - 1) + 1e-12)
    # peak-normalised sine: mean square 1/2 (0.3 % for the sampled peak below 1 and part cycles)
    np.testing.assert_allclose(st[:, COL["energy"]], 0.5, rtol=5e-3)


def test_energy_entropy_of_a_burst():
    # all the energy of each frame in one of its 10 sub-blocks: entropy 0; spread evenly: log2(10)
    x = np.zeros(W * 4)
    for k in range(4):
        x[k * W + 10 : k * W + 200] = np.sin(np.arange(190) * 0.7)  # inside sub-block 0 (220 samples)
    x[1] = 1e-3  # not constant
    st = short_term_features(x, SR)
    np.testing.assert_allclose(st[1:, COL["energy_entropy"]], 0.0, atol=1e-4)  # DC removal leaks a little
    noise = np.random.default_rng(0).choice([-1.0, 1.0], size=W * 3)
    st2 = short_term_features(noise, SR)
    p = 220 / W  # each sub-block's share: the 5 samples past 10 x 220 count in the total only
    np.testing.assert_allclose(st2[:, COL["energy_entropy"]], -10 * p * np.log2(p), atol=1e-3)


def test_deltas_are_first_differences():
    x = np.random.default_rng(1).standard_normal(SR)
    st = short_term_features(x, SR)
    np.testing.assert_array_equal(st[0, 34:], 0.0)
    np.testing.assert_allclose(st[1:, 34:], np.diff(st[:, :34], axis=0), atol=1e-12)
    # spectral flux of the first frame is 0 (compared with itself)
    assert st[0, COL["spectral_flux"]] == 0.0 and np.all(st[1:, COL["spectral_flux"]] > 0)


def test_mid_term_windows_closed_form():
    short = np.arange(45, dtype=float)[:, None] * np.array([[1.0, -2.0]])
    mid = mid_term_features(short, frames_per_window=20, frames_per_step=20)
    # windows 0..19, 20..39, 40..44 (cut at the end)
    np.testing.assert_allclose(mid[:, 0], [9.5, 29.5, 42.0])
    np.testing.assert_allclose(mid[:, 1], [-19.0, -59.0, -84.0])
    np.testing.assert_allclose(mid[:, 2], [np.std(np.arange(20)), np.std(np.arange(20)), np.std(np.arange(5))])
    np.testing.assert_allclose(mid[:, 3], 2 * mid[:, 2])
    overlap = mid_term_features(short, frames_per_window=20, frames_per_step=10)
    np.testing.assert_allclose(overlap[:, 0], [9.5, 19.5, 29.5, 37.0, 42.0])


def test_clip_descriptor_is_mean_of_mid_term():
    x = np.random.default_rng(2).standard_normal(int(3.3 * SR)) * np.linspace(0.1, 1, int(3.3 * SR))
    st = short_term_features(x, SR)
    mid = mid_term_features(st, frames_per_window=20, frames_per_step=20)
    np.testing.assert_allclose(clip_features(x, SR), mid.mean(axis=0), rtol=1e-12)
    # scale invariant (peak normalisation), DC removed
    np.testing.assert_allclose(clip_features(3 * x + 0.2, SR), clip_features(x, SR), rtol=1e-6, atol=1e-9)


def test_bad_clips_raise_naming_the_source():
    with pytest.raises(FeatureError, match="clip7.*silent"):
        clip_features(np.zeros(SR), SR, source="clip7")
    with pytest.raises(FeatureError, match="clip8.*shorter than 0.2 s"):
        clip_features(tone(440, 0.1), SR, source="clip8")
    with pytest.raises(FeatureError, match="shorter than one"):
        short_term_features(tone(440, 0.01), SR)
    with pytest.raises(FeatureError, match="x.wav: clip is silent"):
        audio_log_mel(Audio(np.zeros((SR, 2)), SR), source="x.wav")


def test_channels_mix_and_each():
    x = tone(523.0, 1.5)
    stereo = Audio(np.stack([x, 0.5 * x], axis=1), SR)
    mix = audio_clip_features(stereo)
    each = audio_clip_features(stereo, config=FeatureConfig(channels="each"))
    assert each.shape == (2 * 136,)
    # the same waveform at two loudnesses: the same (peak-normalised) features, = those of the mix
    np.testing.assert_allclose(each[:136], each[136:], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(mix, each[:136], rtol=1e-4, atol=1e-9)


def test_pyaudioanalysis_flavour_frequency_axis():
    # pyAudioAnalysis labels bin k with (k + 1) fs / (2 N): a tone on bin k has centroid (k+1)/N
    k = 22  # 440 Hz
    st = short_term_features(tone(440.0, 1.0), SR, config=FeatureConfig(flavour="pyaudioanalysis"))
    np.testing.assert_allclose(st[:, COL["spectral_centroid"]], (k + 1) / (W // 2), rtol=1e-9)
    # everything but the frequency axis (centroid, spread, MFCC, chroma) is shared
    same = [COL[n] for n in ("zcr", "energy", "energy_entropy", "spectral_entropy", "spectral_flux",
                             "spectral_rolloff")]
    x = np.random.default_rng(3).standard_normal(SR)
    a = short_term_features(x, SR, config=FeatureConfig(flavour="pyaudioanalysis"))
    b = short_term_features(x, SR)
    np.testing.assert_allclose(a[:, same], b[:, same], rtol=1e-12)


def test_agrees_with_pyaudioanalysis_when_installed(shared_data):
    ShortTermFeatures = pytest.importorskip("pyAudioAnalysis.ShortTermFeatures")
    MidTermFeatures = pytest.importorskip("pyAudioAnalysis.MidTermFeatures")
    audio = read_audio(shared_data / "ccm_audio" / "id9_s2_fi1_fu2_b0_l1_audio.wav")
    x = audio.mono().astype(np.float64) * 32768  # pyAudioAnalysis expects int16-scaled samples
    cfg = FeatureConfig(flavour="pyaudioanalysis")
    ref_st, _ = ShortTermFeatures.feature_extraction(x, SR, W, W)
    np.testing.assert_allclose(short_term_features(x, SR, config=cfg), ref_st.T, rtol=1e-6, atol=1e-10)
    mid, _, _ = MidTermFeatures.mid_feature_extraction(x, SR, SR, SR, W, W)
    np.testing.assert_allclose(clip_features(x, SR, config=cfg), mid.T.mean(axis=0), rtol=1e-6, atol=1e-10)


def test_real_ccm_clips_featurise(shared_data):
    files = sorted((shared_data / "ccm_audio").glob("*.wav"))
    assert len(files) == 3
    for f in files:
        audio = read_audio(f)
        assert audio.channels == 8 and audio.rate == SR
        feats = audio_clip_features(audio, source=f.name)
        assert feats.shape == (136,) and np.all(np.isfinite(feats))
        mel = audio_log_mel(audio, source=f.name)
        assert mel.shape[1] == 64 and np.all(np.isfinite(mel))
        # roughly 1 frame per hop
        assert abs(len(mel) - audio.duration / 0.032) < 3


def test_mel_filter_bank_closed_form():
    bank = mel_filter_bank(16000, 512, 40, 0.0, 8000.0)
    assert bank.shape == (40, 257)
    f = np.arange(257) * 16000 / 512
    mel = 2595 * np.log10(1 + f / 700)
    edges = np.linspace(0, mel[-1], 42)
    # between the first and last centre the triangles sum to 1 (a partition of unity)
    inside = (mel >= edges[1]) & (mel <= edges[-2])
    np.testing.assert_allclose(bank[:, inside].sum(axis=0), 1.0, atol=0.06)  # linear in Hz, not mel
    assert np.all(bank >= 0) and np.all(bank <= 1)


def test_log_mel_of_a_tone_peaks_at_its_band():
    cfg = MelConfig()
    x = tone(1000.0, 1.0)
    frames = log_mel_spectrogram(x, SR, config=cfg)
    n_res = int(round(1.0 * cfg.rate))
    n_fft, hop = int(round(cfg.frame * cfg.rate)), int(round(cfg.hop * cfg.rate))
    assert frames.shape == (1 + (n_res - n_fft) // hop, cfg.n_mels)
    bank = mel_filter_bank(cfg.rate, n_fft, cfg.n_mels, cfg.fmin, cfg.fmax)
    centres = np.arange(n_fft // 2 + 1)[np.argmax(bank, axis=1)] * cfg.rate / n_fft
    band = int(np.argmax(frames.mean(axis=0)))
    assert abs(centres[band] - 1000.0) <= 0.5 * np.diff(centres)[max(band - 1, 0)] + cfg.rate / n_fft
