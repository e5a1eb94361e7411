"""Training augmentation: noise, rooms, microphones, levels and MP3 on speech-like audio.

The signal is a voiced-sounding test tone (150 Hz harmonics, syllable-rate bursts) with
digitally silent pauses, like the corpus's speech; no speech engine is needed.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import fftconvolve, welch

from headsync.models.training import augment as aug
from headsync.models.training.loaders import (
    AUGMENTED_TAG,
    RawCorpus,
    Recording,
    augment_corpus,
    augmented_copies,
)

SR = 16000


def speechlike(seconds: float = 6.0, seed: int = 0) -> np.ndarray:
    """Harmonic bursts at 4 syllables/s in 1 s phrases, with 0.5 s pauses of zeros."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SR)) / SR
    voice = sum(np.sin(2 * np.pi * 150 * k * t + rng.uniform(0, 6)) / k for k in range(1, 25))
    envelope = np.clip(np.sin(2 * np.pi * 4 * t), 0, None) * ((t % 1.5) < 1.0)
    return (0.3 * voice * envelope / np.abs(voice).max()).astype(np.float32)


def pauses(x: np.ndarray) -> np.ndarray:
    t = np.arange(len(x)) / SR
    return ((t % 1.5) > 1.05) & ((t % 1.5) < 1.45)


def lag(a: np.ndarray, b: np.ndarray, max_lag: int = 400) -> int:
    """Lag of b against a at the peak of the waveforms' cross-correlation (positive: b later).

    A room's direct sound, a filter's main lobe and a codec's aligned output all peak there.
    """
    corr = np.abs(fftconvolve(b.astype(np.float64), a[::-1].astype(np.float64), mode="full"))
    mid = len(a) - 1
    window = corr[mid - max_lag:mid + max_lag + 1]
    return int(np.argmax(window)) - max_lag


TRANSFORMS = {
    "noise": lambda x, rng: aug.add_noise(x, SR, rng),
    "reverb": lambda x, rng: aug.reverb(x, SR, rng),
    "colour": lambda x, rng: aug.colour(x, SR, rng),
    "gain": lambda x, rng: aug.gain(x, SR, rng),
    "mp3_like": lambda x, rng: aug.mp3_like(x, SR, rng),
    "augment": lambda x, rng: aug.augment(x, SR, rng),
}


@pytest.mark.parametrize("name", sorted(TRANSFORMS))
def test_every_transform_keeps_length_and_timing_and_is_a_function_of_its_seed(name):
    x = speechlike()
    fn = TRANSFORMS[name]
    a = fn(x, np.random.default_rng(1))
    b = fn(x, np.random.default_rng(1))
    c = fn(x, np.random.default_rng(2))
    assert a.dtype == np.float32 and a.shape == x.shape
    assert np.all(np.isfinite(a)) and np.abs(a).max() <= 1.0
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    if name != "reverb":  # a strong early reflection can outweigh the direct sound: below
        assert abs(lag(x, a)) <= 32  # at most 2 ms: the speech stays on its motion frames


def test_reverb_does_not_delay_the_direct_sound():
    click = np.zeros(SR, np.float32)
    click[1000] = 0.5
    for seed in range(5):
        y = aug.reverb(click, SR, np.random.default_rng(seed))
        assert np.abs(y[:1000]).max() < 1e-6 * y[1000] and y[1000] > 0.0  # FFT rounding only


@pytest.mark.parametrize("kind", aug.NOISE_KINDS)
@pytest.mark.parametrize("snr", [5.0, 20.0, 30.0])
def test_noise_has_the_asked_snr_against_the_speech_and_fills_the_pauses(kind, snr):
    x = speechlike()
    y = aug.add_noise(x, SR, np.random.default_rng(3), snr_db=snr, kind=kind)
    noise = y.astype(np.float64) - x
    measured = 10 * np.log10(aug.speech_power(x) / np.mean(noise ** 2))
    assert abs(measured - snr) < 1.0, (kind, measured)
    quiet = pauses(x)
    assert np.abs(x[quiet]).max() == 0.0
    # a recording's pauses are never silent: the noise is there at about its mean level
    assert np.mean(y[quiet].astype(np.float64) ** 2) > 0.1 * np.mean(noise ** 2)


def test_unknown_noise_kind_is_refused():
    with pytest.raises(ValueError, match="unknown noise kind"):
        aug.add_noise(speechlike(1.0), SR, np.random.default_rng(0), kind="rain")


