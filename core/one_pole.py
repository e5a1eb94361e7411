"""The one-pole recursion ``y[n] = v[n] + pole * y[n-1]`` in numpy, without a Python loop.

Used by the audio DC blocker, the running cepstral mean and the gesture sampler. Not
scipy.signal.lfilter because importing scipy.signal costs about 0.6 s of every ``headsync
predict``/``run`` start, and this recursion is all those stages need.
"""

from __future__ import annotations

import math

import numpy as np


def chunk_length(pole: float) -> int:
    """Samples per cumsum chunk of the recursion (``pole**-i`` stays below 4)."""
    return max(1, int(math.log(4.0) / -math.log(pole)))


def one_pole(v: np.ndarray, pole: float, prev: float | np.ndarray = 0.0) -> np.ndarray:
    """``y[n] = v[n] + pole * y[n-1]`` along axis 0 with ``y[-1] = prev``.

    ``v`` is (n,) or (n, d) (then ``prev`` is a scalar or (d,)). Evaluated chunk by chunk as
    ``pole**i * cumsum(v * pole**-i)`` plus the carried output, with chunks short enough that
    ``pole**-i`` stays below 4, so it matches lfilter to float rounding (about 1e-15), and a
    signal processed in pieces (carrying the last output) matches one call to the same
    rounding.
    """
    v = np.asarray(v, dtype=np.float64)
    n_chunk = chunk_length(pole)
    powers = pole ** np.arange(min(n_chunk, len(v)) + 1)
    if v.ndim == 2:
        powers = powers[:, None]
    y = np.empty_like(v)
    last = np.asarray(prev, dtype=np.float64)
    for start in range(0, len(v), n_chunk):
        seg = v[start:start + n_chunk]
        m = len(seg)
        p = powers[:m]
        y[start:start + m] = p * np.cumsum(seg / p, axis=0) + powers[1:m + 1] * last
        last = y[start + m - 1]
    return y
