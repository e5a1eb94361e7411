"""MFCC features, offline and streaming, shared by training and the real-time controller.

The framing convention is fixed (docs/design.md, "Conventions"): frame ``t`` is centred on audio
sample ``t * hop`` (time ``t / 100`` s, the motion frame ``t``), the signal is zero padded by
half an FFT before the start and after the end (librosa ``center=True, pad_mode="constant"``),
so a signal of ``n`` samples has ``1 + n // hop`` frames. With the defaults: a 25 ms periodic
Hann window (400 samples) centred in a 512-point FFT, power spectrum, 40 Slaney mel bands
(Slaney-normalised, ``fmin_hz``..``fmax_hz``), ``10 * log10(max(mel, 1e-10))`` and an
orthonormal DCT-II keeping 13 coefficients. This equals librosa's
``mfcc(S=power_to_db(melspectrogram(...), ref=1, amin=1e-10, top_db=None))`` (see
tests/unit/test_features.py for the tolerance) but needs only numpy.

Only the ``win`` samples under the window contribute to a frame, and a circular shift does not
change a magnitude spectrum, so each frame is computed as the FFT of its 400 windowed samples
zero padded to 512: that is exactly librosa's frame up to rounding. Consequence for streaming:
frame ``t`` is final as soon as samples up to ``t * hop + lookahead_samples - 1`` have arrived
(``lookahead_samples = 200`` = 12.5 ms with the defaults).
"""

from __future__ import annotations

import math

import numpy as np

from headsync.controller.cepstral_mean import RunningCepstralMean
from headsync.controller.config import FeatureConfig
from headsync.core.arrays import overlapping_rows
from headsync.core.rates import SAMPLE_RATE_HZ

# The log floor of the power (librosa's amin): silence gives 10*log10(1e-10) = -100 dB.
POWER_FLOOR = 1e-10
# Frames are analysed this many at a time: an hour of audio never builds a (360000, 512)
# array (1.5 GB in float64), and each pass's temporaries stay in cache.
_FRAMES_PER_PASS = 128


def _hz_to_mel(hz: np.ndarray | float) -> np.ndarray:
    """Slaney's mel scale (librosa ``htk=False``): linear below 1 kHz, logarithmic above."""
    hz = np.asarray(hz, dtype=np.float64)
    f_sp = 200.0 / 3.0
    mels = hz / f_sp
    min_log_hz = 1000.0
    min_log_mel = min_log_hz / f_sp
    logstep = math.log(6.4) / 27.0
    log_region = hz >= min_log_hz
    mels = np.where(log_region, min_log_mel + np.log(np.maximum(hz, min_log_hz) / min_log_hz)
                    / logstep, mels)
    return mels


