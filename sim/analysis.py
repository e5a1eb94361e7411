"""Tracking, lag and smoothness numbers of a simulated run (commanded vs simulated joints).

Both arrays are sampled at the control rate at the same instants: row k of ``commanded`` is
the target written at tick k, row k of ``simulated`` the joint angle read at the start of
tick k (before that write), so any lag measured is physical, bus delay included.
"""

from __future__ import annotations

import numpy as np

from headsync.core.head import JOINT_ORDER


def xcorr_lag_s(reference: np.ndarray, delayed: np.ndarray, fs: float,
                max_lag_s: float = 0.3) -> float:
    """Delay of ``delayed`` behind ``reference`` by cross-correlation, in seconds.

    Both signals are mean-removed. The reference is cut to a fixed central segment (``max_lag``
    samples short of both ends) and slid along ``delayed``, so every lag sums the same number
    of products: normalising a full cross-correlation by its overlap instead biases the peak
    of slow signals (a 0.5 Hz sine read 12 ms late). The peak over lags -max_lag..max_lag is
    refined by a parabola through its neighbours, for sub-sample resolution. A constant
    signal has no measurable lag: 0.0.

    Args:
        reference: 1-D signal.
        delayed: 1-D signal of the same length, expected to follow ``reference``.
        fs: sampling rate, Hz.
        max_lag_s: largest lag searched, seconds.

    Returns:
        Lag in seconds (positive: ``delayed`` comes later).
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


def tracking_lag_s(commanded: np.ndarray, simulated: np.ndarray, fs: float) -> float:
    """Lag of a joint behind its targets: cross-correlation of the two angular velocities.

    Velocities, not angles: head motion is mostly slow drift, whose broad correlation peak
    makes an angle-based lag swing by tens of ms between recordings; the gestures, which
    carry the timing, dominate the velocity. Falls back to angles for a constant velocity.
    """
    dc = np.diff(np.asarray(commanded, dtype=float))
    ds = np.diff(np.asarray(simulated, dtype=float))
    if np.ptp(dc) > 0 and np.ptp(ds) > 0:
        return xcorr_lag_s(dc, ds, fs)
    return xcorr_lag_s(commanded, simulated, fs)


def tracking_report(commanded: np.ndarray, simulated: np.ndarray, fs: float,
                    lower: np.ndarray | None = None, upper: np.ndarray | None = None
                    ) -> dict[str, dict[str, float]]:
    """Per joint: RMS and max tracking error (deg), lag (ms) and limit excursion (deg).

    Args:
        commanded: (n, 3) joint targets, radians.
        simulated: (n, 3) simulated joint angles at the same instants, radians.
        fs: sampling rate, Hz.
        lower: joint lower limits (rad); with ``upper``, reports how far outside they went.
        upper: joint upper limits (rad).

    Returns:
        ``{joint: {"rms_error_deg", "max_error_deg", "lag_ms", "limit_excursion_deg"}}``;
        the lag is :func:`tracking_lag_s`.
    """
    commanded = np.asarray(commanded, dtype=float)
    simulated = np.asarray(simulated, dtype=float)
    out: dict[str, dict[str, float]] = {}
    for j, name in enumerate(JOINT_ORDER):
        err = simulated[:, j] - commanded[:, j]
        row = {"rms_error_deg": float(np.degrees(np.sqrt(np.mean(err ** 2)))),
               "max_error_deg": float(np.degrees(np.max(np.abs(err)))),
               "lag_ms": 1000.0 * tracking_lag_s(commanded[:, j], simulated[:, j], fs)}
        if lower is not None and upper is not None:
            below = np.max(lower[j] - simulated[:, j])
            above = np.max(simulated[:, j] - upper[j])
            row["limit_excursion_deg"] = float(np.degrees(max(0.0, below, above)))
        out[name] = row
    return out


def joint_speed(joints: np.ndarray, fs: float) -> np.ndarray:
    """Per-joint absolute angular speed (rad/s), (n - 1, 3), by first differences."""
    return np.abs(np.diff(np.asarray(joints, dtype=float), axis=0)) * fs
