"""Fitting the gesture sampler's gains: they give back the spread that the regressor lost."""

from __future__ import annotations

import numpy as np

from headsync.controller.gestures import GestureParams, GestureSampler
from headsync.models.training.gestures import activity_target, fit_gesture_params


def test_fitted_gains_recover_the_residual_a_known_sampler_made():
    """Truth = prediction + samples of a sampler with known gains: the fit finds the gains."""
    true = GestureParams(mean_gain=(1.0, 1.0, 1.0), drift_deg=(1.5, 2.5, 2.0), drift_tau_s=1.0,
                         gesture_deg=(1.0, 0.4, 0.8), band_hz=(0.5, 3.0), activity_mean=5.0)
    rng = np.random.default_rng(0)
    truths, preds, acts = [], [], []
    for i in range(12):
        n = 3000
        act = np.repeat(rng.uniform(1.0, 9.0, n // 100), 100)
        pred = np.deg2rad(np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0))
        truths.append(GestureSampler(true, seed=i).offline(pred, act))
        preds.append(pred)
        acts.append(act)
    fitted, record = fit_gesture_params(truths, preds, acts)
    np.testing.assert_allclose(fitted.drift_deg, true.drift_deg, rtol=0.2)
    np.testing.assert_allclose(fitted.gesture_deg, true.gesture_deg, rtol=0.2, atol=0.1)
    assert record["fitted_on"].startswith("12 validation utterances")


def test_a_perfect_regressor_leaves_nothing_to_sample():
    rng = np.random.default_rng(1)
    truth = [np.deg2rad(np.cumsum(rng.normal(0, 0.05, (2000, 3)), axis=0)) for _ in range(3)]
    fitted, _ = fit_gesture_params(truth, truth, [np.full(2000, 3.0)] * 3)
    assert max(fitted.drift_deg + fitted.gesture_deg) < 1e-6


def test_activity_is_the_log_speed_of_the_motion():
    t = np.arange(2000) / 100.0
    still = np.zeros((2000, 3))
    nodding = np.zeros((2000, 3))
    nodding[:, 0] = np.deg2rad(3.0 * np.sin(2 * np.pi * 1.0 * t))  # 3 deg at 1 Hz
    assert np.allclose(activity_target(still), 0.0)
    # mean |d/dt 3 sin(2 pi t)| = 3 * 2 pi * 2 / pi = 12 deg/s
    assert abs(np.median(np.expm1(activity_target(nodding))) - 12.0) < 0.5


def test_a_regressor_that_moves_half_as_much_as_the_truth_is_scaled_back_up():
    """Global-variance compensation: truth = 2 x prediction needs gain 2 and no samples."""
    rng = np.random.default_rng(2)
    t = np.arange(3000) / 100.0
    preds = [np.deg2rad(np.stack([np.sin(2 * np.pi * f * t + rng.uniform(0, 6))
                                  for f in (0.7, 1.1, 0.9)], axis=1)) for _ in range(4)]
    fitted, _ = fit_gesture_params([2.0 * p for p in preds], preds, [np.full(3000, 3.0)] * 4)
    np.testing.assert_allclose(fitted.mean_gain, 2.0, rtol=0.02)
    assert max(fitted.drift_deg + fitted.gesture_deg) < 0.1
