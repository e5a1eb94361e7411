"""MFCC features: the framing contract, librosa agreement, streaming == offline."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headsync.controller.config import FeatureConfig
from headsync.controller.features import StreamingMfcc, log_energy, mfcc
from headsync.controller.stream import Stage, run_stream, split_chunks

SR = 16000
# Ours vs librosa on float64 input: the only difference is librosa's float32 mel filterbank.
# Measured max |diff| 2.7e-5 on coefficients spanning about +-600 (c0 of silence is -632).
LIBROSA_ATOL = 2e-4
STREAM_ATOL = 1e-5  # streaming == offline (docs/design.md, "Data flow")


def speechlike(n: int, seed: int = 0) -> np.ndarray:
    """Voiced harmonics with a syllable-rate envelope, noise bursts and a pause."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / SR
    f0 = 120 + 30 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / SR
    voiced = sum(np.sin(k * phase) / k for k in range(1, 12))
    env = np.clip(np.sin(2 * np.pi * 4 * t), 0, None)
    x = 0.2 * voiced * env + 0.02 * rng.standard_normal(n) * (1 - env)
    x[n // 3 : n // 3 + SR // 4] = 0.0  # a pause of digital silence
    return x


def librosa_mfcc(x: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    librosa = pytest.importorskip("librosa")
    win = round(SR * cfg.win_ms / 1000)
    mel = librosa.feature.melspectrogram(
        y=np.asarray(x, np.float64), sr=SR, n_fft=cfg.n_fft, win_length=win, hop_length=160,
        window="hann", center=True, pad_mode="constant", power=2.0, n_mels=cfg.n_mels,
        fmin=cfg.fmin_hz, fmax=cfg.fmax_hz, htk=False, norm="slaney")
    db = librosa.power_to_db(mel, ref=1.0, amin=1e-10, top_db=None)
    return librosa.feature.mfcc(S=db, n_mfcc=cfg.n_mfcc, dct_type=2, norm="ortho").T


@pytest.mark.parametrize("n", [0, 1, 159, 160, 161, 399, 400, 16000, 16001])
def test_frame_count_is_one_plus_samples_over_hop(n):
    x = speechlike(n)
    assert mfcc(x).shape == (1 + n // 160, 13)
    assert mfcc(x).dtype == np.float32
    assert log_energy(x).shape == (1 + n // 160,)


PLAIN = FeatureConfig(cmn_time_s=0.0)  # plain MFCC, as librosa computes them


@pytest.mark.parametrize("cfg", [
    PLAIN,
    FeatureConfig(n_fft=1024, n_mels=64, n_mfcc=20, fmin_hz=0.0, cmn_time_s=0.0),
    FeatureConfig(win_ms=20.0625, n_mels=26, fmax_hz=7600.0, cmn_time_s=0.0),  # 321 samples
], ids=["default", "nfft1024", "odd-window"])
def test_matches_librosa(cfg):
    x = speechlike(2 * SR + 123)
    ours = mfcc(x, cfg)
    ref = librosa_mfcc(x, cfg)
    assert ours.shape == ref.shape
    assert np.max(np.abs(ours - ref)) <= LIBROSA_ATOL


def test_matches_librosa_on_float32_input_within_float32_rounding():
    x = speechlike(SR, seed=3).astype(np.float32)
    # librosa computes the STFT of float32 input in complex64; we always work in float64.
    assert np.max(np.abs(mfcc(x, PLAIN) - librosa_mfcc(x.astype(np.float64), PLAIN))) \
        <= LIBROSA_ATOL


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 4000), seed=st.integers(0, 2**31 - 1),
       sizes=st.lists(st.integers(1, 5000), min_size=0, max_size=40))
def test_streaming_equals_offline_for_any_blocks(n, seed, sizes):
    x = speechlike(n, seed) + 0.01 * np.random.default_rng(seed).standard_normal(n)
    stage = StreamingMfcc()
    out = run_stream(stage, split_chunks(x, sizes))
    ref = mfcc(x)
    assert out.shape == ref.shape
    assert np.max(np.abs(out - ref), initial=0.0) <= STREAM_ATOL


def test_streaming_one_sample_blocks_and_one_huge_block():
    x = speechlike(1234, seed=5)
    ref = mfcc(x)
    ones = run_stream(StreamingMfcc(), [x[i : i + 1] for i in range(len(x))])
    whole = run_stream(StreamingMfcc(), [x])  # one block holding the whole signal
    np.testing.assert_allclose(ones, ref, atol=STREAM_ATOL, rtol=0)
    np.testing.assert_allclose(whole, ref, atol=STREAM_ATOL, rtol=0)


def test_streaming_energy_matches_offline_energy():
    x = speechlike(5000, seed=2)
    stage, energies = StreamingMfcc(), []
    for chunk in split_chunks(x, [77] * 100):
        stage.push(chunk)
        energies.append(stage.last_log_energy)
    stage.flush()
    energies.append(stage.last_log_energy)
    np.testing.assert_allclose(np.concatenate(energies), log_energy(x), atol=1e-4)


def test_frame_is_emitted_exactly_when_its_window_is_complete():
    """Frame t needs samples up to t*160 + 199: 12.5 ms look-ahead, no more, no less."""
    stage = StreamingMfcc()
    assert stage.lookahead_samples == 200
    assert stage.lookahead_ms == pytest.approx(12.5)
    assert stage.latency_frames == 2
    x = speechlike(2000, seed=1)
    emitted = 0
    for i in range(len(x)):
        emitted += len(stage.push(x[i : i + 1]))
        pushed = i + 1
        # frames t with t*160 + 200 <= pushed are final
        expected = 0 if pushed < 200 else (pushed - 200) // 160 + 1
        assert emitted == expected, pushed
    assert emitted + len(stage.flush()) == 1 + 2000 // 160


def test_ten_ms_blocks_give_frame_t_after_block_t_plus_1():
    stage = StreamingMfcc()
    x = speechlike(160 * 10)
    counts = [len(stage.push(b)) for b in split_chunks(x, [160] * 10)]
    assert counts == [0] + [1] * 9  # frame 0 (centre in block 0) comes with block 1


def test_flush_resets_the_stage_for_a_new_stream():
    stage = StreamingMfcc()
    a, b = speechlike(3000, 1), speechlike(2500, 2)
    run_stream(stage, split_chunks(a, [500] * 6))
    again = run_stream(stage, split_chunks(b, [333] * 8))
    np.testing.assert_allclose(again, mfcc(b), atol=STREAM_ATOL, rtol=0)


def test_frame_t_is_centred_on_sample_t_times_hop():
    """A click at sample 50*160 carries most energy in frame 50 (time 0.5 s = motion frame 50)."""
    x = np.zeros(SR)
    x[50 * 160] = 1.0
    e = log_energy(x)
    assert int(np.argmax(e)) == 50
    # symmetric window: the neighbours at +-1 hop see the click at the same window weight
    assert e[49] == pytest.approx(e[51], abs=1e-4)


def test_silence_and_sine_levels_are_what_a_user_reads():
    assert np.all(log_energy(np.zeros(SR)) == pytest.approx(-100.0))
    sil = mfcc(np.zeros(SR), PLAIN)
    assert np.all(np.isfinite(sil))
    assert np.allclose(sil, sil[0])  # silence is constant, not noise from the floor
    t = np.arange(SR) / SR
    e = log_energy(np.sin(2 * np.pi * 440 * t))
    assert np.median(e) == pytest.approx(-3.01, abs=0.05)  # full-scale sine: mean square 1/2


def test_streaming_stage_satisfies_protocol_and_rejects_multichannel():
    stage = StreamingMfcc()
    assert isinstance(stage, Stage)
    assert stage.push(np.zeros((300, 1))).shape == (1, 13)  # an (n, 1) column is mono
    with pytest.raises(ValueError, match="mono"):
        stage.push(np.zeros((10, 2)))


def test_feature_config_is_reused_not_duplicated():
    cfg = dataclasses.replace(FeatureConfig(), n_mfcc=20)
    assert mfcc(speechlike(1600), cfg).shape == (11, 20)
    assert StreamingMfcc(cfg).n_mfcc == 20


def test_microphone_level_and_colour_do_not_change_the_normalised_features():
    """A quiet, bright microphone and a loud, dull one give the regressor the same frames
    once the running mean has seen a few seconds of speech."""
    from scipy.signal import lfilter

    x = speechlike(8 * SR, seed=5)
    quiet_bright = 0.05 * lfilter([1.0, -0.6], [1.0], x)
    loud_dull = 0.9 * lfilter([1.0, 0.6], [1.0], x)
    a, b = mfcc(quiet_bright), mfcc(loud_dull)
    settled = slice(300, None)  # after 3 s (the time constant)
    plain_gap = np.abs(mfcc(quiet_bright, PLAIN) - mfcc(loud_dull, PLAIN))[settled, 0]
    gap = np.abs(a - b)[settled, 0]
    assert np.median(plain_gap) > 50.0  # 25 dB of level moves c0 by about 160
    assert np.median(gap) < 0.05 * np.median(plain_gap)


def test_running_mean_is_level_invariant_and_streams_like_offline():
    from headsync.controller.cepstral_mean import RunningCepstralMean

    x = speechlike(3 * SR + 77, seed=8)
    cfg = FeatureConfig()
    x += 1e-3 * np.random.default_rng(1).standard_normal(len(x))  # no band on the log floor
    np.testing.assert_allclose(mfcc(0.1 * x, cfg), mfcc(x, cfg), atol=0.05)
    stage = StreamingMfcc(cfg)
    rows = np.concatenate([stage.push(c) for c in np.array_split(x, 17)] + [stage.flush()])
    np.testing.assert_allclose(rows, mfcc(x, cfg), atol=2e-3)
    cmn = RunningCepstralMean(3.0, 13)
    frames, energy = np.random.default_rng(0).normal(size=(500, 13)), np.linspace(-60, -10, 500)
    parts = [cmn.push(frames[a:b], energy[a:b]) for a, b in ((0, 1), (1, 250), (250, 500))]
    np.testing.assert_allclose(np.concatenate(parts), cmn.offline(frames, energy), atol=1e-5)
