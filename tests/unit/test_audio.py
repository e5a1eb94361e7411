"""Audio sources without a sound device: WAV loading and bad files, pacing, TTS, conditioning,
resampling. (The live microphone path is in tests/system/test_mic.py.)"""

from __future__ import annotations

import builtins
import logging
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.io import wavfile
from scipy.signal import firwin, resample_poly

from headsync.controller.audio import (
    AudioSource,
    InputConditioner,
    WavSource,
    condition,
    load_wav,
    open_input,
)
from headsync.controller.audio.resample import StreamingResampler, kaiser_lowpass, ratio
from headsync.controller.config import FeatureConfig
from headsync.controller.features import log_energy, mfcc
from headsync.controller.stream import split_chunks
from headsync.core.errors import InputError, RuntimeFailure
from tests.conftest import require_executable

SR = 16000


def tone(seconds: float, rate: int = SR, freq: float = 440.0, amp: float = 0.5) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return amp * np.sin(2 * np.pi * freq * t)


def write_pcm24(path, rate: int, x: np.ndarray) -> None:
    """scipy cannot write 24-bit PCM; write the RIFF by hand. x: (n, channels) in [-1, 1)."""
    x = np.atleast_2d(x.T).T
    ints = np.clip(np.round(x * 2**23), -(2**23), 2**23 - 1).astype("<i4")
    raw = ints.view(np.uint8).reshape((*ints.shape, 4))[..., :3].tobytes()
    ch = x.shape[1]
    fmt = struct.pack("<HHIIHH", 1, ch, rate, rate * ch * 3, ch * 3, 24)
    body = b"WAVE" + b"fmt " + struct.pack("<I", 16) + fmt + b"data" + \
        struct.pack("<I", len(raw)) + raw
    path.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)


def peak_hz(x: np.ndarray, rate: int = SR) -> float:
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x))))
    return float(np.fft.rfftfreq(len(x), 1 / rate)[np.argmax(spec)])


# --- load_wav: formats and conversions ----------------------------------------------------


@pytest.mark.parametrize("kind", ["PCM8", "PCM16", "PCM24", "PCM32", "float32", "float64"])
def test_every_sample_format_loads_as_the_same_signal(tmp_path, kind):
    x = tone(0.5)
    p = tmp_path / f"{kind}.wav"
    if kind == "PCM8":
        wavfile.write(p, SR, np.round(x * 127 + 128).astype(np.uint8))
        tol = 1 / 100
    elif kind == "PCM16":
        wavfile.write(p, SR, np.round(x * 32767).astype(np.int16))
        tol = 1e-4
    elif kind == "PCM24":
        write_pcm24(p, SR, x)
        tol = 1e-6
    elif kind == "PCM32":
        wavfile.write(p, SR, np.round(x * 2**31).astype(np.int32))
        tol = 1e-6
    else:
        wavfile.write(p, SR, x.astype(kind))
        tol = 1e-7
    audio, info = load_wav(p)
    assert audio.dtype == np.float32 and audio.ndim == 1 and len(audio) == len(x)
    assert info.format == kind
    assert np.max(np.abs(audio - x)) <= tol


def test_other_rate_and_channels_are_converted_and_logged(tmp_path, caplog):
    rate = 44100
    left, right = tone(1.0, rate, 440.0, 0.4), tone(1.0, rate, 440.0, 0.2)
    p = tmp_path / "stereo44k.wav"
    write_pcm24(p, rate, np.stack([left, right], axis=1))
    with caplog.at_level(logging.INFO, logger="headsync.controller.audio"):
        audio, info = load_wav(p)
    assert (info.sample_rate, info.channels, info.format) == (44100, 2, "PCM24")
    assert len(audio) == SR  # 1 s stays 1 s
    assert peak_hz(audio) == pytest.approx(440.0, abs=2.0)  # the pitch is not misread
    assert np.max(np.abs(audio[1000:-1000])) == pytest.approx(0.3, abs=0.01)  # channel mean
    assert "44100 Hz -> 16000 Hz" in caplog.text and "2 channels -> mono" in caplog.text


