"""The MuJoCo head model and its two faces: the in-process head driver and the physics
behind the virtual bus. Servo classes, rates, safety envelope, determinism."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from headsync.controller.config import load_config
from headsync.core.errors import InputError
from headsync.core.head import JOINT_ORDER
from headsync.core.profile import load_profile
from headsync.sim.backend import MujocoHead
from headsync.sim.head_model import SERVOS, d_gain_to_kv, joint_ids, load_model, p_gain_to_kp
from headsync.sim.servo_physics import MujocoServoPhysics
from tests.helpers import REPO_ROOT, head_motion
from tests.sim_helpers import XL430_PROFILE

XL330_PROFILE = REPO_ROOT / "config/robots/xl330_head.toml"


def test_scene_rates_are_the_shared_ones() -> None:
    model = load_model()
    assert model.opt.timestep == pytest.approx(0.002)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert [model.joint(n).name for n in JOINT_ORDER] == list(JOINT_ORDER)
    assert {model.camera(i).name for i in range(model.ncam)} >= {"front", "three_quarter"}


@pytest.mark.parametrize("path", [XL430_PROFILE, XL330_PROFILE])
def test_profile_sets_servo_class_limits_and_gains(path) -> None:
    profile = load_profile(path)
    model = load_model(profile)
    _, dadr, act = joint_ids(model)
    for i, name in enumerate(JOINT_ORDER):
        jp = profile.joint(name)
        spec = SERVOS[jp.model]
        assert model.jnt_range[model.joint(name).id] == pytest.approx([jp.min_rad, jp.max_rad])
        assert model.actuator_forcerange[act[i]] == pytest.approx(
            [-spec.stall_torque_nm, spec.stall_torque_nm])
        # damping = stall / no-load speed: the drive saturated at stall torque cannot beat
        # the no-load speed
        assert model.dof_damping[dadr[i]] == pytest.approx(spec.back_emf_damping, rel=0.02)
        assert model.actuator_gainprm[act[i], 0] == pytest.approx(
            p_gain_to_kp(jp.p_gain, jp.model), rel=1e-5)


def test_gain_conversion_follows_the_register_units() -> None:
    # P 128 -> 1 PWM unit per encoder tick; full duty (885) at stall torque
    kp = p_gain_to_kp(128, "XL430-W250")
    assert kp == pytest.approx(4096 / (2 * np.pi) / 885 * 1.5)
    assert p_gain_to_kp(1600, "XL430-W250") == pytest.approx(2 * p_gain_to_kp(800, "XL430-W250"))
    assert d_gain_to_kv(0, "XM430-W350") == 0.0
    with pytest.raises(InputError, match="XH540"):
        p_gain_to_kp(800, "XH540-W270")


def test_free_running_speed_is_capped_near_the_no_load_speed() -> None:
    # A big step saturates the drive: the joint's top speed is the servo's no-load speed
    profile = load_profile(XL430_PROFILE)
    joints = {n: dataclasses.replace(profile.joint(n), max_velocity_rad_s=20.0)
              for n in JOINT_ORDER}
    profile = dataclasses.replace(profile, joints=joints)
    head = MujocoHead(profile, load_config())
    head.start()
    top = 0.0
    for _ in range(60):
        head.write_targets(np.array([1.1, 0.0, 0.0]))
        top = max(top, abs(head.velocity[0]))
    v0 = SERVOS["XL430-W250"].no_load_speed_rad_s
    assert 0.7 * v0 < top <= 1.05 * v0


def test_in_process_head_is_deterministic_and_safe() -> None:
    config, profile = load_config(), load_profile(XL430_PROFILE)
    targets = head_motion(3.0)[:, [1, 0, 2]]
    runs = []
    for _ in range(2):
        head = MujocoHead(profile, config)
        head.start()
        runs.append(np.array([head.write_targets(t) for t in targets]))
        runs.append(head.position)
        head.stop()
    assert np.array_equal(runs[0], runs[2]) and np.array_equal(runs[1], runs[3])

    head = MujocoHead(profile, config)
    head.start()
    held = head.write_targets(np.array([0.1, 0.0, 0.0]))
    sent = head.write_targets(np.array([np.nan, 0.0, 0.0]))   # refused: the last one holds
    assert np.array_equal(sent, held)
    far = head.write_targets(np.array([5.0, -5.0, 5.0]))      # clamped, rate-limited
    step = np.array([profile.joint(n).max_velocity_rad_s for n in JOINT_ORDER]) * 0.01
    assert np.all(np.abs(far - held) <= step + 1e-12)
    for _ in range(200):
        sent = head.write_targets(np.array([5.0, -5.0, 5.0]))
    assert sent == pytest.approx([profile.joint(n).max_rad if s > 0 else
                                  profile.joint(n).min_rad
                                  for n, s in zip(JOINT_ORDER, (1, -1, 1), strict=True)])
    assert head.stats.rejected_targets >= 200
    head.stop()
    with pytest.raises(Exception, match="not started"):
        head.write_targets(np.zeros(3))


def test_torque_off_at_stop_lets_the_head_droop() -> None:
    # shutdown = "torque_off": no position loop; gravity pulls the head (COM 5 mm forward)
    profile = load_profile(XL430_PROFILE)
    assert profile.shutdown == "torque_off"
    head = MujocoHead(profile, load_config())
    head.start()
    for _ in range(20):
        head.write_targets(np.zeros(3))
    before = head.position.copy()
    head.stop()
    head.advance(100)
    assert abs(head.position[1] - before[1]) > np.radians(1.0)   # tilt nods down


def test_bus_physics_follows_goals_in_servo_coordinates() -> None:
    # direction -1 and a zero offset: the joint = direction * (shaft - zero)
    profile = load_profile(XL430_PROFILE)
    pan = dataclasses.replace(profile.joint("pan"), direction=-1, zero_offset_rad=0.3)
    profile = dataclasses.replace(profile, joints={**profile.joints, "pan": pan})
    physics = MujocoServoPhysics(profile)
    for i in range(3):
        physics.set_torque(i, True)
    shaft0 = physics.state(0)[0]
    assert shaft0 == pytest.approx(0.3, abs=1e-6)          # neutral joint 0 = shaft 0.3
    physics.set_goal(0, 0.5)                               # joint -0.2
    physics.step(1.0)
    assert physics.state(0)[0] == pytest.approx(0.5, abs=2e-3)
    assert physics.joint_positions()[0] == pytest.approx(-0.2, abs=2e-3)
    assert physics.sim_time == pytest.approx(1.0 + 0.0, abs=0.002)


def test_bus_physics_profile_velocity_limits_the_speed() -> None:
    physics = MujocoServoPhysics(load_profile(XL430_PROFILE), record=True)
    for i in range(3):
        physics.set_torque(i, True)
    physics.set_profile(0, 1.0, 0.0)          # 1 rad/s, unlimited acceleration
    physics.set_goal(0, 0.5)
    for _ in range(30):
        physics.step(0.01)
    t, q = physics.recording()                 # every 2 ms physics step, wall clock
    assert len(t) == 150 and np.all(np.diff(t) > 0)
    speed = np.abs(np.diff(q[:, 0])) / 0.002
    assert speed.max() < 1.15                  # follows the 1 rad/s profile, not the step
    assert 0.2 < q[-1, 0] < 0.3                # 0.3 s along the profile, less the servo lag
