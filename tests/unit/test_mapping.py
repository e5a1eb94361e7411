"""Rotation vector -> pan/tilt/roll joint targets (controller/mapping.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from headsync.controller.config import IdleConfig, JointMapping, MappingConfig, load_config
from headsync.controller.mapping import (
    IDLE_FADE_OUT_S,
    HeadMapper,
    joints_to_rotvec,
    rotvec_to_joints,
)
from headsync.controller.stream import split_chunks
from headsync.core.profile import JointProfile, RobotProfile, load_profile
from headsync.core.resources import resolve_path

RATE = 100.0


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def profile(limits=(1.2, 0.6, 0.5), neutral=(0.0, 0.0, 0.0), vmax=(3.0, 3.0, 3.0)):
    joints = {name: JointProfile(id=i + 1, model="XL430-W250", min_rad=-lim, max_rad=lim,
                                 neutral_rad=neu, max_velocity_rad_s=v)
              for i, (name, lim, neu, v) in
              enumerate(zip(("pan", "tilt", "roll"), limits, neutral, vmax, strict=True))}
    return RobotProfile(name="test", joints=joints)


def mapping(idle: bool = False, **kw) -> MappingConfig:
    base = MappingConfig(idle=IdleConfig(enabled=idle))
    return dataclasses.replace(base, **kw)


def rest_start(n: int, amp=(0.3, 0.2, 0.15), freq=(0.5, 0.8, 0.3)) -> np.ndarray:
    """Joint-space motion that starts at rest (1 - cos shapes): within default limits."""
    t = np.arange(n) / RATE
    return np.stack([a * (1 - np.cos(2 * np.pi * f * t)) / 2 for a, f in
                     zip(amp, freq, strict=True)], axis=1)


# --- the decomposition ----------------------------------------------------------------------


def test_single_axis_rotations_move_only_their_joint():
    pan, tilt, roll = rotvec_to_joints(np.array([[0, 0.3, 0], [0.2, 0, 0], [0, 0, -0.1]]))
    np.testing.assert_allclose(pan, [0.3, 0, 0], atol=1e-12)    # y (vertical) -> pan
    np.testing.assert_allclose(tilt, [0, 0.2, 0], atol=1e-12)   # x (lateral) -> tilt
    np.testing.assert_allclose(roll, [0, 0, -0.1], atol=1e-12)  # z (frontal) -> roll


def test_joint_angles_rebuild_the_head_rotation_through_the_serial_chain():
    rng = np.random.default_rng(0)
    rotvecs = rng.uniform(-0.6, 0.6, (50, 3))
    for r, (pan, tilt, roll) in zip(rotvecs, rotvec_to_joints(rotvecs), strict=True):
        # pan about the base's vertical axis, then tilt about the turned lateral axis, then
        # roll about the tilted frontal axis.
        chain = rot_y(pan) @ rot_x(tilt) @ rot_z(roll)
        np.testing.assert_allclose(chain, Rotation.from_rotvec(r).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(joints_to_rotvec(rotvec_to_joints(rotvecs)), rotvecs, atol=1e-12)


def test_numpy_decomposition_matches_scipys_yxz_euler_angles():
    # rotvec_to_joints avoids importing scipy.spatial (start-up time); it must agree with
    # Rotation.as_euler("YXZ") over the whole range, small angles and gimbal lock included.
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(3000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvecs = axes * rng.uniform(0.0, 3.1, (3000, 1))
    rotvecs[:1000] *= 1e-4
    np.testing.assert_allclose(rotvec_to_joints(rotvecs),
                               Rotation.from_rotvec(rotvecs).as_euler("YXZ"), atol=1e-12)
    locked = Rotation.from_euler("YXZ", [[0.3, np.pi / 2, 0.0], [-0.4, -np.pi / 2, 0.0]])
    np.testing.assert_allclose(rotvec_to_joints(locked.as_rotvec()),
                               [[0.3, np.pi / 2, 0.0], [-0.4, -np.pi / 2, 0.0]], atol=1e-9)
    assert not np.signbit(rotvec_to_joints(np.zeros((1, 3)))).any()


def test_combined_rotation_is_not_read_as_independent_axes():
    # Turn 0.8 rad, then nod 0.5 rad about the turned head's lateral axis: the rotation vector
    # mixes axes, but the chain needs exactly pan 0.8 and tilt 0.5.
    r = Rotation.from_matrix(rot_y(0.8) @ rot_x(0.5)).as_rotvec()
    assert abs(r[2]) > 0.1  # read naively, this would roll the head
    np.testing.assert_allclose(rotvec_to_joints(r[None])[0], [0.8, 0.5, 0.0], atol=1e-12)


# --- gains, offsets, limits -----------------------------------------------------------------


def test_zero_motion_holds_the_neutral_pose_plus_offsets():
    prof = profile(neutral=(0.1, -0.05, 0.0))
    cfg = mapping(tilt=JointMapping(offset_rad=0.02))
    mapper = HeadMapper(cfg, prof, RATE)
    np.testing.assert_allclose(mapper.neutral_pose, [0.1, -0.03, 0.0])
    out = mapper.push(np.zeros((30, 3)))
    np.testing.assert_allclose(out, np.tile([0.1, -0.03, 0.0], (30, 1)), atol=1e-15)


def test_gain_sign_and_offset_apply_per_joint():
    cfg = mapping(pan=JointMapping(gain=-1.0), tilt=JointMapping(gain=0.5, offset_rad=0.1),
                  roll=JointMapping(gain=2.0))
    mapper = HeadMapper(cfg, profile(), RATE)
    joints = rest_start(300, amp=(0.2, 0.2, 0.05))
    out = mapper.push(joints_to_rotvec(joints))
    expected = joints * [-1.0, 0.5, 2.0] + [0.0, 0.1, 0.0]
    # The tilt offset is a step at the start, taken within the rate limits; after it settles
    # the mapping is exact.
    np.testing.assert_allclose(out[50:], expected[50:], atol=1e-12)


def test_targets_beyond_the_joint_limits_are_clipped():
    mapper = HeadMapper(mapping(), profile(limits=(0.4, 0.3, 0.2)), RATE)
    joints = rest_start(400, amp=(1.0, -0.9, 0.8))
    out = mapper.push(joints_to_rotvec(joints))
    assert out[:, 0].max() == pytest.approx(0.4, abs=1e-12)
    assert out[:, 1].min() == pytest.approx(-0.3, abs=1e-12)
    assert out[:, 2].max() == pytest.approx(0.2, abs=1e-12)
    assert np.all(np.abs(out) <= [0.4 + 1e-12, 0.3 + 1e-12, 0.2 + 1e-12])


def test_smooth_motion_inside_the_limits_passes_bit_for_bit():
    mapper = HeadMapper(mapping(), profile(), RATE)
    joints = rest_start(1000)
    out = mapper.push(joints_to_rotvec(joints))
    np.testing.assert_array_equal(out, rotvec_to_joints(joints_to_rotvec(joints)))


def _speed_and_accel(out: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.vstack([start, out])
    v = np.diff(pos, axis=0) * RATE
    a = np.diff(np.vstack([np.zeros(3), v]), axis=0) * RATE
    return v, a


def test_a_step_is_reached_within_speed_and_acceleration_limits_without_ringing():
    cfg = mapping(max_velocity_rad_s=2.0, max_acceleration_rad_s2=40.0)
    mapper = HeadMapper(cfg, profile(), RATE)
    target = np.array([0.8, -0.4, 0.2])
    out = mapper.push(joints_to_rotvec(np.tile(target, (200, 1))))
    v, a = _speed_and_accel(out, mapper.neutral_pose)
    assert np.abs(v).max() <= 2.0 + 1e-9
    assert np.abs(a).max() <= 40.0 + 1e-6
    overshoot = np.max((out - target) * np.sign(target), axis=0)
    assert np.all(overshoot < 1e-3)
    # Time-optimal bound for 0.8 rad at 2 rad/s and 40 rad/s^2 is 0.45 s; settled by 0.6 s.
    np.testing.assert_allclose(out[60:], np.tile(target, (140, 1)), atol=1e-9)
    assert np.abs(out[30, 0] - target[0]) > 0.1  # and it did take time: the limit acted


def test_speed_limit_is_the_stricter_of_mapping_and_profile():
    mapper = HeadMapper(mapping(max_velocity_rad_s=3.0), profile(vmax=(1.0, 3.0, 3.0)), RATE)
    out = mapper.push(joints_to_rotvec(np.tile([1.0, 0.5, 0.0], (100, 1))))
    v, _ = _speed_and_accel(out, mapper.neutral_pose)
    assert np.abs(v[:, 0]).max() == pytest.approx(1.0, abs=1e-9)
    assert np.abs(v[:, 1]).max() == pytest.approx(3.0, abs=1e-9)


def test_noisy_motion_never_exceeds_the_limits():
    cfg = mapping(max_velocity_rad_s=1.5, max_acceleration_rad_s2=20.0)
    mapper = HeadMapper(cfg, profile(limits=(0.5, 0.3, 0.3)), RATE)
    rng = np.random.default_rng(3)
    out = mapper.push(rng.normal(0, 0.4, (2000, 3)))
    v, a = _speed_and_accel(out, mapper.neutral_pose)
    assert np.abs(v).max() <= 1.5 + 1e-9
    assert np.abs(a).max() <= 20.0 + 1e-6
    assert np.all(np.abs(out) <= [0.5 + 1e-12, 0.3 + 1e-12, 0.3 + 1e-12])


# --- idle motion ----------------------------------------------------------------------------


def test_idle_motion_fades_in_after_silence_and_out_when_speech_resumes():
    idle = IdleConfig(enabled=True, amplitude_rad=0.03, period_s=4.0, silence_s=1.0)
    mapper = HeadMapper(MappingConfig(idle=idle), profile(), RATE)
    speaking = np.r_[np.ones(50, bool), np.zeros(700, bool), np.ones(300, bool)]
    out = mapper.push(np.zeros((len(speaking), 3)), speaking)
    quiet_start = 50
    # Still for the first second of silence: no idle before silence_s.
    np.testing.assert_array_equal(out[:quiet_start + 99], 0.0)
    sway = out[quiet_start + 300:750]
    assert np.abs(sway).max() > 0.01          # visible once faded in
    assert np.all(np.abs(out) <= 0.03 + 1e-12)  # never beyond the configured amplitude
    v = np.diff(out, axis=0) * RATE
    assert np.abs(v).max() < 0.2               # gentle: well under a nod's speed
    # Speech resumes at frame 750: the sway is gone after the fade-out.
    gone = 750 + int(IDLE_FADE_OUT_S * RATE) + 1
    np.testing.assert_allclose(out[gone:], 0.0, atol=1e-12)
    assert np.abs(out[750:gone]).max() > 0     # it faded, it did not jump


def test_no_idle_motion_when_disabled_or_while_speaking():
    off = HeadMapper(MappingConfig(idle=IdleConfig(enabled=False)), profile(), RATE)
    np.testing.assert_array_equal(off.push(np.zeros((800, 3)), np.zeros(800, bool)), 0.0)
    on = HeadMapper(MappingConfig(), profile(), RATE)
    np.testing.assert_array_equal(on.push(np.zeros((800, 3)), np.ones(800, bool)), 0.0)
    np.testing.assert_array_equal(on.push(np.zeros((800, 3))), 0.0)  # no flags = speaking


# --- streaming ------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 400), sizes=st.lists(st.integers(0, 80), min_size=1, max_size=20),
       seed=st.integers(0, 1000))
def test_streaming_equals_offline_for_any_chunking(n, sizes, seed):
    cfg = MappingConfig(idle=IdleConfig(enabled=True, silence_s=0.2, amplitude_rad=0.05),
                        max_velocity_rad_s=2.0, max_acceleration_rad_s2=30.0)
    mapper = HeadMapper(cfg, profile(limits=(0.6, 0.4, 0.3)), RATE)
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 0.03, (n, 3)), axis=0)
    speaking = np.repeat(rng.random(n // 20 + 1) < 0.5, 20)[:n]
    offline = mapper.offline(x, speaking)
    parts, start = [], 0
    for chunk in split_chunks(x, sizes):
        parts.append(mapper.push(chunk, speaking[start:start + len(chunk)]))
        start += len(chunk)
    assert len(mapper.flush()) == 0 and mapper.latency_frames == 0
    np.testing.assert_array_equal(np.concatenate(parts), offline)


def test_default_config_and_profiles_build_a_mapper():
    cfg = load_config()
    for name in ("xl430_head", "xl330_head"):
        prof = load_profile(resolve_path(f"config/robots/{name}.toml"))
        mapper = HeadMapper(cfg.mapping, prof, cfg.runtime.control_rate_hz)
        out = mapper.push(np.zeros((10, 3)))
        np.testing.assert_allclose(out, np.tile(mapper.neutral_pose, (10, 1)))


def _reference(mapper: HeadMapper) -> HeadMapper:
    """A twin of ``mapper`` that runs the limiter's per-frame recursion on every frame."""
    slow = HeadMapper(mapper.mapping, mapper.profile, 1.0 / mapper.dt)
    slow._vectorised = False
    return slow


