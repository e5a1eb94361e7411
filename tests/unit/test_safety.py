"""The safety envelope: whatever the pipeline asks for, only safe goals reach the bus."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from headsync.core.profile import load_profile
from headsync.core.safety import SafetyEnvelope
from tests.helpers import REPO_ROOT

PROFILE = load_profile(REPO_ROOT / "config/robots/xl430_head.toml")
TICK = 0.01

# Targets: ordinary angles, huge jumps, and the values a broken model produces.
wild_float = st.one_of(
    st.floats(-4.0, 4.0),
    st.floats(-1e12, 1e12),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 1e308, -1e308]),
)
target_vec = st.lists(wild_float, min_size=3, max_size=3)
# Time steps: on time, late, early, repeated, and (rarely) going backwards.
time_step = st.one_of(st.just(TICK), st.floats(0.0, 0.5), st.floats(-0.02, 0.0))


def envelope() -> SafetyEnvelope:
    return SafetyEnvelope.from_profile(PROFILE, TICK)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(target_vec, time_step), min_size=1, max_size=60),
       st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_every_sent_goal_is_inside_limits_and_speed(seq, start) -> None:
    env = envelope()
    t = 100.0
    prev = env.reset(np.array(start), t)
    assert np.all(prev >= env.min_rad) and np.all(prev <= env.max_rad)
    last_t = t
    for targets, step in seq:
        t += step
        res = env.apply(np.array(targets), t)
        sent = res.sent
        assert np.all(np.isfinite(sent))
        assert np.all(sent >= env.min_rad) and np.all(sent <= env.max_rad)
        dt = min(max(t - last_t, 0.0), TICK)
        assert np.all(np.abs(sent - prev) <= env.max_velocity * dt + 1e-9)
        if not np.all(np.isfinite(targets)):
            assert res.rejected
            np.testing.assert_array_equal(sent, prev)  # the last safe goal is held
        prev = sent
        last_t = max(last_t, t)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-0.4, 0.4), min_size=3, max_size=3))
def test_reachable_targets_are_reached_and_then_passed_through_unchanged(goal) -> None:
    env = envelope()
    env.reset(np.zeros(3), 0.0)
    t = 0.0
    for _ in range(200):  # 2 s at 3 rad/s covers any 0.8 rad move
        t += TICK
        res = env.apply(np.array(goal), t)
    np.testing.assert_allclose(res.sent, goal, atol=1e-12)
    assert not res.clamped


def test_nan_in_one_joint_holds_all_joints_and_recovers() -> None:
    env = envelope()
    env.reset(np.array([0.1, 0.0, -0.1]), 0.0)
    held = env.apply(np.array([0.1, math.nan, -0.1]), 0.01)
    assert held.rejected
    np.testing.assert_array_equal(held.sent, [0.1, 0.0, -0.1])
    ok = env.apply(np.array([0.1, 0.01, -0.1]), 0.02)
    assert not ok.rejected
    np.testing.assert_allclose(ok.sent, [0.1, 0.01, -0.1])


def test_a_long_pause_does_not_allow_a_jump() -> None:
    env = envelope()
    env.reset(np.zeros(3), 0.0)
    res = env.apply(np.array([1.0, 0.5, 0.4]), 10.0)  # ten seconds later
    np.testing.assert_allclose(res.sent, env.max_velocity * TICK)
    assert res.clamped


def test_start_pose_outside_limits_is_clipped_in() -> None:
    env = envelope()
    start = env.reset(np.array([2.0, -2.0, math.nan]), 0.0)
    np.testing.assert_allclose(start, [PROFILE.joints["pan"].max_rad,
                                       PROFILE.joints["tilt"].min_rad, 0.0])


def test_wrong_shape_is_an_error() -> None:
    with pytest.raises(ValueError, match="3 joint targets"):
        envelope().apply(np.zeros(4), 0.0)


def test_inverted_limits_are_refused() -> None:
    with pytest.raises(ValueError, match="inverted"):
        SafetyEnvelope(np.array([0.5, -1, -1]), np.array([0.1, 1, 1]), np.ones(3), TICK)