def _mel_to_hz(mels: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_hz_to_mel`."""
    mels = np.asarray(mels, dtype=np.float64)
    f_sp = 200.0 / 3.0
    freqs = f_sp * mels
    min_log_hz = 1000.0
    min_log_mel = min_log_hz / f_sp
    logstep = math.log(6.4) / 27.0
    log_region = mels >= min_log_mel
    return np.where(log_region, min_log_hz * np.exp(logstep * (mels - min_log_mel)), freqs)


def mel_filterbank(cfg: FeatureConfig, sample_rate: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """Slaney-normalised triangular mel filters, as ``librosa.filters.mel(htk=False,
    norm="slaney")``.

    Args:
        cfg: feature settings (n_fft, n_mels, fmin_hz, fmax_hz).
        sample_rate: audio rate in Hz.

    Returns:
        (n_mels, n_fft // 2 + 1) float64 weights.
    """
    fft_freqs = np.fft.rfftfreq(cfg.n_fft, d=1.0 / sample_rate)
    mel_pts = np.linspace(_hz_to_mel(cfg.fmin_hz), _hz_to_mel(cfg.fmax_hz), cfg.n_mels + 2)
    mel_f = _mel_to_hz(mel_pts)
    fdiff = np.diff(mel_f)
    ramps = mel_f[:, None] - fft_freqs[None, :]
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    weights = np.maximum(0.0, np.minimum(lower, upper))
    # Slaney normalisation: each triangle has unit area in Hz (constant energy per band).
    weights *= (2.0 / (mel_f[2:] - mel_f[:-2]))[:, None]
    return weights


def dct_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Orthonormal DCT-II (scipy ``dct(type=2, norm="ortho")``), first ``n_out`` rows.

    Returns:
        (n_in, n_out) matrix D so that ``x @ D`` transforms the last axis of ``x``.
    """
    n = np.arange(n_in)
    k = np.arange(n_out)[:, None]
    d = np.cos(np.pi * k * (2 * n + 1) / (2 * n_in)) * math.sqrt(2.0 / n_in)
    d[0] *= 1.0 / math.sqrt(2.0)
    return d.T.copy()


class _Analysis:
    """The per-frame computation shared by the offline and the streaming MFCC.

    Both paths call :meth:`frames` on windows of raw samples, so streaming equals offline up
    to the FFT's rounding whatever the block sizes.
    """

    def __init__(self, cfg: FeatureConfig, sample_rate: int = SAMPLE_RATE_HZ) -> None:
        self.cfg = cfg
        self.hop = round(sample_rate * cfg.hop_ms / 1000.0)
        self.win = round(sample_rate * cfg.win_ms / 1000.0)
        if self.win > cfg.n_fft:
            raise ValueError(f"window {self.win} samples is longer than n_fft {cfg.n_fft}")
        if cfg.n_mfcc > cfg.n_mels:
            raise ValueError(f"n_mfcc {cfg.n_mfcc} > n_mels {cfg.n_mels}")
        # librosa pads the window centred inside the FFT frame and the frame centred on
        # t*hop, so the window's first sample sits at t*hop - (n_fft//2 - (n_fft-win)//2).
        self.before = cfg.n_fft // 2 - (cfg.n_fft - self.win) // 2
        self.after = self.win - self.before  # frame t needs samples < t*hop + after
        n = np.arange(self.win)
        # Periodic Hann (scipy get_window('hann', win, fftbins=True)), as librosa uses.
        self.window = 0.5 - 0.5 * np.cos(2.0 * np.pi * n / self.win)
        self.window_energy = float(np.sum(self.window**2))
        self.window_energy_db = 10.0 * math.log10(self.window_energy)
        mel = mel_filterbank(cfg, sample_rate)
        # FFT bins above fmax or below fmin have zero weight in every band: skip them.
        used = np.nonzero(mel.any(axis=0))[0]
        self.bin_lo, self.bin_hi = int(used[0]), int(used[-1]) + 1
        self.mel_t = np.ascontiguousarray(mel[:, self.bin_lo:self.bin_hi].T)
        # 10 * log10(mel) followed by the DCT = log10(mel) @ (10 * DCT): one multiply saved.
        self.dct10 = 10.0 * dct_matrix(cfg.n_mels, cfg.n_mfcc)

    def n_frames(self, n_samples: int) -> int:
        return 1 + n_samples // self.hop

    def frames(self, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """MFCC and log energy of ``segments`` (k, win) raw samples (float64)."""
        # Written with few temporaries: in real time this runs for single frames, where
        # numpy's per-call overhead, not arithmetic, is the cost. Long inputs go through in
        # sub-blocks of _FRAMES_PER_PASS, which keeps every temporary in cache and reuses
        # one zero-padded FFT buffer (half the time of one pass over 1000 frames).
        k = len(segments)
        mfcc = np.empty((k, self.cfg.n_mfcc), np.float32)
        log_e = np.empty(k, np.float32)
        # Windowed straight into the zero-padded FFT input: rfft(n=n_fft) would pad by
        # copying the frames again (same zeros, same spectrum). Only [:, :win] is written.
        buffer = np.zeros((min(k, _FRAMES_PER_PASS), self.cfg.n_fft))
        for start in range(0, k, _FRAMES_PER_PASS):
            part = segments[start:start + _FRAMES_PER_PASS]
            m = len(part)
            xw = np.multiply(part, self.window, out=buffer[:m, :self.win])
            energy = np.einsum("ij,ij->i", xw, xw)
            spec = np.fft.rfft(buffer[:m], axis=1)[:, self.bin_lo:self.bin_hi]
            power = np.abs(spec)
            power *= power
            mel = power @ self.mel_t
            np.maximum(mel, POWER_FLOOR, out=mel)
            log_mel = np.log10(mel, out=mel)
            mfcc[start:start + m] = log_mel @ self.dct10
            np.maximum(energy, POWER_FLOOR * self.window_energy, out=energy)
            np.log10(energy, out=energy)
            energy *= 10.0
            energy -= self.window_energy_db
            log_e[start:start + m] = energy
        return mfcc, log_e

    def offline(self, audio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = _as_samples(audio)
        n_frames = self.n_frames(len(x))
        # Samples needed: from -before to (n_frames-1)*hop + after, zeros outside the signal.
        padded = np.zeros(self.before + (n_frames - 1) * self.hop + self.after)
        padded[self.before:self.before + len(x)] = x[: len(padded) - self.before]
        windows = np.lib.stride_tricks.sliding_window_view(padded, self.win)[:: self.hop]
        mfcc, log_e = self.frames(windows)
        return mfcc, log_e


def _as_samples(audio: np.ndarray) -> np.ndarray:
    x = np.asarray(audio, dtype=np.float64)
    if x.ndim == 2 and x.shape[1] == 1:
        x = x[:, 0]
    if x.ndim != 1:
        raise ValueError(f"audio must be 1-D mono samples, got shape {x.shape}")
    return x


_ANALYSES: dict[FeatureConfig, _Analysis] = {}


def _analysis(cfg: FeatureConfig | None) -> _Analysis:
    cfg = cfg or FeatureConfig()
    if cfg not in _ANALYSES:  # filterbank and DCT are built once per configuration
        _ANALYSES[cfg] = _Analysis(cfg)
    return _ANALYSES[cfg]


def mfcc(audio: np.ndarray, cfg: FeatureConfig | None = None) -> np.ndarray:
    """MFCC of a whole signal.

    Args:
        audio: 1-D samples at 16 kHz (any float dtype; values nominally in [-1, 1]).
        cfg: feature settings; ``None`` = the defaults of config/default.toml.

    Returns:
        (1 + len(audio) // hop, n_mfcc) float32, frame t centred on sample t * hop; with
        ``cfg.cmn_time_s > 0`` (the default) normalised by the running cepstral mean
        (:mod:`headsync.controller.cepstral_mean`), else plain MFCC as librosa computes them.
    """
    a = _analysis(cfg)
    rows, energy = a.offline(audio)
    if a.cfg.cmn_time_s > 0:
        rows = RunningCepstralMean(a.cfg.cmn_time_s, a.cfg.n_mfcc).push(rows, energy)
    return rows


def log_energy(audio: np.ndarray, cfg: FeatureConfig | None = None) -> np.ndarray:
    """Per-frame log energy in dB, on the same frames as :func:`mfcc`.

    The energy is the mean square of the signal under the Hann window (normalised by the
    window's energy), so a full-scale sine reads about -3 dB and digital silence -100 dB.

    Returns:
        (n_frames,) float32.
    """
    return _analysis(cfg).offline(audio)[1]


class StreamingMfcc:
    """Streaming MFCC: push blocks of samples of any size, get the MFCC rows now final.

    Look-ahead: frame t is emitted once ``t * hop + lookahead_samples`` samples have been
    pushed, i.e. ``lookahead_samples - 1`` samples past the frame's centre sample
    (200 samples = 12.5 ms with a 25 ms window). ``latency_frames`` is that look-ahead rounded
    up to whole 10 ms frames (2), for summing with the other stages' look-ahead in
    :class:`controller.stream.Chain`; ``lookahead_ms`` is the exact figure.
    With 10 ms blocks aligned to the hop, frame t (centred in block t) comes out of the push
    of block t + 1.

    ``last_log_energy`` holds the log energy (dB) of the rows returned by the last
    ``push``/``flush``, for telemetry.
    """

    def __init__(self, cfg: FeatureConfig | None = None) -> None:
        self._a = _analysis(cfg)
        self.cfg = self._a.cfg
        self.n_mfcc = self.cfg.n_mfcc
        self.hop_samples = self._a.hop
        self.lookahead_samples = self._a.after
        self.lookahead_ms = 1000.0 * self._a.after / SAMPLE_RATE_HZ
        self.latency_frames = math.ceil(self._a.after / self._a.hop)
        self.last_log_energy = np.zeros(0, np.float32)
        self._cmn = (RunningCepstralMean(self.cfg.cmn_time_s, self.n_mfcc)
                     if self.cfg.cmn_time_s > 0 else None)
        self._reset()

    def _reset(self) -> None:
        if self._cmn is not None:
            self._cmn.reset()
        # The buffer holds samples from index self._buf_start (negative = left zero padding).
        self._buf = np.zeros(self._a.before)
        self._buf_start = -self._a.before
        self._n = 0  # samples pushed so far
        self._t = 0  # next frame to emit

    @property
    def samples_pushed(self) -> int:
        """Audio samples pushed since the stream started."""
        return self._n

    @property
    def frames_emitted(self) -> int:
        """MFCC frames released since the stream started."""
        return self._t

    def _emit(self, last_frame_exclusive: int) -> np.ndarray:
        a = self._a
        k = last_frame_exclusive - self._t
        if k <= 0:
            self.last_log_energy = np.zeros(0, np.float32)
            return np.zeros((0, self.n_mfcc), np.float32)
        first = self._t * a.hop - a.before - self._buf_start
        if first < 0 or first + (k - 1) * a.hop + a.win > len(self._buf):
            raise AssertionError("StreamingMfcc buffer does not cover the frames to emit")
        if k == 1:  # the real-time case (one frame per 10 ms block): a slice is cheapest
            views = self._buf[first:first + a.win][None]
        else:
            views = overlapping_rows(self._buf[first:], k, a.win, a.hop)
        out, self.last_log_energy = a.frames(views)
        if self._cmn is not None:
            out = self._cmn.push(out, self.last_log_energy)
        self._t = last_frame_exclusive
        drop = self._t * a.hop - a.before - self._buf_start
        if drop > 0:
            self._buf = self._buf[drop:]
            self._buf_start += drop
        return out

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Consume samples, return the (m, n_mfcc) float32 MFCC rows now final."""
        x = _as_samples(chunk)
        if len(x):
            self._buf = np.concatenate([self._buf, x])
            self._n += len(x)
        ready = (self._n - self._a.after) // self._a.hop + 1 if self._n >= self._a.after else 0
        return self._emit(ready)

    def flush(self) -> np.ndarray:
        """Zero pad the end (librosa's ``center=True``), return the remaining rows, reset."""
        a = self._a
        n_frames = a.n_frames(self._n)
        need = (n_frames - 1) * a.hop + a.after - self._buf_start
        if need > len(self._buf):
            self._buf = np.concatenate([self._buf, np.zeros(need - len(self._buf))])
        out = self._emit(n_frames)
        energy = self.last_log_energy
        self._reset()
        self.last_log_energy = energy
        return out

    def offline(self, audio: np.ndarray) -> np.ndarray:
        """The offline twin: :func:`mfcc` of a whole signal with this stage's settings."""
        return mfcc(audio, self.cfg)


__all__ = ["POWER_FLOOR", "StreamingMfcc", "dct_matrix", "log_energy", "mel_filterbank", "mfcc"]
