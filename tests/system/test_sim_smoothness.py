"""Smoothness on the simulated head: the post-filter makes the head's motion smoother.

The regressor's output for the shipped test speech drives the simulated XL430 head once
through the autoencoder post-filter and once unfiltered; SPARC of the head's angular speed
(mean over 5 s windows: SPARC compares filters only on equal segments) must be better (less
negative) with the post-filter by at least SPARC_MARGIN (0.25 in paper mode, 0.15 in
low-latency mode).
"""

from __future__ import annotations

import numpy as np
import pytest

from headsync.controller.pipeline import read_wav
from headsync.core.profile import load_profile
from headsync.sim.playback import head_metrics, run_head, targets_from_audio
from tests.sim_helpers import SAMPLE_SPEECH, XL430_PROFILE, shipped_models_config

# Margins in SPARC units (dimensionless arc length), per mode. With the shipped models on the
# shipped XL430 head the post-filter gains 0.57 in paper mode (-3.43 vs -4.00) and 0.39 in
# low-latency mode (-4.28 vs -4.67): the regressor's own output is already slow where it
# follows the voice, so the filter has less jitter to take out than the gain suggests. The
# simulation is deterministic, so the margins guard against a filter that stops smoothing
# (or a head that adds jerk), not against noise.
SPARC_MARGIN = {"paper": 0.25, "low-latency": 0.15}


@pytest.fixture(scope="module")
def speech():
    return read_wav(SAMPLE_SPEECH)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_post_filter_makes_the_simulated_head_smoother(speech, mode) -> None:
    config = shipped_models_config()
    profile = load_profile(XL430_PROFILE)
    heads = {}
    for name in ("ae", "none"):
        source = targets_from_audio(speech, config, profile, name, mode)
        heads[name] = head_metrics(run_head(name, source, profile, config), profile)
    ae, none = heads["ae"]["sparc_angular_speed"], heads["none"]["sparc_angular_speed"]
    assert np.isfinite([ae, none]).all() and ae < 0 and none < 0
    assert ae >= none + SPARC_MARGIN[mode], f"{mode}: SPARC ae {ae:.3f} vs none {none:.3f}"
    # the same regressor output, so the filter does not just flatten the head: it still moves
    moved = [heads["ae"]["joints"][j]["max_error_deg"] for j in ("pan", "tilt", "roll")]
    assert heads["ae"]["frames"] == heads["none"]["frames"]
    assert max(moved) > 0.0
