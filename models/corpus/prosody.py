"""Acoustic events of an utterance, measured from its audio at the 100 Hz motion frame rate.

Head gestures follow the prosody of speech: nods fall on pitch accents, posture shifts come
at phrase boundaries, the head is calmer in pauses. This module finds those events from the
waveform alone (not from the synthesiser's text), so the coupling between motion and audio is
the kind a regressor on MFCCs can pick up:

- loudness envelope (25 ms RMS, dB),
- voicing and F0 (normalised autocorrelation over 40 ms),
- syllable nuclei: peaks of the 300-2500 Hz band energy, smoothed below syllable rate,
- pitch accents: the strongest nuclei by energy and pitch excursion, spaced >= 300 ms,
- phrases: stretches of speech between pauses of at least 200 ms.

Frame ``t`` is centred on sample ``t * 160`` like the MFCC frames (``controller.features``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, find_peaks, sosfiltfilt

from headsync.core.rates import FRAME_RATE_HZ, HOP_SAMPLES, SAMPLE_RATE_HZ

MIN_PAUSE_S = 0.2   # a silence this long separates phrases
MIN_PHRASE_S = 0.15  # shorter bursts are clicks, not phrases
F0_MIN_HZ, F0_MAX_HZ = 60.0, 400.0


@dataclass
class Prosody:
    """Per-frame tracks and event lists of one utterance (frames at 100 Hz).

    Attributes:
        loudness_db: (n,) 25 ms RMS level in dB re full scale.
        band_db: (n,) smoothed 300-2500 Hz band energy in dB.
        voiced: (n,) bool voicing decision.
        f0_hz: (n,) fundamental frequency, 0 where unvoiced.
        active: (n,) bool speech activity from the energy (pauses < 200 ms bridged).
        phrases: (start, stop) frame ranges of phrases, stop exclusive.
        nuclei: frame indices of syllable nuclei.
        nucleus_strength: (len(nuclei),) prominence score in [0, 1].
        accents: frame indices of pitch accents (a subset of nuclei).
        accent_strength: (len(accents),) in [0, 1].
    """

    loudness_db: np.ndarray
    band_db: np.ndarray
    voiced: np.ndarray
    f0_hz: np.ndarray
    active: np.ndarray
    phrases: list[tuple[int, int]]
    nuclei: np.ndarray
    nucleus_strength: np.ndarray
    accents: np.ndarray
    accent_strength: np.ndarray

    @property
    def n_frames(self) -> int:
        """Number of 100 Hz frames the prosody covers."""
        return len(self.loudness_db)


def _frames(x: np.ndarray, n_frames: int, win: int, first: int = 0) -> np.ndarray:
    """Windows of ``win`` samples centred on t*HOP for t in [first, n_frames), zero padded."""
    pad = win // 2
    xp = np.concatenate([np.zeros(pad, x.dtype), x, np.zeros(pad + win, x.dtype)])
    idx = np.arange(first, n_frames)[:, None] * HOP_SAMPLES + np.arange(win)[None, :]
    return xp[idx]


def loudness_db(audio: np.ndarray, n_frames: int, win: int = 400) -> np.ndarray:
    """25 ms RMS level per frame in dB (floor -120 dB)."""
    fr = _frames(audio.astype(np.float64), n_frames, win)
    return 10.0 * np.log10(np.mean(fr ** 2, axis=1) + 1e-12)


def band_energy_db(audio: np.ndarray, n_frames: int, lo_hz: float = 300.0,
                   hi_hz: float = 2500.0, smooth_hz: float = 12.0) -> np.ndarray:
    """Energy in the vowel formant band, smoothed below syllable-rate modulation, in dB."""
    sos = butter(4, [lo_hz, hi_hz], btype="bandpass", fs=SAMPLE_RATE_HZ, output="sos")
    power = sosfiltfilt(sos, audio.astype(np.float64)) ** 2
    # Average power per hop, then a zero-phase low-pass at frame rate keeps nuclei as peaks.
    n = len(power) // HOP_SAMPLES
    hop_power = np.zeros(n_frames)
    hop_power[:n] = power[:n * HOP_SAMPLES].reshape(n, HOP_SAMPLES).mean(axis=1)
    sos_s = butter(2, smooth_hz, fs=FRAME_RATE_HZ, output="sos")
    smooth = sosfiltfilt(sos_s, hop_power) if n_frames > 15 else hop_power
    return 10.0 * np.log10(np.maximum(smooth, 0.0) + 1e-12)


def pitch_track(audio: np.ndarray, n_frames: int, win: int = 640,
                threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """F0 and voicing per frame from the normalised autocorrelation of 40 ms windows.

    Returns:
        (f0_hz, voiced): F0 is 0 where unvoiced.
    """
    lag_min = int(SAMPLE_RATE_HZ / F0_MAX_HZ)
    lag_max = int(SAMPLE_RATE_HZ / F0_MIN_HZ)
    nfft = 1 << int(np.ceil(np.log2(2 * win)))
    f0 = np.zeros(n_frames)
    voiced = np.zeros(n_frames, dtype=bool)
    hann = np.hanning(win)
    # Autocorrelation of the window itself, to undo the taper's bias towards short lags.
    w_ac = np.fft.irfft(np.abs(np.fft.rfft(hann, nfft)) ** 2)[:lag_max + 2]
    w_ac /= w_ac[0]
    audio = np.asarray(audio, dtype=np.float64)
    block = 2000  # frames per block keeps memory small on long files
    for b0 in range(0, n_frames, block):
        b1 = min(n_frames, b0 + block)
        fr = _frames(audio, b1, win, first=b0)
        fr = (fr - fr.mean(axis=1, keepdims=True)) * hann
        ac = np.fft.irfft(np.abs(np.fft.rfft(fr, nfft, axis=1)) ** 2, axis=1)[:, :lag_max + 2]
        energy = ac[:, 0] + 1e-12
        r = ac / energy[:, None] / w_ac[None, :]
        seg = r[:, lag_min:lag_max + 1]
        best = np.argmax(seg, axis=1)
        peak = seg[np.arange(len(seg)), best]
        lag = best + lag_min
        # Parabolic interpolation of the peak for sub-sample lag.
        inner = (lag > lag_min) & (lag < lag_max)
        rows = np.arange(len(seg))
        y0 = r[rows, np.maximum(lag - 1, 0)]
        y1 = r[rows, lag]
        y2 = r[rows, np.minimum(lag + 1, lag_max + 1)]
        denom = y0 - 2 * y1 + y2
        shift = np.where(inner & (np.abs(denom) > 1e-9), 0.5 * (y0 - y2) / np.where(
            np.abs(denom) > 1e-9, denom, 1.0), 0.0)
        v = peak > threshold
        voiced[b0:b1] = v
        f0[b0:b1] = np.where(v, SAMPLE_RATE_HZ / (lag + shift), 0.0)
    return f0, voiced


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of runs of True."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[0::2].tolist(), d[1::2].tolist(), strict=True))


def speech_regions(level_db: np.ndarray, rel_db: float = -40.0,
                   min_pause_s: float = MIN_PAUSE_S) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Activity mask and phrases from a loudness track: pauses >= ``min_pause_s`` split.

    The threshold is relative to the file's loud frames (95th percentile), and never below
    the noise floor (10th percentile) plus 10 dB, so a noise floor is not taken for speech.
    """
    ref = np.percentile(level_db, 95)
    floor = np.percentile(level_db, 10)
    on = level_db > max(ref + rel_db, floor + 10.0)
    active = on.copy()
    min_pause = round(min_pause_s * FRAME_RATE_HZ)
    for start, stop in _runs(~on):
        if stop - start < min_pause and start > 0 and stop < len(on):
            active[start:stop] = True  # a short gap inside a phrase
    phrases = [(a, b) for a, b in _runs(active) if b - a >= MIN_PHRASE_S * FRAME_RATE_HZ]
    active[:] = False
    for a, b in phrases:
        active[a:b] = True
    return active, phrases


