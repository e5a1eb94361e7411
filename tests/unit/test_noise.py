"""The paper's noise models, seeded."""

import numpy as np
import pytest

from headsync.controller.noise import add_noise, dropout_noise, gaussian_noise
from tests.helpers import head_motion


def test_dropout_zeroes_half_of_each_window_in_all_axes():
    m = head_motion(10.0) + 1.0  # no true zeros
    noisy = dropout_noise(m, np.random.default_rng(0))
    dropped = np.all(noisy == 0.0, axis=1)
    assert np.all(np.any(noisy == 0.0, axis=1) == dropped)  # all three axes at once
    assert dropped.reshape(-1, 50).sum(axis=1).tolist() == [25] * 20
    assert np.array_equal(noisy[~dropped], m[~dropped])


def test_gaussian_noise_is_02_in_normalised_units():
    m = head_motion(60.0)
    noisy = gaussian_noise(m, np.random.default_rng(0))
    ratio = (noisy - m).std(axis=0) / m.std(axis=0)
    assert ratio == pytest.approx(np.full(3, 0.2), rel=0.05)


def test_seeded():
    m = head_motion(5.0)
    assert np.array_equal(add_noise("dropout", m, 3), add_noise("dropout", m, 3))
    assert not np.array_equal(add_noise("gaussian", m, 3), add_noise("gaussian", m, 4))
