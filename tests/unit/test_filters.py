"""Classical filters: streaming equals offline for any chunking; look-ahead as stated;
the same results as scipy's reference filters; the paper's matching rule."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import gaussian_filter1d, uniform_filter1d
from scipy.signal import savgol_filter

from headsync.controller.config import load_config
from headsync.controller.filters import (
    FILTERS,
    Identity,
    OneEuroFilter,
    gaussian,
    make_filter,
    moving_average,
    savitzky_golay,
)
from headsync.controller.filters.fir import edge_normalised_gaussian_matrix
from headsync.controller.filters.matching import match_hf_share
from headsync.controller.metrics import hf_power_share
from headsync.controller.stream import run_stream, split_chunks
from tests.helpers import head_motion

CLASSICAL = {
    "mva": lambda: moving_average(35),
    "mva_even": lambda: moving_average(8),
    "gaussian": lambda: gaussian(8.0),
    "savgol": lambda: savitzky_golay(31, 3),
    "one_euro": lambda: OneEuroFilter(1.0, 0.5, 1.0),
    "none": Identity,
}
SIGNAL = head_motion(4.0, seed=5) + 0.01 * np.random.default_rng(5).normal(size=(400, 3))


@pytest.mark.parametrize("name", sorted(CLASSICAL))
@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(min_value=0, max_value=120), min_size=1, max_size=40),
       n=st.integers(min_value=1, max_value=400))
def test_streaming_equals_offline_for_any_chunking(name, sizes, n):
    stage = CLASSICAL[name]()
    x = SIGNAL[:n]
    out = run_stream(stage, split_chunks(x, sizes))
    assert out.shape == x.shape
    assert np.abs(out - CLASSICAL[name]().offline(x)).max() <= 1e-9


def test_matches_scipy_reference_filters():
    x = SIGNAL
    assert np.allclose(moving_average(35).offline(x),
                       uniform_filter1d(x, 35, axis=0, mode="nearest"), atol=1e-12)
    assert np.allclose(gaussian(8.0).offline(x),
                       gaussian_filter1d(x, 8.0, axis=0, mode="nearest"), atol=1e-12)
    assert np.allclose(savitzky_golay(31, 3).offline(x),
                       savgol_filter(x, 31, 3, axis=0, mode="nearest"), atol=1e-12)


@pytest.mark.parametrize("name, lookahead", [("mva", 17), ("mva_even", 4), ("gaussian", 32),
                                             ("savgol", 15), ("one_euro", 0), ("none", 0)])
def test_stated_lookahead_is_the_real_one(name, lookahead):
    """An impulse at frame 100 must not move any output before frame 100 - look-ahead, and a
    stage holding back exactly ``latency_frames`` emits frame t when t + latency arrived."""
    stage = CLASSICAL[name]()
    assert stage.latency_frames == lookahead
    x = np.zeros((200, 3))
    x[100] = 1.0
    y = stage.offline(x)
    assert np.all(y[: 100 - lookahead] == 0.0)
    streaming = CLASSICAL[name]()
    emitted = sum(len(streaming.push(x[i:i + 1])) for i in range(150))
    assert emitted == 150 - lookahead


def test_one_euro_follows_fast_motion_and_smooths_rest():
    t = np.arange(300) / 100
    step = np.where(t > 1.0, 0.3, 0.0)[:, None] * np.ones(3)
    noisy = step + 0.005 * np.random.default_rng(0).normal(size=step.shape)
    out = OneEuroFilter(1.0, 5.0).offline(noisy)
    assert out[:90].std() < noisy[:90].std() / 2  # jitter at rest is damped
    assert out[130, 0] > 0.25  # but the jump is followed within 300 ms


def test_make_filter_uses_config_and_lists_every_method():
    cfg = load_config(overrides={"filter": {"method": "gaussian", "gaussian": {"sigma": 2.0}}})
    assert make_filter(cfg).latency_frames == 8
    assert set(FILTERS) == {"ae", "mva", "gaussian", "savgol", "one_euro", "none"}


def test_matching_rule_finds_window_and_sigma_of_equal_hf_share():
    rng = np.random.default_rng(7)
    raw = head_motion(30.0, seed=7) + 0.01 * rng.normal(size=(3000, 3))
    target = hf_power_share(gaussian(5.0).offline(raw))
    m = match_hf_share(raw, target)
    assert m.gaussian_sigma == pytest.approx(5.0, rel=0.05)
    assert abs(m.mva_share - target) < 0.3 * target


# --- the windowed Gaussian of the autoencoder's low-pass design --------------------------------


@pytest.mark.parametrize("window, sigma", [(41, 3.0), (50, 1.7), (9, 0.8)])
def test_edge_normalised_gaussian_rows_sum_to_one_and_keep_a_constant(window, sigma):
    g = edge_normalised_gaussian_matrix(window, sigma)
    assert g.shape == (window, window)
    np.testing.assert_allclose(g.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(g @ np.full(window, 0.3), 0.3, atol=1e-12)
    assert np.all(g >= 0)


def test_edge_normalised_gaussian_centre_row_is_the_fir_gaussian_kernel():
    """Away from the window's edges the matrix is the centred Gaussian filter: the centre row
    of a 41-frame window is gaussian(3)'s kernel with its radius at the window's half."""
    g = edge_normalised_gaussian_matrix(41, 3.0)
    np.testing.assert_allclose(g[20], gaussian(3.0, truncate=20 / 3.0).kernel, atol=1e-12)
    x = SIGNAL[:41]
    np.testing.assert_allclose(g[20] @ x, gaussian(3.0, truncate=20 / 3.0).offline(x)[20],
                               atol=1e-12)


def test_edge_normalised_gaussian_is_one_sided_at_the_window_end():
    """The last row averages only frames before it (a half Gaussian): no padding, no
    look-ahead past the window, which is what the low-latency layout's last rows use."""
    sigma = 2.0
    g = edge_normalised_gaussian_matrix(50, sigma)
    half = np.exp(-0.5 * (np.arange(49, -1, -1) / sigma) ** 2)
    np.testing.assert_allclose(g[-1], half / half.sum(), atol=1e-12)
    np.testing.assert_allclose(g[0], g[-1][::-1], atol=1e-12)


@pytest.mark.parametrize("window, sigma", [(0, 1.0), (5, 0.0), (5, -1.0)])
def test_edge_normalised_gaussian_refuses_bad_arguments(window, sigma):
    with pytest.raises(ValueError):
        edge_normalised_gaussian_matrix(window, sigma)