def schroeder_rt60(ir: np.ndarray) -> float:
    energy = np.cumsum(ir[::-1] ** 2)[::-1]
    db = 10 * np.log10(energy / energy[0])
    t = np.arange(len(ir)) / SR
    sel = (db < -5) & (db > -25)
    return -60.0 / np.polyfit(t[sel], db[sel], 1)[0]


@pytest.mark.parametrize("rt60", [0.2, 0.5, 0.8])
def test_room_impulse_responses_decay_in_the_asked_time_and_start_with_the_direct_sound(rt60):
    for seed in range(4):
        ir = aug.room_impulse_response(SR, np.random.default_rng(seed), rt60)
        assert ir[0] == 1.0 and np.abs(ir[1:]).max() < 1.0
        assert schroeder_rt60(ir) == pytest.approx(rt60, rel=0.15)


def test_reverb_fills_the_start_of_pauses_and_keeps_the_speech_level():
    x = speechlike()
    y = aug.reverb(x, SR, np.random.default_rng(4), rt60_s=0.8)
    t = np.arange(len(x)) / SR
    just_after = ((t % 1.5) > 1.0) & ((t % 1.5) < 1.1)
    assert np.mean(y[just_after] ** 2) > 1e-4 * aug.speech_power(x)  # the room rings on
    assert 10 * np.log10(aug.speech_power(y) / aug.speech_power(x)) == pytest.approx(0.0, abs=1.0)


def band_db(x: np.ndarray, lo: float, hi: float) -> float:
    f, p = welch(x, fs=SR, nperseg=1024)
    return 10 * np.log10(p[(f >= lo) & (f < hi)].mean())


