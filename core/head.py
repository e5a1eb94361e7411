"""The head-driver protocol: joint targets in, joint state out.

Backends implement it: the Dynamixel bus (``headsync.firmware_bridge``), the MuJoCo head
in-process (``headsync.sim``) and a dry run that only records; the CLI chooses one by
``runtime.backend`` or ``--backend``. Joint order is :data:`JOINT_ORDER`, radians at the joint.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from headsync.core.joints import JOINT_ORDER

__all__ = ["JOINT_ORDER", "DriverStats", "HeadDriver", "JointState"]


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
    """What the runtime needs from a head. Implementations own their safety envelope.

    Optional: a driver whose bus I/O runs in a thread of this interpreter and busy-waits for
    replies (the Dynamixel SDK) sets the class attribute ``wake_on_ticks_only = True``. The
    runtime then computes small batches in the tick instead of waking the real-time loop
    between ticks to compute them as their audio arrives (which would starve that thread).
    """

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
