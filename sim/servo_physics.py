"""MuJoCo behind the virtual Dynamixel bus: ``firmware_bridge.physics.ServoPhysics``.

The emulator owns registers and firmware behaviour; this class moves the servos by
simulating the whole head (inertia, gravity, coupling between joints, back-EMF, friction,
stall torque). Angles crossing the interface are servo shaft angles; the head is assembled
as the profile says, ``joint = direction * (shaft - zero_offset_rad)``.

With a Profile Velocity set, the servo firmware drives its position loop along a trapezoidal
profile towards the goal (e-manual, "Profile Velocity"); this class does the same, so the
MuJoCo position actuator follows the profile's moving set-point rather than the raw goal.
No extra bus delay is added here: on the virtual bus the delay is the bus's own.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from headsync.core.joints import JOINT_ORDER
from headsync.sim.head_model import joint_ids, load_model, servo_spec

if TYPE_CHECKING:
    from headsync.core.profile import RobotProfile


class MujocoServoPhysics:
    """The servos of one bus, moved by the MuJoCo head (see module docstring).

    Args:
        profile: robot profile; servo index i is joint ``JOINT_ORDER[i]`` (pan, tilt, roll).
        initial: initial shaft angles; default = the profile's neutral pose.
        record: keep the joint angles of every 2 ms physics step with its time on the
            ``time.monotonic`` clock (the bus advances physics to "now" on every packet, so
            simulated time runs with the wall clock from the first step on), for measuring
            what the head did during a hardware-in-the-loop run (:meth:`recording`).
    """

    def __init__(self, profile: RobotProfile, initial: list[float] | None = None, *,
                 record: bool = False) -> None:
        self.model = load_model(profile)
        self.data = mujoco.MjData(self.model)
        self._qadr, self._dadr, self._act = joint_ids(self.model)
        joints = [profile.joint(n) for n in JOINT_ORDER]
        self._dir = np.array([float(j.direction) for j in joints])
        self._zero = np.array([j.zero_offset_rad for j in joints])
        self._stall = np.array([servo_spec(j.model).stall_torque_nm for j in joints])
        self._gain = self.model.actuator_gainprm[self._act, 0].copy()
        self._bias = self.model.actuator_biasprm[self._act, :3].copy()
        self._h = float(self.model.opt.timestep)
        n = len(JOINT_ORDER)
        if initial is None:
            shaft = [j.zero_offset_rad + j.direction * j.neutral_rad for j in joints]
        else:
            shaft = list(initial)
        if len(shaft) != n:
            raise ValueError(f"initial has {len(shaft)} angles for {n} servos")
        q = self._dir * (np.asarray(shaft, dtype=float) - self._zero)
        self.data.qpos[self._qadr] = q
        self.data.ctrl[self._act] = q
        mujoco.mj_forward(self.model, self.data)
        self._torque = [False] * n
        self._goal = q.copy()           # joint-space goal
        self._setpoint = q.copy()       # profile generator's current set-point
        self._sp_vel = np.zeros(n)
        self._prof_v = np.zeros(n)
        self._prof_a = np.zeros(n)
        self._carry = 0.0
        self._record = bool(record)
        self._rec_t: list[float] = []
        self._rec_q: list[np.ndarray] = []
        self._rec_offset: float | None = None
        for i in range(n):
            self._apply_torque(i)

    # --- ServoPhysics ---------------------------------------------------------------------

    def set_torque(self, index: int, on: bool) -> None:
        """Torque Enable. On: hold the present position (as the firmware does)."""
        if on and not self._torque[index]:
            q = float(self.data.qpos[self._qadr[index]])
            self._goal[index] = self._setpoint[index] = q
            self._sp_vel[index] = 0.0
        self._torque[index] = bool(on)
        self._apply_torque(index)

    def set_goal(self, index: int, rad: float) -> None:
        """Goal shaft angle (radians from the servo centre, native direction)."""
        self._goal[index] = self._dir[index] * (float(rad) - self._zero[index])
        if self._prof_v[index] <= 0.0:
            self._setpoint[index] = self._goal[index]

    def set_profile(self, index: int, velocity_rad_s: float, acceleration_rad_s2: float) -> None:
        """Profile Velocity / Acceleration in SI units; 0 = unlimited."""
        self._prof_v[index] = max(0.0, float(velocity_rad_s))
        self._prof_a[index] = max(0.0, float(acceleration_rad_s2))
        if self._prof_v[index] <= 0.0:
            self._setpoint[index] = self._goal[index]
            self._sp_vel[index] = 0.0

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds in whole 2 ms physics steps, carrying the remainder."""
        if dt <= 0.0:
            return
        self._carry += dt
        n = int(self._carry / self._h + 1e-9)
        self._carry -= n * self._h
        if n == 0:
            return
        now = time.monotonic()
        if np.all(self._prof_v <= 0.0) and not self._record:
            # No Profile Velocity: the set-point is the goal, so all n steps run in one call
            # (this runs inside the bus thread, between a packet and its reply).
            self._setpoint[:] = self._goal
            self._sp_vel[:] = 0.0
            self.data.ctrl[self._act] = self._setpoint
            mujoco.mj_step(self.model, self.data, nstep=n)
            self._check()
            return
        rec_offset = 0.0
        if self._record:
            if self._rec_offset is None:
                # The bus steps physics by the wall time elapsed since its last step, so wall
                # time = simulated time + a constant: "now", less the remainder carried to
                # the next call, is where these n steps end.
                self._rec_offset = now - self._carry - (float(self.data.time) + n * self._h)
            rec_offset = self._rec_offset
        for _ in range(n):
            self._advance_setpoints()
            self.data.ctrl[self._act] = self._setpoint
            mujoco.mj_step(self.model, self.data)
            if self._record:
                # every step, so the recording is the motion, not a line between packets
                self._rec_t.append(float(self.data.time) + rec_offset)
                self._rec_q.append(self.data.qpos[self._qadr].copy())
        self._check()

    def _check(self) -> None:
        if not np.all(np.isfinite(self.data.qpos)):
            raise RuntimeError(f"MuJoCo head diverged at t = {self.data.time:.3f} s")

    def state(self, index: int) -> tuple[float, float, float]:
        """(shaft angle rad, shaft velocity rad/s, load as a signed fraction of stall)."""
        q = float(self.data.qpos[self._qadr[index]])
        v = float(self.data.qvel[self._dadr[index]])
        tau = float(self.data.actuator_force[self._act[index]])
        d = self._dir[index]
        load = max(-1.0, min(1.0, d * tau / self._stall[index]))
        return float(self._zero[index] + d * q), float(d * v), load

    # --- helpers ----------------------------------------------------------------------------

    @property
    def sim_time(self) -> float:
        """Simulated seconds so far."""
        return float(self.data.time)

    def recording(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (n,) in ``time.monotonic`` seconds, joint angles (n, 3)) of every physics
        step so far; empty unless constructed with ``record=True``."""
        q = np.array(self._rec_q).reshape(-1, len(self._qadr))
        return np.array(self._rec_t), q

    def joint_positions(self) -> np.ndarray:
        """Joint angles (pan, tilt, roll) of the simulated head, radians."""
        return self.data.qpos[self._qadr].copy()

    def _apply_torque(self, i: int) -> None:
        on = self._torque[i]
        a = self._act[i]
        self.model.actuator_gainprm[a, 0] = self._gain[i] if on else 0.0
        self.model.actuator_biasprm[a, :3] = self._bias[i] if on else 0.0

    def _advance_setpoints(self) -> None:
        """Trapezoidal profile of the firmware: speed <= Profile Velocity, accel <= Profile
        Acceleration (0 = unlimited), braking so as to stop on the goal."""
        h = self._h
        for i in range(len(self._goal)):
            vmax = self._prof_v[i]
            if vmax <= 0.0:
                self._setpoint[i] = self._goal[i]
                self._sp_vel[i] = 0.0
                continue
            amax = self._prof_a[i] if self._prof_a[i] > 0.0 else math.inf
            err = self._goal[i] - self._setpoint[i]
            if abs(err) < 1e-12 and abs(self._sp_vel[i]) < 1e-9:
                continue
            v_stop = math.sqrt(2.0 * amax * abs(err)) if math.isfinite(amax) else math.inf
            v_des = math.copysign(min(vmax, v_stop, abs(err) / h), err)
            dv = v_des - self._sp_vel[i]
            if math.isfinite(amax):
                dv = max(-amax * h, min(amax * h, dv))
            v = self._sp_vel[i] + dv
            nxt = self._setpoint[i] + v * h
            if (err >= 0 and nxt >= self._goal[i]) or (err <= 0 and nxt <= self._goal[i]):
                self._setpoint[i] = self._goal[i]
                self._sp_vel[i] = 0.0
            else:
                self._setpoint[i] = nxt
                self._sp_vel[i] = v
