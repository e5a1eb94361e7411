"""Sample-rate conversion: offline (``scipy.signal.resample_poly``) and an exact streaming twin.

The streaming resampler computes what ``resample_poly(x, up, down)`` computes (same
Kaiser-windowed FIR, same alignment, zero padding at both ends; equal to float rounding, as its
sums run in another order, and the same floats however the input is split), so audio recorded
from a 44.1 or 48 kHz microphone gives the same features as the same audio read from a file.
The price is a look-ahead of half the filter: ``lookahead_in`` input samples (10 * max(up,
down) upsampled samples; 0.6 ms for 48 kHz -> 16 kHz, 0.6 ms for 44.1 kHz -> 16 kHz).
"""

from __future__ import annotations

from math import gcd

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

# Taps times outputs per phase from which a strided product per phase beats gathering all
# windows at once (per-call overhead against copying; measured on 8 to 96 kHz input).
_STRIDED_MIN_WORK = 2000


def ratio(rate_in: int, rate_out: int) -> tuple[int, int]:
    """(up, down) in lowest terms."""
    g = gcd(int(rate_in), int(rate_out))
    return int(rate_out) // g, int(rate_in) // g


def kaiser_lowpass(numtaps: int, cutoff: float, beta: float = 5.0) -> np.ndarray:
    """``scipy.signal.firwin(numtaps, cutoff, window=("kaiser", beta))`` in numpy.

    The same operations as scipy's (windowed sinc, Kaiser window from ``np.i0``, unit gain at
    DC), so the same floats (tests/unit/test_audio.py compares them): the streaming
    resampler needs the filter, and importing scipy.signal for it cost about 0.6 s of every
    ``headsync predict`` of a 44.1 or 48 kHz file.

    Args:
        numtaps: filter length (odd).
        cutoff: cutoff relative to the Nyquist frequency, 0 < cutoff < 1.
        beta: the Kaiser window's shape parameter.
    """
    m = np.arange(0, numtaps, dtype=np.float64) - 0.5 * (numtaps - 1)
    h = cutoff * np.sinc(cutoff * m)
    alpha = (numtaps - 1) / 2.0
    n = np.arange(0, numtaps, dtype=np.float64)
    h *= np.i0(beta * np.sqrt(1 - ((n - alpha) / alpha) ** 2.0)) / np.i0(np.float64(beta))
    return h / np.sum(h)


def resample(x: np.ndarray, rate_in: int, rate_out: int) -> np.ndarray:
    """Offline resampling of a 1-D signal (float64 out); identity when the rates match."""
    if rate_in == rate_out:
        return np.asarray(x, dtype=np.float64)
    # Imported here: scipy.signal costs about 0.6 s at start-up and 16 kHz input never needs it.
    from scipy.signal import resample_poly

    up, down = ratio(rate_in, rate_out)
    return resample_poly(np.asarray(x, dtype=np.float64), up, down)


