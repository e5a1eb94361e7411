"""Training side of the gesture sampler (``controller/gestures.py``).

- :func:`activity_target`: what the regressor's 4th output learns, the head's motion
  activity: the speed (deg/s) of the motion low-passed at 5 Hz, averaged over 250 ms (the
  definitions of ``models/reference/speech_coupling.json``), as ``log1p``.
- :func:`fit_gesture_params`: the sampler's gains, fitted on validation speakers so that
  the regressor's mean (scaled) plus the samples has the spread and the speed of the true
  motion per axis (an MSE regressor predicts the mean of what it cannot tell apart, so its
  output moves less than the truth: global-variance compensation plus a slow drift give the
  variance back, with the mean's speech-locked motion kept first).
"""

from __future__ import annotations

import numpy as np

from headsync.controller.gestures import (
    GestureParams,
    band_pass_taps,
    drift_pole,
    drift_unit_gain,
)
from headsync.controller.metrics import lowpass_angles_deg, motion_speed_deg_s
from headsync.core.rates import FRAME_RATE_HZ

FS = float(FRAME_RATE_HZ)
ACTIVITY_BLOCK_S = 0.25
DRIFT_TAU_S = 0.5  # seconds per one-pole stage: sway of about a second, visible in short clips
MAX_MEAN_GAIN = 3.0  # the regressor's mean is never amplified beyond this (its errors grow too)
BAND_HZ = (0.5, 3.0)


def activity_target(motion_rad: np.ndarray) -> np.ndarray:
    """``log1p`` of the 250 ms mean speed (deg/s) of the 5 Hz low-passed motion, (n,).

    The speed is the speech-coupling measures' (:func:`controller.metrics.motion_speed_deg_s`),
    so what the regressor learns is what the report measures.
    """
    speed = motion_speed_deg_s(motion_rad, FS)
    k = round(ACTIVITY_BLOCK_S * FS)
    kernel = np.ones(k) / k
    smooth = np.convolve(np.pad(speed, (k // 2, k - 1 - k // 2), mode="edge"), kernel, "valid")
    return np.log1p(smooth)


def _unit_velocity_var() -> tuple[float, float]:
    """Velocity variance ((deg/s)^2 per deg^2) of the sampler's unit drift and band process."""
    pole = drift_pole(DRIFT_TAU_S)
    n = int(40 * DRIFT_TAU_S * FS)
    h = drift_unit_gain(pole) * (np.arange(n) + 1.0) * pole ** np.arange(n)
    drift = float(np.sum((np.diff(h, prepend=0.0) * FS) ** 2))
    taps = band_pass_taps(BAND_HZ)
    band = float(np.sum((np.diff(taps, prepend=0.0, append=0.0) * FS) ** 2))
    return drift, band


def _centred_lowpassed(motions: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Pooled (position, velocity) of the 5 Hz low-passed motions, each about its mean."""
    pos, vel = [], []
    for m in motions:
        x = lowpass_angles_deg(m, FS)
        x -= x.mean(axis=0)  # about the filtered mean, as the low-pass's edges move it a little
        pos.append(x)
        vel.append(np.gradient(x, axis=0) * FS)
    return np.concatenate(pos), np.concatenate(vel)


def fit_gesture_params(truths: list[np.ndarray], preds: list[np.ndarray],
                       activities: list[np.ndarray]) -> tuple[GestureParams, dict]:
    """Gains that give the output the truth's position and velocity variance per axis.

    Args:
        truths: true motion per utterance (rad, (n, 3)).
        preds: the regressor's (post-filter input) motion for the same frames (rad).
        activities: the regressor's predicted activity (deg/s, (n,)).

    Returns:
        The parameters and a record of what they were fitted to (for the card).

    The output is ``gain * mean + drift + gestures``, the three independent, so per axis its
    variance is ``gain^2 Pm + a + g m2`` and its velocity variance ``gain^2 Vm + a vd +
    g m2 vb`` (``Pm``/``Vm`` the mean's, ``a`` the drift variance, ``g`` the gesture variance
    at the mean activity, ``m2`` the mean squared activity over its mean squared, ``vd``/``vb``
    the unit processes' velocity variances; all of the 5 Hz low-passed motion, each utterance
    about its mean). Both are set to the truth's. The mean's speech-locked motion is kept
    first: its gain is what leaves the truth's velocity-to-position ratio to the slow drift
    (within 1..``MAX_MEAN_GAIN``, global-variance compensation); the rest goes to the drift
    and the gestures (a negative solution clipped to 0 and the other refitted).
    """
    pos_t, vel_t = _centred_lowpassed(truths)
    pos_m, vel_m = _centred_lowpassed(preds)
    act = np.maximum(np.concatenate([np.asarray(a, dtype=np.float64) for a in activities]), 0.0)
    mean_act = float(act.mean())
    m2 = float(np.mean(act ** 2)) / mean_act ** 2
    vd, vb = _unit_velocity_var()
    gains, drift, gesture = [], [], []
    for k in range(3):
        p_t, v_t = float(np.mean(pos_t[:, k] ** 2)), float(np.mean(vel_t[:, k] ** 2))
        p_m, v_m = float(np.mean(pos_m[:, k] ** 2)), float(np.mean(vel_m[:, k] ** 2))
        num, den = v_t - vd * p_t, v_m - vd * p_m
        gain = float(np.clip(np.sqrt(num / den), 1.0, MAX_MEAN_GAIN)) \
            if num > 0 and den > 0 else 1.0
        p_r, v_r = max(p_t - gain ** 2 * p_m, 0.0), max(v_t - gain ** 2 * v_m, 0.0)
        a, g = (float(v) for v in np.linalg.solve([[1.0, m2], [vd, m2 * vb]], [p_r, v_r]))
        if g < 0:
            a, g = p_r, 0.0
        elif a < 0:
            a, g = 0.0, v_r / (m2 * vb)
        gains.append(gain)
        drift.append(float(np.sqrt(a)))
        gesture.append(float(np.sqrt(g)))
    params = GestureParams(mean_gain=(gains[0], gains[1], gains[2]),
                           drift_deg=(drift[0], drift[1], drift[2]), drift_tau_s=DRIFT_TAU_S,
                           gesture_deg=(gesture[0], gesture[1], gesture[2]), band_hz=BAND_HZ,
                           activity_mean=mean_act)

    def std(x: np.ndarray) -> list[float]:
        return np.sqrt(np.mean(x ** 2, axis=0)).round(3).tolist()

    record = {"truth_std_deg": std(pos_t), "truth_velocity_std_deg_s": std(vel_t),
              "mean_std_deg": std(pos_m), "mean_velocity_std_deg_s": std(vel_m),
              "fitted_on": f"{len(truths)} validation utterances, {len(pos_t)} frames"}
    return params, record
