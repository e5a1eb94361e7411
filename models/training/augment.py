"""Training augmentation: what real recordings bring that synthesised speech does not have.

The corpus is speech from espeak-ng, flite and festival in a quiet, dry, digital room: its
pauses are a faint noise floor, its level is steady, its spectrum is the engine's. People's
recordings have background noise (in the pauses too), room reverberation, a microphone's
colouring and bandwidth, level changes and often MP3 coding. A model that never heard
those takes them for speech (it moves the head in noisy pauses) or for a different voice.
Each transform here adds one of them to 16 kHz mono float audio; :func:`augment` applies a
random chain. All are pure functions of their arguments and the Generator's state, and keep
the audio's length and timing (no transform shifts the speech against its motion), so an
augmented copy keeps the clean recording's head motion and voice activity.
"""

from __future__ import annotations

import io
from collections.abc import Callable

import numpy as np
from scipy.signal import butter, fftconvolve, sosfilt

NOISE_KINDS = ("white", "pink", "babble", "hum")
SNR_DB = (5.0, 30.0)          # speech level over noise level
RT60_S = (0.2, 0.8)           # reverberation time of the synthetic rooms
LOWPASS_HZ = (3400.0, 8000.0)  # telephone band .. full band at 16 kHz
HIGHPASS_HZ = (80.0, 300.0)
TILT_DB_PER_OCTAVE = (-2.0, 2.0)
GAIN_DB = (-30.0, 0.0)
RIDE_DB = 6.0                  # largest slow gain ride (peak deviation)
MP3_COMPRESSION = (0.3, 0.95)  # libsndfile's MP3 compression level: ~100 kbps .. ~16 kbps
SPEECH_RANGE_DB = 30.0         # frames within this of the 95th-percentile level are speech


def _frame_power(audio: np.ndarray, hop: int = 160) -> np.ndarray:
    n = len(audio) // hop
    if n == 0:
        return np.array([np.mean(np.square(audio, dtype=np.float64)) + 1e-20])
    x = audio[:n * hop].astype(np.float64).reshape(n, hop)
    return np.mean(np.square(x), axis=1) + 1e-20


def speech_power(audio: np.ndarray) -> float:
    """Mean power of the speaking frames (10 ms, within 30 dB of the 95th percentile).

    The SNR of :func:`add_noise` is relative to this, not to the whole file's power, so a
    file with long pauses gets the same noise as a file that talks all the time.
    """
    power = _frame_power(audio)
    db = 10.0 * np.log10(power)
    return float(np.mean(power[db >= np.percentile(db, 95) - SPEECH_RANGE_DB]))


def _unit(x: np.ndarray) -> np.ndarray:
    return x / (np.sqrt(np.mean(np.square(x))) + 1e-20)


def _pink(n: int, rng: np.random.Generator) -> np.ndarray:
    """1/f noise: white noise shaped by 1/sqrt(f) in the frequency domain."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.arange(len(spec), dtype=float)
    spec[1:] /= np.sqrt(f[1:])
    spec[0] = 0.0
    return np.fft.irfft(spec, n)


def _babble(audio: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Several talkers at once: time-reversed, circularly shifted copies of the speech.

    Reversed speech keeps a voice's spectrum and syllable rhythm but says nothing, and its
    loud stretches fall anywhere, pauses included, as a room full of people does.
    """
    n = len(audio)
    rev = audio[::-1].astype(np.float64)
    talkers = int(rng.integers(3, 8))
    out = np.zeros(n)
    for _ in range(talkers):
        out += np.roll(rev, int(rng.integers(0, n))) * rng.uniform(0.5, 1.0)
    return out


def _hum(n: int, sr: int, rng: np.random.Generator) -> np.ndarray:
    """Mains hum: 50 or 60 Hz and its harmonics, drifting a little in frequency."""
    f0 = float(rng.choice([50.0, 60.0])) * (1.0 + rng.uniform(-0.003, 0.003))
    t = np.arange(n) / sr
    out = np.zeros(n)
    for k in range(1, int(rng.integers(3, 9))):
        if k * f0 >= sr / 2:
            break
        phase = rng.uniform(0.0, 2.0 * np.pi)
        out += rng.uniform(0.2, 1.0) / k * np.sin(2.0 * np.pi * k * f0 * t + phase)
    return out


