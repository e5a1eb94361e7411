"""``DynamixelHead``: the head driver for a pan/tilt/roll neck of Dynamixel X servos.

Implements :class:`headsync.core.head.HeadDriver` on the unmodified ``dynamixel_sdk`` (through
:mod:`firmware_bridge.bus`). The driver is a facade over three parts, one per concern:

- :class:`~headsync.firmware_bridge.startup.HeadStartup` (start-up configuration):
  :meth:`DynamixelHead.start` opens the port, pings every configured ID and checks its model
  number, reads Hardware Error Status, configures EEPROM with torque off, then RAM, sets each
  goal to the present position, enables torque and arms the bus watchdog. Anything wrong
  stops *before* torque is enabled, with a message naming the servo and the value. The ramp
  to neutral after start is the runtime's (it writes targets; the safety envelope limits
  their speed); tools call :meth:`DynamixelHead.ramp_to` themselves.
- :class:`~headsync.firmware_bridge.goal_writer.GoalWriter` (the write path):
  :meth:`DynamixelHead.write_targets` every control tick: the safety envelope, then one
  GroupSyncWrite of the three goal positions (no status packets, no waiting).
- :class:`~headsync.firmware_bridge.monitor.HeadMonitor` (the reader and fault policy): a
  background thread at ``profile.read_rate_hz`` reads the state, handles hardware errors by
  the profile's policy, puts the head in its safe state on bus silence and re-arms a bus
  watchdog tripped by a stall of this (live) process.

:meth:`DynamixelHead.stop`: a ramp to neutral (a no-op when the runtime already ramped out;
skipped in the safe state), bus watchdog cleared, then torque off or hold
(``profile.shutdown``), re-sent until every servo reads it back or
``profile.shutdown_timeout_s`` passes (:mod:`headsync.firmware_bridge.shutdown`), port closed;
:attr:`DynamixelHead.shutdown_report` says the outcome per servo.

Joint angles and servo ticks convert as :mod:`headsync.firmware_bridge.head_joints` says.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.core.head import JOINT_ORDER, DriverStats, JointState
from headsync.core.safety import SafetyEnvelope
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.bus import BusError, DynamixelBus, SyncWriter
from headsync.firmware_bridge.goal_writer import GoalWriter
from headsync.firmware_bridge.head_joints import Joint, joints_of, state_block
from headsync.firmware_bridge.monitor import HardwareEvent, HeadFault, HeadMonitor
from headsync.firmware_bridge.shutdown import ShutdownReport
from headsync.firmware_bridge.startup import HeadStartup

__all__ = ["DynamixelHead", "HardwareEvent", "HeadFault", "Joint", "joints_of", "state_block"]

log = logging.getLogger(__name__)


class DynamixelHead:
    """The Dynamixel backend of :class:`headsync.core.head.HeadDriver`.

    Args:
        profile: The robot profile (IDs, models, limits, gains, policies).
        config: The pipeline config (for the control rate); may be None in tools.
        port: Serial path overriding ``profile.port``.
    """

    # The state reader's SDK calls busy-wait for replies in this interpreter (see
    # core/head.py: the runtime does not wake between ticks for small batches).
    wake_on_ticks_only = True

    def __init__(self, profile, config=None, port: str | None = None) -> None:
        self.profile = profile
        self.port_path = port or profile.port
        rate = config.runtime.control_rate_hz if config is not None else 100
        self.tick_s = 1.0 / rate
        self.ramp_s = config.runtime.ramp_s if config is not None else 1.0
        self.neutral = np.array([profile.joint(n).neutral_rad for n in JOINT_ORDER])
        self.joints = joints_of(profile)
        self.ids = [j.dxl_id for j in self.joints]
        self.stats = DriverStats()
        self.envelope = SafetyEnvelope.from_profile(profile, self.tick_s)
        self.bus = DynamixelBus(self.port_path, profile.baud_rate, profile.max_retries,
                                reply_margin_ms=profile.reply_margin_ms)
        self.startup = HeadStartup(profile, self.bus, self.joints, self.port_path)
        self.writer = GoalWriter(self.bus, self.joints, self.envelope, self.stats)
        self.monitor = HeadMonitor(profile, self.bus, self.joints, self.stats, self.writer,
                                   self.startup)
        self._started = False
        self._stopped = False
        # The outcome of the last safe-state sequence (stop, or a failed start), per servo.
        self.shutdown_report: ShutdownReport | None = None

    # --- context manager ------------------------------------------------------------------

    def __enter__(self) -> DynamixelHead:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- what the monitor knows -----------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """Why the head is in its safe state (None while it is not)."""
        return self.monitor.fault

    @fault.setter
    def fault(self, reason: str | None) -> None:
        # Tools mark a head done without a ramp out (benchmarks); the policy does not run.
        self.monitor.fault = reason

    @property
    def fault_event(self) -> threading.Event:
        """Set when the head enters its safe state."""
        return self.monitor.fault_event

    @property
    def hardware_events(self) -> list[HardwareEvent]:
        """Every hardware error the reader saw, in order."""
        return self.monitor.hardware_events

    @property
    def polls(self) -> int:
        """State reads started by the reader thread."""
        return self.monitor.polls

    @property
    def watchdog_trips(self) -> int:
        """Bus watchdog trips seen (and re-armed) while this process lives."""
        return self.monitor.watchdog_trips

    # The reader thread and the state Sync Read's layout, for tests and benchmarks that stop
    # the reader or issue the same read themselves.
    @property
    def _reader(self) -> threading.Thread | None:
        return self.monitor.thread

    @property
    def _stop_reader(self) -> threading.Event:
        return self.monitor.stop_event

    @property
    def _state_start(self) -> int:
        return self.monitor.state_start

    @property
    def _state_len(self) -> int:
        return self.monitor.state_len

    @property
    def _writer(self) -> SyncWriter | None:
        return self.writer.sync_write

    # --- start-up -------------------------------------------------------------------------

    def start(self) -> JointState:
        """Connect, check and configure the head, enable torque; return the current pose.

        Raises:
            RuntimeFailure: The port, a servo or a value is wrong; torque stays off.
        """
        if self.profile.read_rate_hz <= 0:
            log.warning("read_rate_hz = 0: no state reads, so hardware errors and bus "
                        "silence go unnoticed (the bus watchdog still protects the head)")
        self.startup.connect()
        try:
            self.startup.configure()
            pose = self.startup.enable_torque()
            self.writer.open()
        except BusError as exc:
            self.shutdown_report = self.startup.abort()
            if not self.shutdown_report.safe:
                raise RuntimeFailure(f"{exc}; {self.shutdown_report.message()}") from exc
            raise RuntimeFailure(f"{exc} (torque off, confirmed on every servo)") from exc
        except BaseException:
            self.shutdown_report = self.startup.abort()
            raise
        now = time.monotonic()
        self.writer.reset(pose, now)
        self._started = True
        self.monitor.start(pose, now)
        log.info("head on %s ready: pan %.3f tilt %.3f roll %.3f rad", self.port_path, *pose)
        return JointState(t=now, position_rad=pose.copy())

    def connect(self) -> None:
        """Open the port and check every servo (answers, model, no hardware error).

        Torque is not touched. Used by :meth:`start` and by tools (calibration).

        Raises:
            RuntimeFailure: The port cannot be opened or a servo is missing or wrong.
        """
        self.startup.connect()

    def prepare_limp(self) -> None:
        """Torque off on every joint and the EEPROM frame settings (drive mode for the
        direction, homing offset 0) applied, so positions read as the driver will use them.
        For calibration: the person moves the head by hand."""
        self.startup.prepare_limp()

    def read_reported(self, j: Joint) -> float:
        """Present position of joint ``j`` as its reported angle (radians, no zero offset)."""
        return self.startup.read_reported(j)

    # --- the control tick -----------------------------------------------------------------

    def write_targets(self, targets_rad: np.ndarray) -> np.ndarray:
        """Send (pan, tilt, roll) targets for this tick through the safety envelope.

        Returns:
            The goals actually sent, radians (held goals while the head holds).

        Raises:
            HeadFault: The head is in its safe state; nothing is sent.
            RuntimeFailure: The driver is not started, or the port failed.
        """
        if self.fault is not None:
            raise HeadFault(self.fault)
        if not self._started or self._stopped:
            raise RuntimeFailure("DynamixelHead.write_targets before start() or after stop()")
        return self.writer.write(targets_rad, time.monotonic())

    def read_state(self) -> JointState | None:
        """The latest state from the reader thread (never blocks on the bus)."""
        return self.monitor.state

    # --- shutdown -------------------------------------------------------------------------

    def ramp_to(self, target_rad: np.ndarray, duration_s: float | None = None) -> None:
        """Move to ``target_rad`` along a raised cosine, one goal per control tick.

        The duration is ``duration_s`` (default: ``runtime.ramp_s``), stretched so that no joint
        needs more than 80 % of its velocity limit; the envelope still checks every goal.

        Raises:
            HeadFault: The head went to its safe state during the ramp.
        """
        start = self.envelope.last_sent
        target = np.clip(np.asarray(target_rad, dtype=float).reshape(3), self.envelope.min_rad,
                         self.envelope.max_rad)
        # A raised cosine peaks at pi/2 times the mean speed.
        needed = float(np.max(np.abs(target - start) * (np.pi / 2)
                              / (0.8 * self.envelope.max_velocity)))
        duration = max(self.ramp_s if duration_s is None else duration_s, needed)
        n = max(1, round(duration / self.tick_s))
        t_next = time.monotonic()
        for k in range(1, n + 1):
            w = 0.5 - 0.5 * np.cos(np.pi * k / n)
            self.write_targets(start + w * (target - start))
            t_next += self.tick_s
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def stop(self) -> None:
        """Ramp to neutral, clear the bus watchdog, then torque off or hold per profile;
        close the port.

        Never raises: it runs on the way out of errors. Failures are logged.
        """
        if self._stopped:
            return
        if self._started and self.fault is None and self.bus.is_open and \
                np.max(np.abs(self.envelope.last_sent - self.neutral)) > tables.RAD_PER_TICK:
            try:
                self.ramp_to(self.neutral)
            except Exception as exc:  # still switch torque off below
                log.error("ramp to neutral on stop failed: %s", exc)
        self._stopped = True
        self.monitor.stop()
        if not self._started and not self.bus.is_open:
            return  # never connected, or a failed start (its abort released the servos)
        try:
            # Also when the port has failed: release() reopens it, the head may still be
            # under torque.
            self.shutdown_report = self.startup.release()
        except Exception:  # never raise on the way out; the report stays None = unknown
            log.exception("safe-state sequence failed")
        finally:
            self.monitor.sync_stats()
            self.bus.close()
