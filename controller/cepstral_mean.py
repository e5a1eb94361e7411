"""Running cepstral mean normalisation (CMN) of MFCC frames, weighted by frame power.

Why: a microphone's gain adds a constant to every log-mel band, and its colouring (and a
speaker's voice) a fixed spectral tilt; both move every MFCC by a constant, which a model
trained on one corpus's levels and voices reads as a different voice. Subtracting a running
mean of the *speech* frames removes both, so a quiet or a loud microphone moves the head
alike, and what is left is how the voice changes: louder or softer than the speaker's recent
speech, brighter or duller.

The mean is ``sum_s a^(t-s) w_s x_s / sum_s a^(t-s) w_s`` over the frames so far, with
``a = exp(-1 / (time_constant * 100 Hz))`` and ``w_s`` the frame's power (``10^(E/10)``):
speech outweighs a pause 30 dB below it a thousandfold, so pauses do not drag the mean to the
room's noise, and the result does not depend on the input's level at all. It is causal (frame
t uses frames up to t), so streaming and offline are the same recursion, and both agree to
float rounding however the frames are chunked.
"""

from __future__ import annotations

import math

import numpy as np

from headsync.core.one_pole import one_pole
from headsync.core.rates import FRAME_RATE_HZ

# Frame powers are taken relative to this level (dB) before exponentiating, so that the
# running sums stay well inside float64 range for any input level.
_REFERENCE_DB = -30.0


class RunningCepstralMean:
    """Streaming CMN: ``push(mfcc, log_energy_db)`` returns the normalised rows.

    Args:
        time_constant_s: memory of the running mean (seconds).
        n_coefficients: MFCC coefficients per frame.
    """

    def __init__(self, time_constant_s: float, n_coefficients: int) -> None:
        if time_constant_s <= 0:
            raise ValueError(f"time_constant_s must be > 0, got {time_constant_s}")
        self.time_constant_s = time_constant_s
        self.pole = math.exp(-1.0 / (time_constant_s * FRAME_RATE_HZ))
        self.n_coefficients = n_coefficients
        self.reset()

    def reset(self) -> None:
        """Forget the speech seen so far (a new stream)."""
        # The running weighted sums of the coefficients, and of the weights in the last column.
        self._sums = np.zeros(self.n_coefficients + 1)

    def push(self, mfcc: np.ndarray, log_energy_db: np.ndarray) -> np.ndarray:
        """Normalise (m, n_coefficients) frames with their (m,) log energies (dB)."""
        x = np.asarray(mfcc, dtype=np.float64)
        if not len(x):
            return np.asarray(mfcc, dtype=np.float32).reshape(0, self.n_coefficients)
        weighted = np.empty((len(x), self.n_coefficients + 1))
        w = weighted[:, -1]
        np.subtract(log_energy_db, _REFERENCE_DB, out=w, dtype=np.float64)
        w /= 10.0
        np.power(10.0, w, out=w)
        np.multiply(x, w[:, None], out=weighted[:, :-1])
        # One recursion for both sums: one set of numpy calls per (often 2-4 frame) push.
        sums = one_pole(weighted, self.pole, self._sums)
        self._sums = sums[-1].copy()
        return (x - sums[:, :-1] / sums[:, -1:]).astype(np.float32)

    def offline(self, mfcc: np.ndarray, log_energy_db: np.ndarray) -> np.ndarray:
        """The offline twin: the whole utterance from a fresh state."""
        return RunningCepstralMean(self.time_constant_s, self.n_coefficients).push(
            mfcc, log_energy_db)