def add_noise(audio: np.ndarray, sr: int, rng: np.random.Generator, snr_db: float | None = None,
              kind: str | None = None) -> np.ndarray:
    """Add stationary-ish background noise at ``snr_db`` below the speech level.

    The noise runs through the whole file, pauses included (a recording's pauses are never
    silent), and its level drifts slowly by a few dB.

    Args:
        audio: 16 kHz (any ``sr``) mono float samples.
        sr: sample rate in Hz.
        rng: random generator.
        snr_db: speech-to-noise ratio in dB; drawn from ``SNR_DB`` when None.
        kind: one of ``NOISE_KINDS``; drawn when None.

    Returns:
        The noisy audio (float32, same length).

    Raises:
        ValueError: an unknown ``kind``.
    """
    kind = kind if kind is not None else str(rng.choice(NOISE_KINDS))
    snr = float(rng.uniform(*SNR_DB)) if snr_db is None else float(snr_db)
    n = len(audio)
    makers: dict[str, Callable[[], np.ndarray]] = {
        "white": lambda: rng.standard_normal(n),
        "pink": lambda: _pink(n, rng),
        "babble": lambda: _babble(audio, rng),
        "hum": lambda: _hum(n, sr, rng),
    }
    if kind not in makers:
        raise ValueError(f"unknown noise kind {kind!r} (known: {', '.join(NOISE_KINDS)})")
    # unit power after the level drift too, so that the SNR is the one asked for
    noise = _unit(_unit(makers[kind]()) * _slow_gain(n, sr, rng, 3.0))
    level = np.sqrt(speech_power(audio) / 10.0 ** (snr / 10.0))
    return (audio + level * noise).astype(np.float32)


def room_impulse_response(sr: int, rng: np.random.Generator, rt60_s: float | None = None
                          ) -> np.ndarray:
    """A synthetic room: direct sound, a few early reflections and a decaying noise tail.

    The tail's energy falls by 60 dB in ``rt60_s`` and its high frequencies die sooner (air
    and wall absorption: a one-pole low-pass whose cut-off falls along the tail). The direct
    sound is the first sample, so convolving does not delay the speech.
    """
    rt60 = float(rng.uniform(*RT60_S)) if rt60_s is None else float(rt60_s)
    n = int(1.2 * rt60 * sr)  # a little beyond -60 dB, so the decay is whole
    t = np.arange(n) / sr
    tail = rng.standard_normal(n) * 10.0 ** (-3.0 * t / rt60)  # -60 dB at rt60
    # darken the tail progressively: blend towards a low-passed copy (of the same power, so
    # that the decay rate stays) as it decays
    sos = butter(2, rng.uniform(1500.0, 4000.0), fs=sr, output="sos")
    dark = sosfilt(sos, tail)
    dark *= np.sqrt(np.sum(tail ** 2) / max(float(np.sum(dark ** 2)), 1e-30))
    blend = np.clip(t / rt60, 0.0, 1.0)
    tail = (1.0 - blend) * tail + blend * dark
    onset = int(rng.uniform(0.003, 0.015) * sr)  # first reflection 1-5 m of extra path
    tail[:onset] = 0.0
    for _ in range(int(rng.integers(2, 7))):  # early reflections
        k = int(rng.uniform(0.002, 0.05) * sr)
        if k < n:
            tail[k] += rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.7)
    drr_db = rng.uniform(-3.0, 10.0)  # direct-to-reverberant ratio
    ir = tail / (np.sqrt(np.sum(tail ** 2)) + 1e-20) * 10.0 ** (-drr_db / 20.0)
    ir[0] = 1.0
    return ir


def reverb(audio: np.ndarray, sr: int, rng: np.random.Generator, rt60_s: float | None = None
           ) -> np.ndarray:
    """Convolve with :func:`room_impulse_response`, keep the length and the speech level."""
    ir = room_impulse_response(sr, rng, rt60_s)
    wet = fftconvolve(audio.astype(np.float64), ir)[:len(audio)]
    scale = np.sqrt(speech_power(audio) / max(speech_power(wet), 1e-20))
    return (wet * scale).astype(np.float32)