def test_resampled_file_gives_the_features_of_the_16k_original(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(SR) / SR
    env = np.clip(np.sin(2 * np.pi * 3 * t), 0, 1)
    x = sum(0.1 / k * np.sin(2 * np.pi * 150 * k * t) for k in range(1, 20)) * env
    x += 1e-3 * rng.standard_normal(SR)  # a recording's noise floor (no digital silence)
    wavfile.write(tmp_path / "a.wav", 48000, resample_poly(x, 3, 1).astype(np.float32))
    audio, info = load_wav(tmp_path / "a.wav")
    assert info.sample_rate == 48000 and len(audio) == len(x)
    voiced = log_energy(x) > -40.0
    assert voiced.sum() > 30
    # Up to 7 kHz the 48 kHz copy gives the 16 kHz original's MFCC where there is speech.
    # Above that the anti-aliasing filters of the two conversions (resample_poly's Kaiser
    # FIR: -1.9 dB at 7.5 kHz, -6 dB at 8 kHz) attenuate the top two mel bands, which hold
    # only the noise floor here; that difference is the filter's, not a misread file.
    passband = FeatureConfig(fmax_hz=7000.0)
    diff = np.abs(mfcc(audio, passband)[voiced] - mfcc(x, passband)[voiced])
    assert np.max(diff) < 0.1
    # With the full band the difference stays within what two attenuated noise bands give
    # (a few dB in 2 of 40 bands spread by the DCT), far below the speech-driven spread.
    full = np.abs(mfcc(audio)[voiced] - mfcc(x)[voiced])
    assert np.max(full) < 1.5 < np.std(mfcc(x)[voiced][:, 1])


# --- load_wav: bad files ------------------------------------------------------------------


def _pcm16_bytes(tmp_path) -> bytes:
    p = tmp_path / "good.wav"
    wavfile.write(p, SR, np.round(tone(1.0) * 32767).astype(np.int16))
    return p.read_bytes()


@pytest.mark.parametrize("case, expect", [
    ("truncated", "truncated WAV"),
    ("header-only", "not a readable WAV"),
    ("empty", "empty file"),
    ("text", "not a readable WAV"),
    ("no-samples", "no audio samples"),
    ("missing", "no such file"),
])
def test_bad_files_raise_input_error_naming_file_and_problem(tmp_path, case, expect):
    good = _pcm16_bytes(tmp_path)
    p = tmp_path / f"{case}.wav"
    if case == "truncated":
        p.write_bytes(good[: len(good) // 2])  # a recorder killed mid-write
    elif case == "header-only":
        p.write_bytes(good[:30])
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "text":
        p.write_text("this is not audio\n" * 10)
    elif case == "no-samples":
        wavfile.write(p, SR, np.zeros(0, np.int16))
    with pytest.raises(InputError, match=expect) as exc:
        load_wav(p)
    assert str(p) in str(exc.value)


def test_bad_file_fails_before_anything_runs(tmp_path):
    p = tmp_path / "trunc.wav"
    p.write_bytes(_pcm16_bytes(tmp_path)[:5000])
    with pytest.raises(InputError, match=r"trunc\.wav"):
        WavSource(p)  # at construction, not deep inside the run
    with pytest.raises(InputError, match="no such file"):
        open_input(str(tmp_path / "nope.wav"))


# --- bad audio content: what reaches the pipeline ------------------------------------------


def test_nan_and_inf_in_a_float_wav_become_zeros_and_are_counted(tmp_path, caplog):
    x = tone(1.0).astype(np.float32)
    x[[100, 5000, 12000]] = [np.nan, np.inf, -np.inf]
    p = tmp_path / "nan.wav"
    wavfile.write(p, 22050, resample_poly(x, 441, 320).astype(np.float32))  # NaN + resample
    y = x.copy()
    y[[100, 5000, 12000]] = np.nan
    wavfile.write(tmp_path / "nan16k.wav", SR, y)
    with caplog.at_level(logging.WARNING):
        src = WavSource(tmp_path / "nan16k.wav", realtime=False)
        audio = np.concatenate([b.samples for b in src.blocks()])
    assert np.isfinite(audio).all()
    assert src.stats.nonfinite == 3
    assert "replaced 3 NaN/inf samples" in caplog.text
    assert np.all(np.isfinite(mfcc(audio)))


def test_nan_blocks_from_a_device_are_sanitised_streaming(caplog):
    c = InputConditioner(name="mic:test")
    blocks = [tone(0.01) for _ in range(20)]
    blocks[3][:40] = np.nan
    blocks[7][5] = np.inf
    with caplog.at_level(logging.WARNING):
        out = [c.process(b) for b in blocks]
    assert all(np.isfinite(o).all() for o in out)
    assert c.nonfinite == 41
    # rate-limited: one warning in this 0.2 s burst, not one per bad block
    assert caplog.text.count("NaN/inf") == 1


def test_clipping_is_counted_warned_and_limited(tmp_path, caplog):
    x = np.clip(3.0 * tone(1.0), -1, 1)  # hard clipped sine, as from a too-hot microphone
    wavfile.write(tmp_path / "clip.wav", SR, np.round(x * 32767).astype(np.int16))
    wavfile.write(tmp_path / "over.wav", SR, (2.0 * tone(1.0)).astype(np.float32))
    with caplog.at_level(logging.WARNING):
        src = WavSource(tmp_path / "clip.wav", realtime=False)
        list(src.blocks())
        over = WavSource(tmp_path / "over.wav", realtime=False, dc_block=False)
        y = np.concatenate([b.samples for b in over.blocks()])
    assert src.stats.clipped > 0.5 * SR  # most samples of a 3x overdriven sine sit at the rail
    assert "clipping" in caplog.text
    assert np.max(np.abs(y)) <= 1.0  # float WAV beyond full scale is limited


def test_dc_offset_is_removed_and_speech_band_kept():
    x = tone(2.0, amp=0.3) + 0.4  # a cheap USB microphone with a big DC offset
    y, counts = condition(x)
    tail = y[SR:]
    assert abs(float(np.mean(tail))) < 1e-3
    assert np.max(np.abs(tail)) == pytest.approx(0.3, rel=0.01)
    assert counts == {"nonfinite": 0, "clipped": 0}
    # the DC offset at the start causes no step (the blocker starts at the first value)
    assert np.max(np.abs(y[:400])) < 0.35


def test_silence_is_delivered_and_reported_once(tmp_path, caplog):
    wavfile.write(tmp_path / "silence.wav", SR, np.zeros(6 * SR, np.int16))
    with caplog.at_level(logging.WARNING):
        src = WavSource(tmp_path / "silence.wav", realtime=False)
        audio = np.concatenate([b.samples for b in src.blocks()])
    assert len(audio) == 6 * SR and not audio.any()
    assert caplog.text.count("no signal for 5 s") == 1
    feats = mfcc(audio)
    assert np.isfinite(feats).all() and np.allclose(feats, feats[0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sizes=st.lists(st.integers(1, 3000), max_size=20))
def test_conditioning_streaming_equals_offline(seed, sizes):
    rng = np.random.default_rng(seed)
    x = 0.2 * rng.standard_normal(4000) + 0.1
    x[rng.integers(0, 4000, 5)] = np.nan
    ref, _ = condition(x)
    c = InputConditioner()
    out = np.concatenate([c.process(b) for b in split_chunks(x, sizes)])
    np.testing.assert_allclose(out, ref, atol=1e-6, rtol=0)


# --- streaming resampler ------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(rate=st.sampled_from([8000, 22050, 32000, 44100, 48000]), n=st.integers(0, 3000),
       sizes=st.lists(st.integers(1, 4000), max_size=30), seed=st.integers(0, 1000))
def test_streaming_resampler_equals_resample_poly(rate, n, sizes, seed):
    x = np.random.default_rng(seed).standard_normal(n)
    r = StreamingResampler(rate, SR)
    out = [r.push(c) for c in split_chunks(x, sizes)] + [r.flush()]
    y = np.concatenate(out)
    up, down = ratio(rate, SR)
    ref = resample_poly(x, up, down) if n else np.zeros(0)
    assert len(y) == len(ref)
    np.testing.assert_allclose(y, ref, atol=1e-9, rtol=0)


@pytest.mark.parametrize("max_rate", [2, 3, 6, 147, 320, 441, 640])
def test_the_resampling_filter_is_scipys_firwin_bit_for_bit(max_rate):
    half = 10 * max_rate  # resample_poly's filter for a conversion whose larger factor this is
    want = firwin(2 * half + 1, 1.0 / max_rate, window=("kaiser", 5.0))
    np.testing.assert_array_equal(kaiser_lowpass(2 * half + 1, 1.0 / max_rate), want)


# 48 and 44.1 kHz compute each phase over a strided view, 11.025 kHz (640 phases) gathers
# them; 22.05 kHz does either, depending on the block.
@pytest.mark.parametrize("rate", [48000, 44100, 22050, 11025, 8000])
def test_streaming_resampler_gives_the_same_floats_for_any_blocks(rate):
    rng = np.random.default_rng(rate)
    x = rng.standard_normal(5 * rate)
    whole = StreamingResampler(rate, SR)
    want = np.concatenate([whole.push(x), whole.flush()])
    for sizes in ([rate] * 5, [1, 2, 3, 500, 7] * 2000, rng.integers(1, 2 * rate, 12).tolist()):
        r = StreamingResampler(rate, SR)
        got = np.concatenate([r.push(c) for c in split_chunks(x, sizes)] + [r.flush()])
        np.testing.assert_array_equal(got, want)


# --- WavSource pacing ---------------------------------------------------------------------


def test_fast_source_yields_every_sample_with_synthesised_times(tmp_path):
    x = tone(1.234)
    wavfile.write(tmp_path / "a.wav", SR, x.astype(np.float32))
    src = WavSource(tmp_path / "a.wav", realtime=False, block_ms=10, dc_block=False)
    assert isinstance(src, AudioSource)
    blocks = list(src.blocks())
    assert [b.start_sample for b in blocks] == list(range(0, len(x), 160))
    assert all(b.t_capture == b.start_sample / SR for b in blocks)
    np.testing.assert_allclose(np.concatenate([b.samples for b in blocks]), x, atol=1e-7)
    assert src.stats.blocks == len(blocks) and src.stats.samples == len(x)


def test_realtime_source_is_paced_on_the_monotonic_clock(tmp_path):
    wavfile.write(tmp_path / "a.wav", SR, tone(0.6).astype(np.float32))
    src = WavSource(tmp_path / "a.wav", realtime=True, block_ms=20)
    t0 = time.monotonic()
    arrivals = []
    for b in src.blocks():
        arrivals.append((time.monotonic(), b))
    elapsed = time.monotonic() - t0
    assert elapsed == pytest.approx(0.6, abs=0.05)
    lateness = np.array([now - (b.t_capture + b.duration_s) for now, b in arrivals])
    # never delivered before its last sample "arrived"; late only by scheduling noise (the
    # two cores are shared, hence the loose bound on the worst block)
    assert lateness.min() >= -1e-4
    assert np.median(lateness) < 0.005 and lateness.max() < 0.05
    caps = np.array([b.t_capture for _, b in arrivals])
    np.testing.assert_allclose(np.diff(caps), 0.02, atol=1e-9)


def test_close_stops_a_running_source(tmp_path):
    wavfile.write(tmp_path / "a.wav", SR, tone(5.0).astype(np.float32))
    with WavSource(tmp_path / "a.wav", realtime=True) as src:
        n = 0
        for _ in src.blocks():
            n += 1
            if n == 5:
                src.close()
    assert n == 5


# --- text-to-speech -----------------------------------------------------------------------


def test_tts_source_speaks_text():
    require_executable("espeak-ng")
    src = open_input("tts:Hello, I am a robot head and I nod when I talk.", realtime=False)
    audio = np.concatenate([b.samples for b in src.blocks()])
    assert 1.5 < len(audio) / SR < 6.0
    assert src.info.sample_rate == 22050  # espeak-ng's rate, converted on input
    assert np.sqrt(np.mean(audio**2)) > 0.01  # speech, not silence
    assert src.stats.nonfinite == 0


def test_tts_errors_say_what_is_wrong(monkeypatch):
    require_executable("espeak-ng")
    from headsync.controller.audio import tts

    with pytest.raises(InputError, match="empty"):
        tts.TtsSource("   ")
    with pytest.raises(InputError, match="voice 'zzvoice'"):
        tts.TtsSource("hello", voice="zzvoice")
    monkeypatch.setattr(tts.shutil, "which", lambda name: None)
    with pytest.raises(RuntimeFailure, match="apt-get install espeak-ng"):
        tts.TtsSource("hello")


def test_text_starting_with_a_dash_is_spoken_not_parsed():
    require_executable("espeak-ng")
    from headsync.controller.audio.tts import TtsSource

    assert TtsSource("-v is not an option here", realtime=False).duration_s > 0.5


# --- microphone without PortAudio ---------------------------------------------------------


def test_missing_portaudio_says_what_to_install(monkeypatch):
    from headsync.controller.audio import mic

    real_import = builtins.__import__

    def no_portaudio(name, *args, **kwargs):
        if name == "sounddevice":
            raise OSError("PortAudio library not found")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(__import__("sys").modules, "sounddevice", raising=False)
    monkeypatch.setattr(builtins, "__import__", no_portaudio)
    with pytest.raises(RuntimeFailure, match="apt-get install libportaudio2"):
        mic.MicSource()
