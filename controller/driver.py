"""The head-driver interface: joint targets in, joint state out.

Three backends implement it, chosen by ``runtime.backend`` in the config or ``--backend``:
the Dynamixel bus (``firmware_bridge``), the MuJoCo head in-process (``sim``), and a dry run
that only records. Joint order everywhere is (pan, tilt, roll), radians at the joint.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from controller.config import PipelineConfig, RobotProfile

JOINT_ORDER = ("pan", "tilt", "roll")


@dataclass
class JointState:
    """Read-back state of the three joints at time ``t`` (monotonic seconds)."""

    t: float
    position_rad: np.ndarray
    velocity_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    load: np.ndarray = field(default_factory=lambda: np.zeros(3))
    temperature_c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    voltage_v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hardware_error: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=int))


@dataclass
class DriverStats:
    """Counters every backend keeps; shown on the status line and in the summary."""

    writes: int = 0
    bus_errors: int = 0
    retries: int = 0
    hardware_errors: int = 0
    rejected_targets: int = 0


class HeadDriver(Protocol):
    """What the runtime needs from a head. Implementations own their safety envelope."""

    stats: DriverStats

    def start(self) -> JointState:
        """Connect, check and configure the head, enable torque; return the current pose."""
        ...

    def write_targets(self, targets_rad: np.ndarray) -> np.ndarray:
        """Send (pan, tilt, roll) targets for this tick; return the targets actually sent
        (after the driver's clamping)."""
        ...

    def read_state(self) -> JointState | None:
        """The latest read-back state, without blocking the control tick (None if none yet)."""
        ...

    def stop(self) -> None:
        """Bring the head to its safe state (profile's shutdown policy) and release it."""
        ...


# Backend name -> "module:factory". A factory takes (profile, config, port) -> HeadDriver.
BACKENDS = {
    "dry-run": "controller.dry_run:DryRunHead",
    "mujoco": "sim.backend:MujocoHead",
    "dynamixel": "firmware_bridge.driver:DynamixelHead",
}


def make_driver(backend: str, profile: RobotProfile, config: PipelineConfig,
                port: str | None = None) -> HeadDriver:
    """Instantiate the backend named ``backend`` (see :data:`BACKENDS`)."""
    module_name, _, factory = BACKENDS[backend].partition(":")
    return getattr(importlib.import_module(module_name), factory)(profile, config, port)
