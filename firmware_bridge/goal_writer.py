"""The write path of a Dynamixel head: the safety envelope, then one sync write of the goals.

Every control tick :meth:`GoalWriter.write` limits the targets by the
:class:`~headsync.core.safety.SafetyEnvelope` and sends the three goal positions in one
GroupSyncWrite (no status packets, no waiting). The monitor thread shares this path: it holds
the head (the hardware-error policy "reboot" cooling down), re-seeds a joint after a reboot or
a watchdog trip, and re-sends the held goal to keep a live but busy host from tripping the
bus watchdog. :attr:`GoalWriter.lock` serialises all of that with the control tick.
"""

from __future__ import annotations

import threading

import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.core.head import DriverStats
from headsync.core.safety import SafetyEnvelope
from headsync.firmware_bridge.bus import BusError, DynamixelBus, SyncWriter
from headsync.firmware_bridge.head_joints import Joint
from headsync.firmware_bridge.tables import Reg


class GoalWriter:
    """Goals through the safety envelope onto the bus, one sync write per tick.

    Args:
        bus: The bus the servos are on.
        joints: The profile's joints in (pan, tilt, roll) order.
        envelope: The safety envelope every goal passes.
        stats: The driver's counters (writes, rejected targets, bus errors) to update.
    """

    def __init__(self, bus: DynamixelBus, joints: list[Joint], envelope: SafetyEnvelope,
                 stats: DriverStats) -> None:
        self.bus = bus
        self.joints = joints
        self.envelope = envelope
        self.stats = stats
        self.lock = threading.RLock()    # shared with the monitor thread
        self.hold = False                # while True, every write re-sends the held goal
        self.last_write_t = 0.0
        self.sync_write: SyncWriter | None = None

    def open(self) -> None:
        """Prepare the GroupSyncWrite of the goal positions (after the servos are armed)."""
        self.sync_write = self.bus.make_sync_write(self.joints[0].reg(Reg.GOAL_POSITION),
                                                   [j.dxl_id for j in self.joints])

    def reset(self, pose: np.ndarray, now: float) -> None:
        """Start from the pose the armed servos hold, at monotonic time ``now``."""
        with self.lock:
            self.envelope.reset(pose, now)
            self.last_write_t = now

    @property
    def last_sent(self) -> np.ndarray:
        """The goal last let through by the envelope (the one held)."""
        return self.envelope.last_sent

    def write(self, targets_rad: np.ndarray, now: float) -> np.ndarray:
        """Limit ``targets_rad`` by the envelope (or hold) and send it; returns what was sent.

        Only rejected targets count in ``stats.rejected_targets``: a clamp is the envelope
        doing its job on a fast but valid motion.

        Raises:
            RuntimeFailure: The sync write failed.
            ValueError: ``targets_rad`` does not hold exactly three values.
        """
        with self.lock:
            if self.hold:
                sent = self.envelope.last_sent
                rejected = False
            else:
                res = self.envelope.apply(targets_rad, now)
                sent, rejected = res.sent, res.rejected
            self.send(sent, now)
        self.stats.writes += 1
        if rejected:
            self.stats.rejected_targets += 1
        return sent

    def send(self, sent: np.ndarray, now: float) -> None:
        """One sync write of the goals ``sent`` (radians, already through the envelope).

        Raises:
            RuntimeFailure: The sync write failed (counted in ``stats.bus_errors``).
        """
        if self.sync_write is None:
            raise RuntimeError("GoalWriter.send before open(): no sync write prepared")
        ticks = [j.ticks(q) for j, q in zip(self.joints, sent, strict=True)]
        try:
            self.sync_write.send(ticks)
        except BusError as exc:
            self.stats.bus_errors += 1
            raise RuntimeFailure(f"goal write failed: {exc}") from exc
        self.last_write_t = now

    def resend_held(self, now: float) -> None:
        """Send the held goal again (the bus watchdog's keepalive)."""
        with self.lock:
            self.send(self.envelope.last_sent, now)
