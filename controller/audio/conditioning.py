"""Input conditioning applied to every audio source: repair what a bad input throws at us.

- NaN and infinite samples are replaced by 0 and counted (one warning per second at most),
  so that nothing downstream (FFT, model) ever sees them.
- Samples at or beyond full scale are counted as clipping and limited to [-1, 1] (float WAVs
  can hold values beyond full scale).
- DC offset is removed by a one-pole DC blocker ``y[n] = x[n] - x[n-1] + R y[n-1]`` whose
  state is kept across blocks; the corner is 3 Hz so the lowest mel band (from 20 Hz) loses
  less than 0.1 dB, while a DC step settles within about 0.2 s.
- A long stretch of near-silence is reported once ("muted microphone?"), because a head that
  only idles with no hint why is what a user would otherwise see.

The stage is exactly streaming: ``process`` over any chunking gives the same samples as one
call over the whole signal (up to float rounding; bit for bit when every block but the last
is a multiple of :func:`exact_block_samples` long, which ``headsync predict`` uses).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from headsync.core.one_pole import chunk_length, one_pole
from headsync.core.rates import SAMPLE_RATE_HZ

log = logging.getLogger(__name__)

CLIP_LEVEL = 0.999  # |x| at or above this is full scale (PCM16 max is 32767/32768 = 0.99997)
DC_CUTOFF_HZ = 3.0
SILENCE_DBFS = -70.0  # peak below this counts as silence (PCM16 noise floor is -96 dBFS)
SILENCE_WARN_S = 5.0
LOG_INTERVAL_S = 1.0


def dc_block_filter(x: np.ndarray, pole: float, z: float) -> tuple[np.ndarray, float]:
    """``lfilter([1, -1], [1, -pole], x, zi=[z])`` in numpy: (output, next state).

    Not scipy.signal.lfilter because importing scipy.signal costs about 0.6 s of every
    ``headsync predict``/``run`` start, and this one-pole filter is all the input needs.
    ``y[n] = v[n] + pole * y[n-1]`` is evaluated chunk by chunk as
    ``pole**i * cumsum(v * pole**-i)`` plus the carried output, with chunks short enough that
    ``pole**-i`` stays below 4, so it matches lfilter to float rounding (about 1e-15).
    """
    v = np.empty_like(x)
    v[0] = x[0] + z
    np.subtract(x[1:], x[:-1], out=v[1:])
    y = one_pole(v, pole, 0.0)
    return y, float(-x[-1] + pole * y[-1])


def dc_block_continue(x: np.ndarray, pole: float, x_prev: float, y_prev: float
                      ) -> tuple[np.ndarray, tuple[float, float]]:
    """The DC blocker continued from the previous block's last input and output.

    Computes what :func:`dc_block_filter` computes over the whole signal, and carries the
    state as (last input, last output) so that blocks whose lengths are multiples of
    :func:`exact_block_samples` give bit for bit the samples of one call over the whole
    signal (other block lengths agree to float rounding).

    Returns:
        (output, (last input, last output)) to pass to the next block.
    """
    v = np.empty_like(x)
    v[0] = x[0] - x_prev
    np.subtract(x[1:], x[:-1], out=v[1:])
    y = one_pole(v, pole, y_prev)
    return y, (float(x[-1]), float(y[-1]))


def exact_block_samples(sample_rate: int = SAMPLE_RATE_HZ) -> int:
    """Block length (samples) whose multiples the conditioner processes exactly as offline."""
    return chunk_length(math.exp(-2.0 * math.pi * DC_CUTOFF_HZ / sample_rate))


class InputConditioner:
    """Streaming sanitiser: non-finite -> 0, clip count and limit, DC blocker.

    Args:
        name: what the audio is (file name, device), used in log messages.
        dc_block: remove DC offset (on by default).
        sample_rate: sample rate of the blocks, Hz.
        warn_silence: warn when the signal stays silent for ``SILENCE_WARN_S`` (a live
            source); a batch reader of a file turns it off and calls
            :meth:`warn_if_all_silent` at the end instead, as the offline :func:`condition`
            warns only about a file silent throughout.
    """

    def __init__(self, name: str = "audio", dc_block: bool = True,
                 sample_rate: int = SAMPLE_RATE_HZ, warn_silence: bool = True) -> None:
        self.name = name
        self.dc_block = dc_block
        self.warn_silence = warn_silence
        self.sample_rate = sample_rate
        # Pole for a -3 dB corner at DC_CUTOFF_HZ: R = exp(-2 pi fc / fs).
        self.pole = math.exp(-2.0 * math.pi * DC_CUTOFF_HZ / sample_rate)
        self._dc_state: tuple[float, float] | None = None  # (last input, last output)
        self._silence_peak = 10.0 ** (SILENCE_DBFS / 20.0)
        self.nonfinite = 0
        self.clipped = 0
        self.samples = 0
        self.silent_samples = 0  # current run of consecutive near-silent samples
        self._silence_warned = False
        self._pending_nonfinite = 0
        self._pending_clipped = 0
        self._last_log = -math.inf

    def process(self, block: np.ndarray) -> np.ndarray:
        """Condition one block.

        Args:
            block: 1-D samples (any float or int dtype; ints are taken as already scaled).

        Returns:
            float32 1-D samples, finite, in [-1, 1], DC removed.
        """
        x = np.asarray(block, dtype=np.float64).reshape(-1)
        if not len(x):
            return np.zeros(0, np.float32)
        # Two reductions answer both questions on clean audio: NaN/inf propagate into max/min.
        hi, lo = float(x.max()), float(x.min())
        if not math.isfinite(hi - lo):
            finite = np.isfinite(x)
            bad = int(len(x) - np.count_nonzero(finite))
            x = np.where(finite, x, 0.0)
            self.nonfinite += bad
            self._pending_nonfinite += bad
            hi, lo = float(x.max()), float(x.min())
        peak = max(hi, -lo)
        if peak >= CLIP_LEVEL:
            n_clip = int(np.count_nonzero(np.abs(x) >= CLIP_LEVEL))
            self.clipped += n_clip
            self._pending_clipped += n_clip
            if peak > 1.0:
                x = np.clip(x, -1.0, 1.0)
        self._track_silence(peak, len(x))
        if self.dc_block:
            if self._dc_state is None:
                # Start as if the signal had always been at its first value: a DC offset
                # present from the start gives no step transient.
                self._dc_state = (float(x[0]), 0.0)
            x, self._dc_state = dc_block_continue(x, self.pole, *self._dc_state)
        self.samples += len(x)
        if self._pending_nonfinite or self._pending_clipped:
            self._maybe_log()
        return x.astype(np.float32)

    def _track_silence(self, peak: float, n: int) -> None:
        if peak < self._silence_peak:
            self.silent_samples += n
            if self.warn_silence and not self._silence_warned and \
                    self.silent_samples >= SILENCE_WARN_S * self.sample_rate:
                self._warn_silent()
        else:
            if self._silence_warned:
                log.info("%s: signal is back after %.1f s of silence", self.name,
                         self.silent_samples / self.sample_rate)
            self.silent_samples = 0
            self._silence_warned = False

    def _warn_silent(self) -> None:
        self._silence_warned = True
        log.warning("%s: no signal for %.0f s (peak below %.0f dBFS): muted microphone "
                    "or silent file? The head idles until speech arrives.",
                    self.name, SILENCE_WARN_S, SILENCE_DBFS)

    def warn_if_all_silent(self) -> None:
        """Warn (once) if every sample so far was silent and that lasted ``SILENCE_WARN_S``."""
        if not self._silence_warned and self.samples and \
                self.silent_samples >= max(self.samples, SILENCE_WARN_S * self.sample_rate):
            self._warn_silent()

    def _maybe_log(self) -> None:
        now = time.monotonic()
        if now - self._last_log < LOG_INTERVAL_S:
            return
        self._last_log = now
        if self._pending_nonfinite:
            log.warning("%s: replaced %d NaN/inf samples by 0 (%d in total)", self.name,
                        self._pending_nonfinite, self.nonfinite)
        if self._pending_clipped:
            log.warning("%s: %d samples at full scale (clipping; %d in total): lower the input "
                        "gain", self.name, self._pending_clipped, self.clipped)
        self._pending_nonfinite = self._pending_clipped = 0

    def reset(self) -> None:
        """Forget the filter state (a new stream starts)."""
        self._dc_state = None
        self.silent_samples = 0
        self._silence_warned = False


def condition(audio: np.ndarray, name: str = "audio", dc_block: bool = True
              ) -> tuple[np.ndarray, dict[str, int]]:
    """Offline twin of :class:`InputConditioner` over a whole signal.

    Returns:
        (conditioned float32 samples, {"nonfinite": n, "clipped": n}).
    """
    c = InputConditioner(name=name, dc_block=dc_block)
    y = c.process(audio)
    return y, {"nonfinite": c.nonfinite, "clipped": c.clipped}