def colour(audio: np.ndarray, sr: int, rng: np.random.Generator) -> np.ndarray:
    """A microphone and a channel: spectral tilt, a resonance, high-pass and low-pass.

    The tilt (``TILT_DB_PER_OCTAVE`` about 1 kHz, flat below 100 Hz) and one broad peak or
    dip of up to 6 dB
    are applied in the frequency domain; the band edges are causal Butterworth filters as
    in real equipment (their delay is a few ms at most: well inside a 10 ms frame).
    """
    n = len(audio)
    spec = np.fft.rfft(audio.astype(np.float64))
    f = np.fft.rfftfreq(n, 1.0 / sr)
    # the tilt stops at 100 Hz: below, the high-pass decides (no +10 dB rumble boosts)
    octaves = np.log2(np.maximum(f, 100.0) / 1000.0)
    gain_db = rng.uniform(*TILT_DB_PER_OCTAVE) * octaves
    centre = np.log2(rng.uniform(300.0, 5000.0) / 1000.0)
    width = rng.uniform(0.3, 1.0)  # octaves
    gain_db += rng.uniform(-6.0, 6.0) * np.exp(-0.5 * ((octaves - centre) / width) ** 2)
    out = np.fft.irfft(spec * 10.0 ** (gain_db / 20.0), n)
    hp = butter(2, rng.uniform(*HIGHPASS_HZ), btype="highpass", fs=sr, output="sos")
    out = sosfilt(hp, out)
    cut = rng.uniform(*LOWPASS_HZ)
    if cut < 0.95 * sr / 2:  # at 16 kHz a cut near 8 kHz is the full band already
        lp = butter(6, cut, fs=sr, output="sos")
        out = sosfilt(lp, out)
    scale = np.sqrt(speech_power(audio) / max(speech_power(out), 1e-20))
    return (out * scale).astype(np.float32)


def _slow_gain(n: int, sr: int, rng: np.random.Generator, max_db: float) -> np.ndarray:
    """A smooth random gain curve (linear), within +-``max_db``, changing over seconds.

    Random levels every 1.5-5 s joined by raised-cosine ramps (smooth, no clicks).
    """
    spacing = rng.uniform(1.5, 5.0) * sr
    knots = int(n / spacing) + 2
    db = rng.uniform(-max_db, max_db, knots)
    pos = np.arange(n) / spacing
    i = np.minimum(pos.astype(int), knots - 2)
    u = pos - i
    curve = db[i] + (db[i + 1] - db[i]) * 0.5 * (1.0 - np.cos(np.pi * u))
    return 10.0 ** (curve / 20.0)


def gain(audio: np.ndarray, sr: int, rng: np.random.Generator, gain_db: float | None = None
         ) -> np.ndarray:
    """Scale the level by ``gain_db`` (drawn from ``GAIN_DB``) with slow gain rides.

    Rides are the speaker moving towards and away from the microphone, or an automatic gain
    control: up to ``RIDE_DB`` over a few seconds. The result is clipped to [-1, 1] as a
    converter would.
    """
    g = float(rng.uniform(*GAIN_DB)) if gain_db is None else float(gain_db)
    ride = _slow_gain(len(audio), sr, rng, rng.uniform(0.0, RIDE_DB))
    return np.clip(audio * 10.0 ** (g / 20.0) * ride, -1.0, 1.0).astype(np.float32)


def mp3_available() -> bool:
    """Whether libsndfile (through soundfile) writes MP3 here (libsndfile >= 1.1)."""
    import soundfile

    return "MP3" in soundfile.available_formats()


def _align(coded: np.ndarray, audio: np.ndarray, max_lag: int = 2400) -> np.ndarray:
    """``coded`` shifted so that it lines up with ``audio`` (the codec's delay), same length.

    The encoder and decoder add a delay (none, or about 1100 samples at low bit rates);
    it is found by cross-correlation over the loudest second and removed.
    """
    n = len(audio)
    if n < 4 * max_lag:
        return np.resize(coded, n) if len(coded) != n else coded
    power = np.convolve(np.square(audio), np.ones(1600), mode="valid")
    start = int(np.clip(np.argmax(power), 0, n - 2 * max_lag - 16000))
    ref = audio[start:start + 16000].astype(np.float64)
    seg = coded[start:start + 16000 + max_lag].astype(np.float64)
    corr = fftconvolve(seg, ref[::-1], mode="valid")
    lag = int(np.argmax(corr[:max_lag + 1]))
    out = coded[lag:lag + n]
    return np.pad(out, (0, n - len(out))) if len(out) < n else out