def transfer_db(x: np.ndarray, y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    f, px = welch(x, fs=SR, nperseg=1024)
    _, py = welch(y, fs=SR, nperseg=1024)
    sel = (f >= lo) & (f < hi)
    return 10 * np.log10(py[sel] / px[sel])


def test_colour_takes_away_the_lowest_band_and_keeps_the_level():
    x = np.random.default_rng(5).standard_normal(4 * SR).astype(np.float32) * 0.1
    for seed in range(10):
        y = aug.colour(x, SR, np.random.default_rng(seed))
        # high-pass at >= 80 Hz (2nd order): 30 Hz is well under the speech band's gain
        assert transfer_db(x, y, 25, 40).max() < transfer_db(x, y, 300, 3000).max() - 10.0
        assert 10 * np.log10(aug.speech_power(y) / aug.speech_power(x)) == pytest.approx(0, abs=1)


def test_colour_low_pass_reaches_down_to_telephone_bandwidth():
    x = np.random.default_rng(6).standard_normal(4 * SR).astype(np.float32) * 0.1
    drops = [band_db(y, 6000, 7500) - band_db(y, 1000, 2000)
             for y in (aug.colour(x, SR, np.random.default_rng(s)) for s in range(20))]
    assert min(drops) < -30.0  # some copies sound like a telephone (3.4-5 kHz cut-off)
    assert max(drops) > -12.0  # and some keep the full band


def test_gain_stays_in_its_range_and_rides_slowly():
    x = speechlike(20.0)
    for seed in range(5):
        y = aug.gain(x, SR, np.random.default_rng(seed))
        change = 10 * np.log10(aug.speech_power(y) / aug.speech_power(x))
        assert aug.GAIN_DB[0] - aug.RIDE_DB - 1 <= change <= aug.GAIN_DB[1] + aug.RIDE_DB + 1
    y = aug.gain(x, SR, np.random.default_rng(0), gain_db=-10.0)
    idx = np.flatnonzero(np.abs(x) > 1e-2)
    g_db = 20 * np.log10(y[idx] / x[idx])
    # a ride, not a jump: never faster than a raised cosine of 2 x RIDE_DB over 1.5 s
    slope = np.abs(np.diff(g_db)) / (np.diff(idx) / SR)
    assert slope.max() < 0.5 * np.pi * 2 * aug.RIDE_DB / 1.5 + 0.5
    assert np.ptp(g_db) > 0.1  # and it does ride


@pytest.mark.skipif(not aug.mp3_available(), reason="libsndfile here writes no MP3")
def test_mp3_round_trip_is_aligned_band_limited_and_lossy():
    x = speechlike(6.0)
    for level in (0.3, 0.9):
        y = aug.mp3(x, SR, np.random.default_rng(7), compression=level)
        assert y.shape == x.shape and lag(x, y) == 0
        snr = 10 * np.log10(np.sum(x.astype(np.float64) ** 2) / np.sum((x - y) ** 2))
        assert 5.0 < snr < 60.0, snr


def test_mp3_like_coding_is_lossy_but_keeps_the_speech():
    x = speechlike(6.0)
    y = aug.mp3_like(x, SR, np.random.default_rng(8))
    snr = 10 * np.log10(np.sum(x.astype(np.float64) ** 2) / np.sum((x - y) ** 2))
    assert 5.0 < snr < 40.0, snr
    assert np.corrcoef(np.abs(x), np.abs(y))[0, 1] > 0.9


def test_augment_chain_varies_and_leaves_empty_audio_empty():
    x = speechlike(4.0)
    outs = [aug.augment(x, SR, np.random.default_rng(s)) for s in range(6)]
    levels = [10 * np.log10(aug.speech_power(y)) for y in outs]
    assert np.ptp(levels) > 3.0  # different chains, different levels
    assert aug.augment(np.zeros(0, np.float32), SR, np.random.default_rng(0)).size == 0


# --- the loaders' copies -------------------------------------------------------------------


def recording(speaker: str, name: str, vad: bool = True) -> Recording:
    x = speechlike(3.0, seed=len(name))
    n = 1 + len(x) // 160
    motion = np.random.default_rng(0).normal(0, 0.01, (n, 3))
    v = np.asarray(np.abs(x[: n * 160:160]) > 0, dtype=bool) if vad else None
    if v is not None and len(v) < n:
        v = np.concatenate([v, np.zeros(n - len(v), dtype=bool)])
    return Recording(speaker=speaker, name=name, audio=x, motion=motion, vad=v,
                     source="csv", path=f"/c/{speaker}/{name}.csv")


def test_augmented_copies_keep_motion_and_vad_and_do_not_depend_on_order():
    rec = recording("spk01", "spk01_000")
    copies = augmented_copies(rec, 3, seed=11)
    assert [c.name for c in copies] == [f"spk01_000{AUGMENTED_TAG}{k}" for k in (1, 2, 3)]
    for c in copies:
        assert c.speaker == rec.speaker and c.audio.shape == rec.audio.shape
        assert np.array_equal(c.motion, rec.motion)
        assert np.array_equal(c.vad, rec.vad)
        assert not np.array_equal(c.audio, rec.audio)
    again = augmented_copies(rec, 2, seed=11)
    assert all(np.array_equal(a.audio, b.audio) for a, b in zip(copies, again, strict=False))
    other = augmented_copies(recording("spk01", "spk01_001"), 1, seed=11)[0]
    assert not np.array_equal(other.audio[:1000], copies[0].audio[:1000])
    assert augmented_copies(rec, 0, seed=11) == []


def test_copies_of_a_recording_without_vad_get_the_clean_audio_vad():
    rec = recording("spk01", "spk01_000", vad=False)
    copies = augmented_copies(rec, 2, seed=0)
    assert copies[0].vad is not None and len(copies[0].vad) == len(rec.motion)
    assert np.array_equal(copies[0].vad, copies[1].vad)  # from the clean audio, not the noise


def test_augment_corpus_adds_copies_to_training_only():
    recs = [recording(s, f"{s}_000") for s in ("a", "b", "c")]
    raw = RawCorpus(root="/c", name="c", recordings=recs,
                    splits={"train": ["a"], "val": ["b"], "test": ["c"]})
    out = augment_corpus(raw, 2, seed=0)
    assert [r.name for r in out.recordings][3:] == [f"a_000{AUGMENTED_TAG}1",
                                                   f"a_000{AUGMENTED_TAG}2"]
    assert out.splits == raw.splits and len(raw.recordings) == 3  # the input is untouched
    by_utt = RawCorpus(root="/c", name="c", recordings=recs,
                       splits={"train": ["a/a_000"], "val": ["b/b_000"], "test": ["c/c_000"]})
    out = augment_corpus(by_utt, 1, seed=0)
    assert out.splits["train"] == ["a/a_000", f"a/a_000{AUGMENTED_TAG}1"]
    assert out.splits["val"] == ["b/b_000"]
    with pytest.raises(Exception, match="no split"):
        augment_corpus(raw, 1, seed=0, split="dev")
