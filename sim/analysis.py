"""Tracking, lag and smoothness numbers of a simulated run (commanded vs simulated joints).

Both arrays are sampled at the control rate at the same instants: row k of ``commanded`` is
the target written at tick k, row k of ``simulated`` the joint angle read at the start of
tick k (before that write), so any lag measured is physical, bus delay included.
"""

from __future__ import annotations

import numpy as np

from headsync.core.head import JOINT_ORDER
from headsync.core.servo_lag import xcorr_lag_s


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
