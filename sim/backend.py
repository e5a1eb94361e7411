"""The MuJoCo head as a :class:`headsync.core.head.HeadDriver`, in-process.

Time advances in lockstep with the controller: each :meth:`MujocoHead.write_targets` is one
control tick (10 ms = 5 physics steps of 2 ms). The target written in a tick reaches the servo
one tick later, the bus delay of a real Dynamixel head (sync write at tick k, applied by the
servo firmware while tick k+1 runs). Runs headless; deterministic for the same targets.

The driver keeps the same safety envelope as the other backends
(:class:`headsync.core.safety.SafetyEnvelope`): non-finite targets are refused (the last
target is held), targets are clamped to the profile's joint limits and to its per-joint
velocity limit. The envelope is timed by simulated time (``ticks * tick_s``), not the wall
clock, so a run is deterministic for the same targets however fast the host computes it.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.core.head import JOINT_ORDER, DriverStats, JointState
from headsync.core.safety import SafetyEnvelope
from headsync.sim.head_model import joint_ids, load_model, servo_spec

if TYPE_CHECKING:
    from headsync.controller.config import PipelineConfig
    from headsync.core.profile import RobotProfile

log = logging.getLogger(__name__)
BUS_DELAY_TICKS = 1
AMBIENT_C = 25.0
# Nominal supply per model family (the voltage the stall torque is quoted at).
NOMINAL_V = {"XL330-M288": 5.0, "XL430-W250": 12.0, "XM430-W350": 12.0}


class MujocoHead:
    """Simulated head: joint targets in, joint state out, one tick per write.

    Args:
        profile: Robot profile: servo model per joint (chooses the MJCF servo class), joint
            limits, gains, neutral pose, velocity limits and shutdown policy.
        config: Pipeline configuration (control rate; checked against the physics step).
        port: Unused (the head is in-process); accepted for the backend factory signature.
        initial_pose: Joint angles (pan, tilt, roll) the head starts at; default neutral.
        bus_delay_ticks: Control ticks between a write and the servo acting on it.
    """

    def __init__(self, profile: RobotProfile, config: PipelineConfig, port: str | None = None,
                 *, initial_pose: np.ndarray | None = None,
                 bus_delay_ticks: int = BUS_DELAY_TICKS) -> None:
        del port  # in-process: there is no bus to open
        self.profile = profile
        self.stats = DriverStats()
        rates = config.rates
        self.model = load_model(profile)
        self.data = mujoco.MjData(self.model)
        self.steps_per_tick = rates.physics_steps_per_tick
        self.tick_s = 1.0 / rates.control_rate_hz
        self._qadr, self._dadr, self._act = joint_ids(self.model)
        self.envelope = SafetyEnvelope.from_profile(profile, self.tick_s)
        joints = [profile.joint(n) for n in JOINT_ORDER]
        self.neutral = np.array([j.neutral_rad for j in joints])
        self._stall = np.array([servo_spec(j.model).stall_torque_nm for j in joints])
        self._voltage = np.array([NOMINAL_V[j.model] for j in joints])
        pose = self.neutral if initial_pose is None else np.asarray(initial_pose, dtype=float)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"initial_pose must be 3 finite angles, got {pose!r}")
        self._initial = self.envelope.reset(pose)  # clipped into the joint limits
        self._gain = self.model.actuator_gainprm[self._act, 0].copy()
        self._bias = self.model.actuator_biasprm[self._act, :3].copy()
        self.bus_delay_ticks = int(bus_delay_ticks)
        self._pipe: deque[np.ndarray] = deque()
        self.started = False
        self.stopped = False
        self.ticks = 0

    # --- HeadDriver ---------------------------------------------------------------------

    def start(self) -> JointState:
        """Reset the simulation to the initial pose, torque on, holding it."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr] = self._initial
        self.data.ctrl[self._act] = self._initial
        self._set_torque(True)
        mujoco.mj_forward(self.model, self.data)
        # No time yet: the first write is credited with one full tick, as every later one.
        self.envelope.reset(self._initial)
        self._pipe = deque([self._initial.copy()] * self.bus_delay_ticks)
        self.started, self.stopped, self.ticks = True, False, 0
        return self._state()

    def write_targets(self, targets_rad: np.ndarray) -> np.ndarray:
        """Limit by the safety envelope, queue for the bus delay and run one control tick.

        ``stats.rejected_targets`` counts the targets the envelope refused or clamped.

        Returns:
            The targets actually sent (after clamping), shape (3,).

        Raises:
            RuntimeFailure: called before :meth:`start` or after :meth:`stop`, or the
                simulation became unstable.
            ValueError: ``targets_rad`` does not hold exactly three values.
        """
        if not self.started or self.stopped:
            raise RuntimeFailure("mujoco head: write_targets called while not started")
        res = self.envelope.apply(targets_rad, self.ticks * self.tick_s)
        if res.limited:
            self.stats.rejected_targets += 1
        sent = res.sent
        self.stats.writes += 1
        self._pipe.append(sent.copy())
        self.advance(1)
        return sent.copy()

    def read_state(self) -> JointState | None:
        """State after the last tick (None before :meth:`start`)."""
        if not self.started:
            return None
        return self._state()

    def stop(self) -> None:
        """Apply the profile's shutdown policy: ``torque_off`` goes limp, ``hold`` holds."""
        if self.stopped or not self.started:
            self.stopped = True
            return
        if self.profile.shutdown == "torque_off":
            self._set_torque(False)
        self.stopped = True

    # --- simulation -----------------------------------------------------------------------

    def advance(self, ticks: int = 1) -> None:
        """Run ``ticks`` control ticks; the servos act on what the bus delivered by then."""
        for _ in range(ticks):
            # the pipe holds the last bus_delay_ticks writes; the oldest one arrives now
            if self._pipe and len(self._pipe) > self.bus_delay_ticks:
                self.data.ctrl[self._act] = self._pipe.popleft()
            mujoco.mj_step(self.model, self.data, nstep=self.steps_per_tick)
            self.ticks += 1
        if not np.all(np.isfinite(self.data.qpos)):
            raise RuntimeFailure(f"mujoco head: simulation diverged at t={self.data.time:.3f} s")

    @property
    def sim_time(self) -> float:
        """Simulated seconds since :meth:`start`."""
        return float(self.data.time)

    @property
    def position(self) -> np.ndarray:
        """Joint angles (pan, tilt, roll) now, radians."""
        return self.data.qpos[self._qadr].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Joint velocities now, rad/s."""
        return self.data.qvel[self._dadr].copy()

    @property
    def torque(self) -> np.ndarray:
        """Actuator torques now, N m."""
        return self.data.actuator_force[self._act].copy()

    def _set_torque(self, on: bool) -> None:
        # Torque off: the motor driver stops driving (no position loop); back-EMF damping,
        # friction and armature stay, as on the real servo.
        self.model.actuator_gainprm[self._act, 0] = self._gain if on else 0.0
        self.model.actuator_biasprm[self._act, :3] = self._bias if on else 0.0

    def _state(self) -> JointState:
        load = np.clip(self.torque / self._stall, -1.0, 1.0)
        return JointState(t=time.monotonic(), position_rad=self.position,
                          velocity_rad_s=self.velocity, load=load,
                          temperature_c=np.full(3, AMBIENT_C), voltage_v=self._voltage.copy())
