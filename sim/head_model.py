"""Build the MuJoCo head for a robot profile: servo class per joint, limits and gains.

``sim/model/head.xml`` holds the robot with one MJCF default class per Dynamixel model
(damping, armature, frictionloss, forcerange, a factory-gain kp); ``scene.xml`` includes it.
For a profile, each joint and its actuator get the class of the profile's servo model, the
joint range and control range become the profile's limits, and kp / kv come from the
profile's P / D gains with the conversion below. The compiled model is checked against the
shared rates (2 ms step dividing the 10 ms control tick).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco

from headsync.core.errors import InputError
from headsync.core.joints import JOINT_ORDER
from headsync.core.rates import PHYSICS_TIMESTEP_S, Rates

if TYPE_CHECKING:
    from headsync.core.profile import RobotProfile

MODEL_DIR = Path(__file__).resolve().parent / "model"
HEAD_XML = MODEL_DIR / "head.xml"
SCENE_XML = MODEL_DIR / "scene.xml"

TICKS_PER_RAD = 4096 / (2.0 * math.pi)
# X-series position loop (e-manual, "Position P Gain"): PWM output = KPP * error[pulse] with
# KPP = P / 128, and the PWM range is +-885 (= 100 % duty, PWM Limit register default).
KPP_SCALE = 1.0 / 128.0
KPD_SCALE = 1.0 / 16.0   # "Position D Gain": KPD = D / 16; its time base taken as 1 ms
PWM_FULL_SCALE = 885.0


@dataclass(frozen=True)
class ServoSpec:
    """Datasheet facts of one Dynamixel model (e-manual specification tables, nominal V)."""

    model: str
    stall_torque_nm: float
    no_load_speed_rad_s: float
    factory_p_gain: int
    mass_kg: float

    @property
    def back_emf_damping(self) -> float:
        """Viscous drag of the driven motor at the output, N m s/rad (stall / no-load speed)."""
        return self.stall_torque_nm / self.no_load_speed_rad_s


def _rpm(rpm: float) -> float:
    return rpm * 2.0 * math.pi / 60.0


SERVOS: dict[str, ServoSpec] = {
    # 5 V: 0.52 N m, 103 rev/min; factory P 400; 18 g
    "XL330-M288": ServoSpec("XL330-M288", 0.52, _rpm(103.0), 400, 0.018),
    # 12 V: 1.5 N m, 61 rev/min; factory P 640; 57.2 g
    "XL430-W250": ServoSpec("XL430-W250", 1.5, _rpm(61.0), 640, 0.0572),
    # 12 V: 4.1 N m, 46 rev/min; factory P 800; 82 g
    "XM430-W350": ServoSpec("XM430-W350", 4.1, _rpm(46.0), 800, 0.082),
}


def servo_spec(model: str) -> ServoSpec:
    """The :class:`ServoSpec` of a Dynamixel model name, or InputError naming it."""
    try:
        return SERVOS[model]
    except KeyError:
        raise InputError(f"servo model {model!r} has no MuJoCo class; known: "
                         f"{', '.join(SERVOS)}") from None


def p_gain_to_kp(p_gain: int, model: str) -> float:
    """Position P gain register value -> MuJoCo position-actuator kp (N m / rad).

    duty per radian of error = P/128 * 4096/(2 pi) / 885; torque at full duty = stall torque.
    """
    duty_per_rad = p_gain * KPP_SCALE * TICKS_PER_RAD / PWM_FULL_SCALE
    return duty_per_rad * servo_spec(model).stall_torque_nm


def d_gain_to_kv(d_gain: int, model: str) -> float:
    """Position D gain register value -> MuJoCo kv (N m s / rad); D/16 per pulse per ms."""
    duty_per_rad_s = d_gain * KPD_SCALE * TICKS_PER_RAD * 1e-3 / PWM_FULL_SCALE
    return duty_per_rad_s * servo_spec(model).stall_torque_nm


def head_xml_for_profile(profile: RobotProfile | None) -> str:
    """The text of head.xml with classes, ranges and gains set from ``profile``."""
    tree = ET.parse(HEAD_XML)
    if profile is None:
        return ET.tostring(tree.getroot(), encoding="unicode")
    root = tree.getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    actuators = {a.get("name"): a for a in root.iter("position")}
    for name in JOINT_ORDER:
        jp = profile.joint(name)
        servo_spec(jp.model)  # refuse an unknown model with a clear message
        rng = f"{jp.min_rad:.6g} {jp.max_rad:.6g}"
        joints[name].set("class", jp.model)
        joints[name].set("range", rng)
        act = actuators[name]
        act.set("class", jp.model)
        act.set("ctrlrange", rng)
        act.set("kp", f"{p_gain_to_kp(jp.p_gain, jp.model):.6g}")
        act.set("kv", f"{d_gain_to_kv(jp.d_gain, jp.model):.6g}")
    key = root.find("keyframe/key")
    if key is not None:
        neutral = " ".join(f"{profile.joint(n).neutral_rad:.6g}" for n in JOINT_ORDER)
        key.set("qpos", neutral)
        key.set("ctrl", neutral)
    return ET.tostring(root, encoding="unicode")


def load_model(profile: RobotProfile | None = None, scene: Path = SCENE_XML) -> mujoco.MjModel:
    """Compile ``scene`` with the head configured for ``profile`` (None: head.xml as is).

    Raises:
        InputError: the profile names a servo model without a class.
        RuntimeFailure: never; a broken shipped model raises mujoco's ValueError.
    """
    assets = {"head.xml": head_xml_for_profile(profile).encode()}
    model = mujoco.MjModel.from_xml_string(Path(scene).read_text(), assets=assets)
    if abs(model.opt.timestep - PHYSICS_TIMESTEP_S) > 1e-12:
        raise ValueError(f"{scene}: timestep {model.opt.timestep} s, expected "
                         f"{PHYSICS_TIMESTEP_S} s (headsync.core.rates)")
    Rates(physics_timestep_s=float(model.opt.timestep))  # must divide the control tick
    return model


def joint_ids(model: mujoco.MjModel) -> tuple[list[int], list[int], list[int]]:
    """qpos addresses, dof addresses and actuator ids of pan, tilt, roll."""
    qadr, dadr, act = [], [], []
    for name in JOINT_ORDER:
        j = model.joint(name)
        qadr.append(int(j.qposadr[0]))
        dadr.append(int(j.dofadr[0]))
        act.append(int(model.actuator(name).id))
    return qadr, dadr, act
