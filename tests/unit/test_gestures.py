"""The gesture sampler: seeded, streaming like offline, amplitude following the activity."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headsync.controller.config import load_config
from headsync.controller.gestures import GestureParams, GestureSampler
from headsync.controller.metrics import hf_power_share
from headsync.controller.pipeline import build_pipeline
from headsync.core.errors import InputError
from tests.model_factory import write_config, write_postfilter, write_regressor

PARAMS = GestureParams(mean_gain=(1.5, 1.2, 2.0), drift_deg=(1.0, 1.5, 1.2), drift_tau_s=2.0,
                       gesture_deg=(0.8, 1.0, 0.6), band_hz=(0.5, 3.0), activity_mean=4.0)


def activity_track(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.uniform(0.0, 10.0, n // 50 + 1), 50)[:n]


def samples(sampler: GestureSampler, activity: np.ndarray) -> np.ndarray:
    """What the sampler adds to a still mean motion, in degrees."""
    return np.rad2deg(sampler.offline(np.zeros((len(activity), 3)), activity))


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 1500), sizes=st.lists(st.integers(1, 300), min_size=1, max_size=12))
def test_streaming_equals_offline_for_any_chunking(n, sizes):
    act = activity_track(n)
    motion = np.deg2rad(np.sin(np.arange(n) / 30.0))[:, None] * np.array([1.0, -2.0, 0.5])
    sampler = GestureSampler(PARAMS, seed=3)
    out, i, k = [], 0, 0
    while i < n:
        size = sizes[k % len(sizes)]
        out.append(sampler.push(motion[i:i + size], act[i:i + size]))
        i, k = i + size, k + 1
    np.testing.assert_allclose(np.concatenate(out), sampler.offline(motion, act), atol=1e-12)


def test_the_same_seed_gives_the_same_motion_and_another_seed_other_motion():
    act = activity_track(2000)
    a = samples(GestureSampler(PARAMS, seed=1), act)
    np.testing.assert_array_equal(a, samples(GestureSampler(PARAMS, seed=1), act))
    assert np.abs(a - samples(GestureSampler(PARAMS, seed=2), act)).max() > 1e-3
    sampler = GestureSampler(PARAMS, seed=1)
    still = np.zeros((2000, 3))
    sampler.push(still, act)
    sampler.flush()  # a new stream starts over
    np.testing.assert_array_equal(np.rad2deg(sampler.push(still, act)), a)


def test_a_lively_voice_moves_the_head_faster_than_a_pause():
    n = 60_000
    quiet = samples(GestureSampler(PARAMS, seed=0), np.full(n, 0.5))
    lively = samples(GestureSampler(PARAMS, seed=0), np.full(n, 8.0))
    speed_quiet = np.gradient(quiet, axis=0).std(axis=0) * 100
    speed_lively = np.gradient(lively, axis=0).std(axis=0) * 100
    assert np.all(speed_lively > 4 * speed_quiet)
    # with no activity only the drift is left: its std is the card's drift_deg
    still = samples(GestureSampler(PARAMS, seed=0), np.zeros(n))
    np.testing.assert_allclose(still.std(axis=0), PARAMS.drift_deg, rtol=0.25)


def test_samples_are_smooth_and_start_at_rest():
    act = np.full(30_000, PARAMS.activity_mean)
    deg = samples(GestureSampler(PARAMS, seed=4), act)
    assert hf_power_share(deg) < 0.001  # no > 5 Hz jitter for the servos to chase
    assert np.abs(deg[0]).max() < 0.05  # no jump to a random pose at the first frame
    first, rest = deg[100:300].std(axis=0), deg[5000:].std(axis=0)
    assert np.all(first > 0.3 * rest)  # grown in within a second or two


def test_the_mean_motion_is_scaled_by_the_fitted_gain_and_scale_zero_leaves_it_alone():
    act = activity_track(500)
    motion = np.deg2rad(np.random.default_rng(0).normal(0, 2, (500, 3)))
    plain = GestureSampler(PARAMS, seed=0, scale=0.0).offline(motion, act)
    np.testing.assert_array_equal(plain, motion)
    no_samples = GestureParams(**{**PARAMS.__dict__, "drift_deg": (0.0, 0.0, 0.0),
                                  "gesture_deg": (0.0, 0.0, 0.0)})
    np.testing.assert_allclose(GestureSampler(no_samples).offline(motion, act),
                               motion * np.array(PARAMS.mean_gain), atol=1e-15)


@pytest.mark.parametrize("key,value,message", [
    ("drift_deg", [1.0, 2.0], r"gestures\.drift_deg must be 3 number"),
    ("band_hz", [3.0, 0.5], r"gestures\.band_hz must be 0 < low < high"),
    ("activity_mean", 0.0, r"gestures\.drift_tau_s and activity_mean must be > 0"),
    ("gesture_deg", [1.0, "x", 1.0], r"gestures\.gesture_deg"),
])
def test_a_bad_gestures_table_names_the_card_and_key(tmp_path, key, value, message):
    table = PARAMS.to_card()
    table[key] = value
    with pytest.raises(InputError, match=message):
        GestureParams.from_card(table, tmp_path / "reg.json")


@pytest.fixture(scope="module")
def configs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gesture_models")
    reg = write_regressor(folder, "reg", past=25, future=25, hidden=16, activity=True)[0]
    pf = write_postfilter(folder, "pf", window=50, hop=25, hidden=16)[0]
    with_gestures = write_config(folder / "on.toml", (reg, pf), (reg, pf))
    without = write_config(folder / "off.toml", (reg, pf), (reg, pf),
                           extra="[gestures]\nenabled = false\n")
    return load_config(with_gestures), load_config(without), reg


def test_pipeline_applies_the_sampler_to_the_filtered_motion_and_its_activity(configs):
    on, off, _ = configs
    audio = np.random.default_rng(0).normal(0, 0.1, 16000 * 3)
    with_g = build_pipeline(on).run(audio, block_samples=1234)
    plain_pipe = build_pipeline(off)
    plain = plain_pipe.run(audio)
    np.testing.assert_allclose(with_g.raw, plain.raw, atol=1e-9)
    # the activity the regressor predicted, offline, gives exactly the added samples
    from headsync.controller.features import mfcc

    reg = plain_pipe.regressor
    reg.offline(mfcc(audio, on.features))
    activity = reg.last_activity[:len(plain)]
    expected = GestureSampler(GestureParams.from_card(
        reg.model.card.raw["gestures"], "card"), seed=0).offline(plain.filtered, activity)
    np.testing.assert_allclose(with_g.filtered, expected, atol=1e-6)


def test_a_regressor_without_activity_output_runs_without_gestures(tmp_path):
    reg = write_regressor(tmp_path, "old", past=25, future=25, hidden=16)[0]
    pf = write_postfilter(tmp_path, "pf", window=50, hop=25, hidden=16)[0]
    pipe = build_pipeline(load_config(write_config(tmp_path / "c.toml", (reg, pf), (reg, pf))))
    assert pipe.gestures is None


def test_a_card_with_a_broken_gestures_table_is_refused_before_anything_runs(tmp_path):
    reg = write_regressor(tmp_path, "reg", past=25, future=25, hidden=16, activity=True)[0]
    card = json.loads(reg.with_suffix(".json").read_text())
    card["gestures"]["band_hz"] = [0.5]
    reg.with_suffix(".json").write_text(json.dumps(card))
    pf = write_postfilter(tmp_path, "pf", window=50, hop=25, hidden=16)[0]
    cfg = load_config(write_config(tmp_path / "c.toml", (reg, pf), (reg, pf)))
    with pytest.raises(InputError, match=r"reg\.json: card key gestures\.band_hz"):
        build_pipeline(cfg)