def mp3(audio: np.ndarray, sr: int, rng: np.random.Generator,
        compression: float | None = None) -> np.ndarray:
    """MP3 (MPEG Layer III) round trip through libsndfile's LAME encoder and mpg123 decoder.

    ``compression`` is libsndfile's level 0..1 (drawn from ``MP3_COMPRESSION``; at 16 kHz
    about 100 kbps .. 16 kbps, constant or variable bit rate). Where libsndfile cannot write
    MP3, :func:`mp3_like` stands in.
    """
    if not mp3_available():
        return mp3_like(audio, sr, rng)
    import soundfile

    level = float(rng.uniform(*MP3_COMPRESSION)) if compression is None else float(compression)
    mode = "CONSTANT" if rng.random() < 0.5 else "VARIABLE"
    buf = io.BytesIO()
    x = np.clip(audio, -1.0, 1.0).astype(np.float32)
    soundfile.write(buf, x, sr, format="MP3", subtype="MPEG_LAYER_III",
                    compression_level=level, bitrate_mode=mode)
    buf.seek(0)
    coded, _ = soundfile.read(buf, dtype="float32")
    return _align(coded.reshape(len(coded), -1)[:, 0], x).astype(np.float32)


def mp3_like(audio: np.ndarray, sr: int, rng: np.random.Generator) -> np.ndarray:
    """An approximation of low-bit-rate perceptual coding, numpy only.

    Short-time spectra (32 ms, half overlap) lose everything above a cut-off of 5-8 kHz,
    and every bin is quantised with a step proportional to the level of its band (so the
    coding noise sits 12-25 dB under the signal, as a perceptual coder's does); bins under
    half a step become zero (the "spectral holes" of low bit rates).
    """
    n_fft, hop = 512, 256
    x = audio.astype(np.float64)
    pad = (-len(x)) % hop + n_fft
    xp = np.pad(x, (hop, pad))
    window = np.sqrt(np.hanning(n_fft + 1)[:-1])  # sqrt-Hann at half overlap: exact overlap-add
    starts = np.arange(0, len(xp) - n_fft + 1, hop)
    frames = xp[starts[:, None] + np.arange(n_fft)[None, :]] * window
    spec = np.fft.rfft(frames, axis=1)
    f = np.fft.rfftfreq(n_fft, 1.0 / sr)
    spec[:, f > rng.uniform(5000.0, 8000.0)] = 0.0
    snr = rng.uniform(12.0, 25.0)
    bands = np.array_split(np.arange(spec.shape[1]), 24)
    for idx in bands:
        level = np.sqrt(np.mean(np.abs(spec[:, idx]) ** 2, axis=1, keepdims=True)) + 1e-12
        step = level * 10.0 ** (-snr / 20.0) * np.sqrt(12.0)
        band = spec[:, idx]
        spec[:, idx] = (np.round(band.real / step) + 1j * np.round(band.imag / step)) * step
    frames = np.fft.irfft(spec, n_fft, axis=1) * window
    out = np.zeros(len(xp))
    np.add.at(out, starts[:, None] + np.arange(n_fft)[None, :], frames)
    return out[hop:hop + len(x)].astype(np.float32)


# (transform, probability) in the order of a recording's signal path: the room, the
# background, the microphone and channel, the level, the coding.
CHAIN: tuple[tuple[str, float], ...] = (("reverb", 0.5), ("noise", 0.8), ("colour", 0.7),
                                        ("gain", 0.8), ("mp3", 0.3))


def augment(audio: np.ndarray, sr: int, rng: np.random.Generator) -> np.ndarray:
    """A random chain of the transforms above, each with its probability in ``CHAIN``.

    Args:
        audio: mono float samples in [-1, 1] (16 kHz in training).
        sr: sample rate in Hz.
        rng: random generator; the result is a pure function of its state and the audio.

    Returns:
        float32 samples of the same length, aligned with the input (same speech timing).
    """
    transforms: dict[str, Callable[[np.ndarray], np.ndarray]] = {
        "reverb": lambda x: reverb(x, sr, rng),
        "noise": lambda x: add_noise(x, sr, rng),
        "colour": lambda x: colour(x, sr, rng),
        "gain": lambda x: gain(x, sr, rng),
        "mp3": lambda x: mp3(x, sr, rng),
    }
    out = np.asarray(audio, dtype=np.float32)
    if out.size == 0:
        return out.copy()
    for name, prob in CHAIN:
        if rng.random() < prob:
            out = transforms[name](out)
    return np.clip(out, -1.0, 1.0).astype(np.float32)