def analyse(audio: np.ndarray, accent_fraction: float = 0.3,
            min_accent_gap_s: float = 0.4) -> Prosody:
    """Measure loudness, voicing, F0, nuclei, accents and phrases of 16 kHz ``audio``.

    Args:
        audio: float samples at 16 kHz.
        accent_fraction: about this share of a phrase's nuclei become accents.
        min_accent_gap_s: accents closer than this to a stronger one are dropped.

    Returns:
        The :class:`Prosody` of the utterance, with ``1 + len(audio) // 160`` frames.
    """
    audio = np.asarray(audio, dtype=np.float64)
    n = 1 + len(audio) // HOP_SAMPLES
    level = loudness_db(audio, n)
    band = band_energy_db(audio, n)
    f0, voiced = pitch_track(audio, n)
    active, phrases = speech_regions(level)
    voiced &= active
    f0 = np.where(voiced, f0, 0.0)

    peaks, props = find_peaks(band, distance=int(0.1 * FRAME_RATE_HZ), prominence=3.0)
    # A nucleus is a band-energy peak in speech with voicing within +-30 ms (a vowel).
    near_voiced = np.convolve(voiced.astype(float), np.ones(7), mode="same") > 0
    keep = active[peaks] & near_voiced[peaks]
    peaks, prominence = peaks[keep], props["prominences"][keep]

    strength = np.zeros(len(peaks))
    accents: list[int] = []
    accent_strength: list[float] = []
    for a, b in phrases:
        sel = np.flatnonzero((peaks >= a) & (peaks < b))
        if sel.size == 0:
            continue
        p = peaks[sel]
        loud = band[p] - np.max(band[a:b])  # dB below the phrase's loudest point
        semis = np.zeros(len(p))
        vf = f0[a:b][f0[a:b] > 0]
        if vf.size:
            ref = np.median(vf)
            # Highest F0 within +-40 ms of the nucleus, in semitones above the phrase median.
            for j, t in enumerate(p):
                w = f0[max(a, t - 4):min(b, t + 5)]
                w = w[w > 0]
                if w.size:
                    semis[j] = 12.0 * np.log2(w.max() / ref)
        score = loud / 6.0 + semis / 3.0 + np.minimum(prominence[sel], 15.0) / 10.0
        lo, hi = score.min(), score.max()
        strength[sel] = (score - lo) / (hi - lo) if hi > lo else 1.0
        n_acc = max(1, round(accent_fraction * sel.size))
        chosen: list[int] = []
        for j in np.argsort(-score, kind="stable"):
            if len(chosen) >= n_acc:
                break
            if all(abs(p[j] - p[c]) >= min_accent_gap_s * FRAME_RATE_HZ for c in chosen):
                chosen.append(j)
        for j in sorted(chosen):
            accents.append(int(p[j]))
            accent_strength.append(float(strength[sel][j]))
    return Prosody(loudness_db=level, band_db=band, voiced=voiced, f0_hz=f0, active=active,
                   phrases=phrases, nuclei=peaks.astype(int), nucleus_strength=strength,
                   accents=np.asarray(accents, dtype=int),
                   accent_strength=np.asarray(accent_strength, dtype=float))