class StreamingResampler:
    """Polyphase FIR resampler with state: push blocks of any size, get the outputs now final.

    ``y[m] = sum_k h[k] u[m*down + half - k]`` with ``u`` the input upsampled by ``up`` (zeros
    inserted) and ``h`` scipy's ``resample_poly`` filter; that is ``resample_poly``'s output.
    Output ``m`` is final once input sample ``(m*down + half) // up`` has arrived.

    Args:
        rate_in: input rate in Hz.
        rate_out: output rate in Hz.
    """

    def __init__(self, rate_in: int, rate_out: int) -> None:
        self.rate_in, self.rate_out = int(rate_in), int(rate_out)
        self.up, self.down = ratio(rate_in, rate_out)
        max_rate = max(self.up, self.down)
        if max_rate == 1:  # same rate: a pass-through
            self.half, self.taps_per_phase, self.lookahead_in = 0, 1, 0
            self.phases = np.ones((1, 1))
            self._reset()
            return
        self.half = 10 * max_rate  # scipy's half_len for the default Kaiser(5.0) window
        h = kaiser_lowpass(2 * self.half + 1, 1.0 / max_rate) * self.up
        self.taps_per_phase = -(-len(h) // self.up)
        h = np.concatenate([h, np.zeros(self.taps_per_phase * self.up - len(h))])
        # phases[p, j] = h[p + j*up]: output m uses phase (m*down + half) % up on inputs
        # i, i-1, ..., i-J+1 with i = (m*down + half) // up.
        self.phases = np.ascontiguousarray(h.reshape(self.taps_per_phase, self.up).T)
        # The same taps in the order of the inputs i-J+1 .. i (a window of the buffer).
        self._reversed = np.ascontiguousarray(self.phases[:, ::-1])
        self.lookahead_in = -(-self.half // self.up)
        self._reset()

    def _reset(self) -> None:
        j = self.taps_per_phase
        self._buf = np.zeros(j - 1)  # history: input samples _buf_start .. (zeros before 0)
        self._buf_start = -(j - 1)
        self._n_in = 0
        self._m = 0  # next output index

    def _emit(self, m_stop: int) -> np.ndarray:
        if m_stop <= self._m:
            return np.zeros(0)
        count = m_stop - self._m
        up, down, j = self.up, self.down, self.taps_per_phase
        # Outputs m and m + up use the same phase, on inputs ``down`` apart: output
        # m = _m + k + q * up (phase k) is the product of the phase's taps with the window
        # of the buffer ending at input first_k + q * down.
        k = np.arange(min(up, count))
        pos = (self._m + k) * down + self.half
        firsts = pos // up - (j - 1) - self._buf_start  # each phase's first window
        windows = sliding_window_view(self._buf, j)  # windows[s] = inputs s .. s + j - 1
        per_phase = -(-count // up)
        if per_phase * j >= _STRIDED_MIN_WORK:
            # Long enough per phase: one product per phase over a strided view of the
            # buffer, no copy (for 48 kHz, one view of all outputs).
            y = np.empty(count)
            for kk, first, phase in zip(k.tolist(), firsts.tolist(), (pos % up).tolist(),
                                        strict=True):
                n_k = (count - 1 - kk) // up + 1
                y[kk::up] = np.einsum("qj,j->q", windows[first:first + (n_k - 1) * down + 1:down],
                                      self._reversed[phase])
        else:
            # Many phases with few outputs each (11.025 kHz has 640): the windows gathered
            # at once; rows past the last output read the first window and are dropped.
            starts = firsts[:, None] + down * np.arange(per_phase)[None, :]
            starts[(k[:, None] + up * np.arange(per_phase)[None, :]) >= count] = 0
            rows = np.einsum("kqj,kj->kq", windows[starts], self._reversed[pos % up])
            y = rows.T.reshape(-1)[:count]
        self._m = m_stop
        keep_from = (self._m * self.down + self.half) // self.up - (j - 1) - self._buf_start
        if keep_from > 0:
            self._buf = self._buf[keep_from:]
            self._buf_start += keep_from
        return y

    def push(self, x: np.ndarray) -> np.ndarray:
        """Consume input samples, return the output samples now final (float64)."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if self.up == self.down:
            return x.copy()
        if len(x):
            self._buf = np.concatenate([self._buf, x])
            self._n_in += len(x)
        # outputs with (m*down + half)//up <= n_in - 1
        last_pos = self._n_in * self.up - 1  # largest upsampled position with a real sample
        m_stop = (last_pos - self.half) // self.down + 1 if last_pos >= self.half else 0
        return self._emit(max(m_stop, self._m))

    def flush(self) -> np.ndarray:
        """Zero pad the end, return the remaining outputs (ceil(n * up / down) in all), reset."""
        if self.up == self.down:
            return np.zeros(0)
        n_out = -(-self._n_in * self.up // self.down)
        last_i = ((n_out - 1) * self.down + self.half) // self.up if n_out else 0
        need = last_i + 1 - self._buf_start
        if need > len(self._buf):
            self._buf = np.concatenate([self._buf, np.zeros(need - len(self._buf))])
        y = self._emit(n_out)
        self._reset()
        return y