def _same_state(a: HeadMapper, b: HeadMapper) -> bool:
    return (a._y, a._v, a._x_prev, a._silent, a._fade, a._frame) == \
        (b._y, b._v, b._x_prev, b._silent, b._fade, b._frame)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scale=st.sampled_from([0.01, 0.3, 3.0]),
       sizes=st.lists(st.integers(1, 60), min_size=1, max_size=12))
def test_vectorised_fast_path_equals_the_per_frame_limiter(seed, scale, sizes):
    rng = np.random.default_rng(seed)
    n = sum(sizes) + 5
    motion = np.cumsum(rng.normal(0, scale * 0.01, (n, 3)), axis=0)  # from gentle to wild
    fast = HeadMapper(mapping(), profile())
    slow = _reference(fast)
    got = np.concatenate([fast.push(c) for c in split_chunks(motion, sizes)])
    want = np.concatenate([slow.push(c) for c in split_chunks(motion, sizes)])
    assert np.array_equal(got, want)
    assert _same_state(fast, slow)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), sizes=st.lists(st.integers(1, 150), min_size=1, max_size=8),
       jerk=st.sampled_from([0.0, 0.002, 0.02]), steps=st.integers(0, 4))
def test_limit_hits_amid_passing_frames_give_the_per_frame_limiter_output(seed, sizes, jerk,
                                                                          steps):
    # What speech-driven motion looks like to the limiter: smooth motion that passes, with
    # the acceleration limit hit now and then (jerk), steps that need a catch-up, and a
    # joint driven onto its limit (tilt and roll here reach their +-0.6 / 0.5 rad).
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    t = np.arange(n) / RATE
    joints = np.stack([0.3 * np.sin(2 * np.pi * 0.4 * t), 0.7 * np.sin(2 * np.pi * 0.3 * t),
                       0.2 * np.sin(2 * np.pi * 0.9 * t)], axis=1)
    joints += np.cumsum(rng.normal(0, jerk, (n, 3)), axis=0) * (rng.random((n, 3)) < 0.1)
    for _ in range(steps):
        at = int(rng.integers(0, n))
        joints[at:] += rng.normal(0, 0.3, 3)
    idle = IdleConfig(enabled=True, silence_s=0.3, amplitude_rad=0.05)
    cfg = mapping(max_velocity_rad_s=2.5, max_acceleration_rad_s2=50.0, idle=idle)
    fast = HeadMapper(cfg, profile(limits=(1.2, 0.6, 0.5)), RATE)
    slow = _reference(fast)
    speaking = np.repeat(rng.random(n // 37 + 1) < 0.6, 37)[:n]
    got, want, start = [], [], 0
    for chunk in split_chunks(joints_to_rotvec(joints), sizes):
        flags = speaking[start:start + len(chunk)]
        got.append(fast.push(chunk, flags))
        want.append(slow.push(chunk, flags))
        start += len(chunk)
    assert np.array_equal(np.concatenate(got), np.concatenate(want))
    assert _same_state(fast, slow)


@pytest.mark.parametrize("block", [7, 100, 1000])
def test_braking_before_a_joint_limit_gives_the_per_frame_limiter_output(block):
    # Each joint speeds up gently (12 rad/s^2) and runs on at constant speed past its limit:
    # no acceleration hit until the clip, so only the "near a joint limit" test can see
    # that the output has to brake before it.
    t = np.arange(1000) / RATE
    ramp = 2.4 * np.clip(t - 0.1, 0.0, None)  # 2.4 rad/s from about 0.1 s on ...
    ramp[t < 0.2] = 6.0 * t[t < 0.2] ** 2     # ... after 0.2 s of acceleration
    ramp = np.minimum(ramp, 1.45)
    joints = np.stack([ramp, 0.6 * ramp, -0.5 * ramp], axis=1)  # past 1.2, 0.6 and -0.5
    fast = HeadMapper(mapping(max_velocity_rad_s=3.0, max_acceleration_rad_s2=60.0),
                      profile())
    slow = _reference(fast)
    rotvec = joints_to_rotvec(joints)
    got = np.concatenate([fast.push(c) for c in split_chunks(rotvec, [block] * 10)])
    want = np.concatenate([slow.push(c) for c in split_chunks(rotvec, [block] * 10)])
    assert np.array_equal(got, want)
    assert _same_state(fast, slow)
    targets = np.clip(rotvec_to_joints(rotvec), fast.lo, fast.hi)
    braked = np.flatnonzero(np.any(want != targets, axis=1))
    assert braked.size and np.all(braked > 20)  # no start-up catch-up: it braked, late on


def test_a_nan_target_holds_the_head_where_the_last_good_frame_put_it():
    x = rest_start(300)
    rotvec = joints_to_rotvec(x)
    rotvec[100:103] = np.nan
    rotvec[0, 2] = np.inf  # a broken first frame holds the previous output (neutral)
    fast = HeadMapper(mapping(), profile())
    slow = _reference(fast)
    out = fast.push(rotvec)
    np.testing.assert_array_equal(out, slow.push(rotvec))
    assert _same_state(fast, slow)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out[100:103], np.repeat(out[99:100], 3, axis=0))


def _envelope_per_frame(mapper: HeadMapper, speaking: np.ndarray) -> np.ndarray:
    """The idle envelope as the per-frame recursion the mapper's docstring describes."""
    env = np.empty(len(speaking))
    silent, fade = mapper._silent, mapper._fade
    for i, s in enumerate(speaking.tolist()):
        if s:
            silent = 0
            fade = max(0.0, fade - mapper._fade_out_step)
        else:
            silent += 1
            fade = (min(1.0, fade + mapper._fade_in_step) if silent >= mapper._silence_frames
                    else max(0.0, fade - mapper._fade_out_step))
        env[i] = fade
    mapper._silent, mapper._fade = silent, fade
    return env


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), run=st.integers(1, 400),
       sizes=st.lists(st.integers(1, 300), min_size=1, max_size=10))
def test_idle_envelope_is_the_per_frame_recursion_bit_for_bit(seed, run, sizes):
    idle = IdleConfig(enabled=True, silence_s=0.5, amplitude_rad=0.05)
    fast = HeadMapper(MappingConfig(idle=idle), profile(), RATE)
    slow = HeadMapper(MappingConfig(idle=idle), profile(), RATE)
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    speaking = np.repeat(rng.random(n // run + 1) < 0.5, run)[:n]
    start = 0
    for size in sizes:
        flags = speaking[start:start + size]
        np.testing.assert_array_equal(fast._envelope(flags), _envelope_per_frame(slow, flags))
        assert (fast._silent, fast._fade) == (slow._silent, slow._fade)
        start += size
