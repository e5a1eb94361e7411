"""The paper's post-filter: a denoising autoencoder over motion windows, joined by overlap-add.

Windows of ``W = window_frames`` rows start every ``hop_frames`` frames on a grid anchored at
frame 0 (window k covers frames ``k*hop ... k*hop + W - 1``). The model reconstructs each
window; only rows ``[keep_start, keep_stop)`` of the reconstruction are used, each weighted
by a Hann shape over the kept rows plus a small floor, and frame t's output is
``sum_k w * y_k(t) / sum_k w`` over the windows whose kept rows contain t (docs/design.md,
"Data flow"). Every window whose kept rows touch ``[0, n)`` is computed; where a
window reaches before the first or past the last frame, the sequence is extended by repeating
that frame (edge padding), so the first and last windows are full.

Weights: with ``L = keep_stop - keep_start`` kept rows, row i gets
``0.5 - 0.5*cos(2*pi*(i + 0.5)/L) + WEIGHT_FLOOR``. In paper mode (W = 50, hop 25, all rows
kept) the Hann parts of the two windows over a frame sum to exactly 1, so the floor only
matters at the ends; with hop = L each frame is covered by exactly one window (the shipped
low-latency card: hop 2, rows 44..45 kept, L = 2), and with hop 2 over rows 44..49 (L = 6) by
three.

Look-ahead: frame t is final once the last window whose kept rows contain t is complete,
which is ``W - 1 - keep_start`` frames later (49 frames = 490 ms in paper mode, 5 frames in
the low-latency layout).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from headsync.controller.inference import MOTION_DIM, OnnxModel, load_postfilter

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig

# Keeps every weight positive, so a frame covered only by a window edge still gets a
# well-defined output (the contract's "small floor so weights never vanish").
WEIGHT_FLOOR = 1e-3
# Offline work in blocks of windows bounds memory on long inputs; results do not depend on it.
_OFFLINE_BLOCK_WINDOWS = 4096
# Frames of overlap-add sums allocated at once while streaming (zeros past the frames in use
# are never read: a frame is released only once all its windows are in).
_ACC_RESERVE_FRAMES = 64


def overlap_weights(keep_rows: int) -> np.ndarray:
    """Hann-shaped weights over ``keep_rows`` kept rows, never zero."""
    i = np.arange(keep_rows)
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * (i + 0.5) / keep_rows) + WEIGHT_FLOOR


class AutoencoderFilter:
    """Streaming and offline autoencoder post-filter on (n, 3) rotation vectors.

    Args:
        model: a post-filter :class:`~controller.inference.OnnxModel` (its card gives window,
            hop, kept rows and normalisation).
    """

    def __init__(self, model: OnnxModel) -> None:
        card = model.card
        if card.kind != "postfilter":
            raise ValueError(f"{model.path}: a {card.kind} model cannot be the post-filter")
        self.model = model
        self.name = f"ae({model.path.name})"
        self.window = card.window_frames
        self.hop = card.hop_frames
        self.keep_start = card.keep_start
        self.keep_stop = card.keep_stop
        self.latency_frames = self.window - 1 - self.keep_start
        self.weights = overlap_weights(self.keep_stop - self.keep_start)
        self._weight_col = self.weights[:, None]
        # First window whose kept rows reach frame 0: k*hop + keep_stop - 1 >= 0.
        self._k_first = -((self.keep_stop - 1) // self.hop)
        self._in_mean = card.input_mean.astype(np.float32)
        self._in_scale = (1.0 / card.input_std).astype(np.float32)
        self._out_mean = card.output_mean
        self._out_std = card.output_std
        self._reset()

    @classmethod
    def from_config(cls, cfg: PipelineConfig, mode: str | None = None) -> AutoencoderFilter:
        """The post-filter model of ``mode`` (default ``cfg.mode``) from ``cfg.models``.

        Raises:
            InputError: the model or its card is missing or invalid.
        """
        return cls(load_postfilter(cfg, mode))

    # --- shared pieces ---------------------------------------------------------------------

    def _normalise(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != MOTION_DIM:
            raise ValueError(f"post-filter input must have shape (n, 3), got {x.shape}")
        return (x - self._in_mean) * self._in_scale

    def _reconstruct(self, frames: np.ndarray, count: int) -> np.ndarray:
        """Kept rows (count, L, 3), de-normalised, of ``count`` windows over ``frames``.

        ``frames`` are normalised rows starting at the first window's first frame.
        """
        width = self.window * MOTION_DIM
        if count == 1:
            # The live low-latency case (one window per 20 ms push): a plain slice, no
            # strided view to build.
            x = np.ascontiguousarray(frames[: self.window]).reshape(1, width)
        else:
            flat = np.ascontiguousarray(frames).reshape(-1)
            # Window k is the flat run of W*3 values starting at row k*hop: one strided view.
            windows = sliding_window_view(flat, width)[:: self.hop * MOTION_DIM]
            x = np.ascontiguousarray(windows[:count])
        y = self.model.run(x)
        y = y.reshape(count, self.window, MOTION_DIM)[:, self.keep_start:self.keep_stop]
        return y.astype(np.float64) * self._out_std + self._out_mean

    def _accumulate(self, num: np.ndarray, den: np.ndarray, start: int,
                    kept: np.ndarray) -> None:
        """Add the weighted kept rows of consecutive windows into the overlap-add sums.

        ``start`` is the index in ``num``/``den`` of the first window's first kept row;
        window m's kept rows land on ``start + m * hop ...``. Few windows (the live case: one
        per push) are added one contiguous block each; many (offline, 1 s pushes) one
        strided slice per kept row, so the Python loop is never longer than L.
        """
        count, keep_len = len(kept), len(self.weights)
        if count <= keep_len:
            for m in range(count):
                s0 = start + m * self.hop
                num[s0:s0 + keep_len] += kept[m] * self._weight_col
                den[s0:s0 + keep_len] += self.weights
            return
        for i, w in enumerate(self.weights):
            sl = slice(start + i, start + i + count * self.hop, self.hop)
            num[sl] += w * kept[:, i]
            den[sl] += w

    # --- streaming -------------------------------------------------------------------------

    def _reset(self) -> None:
        self._buf: np.ndarray | None = None  # normalised rows from frame self._buf_start on
        self._buf_start = 0
        self._next_k = self._k_first
        self._n_in = 0
        self._n_out = 0
        # Overlap-add sums for frames self._acc_start, self._acc_start + 1, ...: from the
        # first window's first kept row (before frame 0 at the start: those rows only pad).
        self._acc_start = self._k_first * self.hop + self.keep_start
        self._num = np.zeros((0, MOTION_DIM))
        self._den = np.zeros(0)

    def _add_windows(self, k_stop: int) -> None:
        """Reconstruct windows ``_next_k .. k_stop - 1`` and add their kept rows."""
        count = k_stop - self._next_k
        if count <= 0:
            return
        if self._buf is None:
            raise RuntimeError("AutoencoderFilter: windows to add but no input buffered")
        first = self._next_k * self.hop - self._buf_start
        span = (count - 1) * self.hop + self.window
        kept = self._reconstruct(self._buf[first: first + span], count)
        start = self._next_k * self.hop + self.keep_start - self._acc_start
        grow = start + (count - 1) * self.hop + len(self.weights) - len(self._den)
        if grow > 0:
            # Room for a while ahead: a live run adds one window per push, and re-allocating
            # the sums at every push cost as much as the rest of the bookkeeping.
            grow = max(grow, _ACC_RESERVE_FRAMES)
            self._num = np.concatenate([self._num, np.zeros((grow, MOTION_DIM))])
            self._den = np.concatenate([self._den, np.zeros(grow)])
        self._accumulate(self._num, self._den, start, kept)
        self._next_k = k_stop

    def _emit(self, stop: int) -> np.ndarray:
        """Release frames ``_n_out .. stop - 1`` (all contributions added) and forget them."""
        if stop <= self._n_out:
            return np.empty((0, MOTION_DIM))
        lo, hi = self._n_out - self._acc_start, stop - self._acc_start
        out = self._num[lo:hi] / self._den[lo:hi, None]
        self._num = self._num[hi:]
        self._den = self._den[hi:]
        self._acc_start = self._n_out = stop
        # Rows before the next window's first frame are never needed again.
        drop = self._next_k * self.hop - self._buf_start
        if drop > 0:
            if self._buf is None:
                raise RuntimeError("AutoencoderFilter: rows to drop but no input buffered")
            self._buf = self._buf[drop:]
            self._buf_start += drop
        return out

    def input_frames_needed(self) -> int:
        """Input frames (counted from the stream start) that must have arrived before
        :meth:`push` can release anything more: the end of the next window. Rows pushed
        earlier are only buffered, so an upstream stage may batch its work up to here."""
        return self._next_k * self.hop + self.window

    def push(self, chunk: np.ndarray) -> np.ndarray:
        """Consume motion rows (n, 3); return the filtered rows now final."""
        z = self._normalise(chunk)
        if len(z) == 0:
            return np.empty((0, MOTION_DIM))
        if self._buf is None:
            # Edge padding at the start: frames before 0 repeat frame 0.
            self._buf_start = min(0, self._k_first * self.hop)
            self._buf = np.concatenate([np.repeat(z[:1], -self._buf_start, axis=0), z])
        else:
            self._buf = np.concatenate([self._buf, z], axis=0)
        self._n_in += len(z)
        # Window k is complete once its last frame k*hop + W - 1 has arrived.
        self._add_windows((self._n_in - self.window) // self.hop + 1)
        # Frames before the next window's first kept row get no more contributions.
        return self._emit(min(self._n_in, self._next_k * self.hop + self.keep_start))

    def flush(self) -> np.ndarray:
        """Edge-pad the end, return the remaining rows and reset for a new stream."""
        if self._buf is None:
            self._reset()
            return np.empty((0, MOTION_DIM))
        n = self._n_in
        # Last window whose kept rows reach frame n - 1.
        k_stop = (n - 1 - self.keep_start) // self.hop + 1
        need = (k_stop - 1) * self.hop + self.window - self._buf_start
        if need > len(self._buf):
            pad = np.repeat(self._buf[-1:], need - len(self._buf), axis=0)
            self._buf = np.concatenate([self._buf, pad], axis=0)
        self._add_windows(k_stop)
        out = self._emit(n)
        self._reset()
        return out

    # --- offline ---------------------------------------------------------------------------

    def offline(self, x: np.ndarray) -> np.ndarray:
        """The offline twin: filter a whole (n, 3) array at once."""
        z = self._normalise(x)
        n = len(z)
        if n == 0:
            return np.empty((0, MOTION_DIM))
        k0 = self._k_first
        k1 = (n - 1 - self.keep_start) // self.hop + 1  # one past the last window
        lo = k0 * self.hop
        hi = (k1 - 1) * self.hop + self.window
        padded = np.pad(z, ((max(0, -lo), max(0, hi - n)), (0, 0)), mode="edge")
        keep_len = self.keep_stop - self.keep_start
        # Overlap-add on a frame axis that starts at window k0's first kept row.
        base = lo + self.keep_start
        num = np.zeros(((k1 - k0 - 1) * self.hop + keep_len, MOTION_DIM))
        den = np.zeros(len(num))
        for b in range(0, k1 - k0, _OFFLINE_BLOCK_WINDOWS):
            count = min(_OFFLINE_BLOCK_WINDOWS, k1 - k0 - b)
            kept = self._reconstruct(padded[b * self.hop:], count)
            self._accumulate(num, den, b * self.hop, kept)
        start = -base
        return num[start:start + n] / den[start:start + n, None]


__all__ = ["WEIGHT_FLOOR", "AutoencoderFilter", "overlap_weights"]
