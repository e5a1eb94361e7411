"""How long a servo takes to follow its target: the stimulus and the fit, shared by the
simulated head (``sim/lag.py``, the shipped profiles' ``lag_ms``) and ``headsync calibrate
--lag`` on a real or emulated bus (``firmware_bridge/lag_calibration.py``).

The lag is defined as the runtime uses it (``controller/runtime.py``): the time from writing a
target to the joint being there. It is measured on a chirp around the neutral pose, small
enough that the drive never saturates and slow to fast across the band of speech-driven head
motion (0.2-3 Hz), by cross-correlating the commanded and the measured joint *velocity*
(gestures carry the timing; slow drift would widen the correlation peak), with the peak
refined by a parabola for sub-sample resolution. Measurements are resampled by their own
timestamps onto the command grid, so a read that comes some ms after its tick is not
mistaken for lag.
"""

from __future__ import annotations

import math

import numpy as np

CHIRP_F0_HZ = 0.2
CHIRP_F1_HZ = 3.0
CHIRP_AMPLITUDE_RAD = math.radians(4.0)
CHIRP_SECONDS = 8.0
MAX_LAG_S = 0.3


def chirp(rate_hz: float, seconds: float = CHIRP_SECONDS, amplitude_rad: float =
          CHIRP_AMPLITUDE_RAD, f0_hz: float = CHIRP_F0_HZ, f1_hz: float = CHIRP_F1_HZ,
          phase: float = 0.0) -> np.ndarray:
    """A linear chirp from ``f0_hz`` to ``f1_hz`` around 0, sampled at ``rate_hz``.

    Faded in and out over 0.5 s (raised cosine), so it starts and ends at rest at 0.
    """
    n = round(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    k = (f1_hz - f0_hz) / seconds
    x = np.sin(2 * np.pi * (f0_hz * t + 0.5 * k * t * t) + phase)
    fade = np.ones(n)
    m = min(n // 2, round(0.5 * rate_hz))
    if m > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(m) / m)
        fade[:m] = ramp
        fade[n - m:] = ramp[::-1]
    return amplitude_rad * x * fade


def xcorr_lag_s(reference: np.ndarray, delayed: np.ndarray, fs: float,
                max_lag_s: float = MAX_LAG_S) -> float:
    """Delay of ``delayed`` behind ``reference`` (same length, rate ``fs``), seconds.

    Mean-removed; a fixed central segment of the reference is slid along ``delayed`` so every
    lag sums the same number of products; the peak is refined by a parabola. 0.0 for a
    constant signal.
    """
    a = np.asarray(reference, dtype=float) - np.mean(reference)
    b = np.asarray(delayed, dtype=float) - np.mean(delayed)
    n = len(a)
    if n != len(b):
        raise ValueError(f"signals differ in length: {n} vs {len(b)}")
    max_lag = min(round(max_lag_s * fs), (n - 3) // 3)
    if max_lag < 1 or not np.any(a) or not np.any(b):
        return 0.0
    seg = a[max_lag: n - max_lag]
    lags = np.arange(-max_lag, max_lag + 1)
    corr = np.array([np.dot(seg, b[max_lag + k: n - max_lag + k]) for k in lags])
    i = int(np.argmax(corr))
    shift = 0.0
    if 0 < i < len(corr) - 1:
        y0, y1, y2 = corr[i - 1], corr[i], corr[i + 1]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            shift = 0.5 * (y0 - y2) / denom
    return float((lags[i] + shift) / fs)


def fit_lag_s(t_command: np.ndarray, command: np.ndarray, t_measured: np.ndarray,
              measured: np.ndarray) -> float:
    """Lag of a joint behind its targets, seconds.

    Args:
        t_command: (n,) times the targets were written (a uniform control-rate grid).
        command: (n,) targets, radians.
        t_measured: (m,) times the positions were read (any spacing, increasing).
        measured: (m,) positions read, radians.

    Returns:
        How long after a target was written the joint was there (positive: later).

    Raises:
        ValueError: fewer than 20 samples, or times not increasing.
    """
    t_command = np.asarray(t_command, dtype=float)
    t_measured = np.asarray(t_measured, dtype=float)
    command = np.asarray(command, dtype=float)
    measured = np.asarray(measured, dtype=float)
    if len(t_command) < 20 or len(t_measured) < 20:
        raise ValueError("need at least 20 commanded and 20 measured samples")
    if np.any(np.diff(t_measured) <= 0) or np.any(np.diff(t_command) <= 0):
        raise ValueError("sample times must increase")
    dt = float(np.median(np.diff(t_command)))
    # the positions at the instants the targets were written
    grid = t_command[0] + dt * np.arange(len(t_command))
    inside = (grid >= t_measured[0]) & (grid <= t_measured[-1])
    pos = np.interp(grid[inside], t_measured, measured)
    cmd = command[inside]
    dc, dp = np.diff(cmd), np.diff(pos)
    if np.ptp(dc) > 0 and np.ptp(dp) > 0:
        return xcorr_lag_s(dc, dp, 1.0 / dt)
    return xcorr_lag_s(cmd, pos, 1.0 / dt)


def lead_ticks(lags_ms: tuple[float, ...] | list[float] | np.ndarray, rate_hz: float
               ) -> np.ndarray:
    """How many control ticks early each joint is written: its lag rounded to whole ticks
    (the runtime, ``controller/runtime.py``, and the simulation, ``sim/playback.py``)."""
    lags = np.asarray(lags_ms, dtype=float)
    return np.rint(np.maximum(lags, 0.0) * 1e-3 * rate_hz).astype(int)


def shift_early(targets: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """(n, j) targets with column j moved ``ticks[j]`` rows earlier, the last row held: what
    a head is sent, tick by tick, when each joint is commanded its lead early."""
    targets = np.asarray(targets, dtype=float)
    out = np.empty_like(targets)
    n = len(targets)
    for j, k in enumerate(np.asarray(ticks, dtype=int)):
        idx = np.minimum(np.arange(n) + int(k), n - 1)
        out[:, j] = targets[idx, j]
    return out
