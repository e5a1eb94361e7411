"""The input conditioning's numpy DC blocker is scipy's lfilter (controller/audio/conditioning.py).

It replaces ``scipy.signal.lfilter`` only to keep scipy.signal out of the start-up path, so it
must give the same samples, in one call or over any chunking, at every supported rate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from headsync.controller.audio.conditioning import dc_block_filter


@pytest.mark.parametrize("fs", [8000, 16000, 44100, 48000])
def test_matches_lfilter_in_one_call_and_in_chunks(fs):
    pole = math.exp(-2.0 * math.pi * 3.0 / fs)
    x = np.random.default_rng(fs).normal(0.2, 0.3, 5 * fs)
    want, want_z = lfilter([1.0, -1.0], [1.0, -pole], x, zi=[-x[0]])
    got, z = dc_block_filter(x, pole, -x[0])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)
    assert z == pytest.approx(want_z[0], abs=1e-13)
    z, parts = -x[0], []
    for chunk in np.array_split(x, 41):
        y, z = dc_block_filter(chunk, pole, z)
        parts.append(y)
    np.testing.assert_allclose(np.concatenate(parts), want, rtol=0, atol=1e-13)


def test_single_sample_blocks():
    pole = math.exp(-2.0 * math.pi * 3.0 / 16000)
    x = np.linspace(-0.5, 0.5, 50)
    want, _ = lfilter([1.0, -1.0], [1.0, -pole], x, zi=[0.1])
    z, got = 0.1, []
    for v in x:
        y, z = dc_block_filter(np.array([v]), pole, z)
        got.append(y[0])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
