"""The audio ingest (controller/audio/ingest.py) on real recordings: FLAC, MP3, OGG/Opus and
Vorbis, rates and channel counts converted, block-wise reading equal to whole-file reading,
bad files, and ``headsync predict`` on MP3 and FLAC.

The clips are real speech from sim/assets/speech/ (sources and licences in SOURCES.md there).
"""

from __future__ import annotations

import csv
import logging

import numpy as np
import pytest
import soundfile as sf
from scipy.signal import resample_poly

from headsync.controller.audio import WavSource, open_input
from headsync.controller.audio.ingest import AudioReader, read_audio, read_conditioned
from headsync.controller.cli import main as cli_main
from headsync.controller.features import mfcc
from headsync.core.errors import InputError
from tests.helpers import REPO_ROOT

SR = 16000
SPEECH = REPO_ROOT / "sim" / "assets" / "speech"
FLAC_16K = SPEECH / "2412-153948-0000.flac"  # 16 kHz mono 16-bit
FLAC_STEREO = SPEECH / "jfk.flac"  # 44.1 kHz stereo 24-bit
MP3_24K = SPEECH / "p240_00000.mp3"  # 24 kHz mono
MP3_48K = SPEECH / "common_voice_en_651325.mp3"  # 48 kHz mono


def n_out(frames: int, rate: int) -> int:
    """Samples resample_poly makes of ``frames`` at ``rate``: ceil(frames * 16000 / rate)."""
    return -(-frames * SR // rate)


def test_libsndfile_reads_every_format_headsync_promises():
    assert {"WAV", "FLAC", "OGG", "MP3"} <= set(sf.available_formats())
    assert {"VORBIS", "OPUS"} <= set(sf.available_subtypes("OGG"))
    major, minor = (int(v) for v in sf.__libsndfile_version__.split(".")[:2])
    assert (major, minor) >= (1, 1)  # MP3 support arrived in libsndfile 1.1


def test_flac_16k_mono_is_used_as_is():
    audio, info = read_audio(FLAC_16K)
    raw, _ = sf.read(FLAC_16K, dtype="float64")
    assert (info.container, info.format, info.sample_rate, info.channels) == \
        ("FLAC", "PCM16", 16000, 1)
    assert audio.dtype == np.float32 and audio.shape == raw.shape
    np.testing.assert_allclose(audio, raw, atol=1e-7, rtol=0)  # bit-exact PCM16 -> float
    assert not any("Hz" in c for c in info.conversions)


def test_flac_44k_24bit_stereo_is_downmixed_and_resampled(caplog):
    with caplog.at_level(logging.INFO, logger="headsync.controller.audio"):
        audio, info = read_audio(FLAC_STEREO)
    assert (info.container, info.format, info.sample_rate, info.channels) == \
        ("FLAC", "PCM24", 44100, 2)
    raw, _ = sf.read(FLAC_STEREO, dtype="float64", always_2d=True)
    assert len(audio) == n_out(len(raw), 44100)  # 11 s stays 11 s
    want = resample_poly(raw.mean(axis=1), 160, 441)  # average of the channels, then 16 kHz
    np.testing.assert_allclose(audio, want, atol=1e-6, rtol=0)
    assert "44100 Hz -> 16000 Hz" in caplog.text and "2 channels -> mono" in caplog.text


@pytest.mark.parametrize("path, rate", [(MP3_24K, 24000), (MP3_48K, 48000)])
def test_mp3_is_decoded_and_resampled(path, rate):
    audio, info = read_audio(path)
    assert (info.container, info.format, info.sample_rate, info.channels) == \
        ("MP3", "MP3", rate, 1)
    decoded, _ = sf.read(path, dtype="float64")
    assert len(audio) == n_out(len(decoded), rate)
    assert info.frames == len(decoded)  # the decoded length, not the header's estimate
    assert np.sqrt(np.mean(audio**2)) > 0.01 and np.max(np.abs(audio)) <= 1.0
    assert np.isfinite(mfcc(audio)).all()


@pytest.mark.parametrize("subtype, rate, channels", [("OPUS", 48000, 2), ("VORBIS", 44100, 1)])
def test_ogg_written_by_soundfile_is_read_at_16k_mono(tmp_path, subtype, rate, channels):
    t = np.arange(rate) / rate  # 1 s
    tone = 0.4 * np.sin(2 * np.pi * 440.0 * t)
    data = np.stack([tone] * channels, axis=1)
    path = tmp_path / f"tone.{'opus' if subtype == 'OPUS' else 'ogg'}"
    sf.write(path, data, rate, format="OGG", subtype=subtype)
    audio, info = read_audio(path)
    assert (info.container, info.format, info.sample_rate, info.channels) == \
        ("OGG", subtype.capitalize(), rate, channels)
    assert abs(len(audio) - SR) <= 0.01 * SR  # 1 s (codec padding trimmed by libsndfile)
    spec = np.abs(np.fft.rfft(audio[2000:-2000] * np.hanning(len(audio) - 4000)))
    peak = np.fft.rfftfreq(len(audio) - 4000, 1 / SR)[np.argmax(spec)]
    assert peak == pytest.approx(440.0, abs=3.0)  # the pitch survives the codec and resampling
    assert np.max(np.abs(audio[2000:-2000])) == pytest.approx(0.4, abs=0.05)


# --- block-wise reading ---------------------------------------------------------------------


@pytest.mark.parametrize("path", [FLAC_STEREO, MP3_24K, MP3_48K, SPEECH / "LJ001-0001.wav"])
def test_streaming_source_gives_the_offline_samples(path):
    want = read_conditioned(path)
    src = WavSource(path, realtime=False, block_ms=10)
    blocks = list(src.blocks())
    got = np.concatenate([b.samples for b in blocks])
    assert len(got) == len(want)
    np.testing.assert_allclose(got, want, atol=2e-6, rtol=0)
    assert [b.start_sample for b in blocks] == list(range(0, len(want), 160))
    assert src.stats.samples == len(want)


def test_a_long_file_is_decoded_a_second_at_a_time(tmp_path):
    rate = 44100
    x = 0.1 * np.random.default_rng(0).standard_normal((30 * rate, 2))
    sf.write(tmp_path / "long.flac", x, rate, subtype="PCM_24")
    with AudioReader(tmp_path / "long.flac") as reader:
        sizes = [len(c) for c in reader.chunks()]
    assert len(sizes) >= 30 and max(sizes) <= 1.01 * SR  # never the whole file at once
    assert sum(sizes) == n_out(30 * rate, rate)


@pytest.mark.parametrize("channels", [1, 2])
def test_pcm16_wav_blocks_are_libsndfiles_float_samples(tmp_path, channels):
    # PCM16 WAV is read as int16 and scaled: the floats libsndfile's own conversion gives.
    x = np.random.default_rng(channels).integers(-32768, 32768, (3 * SR + 11, channels))
    x[:2] = [[-32768], [32767]]  # full scale both ways
    sf.write(tmp_path / "a.wav", x.astype(np.int16), SR, subtype="PCM_16")
    raw, _ = sf.read(tmp_path / "a.wav", dtype="float64", always_2d=True)
    with AudioReader(tmp_path / "a.wav") as reader:
        got = np.concatenate(list(reader.chunks()))
    np.testing.assert_array_equal(got, raw.mean(axis=1).astype(np.float32))
    assert raw[0, 0] == -1.0 and raw[1, 0] == 32767 / 32768


def test_nan_in_a_streamed_float_file_is_repaired_before_resampling(tmp_path, caplog):
    rate = 22050
    x = 0.3 * np.sin(2 * np.pi * 200 * np.arange(3 * rate) / rate)
    x[[10, 30000, 60000]] = [np.nan, np.inf, np.nan]  # in three different read chunks
    sf.write(tmp_path / "nan.wav", x, rate, subtype="FLOAT")
    with caplog.at_level(logging.WARNING):
        src = WavSource(tmp_path / "nan.wav", realtime=False)
        got = np.concatenate([b.samples for b in src.blocks()])
    assert np.isfinite(got).all() and src.stats.nonfinite == 3
    assert "(3 in total)" in caplog.text  # the end-of-file total, whatever the rate limit held
    np.testing.assert_allclose(got, read_conditioned(tmp_path / "nan.wav"), atol=2e-6, rtol=0)


def test_temporary_file_may_go_once_the_source_exists(tmp_path):
    path = tmp_path / "gone.flac"
    sf.write(path, 0.1 * np.ones(SR), SR)
    src = WavSource(path, realtime=False)
    path.unlink()  # as TtsSource does with its temporary WAV
    assert sum(b.n for b in src.blocks()) == SR


# --- bad files ------------------------------------------------------------------------------


@pytest.mark.parametrize("case, suffix, expect", [
    ("truncated", ".flac", "truncated"),
    ("header-only", ".flac", "unreadable FLAC file"),
    ("text", ".mp3", "unreadable MP3 file: not a readable WAV"),
    ("text", ".opus", "unreadable OGG/Opus file"),
    ("empty", ".flac", "empty file"),
    ("missing", ".mp3", "no such file"),
])
def test_bad_files_raise_input_error_naming_file_and_problem(tmp_path, case, suffix, expect):
    good = FLAC_STEREO.read_bytes()
    p = tmp_path / f"{case}{suffix}"
    if case == "truncated":
        p.write_bytes(good[: len(good) // 2])  # a download cut short
    elif case == "header-only":
        p.write_bytes(good[:100])
    elif case == "text":
        p.write_text("this is not audio\n" * 10)
    elif case == "empty":
        p.write_bytes(b"")
    for read in (read_audio, WavSource):  # at construction, before anything streams
        with pytest.raises(InputError, match=expect) as exc:
            read(p)
        assert str(p) in str(exc.value)


def test_open_input_takes_any_audio_file():
    src = open_input(str(MP3_24K), realtime=False)
    assert isinstance(src, WavSource) and src.info.container == "MP3"
    assert src.duration_s == pytest.approx(4.94, abs=0.05)
    src.close()


# --- headsync predict -----------------------------------------------------------------------


@pytest.mark.parametrize("path", [MP3_24K, FLAC_STEREO])
def test_predict_writes_motion_for_mp3_and_flac(tmp_path, capsys, path):
    out = tmp_path / "motion.csv"
    assert cli_main(["predict", str(path), str(out)]) == 0
    with out.open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["time", "rx", "ry", "rz"]
    assert len(rows) - 1 == 1 + len(read_conditioned(path)) // 160  # 100 Hz over the clip
    motion = np.array(rows[1:], dtype=float)[:, 1:]
    assert np.isfinite(motion).all() and np.ptp(motion, axis=0).max() > 0.0  # it moves
    assert "frames" in capsys.readouterr().out
