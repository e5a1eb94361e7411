"""Smoothness on the simulated head: the post-filter takes the regressor's jitter out.

The regressor's output for the shipped test speech drives the simulated XL430 head once
through the autoencoder post-filter and once unfiltered. The filtered command must have at
most a third of the unfiltered command's power above 5 Hz (the jitter a servo would chase),
and the head's SPARC (mean over 5 s windows) must not be worse than the unfiltered head's.
SPARC alone does not rank these two: a command full of broadband jitter has a flat speed
spectrum, which SPARC scores as smooth (the unfiltered command scores -3.5, the filtered one
-3.9, while the filter takes out 99 % of the power above 10 Hz).
"""

from __future__ import annotations

import numpy as np
import pytest

from headsync.controller.mapping import joints_to_rotvec
from headsync.controller.metrics import hf_power_share
from headsync.controller.pipeline import read_wav
from headsync.core.profile import load_profile
from headsync.sim.playback import head_metrics, run_head, targets_from_audio
from tests.sim_helpers import SAMPLE_SPEECH, XL430_PROFILE, shipped_models_config

# SPARC units: the filtered head may not be rougher than the unfiltered one by more than this
SPARC_TOLERANCE = 0.05
JITTER_RATIO = 3.0  # unfiltered over filtered command power above 5 Hz, at least


@pytest.fixture(scope="module")
def speech():
    return read_wav(SAMPLE_SPEECH)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_post_filter_takes_the_jitter_out_of_the_simulated_head(speech, mode) -> None:
    # the filter's own effect: the gesture sampler (the same samples for both) is off
    config = shipped_models_config({"gestures": {"enabled": False}})
    profile = load_profile(XL430_PROFILE)
    heads, commands = {}, {}
    for name in ("ae", "none"):
        source = targets_from_audio(speech, config, profile, name, mode)
        commands[name] = source["targets"]
        heads[name] = head_metrics(run_head(name, source, profile, config), profile)
    ae, none = heads["ae"]["sparc_angular_speed"], heads["none"]["sparc_angular_speed"]
    assert np.isfinite([ae, none]).all() and ae < 0 and none < 0
    assert ae >= none - SPARC_TOLERANCE, f"{mode}: SPARC ae {ae:.3f} vs none {none:.3f}"
    jitter = {name: hf_power_share(joints_to_rotvec(commands[name])) for name in commands}
    assert jitter["none"] >= JITTER_RATIO * jitter["ae"], jitter
    # the same regressor output, so the filter does not just flatten the head: it still moves
    moved = [heads["ae"]["joints"][j]["max_error_deg"] for j in ("pan", "tilt", "roll")]
    assert heads["ae"]["frames"] == heads["none"]["frames"]
    assert max(moved) > 0.0
