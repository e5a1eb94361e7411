"""Servo motion behind one small interface, so the emulator can move a simple model or MuJoCo.

The interface (:class:`ServoPhysics`)
-------------------------------------
The emulator (``firmware_bridge.emulator``) owns the register files and the servo firmware's
behaviour (drive mode, homing offset, limits, watchdog, faults); a physics object owns only
motion. It is constructed with the robot profile, ``cls(profile)``, and knows the servos by
*index*: 0, 1, 2 = the profile's joints in the order ``headsync.core.joints.JOINT_ORDER``
(pan, tilt, roll).

Angles are **servo shaft angles** in radians from the servo's centre (tick 2048), in the
servo's native direction: what Present Position would read with Drive Mode 0 and Homing
Offset 0. The virtual head is assembled as the profile says, so a physics that models the head
(MuJoCo) maps a shaft angle to its joint angle with the profile's joint entry::

    shaft = zero_offset_rad + direction * joint     joint = direction * (shaft - zero_offset_rad)

Methods (all called from the emulator's single thread; no locking needed inside):

- ``set_torque(index, on)``: Torque Enable. Off: the servo is limp (no holding torque).
- ``set_goal(index, rad)``: the goal shaft angle (position control).
- ``set_profile(index, velocity_rad_s, acceleration_rad_s2)``: Profile Velocity/Acceleration
  in SI units; 0 means "unlimited" as on the servo (then only the motor's own limits apply).
- ``step(dt)``: advance every servo by ``dt`` seconds of wall time (the emulator calls it
  before it answers an instruction and from its idle timer, with the time since the last call;
  dt may be anything from microseconds to tens of milliseconds, so integrate in fixed
  sub-steps and carry the remainder).
- ``state(index) -> (pos_rad, vel_rad_s, load_fraction)``: present shaft angle, velocity and
  the load as a signed fraction of stall torque (-1..1, positive = resisting CCW motion).

Optional: ``place(index, rad)`` puts a limp shaft at ``rad`` at rest (moved by hand), used by
:meth:`firmware_bridge.virtual_bus.VirtualBus.set_position`.

:class:`SimpleServoPhysics` is the built-in one. The MuJoCo head
(``headsync.sim.servo_physics.MujocoServoPhysics``) implements the same interface; the command
line plugs it in (``headsync emulate --physics mujoco``), as this layer knows nothing of sim.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from headsync.firmware_bridge.tables import model_info

if TYPE_CHECKING:
    from headsync.core.profile import RobotProfile

@runtime_checkable
class ServoPhysics(Protocol):
    """Motion of the servos of one bus; see the module docstring for units and frames."""

    def set_torque(self, index: int, on: bool) -> None:
        """Torque Enable of servo ``index``; off leaves the shaft limp."""
        ...

    def set_goal(self, index: int, rad: float) -> None:
        """Set the goal shaft angle (rad) of servo ``index``."""
        ...

    def set_profile(self, index: int, velocity_rad_s: float,
                    acceleration_rad_s2: float) -> None:
        """Set Profile Velocity/Acceleration of servo ``index`` (SI; 0 = unlimited)."""
        ...

    def step(self, dt: float) -> None:
        """Advance every servo by ``dt`` seconds of wall time."""
        ...

    def state(self, index: int) -> tuple[float, float, float]:
        """Present shaft angle (rad), velocity (rad/s) and load (fraction of stall torque)."""
        ...


def joint_servo_models(profile: RobotProfile) -> list[str]:
    """Servo model of each physics index (profile joints in JOINT_ORDER order)."""
    from headsync.core.joints import JOINT_ORDER

    return [profile.joint(name).model for name in JOINT_ORDER]


def initial_shaft_angles(profile: RobotProfile) -> list[float]:
    """Shaft angles of the head resting at its neutral pose (where a powered-up head sits)."""
    from headsync.core.joints import JOINT_ORDER

    out = []
    for name in JOINT_ORDER:
        j = profile.joint(name)
        out.append(j.zero_offset_rad + j.direction * j.neutral_rad)
    return out


class SimpleServoPhysics:
    """A kinematic servo: trapezoidal motion towards the goal, no inertia coupling, no gravity.

    The speed is bounded by the profile velocity (when set) and the model's no-load speed at
    its nominal voltage; the acceleration by the profile acceleration (when set) and a motor
    limit (stall torque over an assumed reflected inertia, giving ~0.1 s to full speed). The
    load reported is the share of that motor acceleration in use, so a fast start reads near
    1 and steady holding near 0. Torque off: the shaft coasts to rest with friction and stays.

    Args:
        profile: the robot profile (servo models, initial pose).
        initial: shaft angles at start; default = the profile's neutral pose.
        substep: integration step in seconds.
    """

    MOTOR_ACCEL_TIME_S = 0.1        # time to reach no-load speed at full torque
    FRICTION_DECEL_RAD_S2 = 50.0    # coasting deceleration with torque off

    def __init__(self, profile: RobotProfile, initial: list[float] | None = None,
                 substep: float = 0.001) -> None:
        models = joint_servo_models(profile)
        self._vmax = [model_info(m).no_load_speed_rad_s for m in models]
        self._amax = [v / self.MOTOR_ACCEL_TIME_S for v in self._vmax]
        n = len(models)
        self._pos = list(initial) if initial is not None else initial_shaft_angles(profile)
        if len(self._pos) != n:
            raise ValueError(f"initial has {len(self._pos)} angles for {n} servos")
        self._vel = [0.0] * n
        self._acc = [0.0] * n
        self._goal = list(self._pos)
        self._torque = [False] * n
        self._prof_v = [0.0] * n
        self._prof_a = [0.0] * n
        self._substep = substep
        self._carry = 0.0

    def set_torque(self, index: int, on: bool) -> None:
        """Switch the torque of servo ``index``; switching it on holds the present angle."""
        if on and not self._torque[index]:
            # The servo holds where it is when torque comes on (the firmware copies Present
            # Position into Goal Position); the emulator follows with set_goal.
            self._goal[index] = self._pos[index]
        self._torque[index] = bool(on)

    def set_goal(self, index: int, rad: float) -> None:
        """Set the goal shaft angle (rad) of servo ``index``."""
        self._goal[index] = float(rad)

    def set_profile(self, index: int, velocity_rad_s: float, acceleration_rad_s2: float) -> None:
        """Set the profile velocity and acceleration limits of servo ``index`` (0 = none)."""
        self._prof_v[index] = max(0.0, float(velocity_rad_s))
        self._prof_a[index] = max(0.0, float(acceleration_rad_s2))

    def step(self, dt: float) -> None:
        """Advance every servo by ``dt`` seconds in fixed sub-steps, carrying the rest."""
        if dt <= 0:
            return
        self._carry += dt
        h = self._substep
        # Large gaps (the emulator idles between instructions) are integrated in bigger steps:
        # the trapezoid is exact per step, so accuracy only needs a handful of steps per move.
        n = int(self._carry / h)
        if n > 200:
            h = self._carry / 200
            n = 200
        for _ in range(n):
            for i in range(len(self._pos)):
                self._step_one(i, h)
        self._carry -= n * h
        if self._carry < 0:
            self._carry = 0.0

    def _limits(self, i: int) -> tuple[float, float]:
        v = self._vmax[i] if self._prof_v[i] <= 0 else min(self._prof_v[i], self._vmax[i])
        a = self._amax[i] if self._prof_a[i] <= 0 else min(self._prof_a[i], self._amax[i])
        return v, a

    def _step_one(self, i: int, h: float) -> None:
        v0 = self._vel[i]
        if not self._torque[i]:
            dv = self.FRICTION_DECEL_RAD_S2 * h
            v1 = 0.0 if abs(v0) <= dv else v0 - math.copysign(dv, v0)
            self._acc[i] = 0.0
        else:
            vmax, amax = self._limits(i)
            err = self._goal[i] - self._pos[i]
            # Speed that still lets us stop at the goal with deceleration amax.
            v_des = math.copysign(min(vmax, math.sqrt(2.0 * amax * abs(err))), err)
            if abs(err) < 1e-9:
                v_des = 0.0
            dv = max(-amax * h, min(amax * h, v_des - v0))
            v1 = v0 + dv
            self._acc[i] = dv / h
            # Do not overshoot within a step: the braking curve above makes the speed at the
            # goal small, so landing on it costs at most one step's worth of deceleration.
            nxt = self._pos[i] + 0.5 * (v0 + v1) * h
            if (err >= 0 and nxt >= self._goal[i]) or (err <= 0 and nxt <= self._goal[i]):
                self._pos[i] = self._goal[i]
                self._vel[i] = 0.0
                return
        self._pos[i] += 0.5 * (v0 + v1) * h
        self._vel[i] = v1

    def place(self, index: int, rad: float) -> None:
        """Put the shaft at ``rad``, at rest (a person moved the limp joint)."""
        self._pos[index] = float(rad)
        self._vel[index] = 0.0
        self._acc[index] = 0.0
        if not self._torque[index]:
            self._goal[index] = float(rad)

    def state(self, index: int) -> tuple[float, float, float]:
        """Present shaft angle (rad), velocity (rad/s) and load (-1..1, zero when limp)."""
        load = 0.0
        if self._torque[index]:
            load = max(-1.0, min(1.0, self._acc[index] / self._amax[index]))
        return self._pos[index], self._vel[index], load
