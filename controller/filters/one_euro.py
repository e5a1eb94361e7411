"""The One Euro filter (Casiez, Roussel & Vogel, CHI 2012): causal, speed-adaptive low-pass.

At rest it is a first-order low-pass at ``min_cutoff_hz`` (lag ≈ 1/(2π·min_cutoff)); fast
motion raises the cutoff by ``beta`` × |filtered speed| so it follows without lag.
"""

from __future__ import annotations

import math

import numpy as np

from headsync.core.rates import FRAME_RATE_HZ


def _alpha(cutoff_hz: float | np.ndarray, rate_hz: float) -> float | np.ndarray:
    tau = 1.0 / (2.0 * math.pi * cutoff_hz)
    return 1.0 / (1.0 + tau * rate_hz)


class OneEuroFilter:
    """Per-axis One Euro filter at a fixed frame rate. ``latency_frames`` is 0."""

    latency_frames = 0

    def __init__(self, min_cutoff_hz: float = 1.0, beta: float = 0.5, d_cutoff_hz: float = 1.0,
                 rate_hz: float = FRAME_RATE_HZ) -> None:
        if min_cutoff_hz <= 0 or d_cutoff_hz <= 0 or beta < 0:
            raise ValueError("One Euro needs min_cutoff_hz > 0, d_cutoff_hz > 0, beta >= 0")
        self.min_cutoff_hz, self.beta, self.d_cutoff_hz = min_cutoff_hz, beta, d_cutoff_hz
        self.rate_hz = rate_hz
        self.name = f"one_euro(min_cutoff={min_cutoff_hz:g}, beta={beta:g})"
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Filter rows (n, 3) causally; the output has the same length."""
        chunk = np.asarray(chunk, dtype=float)
        out = np.empty_like(chunk)
        a_d = _alpha(self.d_cutoff_hz, self.rate_hz)
        for i, x in enumerate(chunk):
            if self._x is None:
                self._x, self._dx = x.copy(), np.zeros_like(x)
            else:
                dx = (x - self._x) * self.rate_hz
                self._dx = self._dx + a_d * (dx - self._dx)
                a = _alpha(self.min_cutoff_hz + self.beta * np.abs(self._dx), self.rate_hz)
                self._x = self._x + a * (x - self._x)
            out[i] = self._x
        return out

    def flush(self) -> np.ndarray:
        """Reset the filter state; there is nothing held back to return."""
        self._x = self._dx = None
        return np.empty((0, 3))

    def offline(self, x: np.ndarray) -> np.ndarray:
        """The offline twin: filter a whole array with a fresh filter."""
        twin = OneEuroFilter(self.min_cutoff_hz, self.beta, self.d_cutoff_hz, self.rate_hz)
        return twin.push(x)


class Identity:
    """No filtering (the paper's NonFilter)."""

    latency_frames = 0
    name = "none"

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Return ``chunk`` unchanged (as floats)."""
        return np.asarray(chunk, dtype=float)

    def flush(self) -> np.ndarray:
        """Return no rows: nothing is held back."""
        return np.empty((0, 3))

    def offline(self, x: np.ndarray) -> np.ndarray:
        """Return ``x`` unchanged (as floats)."""
        return np.asarray(x, dtype=float)
