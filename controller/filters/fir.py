"""Centred FIR smoothing filters: moving average, Gaussian, Savitzky–Golay.

All three are a kernel over ``left`` past and ``right`` future frames with the sequence
extended by repeating its first and last frame (scipy's ``mode="nearest"``). The streaming
form keeps the last ``left + right`` frames and emits frame t once frame t + right arrived,
so its look-ahead is ``right`` frames; the offline form pads the whole array the same way.

:func:`edge_normalised_gaussian_matrix` is the Gaussian smoother confined to one window (the
fixed low-pass part of the autoencoder post-filter's low-pass design, built into its ONNX
graph); away from the window's edges its rows are the kernel of :func:`gaussian`.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


class FirFilter:
    """A streaming FIR filter with nearest-edge padding; ``offline`` is its twin."""

    def __init__(self, kernel: np.ndarray, left: int, name: str = "fir") -> None:
        kernel = np.asarray(kernel, dtype=float)
        if kernel.ndim != 1 or not 0 <= left < len(kernel):
            raise ValueError(f"invalid kernel of length {len(kernel)} with left={left}")
        self.name = name
        self.kernel = kernel
        self.left = left
        self.right = len(kernel) - 1 - left
        self.latency_frames = self.right
        self._buf: np.ndarray | None = None

    def _apply(self, padded: np.ndarray) -> np.ndarray:
        if len(padded) < len(self.kernel):
            return np.empty((0, padded.shape[1]))
        windows = sliding_window_view(padded, len(self.kernel), axis=0)  # (m, d, k)
        return windows @ self.kernel

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Consume rows (n, d) and return the filtered rows whose look-ahead has arrived."""
        chunk = np.asarray(chunk, dtype=float)
        if chunk.ndim == 1:
            chunk = chunk[:, None]
        if len(chunk) == 0:
            return np.empty((0, chunk.shape[1] if self._buf is None else self._buf.shape[1]))
        if self._buf is None:
            self._buf = np.repeat(chunk[:1], self.left, axis=0)
        self._buf = np.concatenate([self._buf, chunk], axis=0)
        out = self._apply(self._buf)
        if len(out):
            self._buf = self._buf[len(out):]
        return out

    def flush(self) -> np.ndarray:
        """Edge-pad the end, return the remaining filtered rows and reset."""
        if self._buf is None:
            return np.empty((0, 3))
        buf = self._buf
        self._buf = None
        if len(buf) <= self.left:  # nothing real left to emit
            return np.empty((0, buf.shape[1]))
        return self._apply(np.concatenate([buf, np.repeat(buf[-1:], self.right, axis=0)]))

    def offline(self, x: np.ndarray) -> np.ndarray:
        """The offline twin: filter a whole (n, d) array with edge padding."""
        x = np.asarray(x, dtype=float)
        if len(x) == 0:
            return np.empty_like(x)
        return self._apply(np.pad(x, ((self.left, self.right), (0, 0)), mode="edge"))


def moving_average(window: int) -> FirFilter:
    """Box filter over ``window`` frames, centred (an even window leans one frame ahead)."""
    if window < 1:
        raise ValueError(f"moving-average window must be >= 1, got {window}")
    return FirFilter(np.full(window, 1.0 / window), (window - 1) // 2, f"mva(window={window})")


def gaussian(sigma: float, truncate: float = 4.0) -> FirFilter:
    """Gaussian kernel of ``sigma`` frames, radius ``round(truncate * sigma)`` (as scipy)."""
    if sigma <= 0:
        raise ValueError(f"Gaussian sigma must be > 0, got {sigma}")
    radius = int(truncate * sigma + 0.5)
    t = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (t / sigma) ** 2)
    return FirFilter(kernel / kernel.sum(), radius, f"gaussian(sigma={sigma:g})")


def savitzky_golay(window: int, order: int) -> FirFilter:
    """Savitzky–Golay smoothing: local least-squares polynomial of ``order`` over ``window``."""
    if window % 2 == 0 or order >= window:
        raise ValueError(f"Savitzky–Golay needs an odd window > order, got {window}, {order}")
    # scipy.signal takes about 0.8 s to import: only the savgol filter pays for it.
    from scipy.signal import savgol_coeffs

    return FirFilter(savgol_coeffs(window, order, use="dot"), window // 2,
                     f"savgol(window={window}, order={order})")


def edge_normalised_gaussian_matrix(window: int, sigma: float) -> np.ndarray:
    """(window, window) Gaussian smoother whose rows sum to 1 inside the window.

    Row i weighs frame j by ``exp(-(i - j)^2 / 2 sigma^2)``, normalised over the window only:
    near the window's ends the average becomes one-sided instead of reaching for padding,
    which is what a low-latency layout keeping the window's last rows needs. Rows at least
    ``round(4 sigma)`` frames from both ends equal :func:`gaussian`'s kernel (to its
    truncation).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if sigma <= 0:
        raise ValueError(f"Gaussian sigma must be > 0, got {sigma}")
    t = np.arange(window, dtype=float)
    g = np.exp(-0.5 * ((t[:, None] - t[None, :]) / sigma) ** 2)
    return g / g.sum(axis=1, keepdims=True)
