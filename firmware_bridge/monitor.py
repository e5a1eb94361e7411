"""The reader and fault policy of a Dynamixel head: state reads, hardware errors, safe state.

:class:`HeadMonitor` runs a background thread at ``profile.read_rate_hz``: one Sync Read of
present current or load, velocity, position, input voltage and temperature; Hardware Error
Status when a status packet carries the alert bit (and once a second regardless); hardware
errors handled by the profile's policy ("stop": the safe state; "reboot": hold the head, reboot
the servo after ``cooldown_s`` and bring it back as at start-up); bus silence longer than
``silence_timeout_ms`` -> safe state; a bus watchdog tripped by a stall of this (live) process
is re-armed (checked once a second). The reader shares the port through the bus lock and
sleeps rather than spins while it waits.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.core.head import DriverStats, JointState
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.bus import BusError, DynamixelBus
from headsync.firmware_bridge.goal_writer import GoalWriter
from headsync.firmware_bridge.head_joints import Joint, state_block
from headsync.firmware_bridge.protocol import ALERT_BIT
from headsync.firmware_bridge.startup import HeadStartup
from headsync.firmware_bridge.tables import HardwareError, Reg

log = logging.getLogger(__name__)

# The hardware-error policy "reboot" gives up after this many reboots in one run.
MAX_REBOOTS = 3
# Hardware Error Status is read on every alert bit, and at least this often as a backstop.
HW_STATUS_BACKSTOP_S = 1.0


class HeadFault(RuntimeFailure):
    """The head is in its safe state (hardware error with policy "stop", bus silence)."""


@dataclass(frozen=True)
class HardwareEvent:
    """A hardware error as the reader saw it."""

    t: float
    joint: str
    dxl_id: int
    status: int
    poll: int = 0        # which state read (HeadMonitor.polls) saw it

    @property
    def bits(self) -> str:
        """The error bits by name, e.g. ``"OVERLOAD"``."""
        return HardwareError.describe(self.status)


class HeadMonitor:
    """The state-reading thread and the fault policy of one head.

    Args:
        profile: The robot profile (read rate, policies, timeouts, watchdog period).
        bus: The bus the servos are on.
        joints: The profile's joints in (pan, tilt, roll) order.
        stats: The driver's counters (bus errors, retries, hardware errors) to update.
        writer: The write path (its lock, hold flag, envelope and keepalive).
        startup: The start-up steps, to bring a rebooted servo back and for torque off.
    """

    def __init__(self, profile, bus: DynamixelBus, joints: list[Joint], stats: DriverStats,
                 writer: GoalWriter, startup: HeadStartup) -> None:
        self.profile = profile
        self.bus = bus
        self.joints = joints
        self.ids = [j.dxl_id for j in joints]
        self.stats = stats
        self.writer = writer
        self.startup = startup
        self.fault: str | None = None
        self.fault_event = threading.Event()
        self.polls = 0                    # state reads started by the reader thread
        self.watchdog_trips = 0           # bus watchdog trips seen (and re-armed) while alive
        self.hardware_events: list[HardwareEvent] = []
        self.state: JointState | None = None
        self.state_start, self.state_len = state_block([j.model for j in joints])
        self._recover_at: dict[int, float] = {}
        self._reboots = 0
        self._last_valid: dict[int, float] = {}
        self._last_hw_read = 0.0
        self._hw_status = np.zeros(3, dtype=int)
        self.thread: threading.Thread | None = None
        self.stop_event = threading.Event()

    # --- life -----------------------------------------------------------------------------

    def start(self, pose: np.ndarray, now: float) -> None:
        """Begin watching a head that holds ``pose`` since ``now``; starts the reader thread
        unless ``profile.read_rate_hz`` is 0."""
        for i in self.ids:
            self._last_valid[i] = now
        self._last_hw_read = now
        self.state = JointState(t=now, position_rad=np.array(pose, dtype=float))
        if self.profile.read_rate_hz > 0:
            self.thread = threading.Thread(target=self._read_loop, name="dxl-reader",
                                           daemon=True)
            self.thread.start()

    def stop(self) -> None:
        """Stop the reader thread (waits up to 2 s for a read in progress)."""
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(timeout=2.0)

    def sync_stats(self) -> None:
        """Copy the bus counters the driver reports (missing status packets, retries)."""
        self.stats.bus_errors = self.bus.stats.missing
        self.stats.retries = self.bus.stats.retries

    # --- the reader thread ----------------------------------------------------------------

    def _read_loop(self) -> None:
        period = 1.0 / self.profile.read_rate_hz
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            try:
                self.poll()
            except Exception:  # the reader must survive anything; it guards the head
                log.exception("state read failed")
            next_t += period
            now = time.monotonic()
            if next_t < now:   # late: skip the missed reads rather than bunch them
                next_t = now + period
            self.stop_event.wait(next_t - now)

    def poll(self) -> None:
        """One state read and every check that follows it (one pass of the reader thread)."""
        now = time.monotonic()
        if self.fault is not None:
            return
        self.polls += 1
        self._keepalive(now)
        data, errors = self.bus.sync_read(self.state_start, self.state_len, self.ids)
        now = time.monotonic()
        self.sync_stats()
        for i in data:
            self._last_valid[i] = now
        alerted = [i for i, e in errors.items() if e & ALERT_BIT]
        if alerted or now - self._last_hw_read >= HW_STATUS_BACKSTOP_S:
            self._read_hardware_status(alerted or self.ids, now)
            if not alerted and self.profile.watchdog_ms:
                self._check_watchdog()
        self._publish(data, now)
        self._check_silence(now)
        if self._recover_at:
            self._recover(now)

    def _active(self) -> bool:
        """Whether the head may still be driven (no fault, not being stopped)."""
        return self.fault is None and not self.stop_event.is_set()

    def _keepalive(self, now: float) -> None:
        """Re-send the held goal when the runtime has not written for half a watchdog period.

        Only a live process runs this thread, so the watchdog still catches a dead host; this
        keeps a live but busy one (loading models, a long pause) from tripping it.
        """
        wd = self.profile.watchdog_ms / 1000.0
        if wd and now - self.writer.last_write_t > wd / 2:
            with self.writer.lock:
                if self._active():
                    self.writer.resend_held(now)

    def _read_hardware_status(self, ids: Sequence[int], now: float) -> None:
        reg = self.joints[0].reg(Reg.HARDWARE_ERROR_STATUS)
        data, _ = self.bus.sync_read(reg.address, reg.size, list(ids))
        self._last_hw_read = now
        for j in self.joints:
            if j.dxl_id not in data:
                continue
            status = reg.decode(data[j.dxl_id])
            previous = self._hw_status[j.index]
            self._hw_status[j.index] = status
            if status and not previous and j.dxl_id not in self._recover_at:
                self._on_hardware_error(j, status, now)

    def _check_watchdog(self) -> None:
        """Re-arm a bus watchdog that tripped while this process lives.

        A host that stalls for longer than the watchdog period (swapping, an overloaded
        machine) trips it: the servo stops and silently refuses every goal. The host is back,
        so the joint restarts from where the servo stopped (the envelope then moves it on at
        the velocity limit) instead of staying frozen for the rest of the run.
        """
        reg = self.joints[0].reg(Reg.BUS_WATCHDOG)
        data, _ = self.bus.sync_read(reg.address, reg.size, self.ids)
        for j in self.joints:
            raw = data.get(j.dxl_id)
            if raw is None or reg.decode(raw) != -1 or j.dxl_id in self._recover_at:
                continue
            self.watchdog_trips += 1
            log.warning("servo %s: bus watchdog tripped (the host was silent for more than "
                        "%d ms); re-arming it", j.label, self.profile.watchdog_ms)
            with self.writer.lock:
                if not self._active():
                    return
                self.bus.write(j.dxl_id, reg, 0)
                present = self.bus.read(j.dxl_id, j.reg(Reg.PRESENT_POSITION))
                self.writer.envelope.reset_joint(j.index, j.angle(present))
                self.bus.write(j.dxl_id, j.reg(Reg.GOAL_POSITION), present)
                self.bus.write(j.dxl_id, reg,
                               tables.watchdog_ms_to_units(self.profile.watchdog_ms))

    def _on_hardware_error(self, j: Joint, status: int, now: float) -> None:
        event = HardwareEvent(now, j.name, j.dxl_id, status, self.polls)
        self.hardware_events.append(event)
        self.stats.hardware_errors += 1
        log.error("servo %s: hardware error %s (status 0x%02X)", j.label, event.bits, status)
        if self.profile.hardware_error_policy == "reboot" and self._reboots < MAX_REBOOTS:
            with self.writer.lock:
                self.writer.hold = True
                self._recover_at[j.dxl_id] = now + self.profile.cooldown_s
            log.warning("holding the head; servo %s reboots in %.1f s", j.label,
                        self.profile.cooldown_s)
        else:
            why = ("policy 'stop'" if self.profile.hardware_error_policy == "stop"
                   else f"{MAX_REBOOTS} reboots already")
            self.enter_safe_state(f"hardware error {event.bits} on servo {j.label} ({why})")

    def _recover(self, now: float) -> None:
        for j in self.joints:
            at = self._recover_at.get(j.dxl_id)
            if at is None or now < at:
                continue
            self._reboots += 1
            try:
                self.startup.reboot_and_wait(j)
                status = self.bus.read(j.dxl_id, j.reg(Reg.HARDWARE_ERROR_STATUS))
                if status:
                    self.enter_safe_state(f"servo {j.label} still reports hardware error "
                                          f"{HardwareError.describe(status)} after a reboot")
                    return
                self.startup.configure_ram(j)
                with self.writer.lock:
                    q = self.startup.arm(j)
                    self.writer.envelope.reset_joint(j.index, q)
                    self._hw_status[j.index] = 0
                    del self._recover_at[j.dxl_id]
                    self.writer.hold = bool(self._recover_at)
                self._last_valid[j.dxl_id] = time.monotonic()
                log.info("servo %s rebooted and back under torque at %.3f rad", j.label, q)
            except BusError as exc:
                self.enter_safe_state(f"reboot of servo {j.label} failed: {exc}")
                return

    def _publish(self, data: dict[int, bytes], now: float) -> None:
        prev = self.state
        pos = prev.position_rad.copy() if prev is not None else np.full(3, np.nan)
        vel, load, temp, volt = (np.full(3, np.nan) for _ in range(4))
        start = self.state_start
        for j in self.joints:
            raw = data.get(j.dxl_id)
            if raw is None:
                continue

            def val(reg: tables.Register, raw: bytes = raw) -> int:
                return reg.decode(raw[reg.address - start:])

            pos[j.index] = j.angle(val(j.reg(Reg.PRESENT_POSITION)))
            # Reverse mode reports velocity in the joint's direction already.
            vel[j.index] = tables.velocity_units_to_rad_s(val(j.reg(Reg.PRESENT_VELOCITY)))
            lreg = tables.load_register(j.model)
            unit = tables.model_info(j.model).current_unit_ma
            # Load: percent of stall torque on XL430 (0.1 % units), milliamperes elsewhere.
            load[j.index] = val(lreg) * (unit if unit is not None else tables.LOAD_UNIT_PERCENT)
            temp[j.index] = val(j.reg(Reg.PRESENT_TEMPERATURE))
            volt[j.index] = tables.voltage_units_to_v(val(j.reg(Reg.PRESENT_INPUT_VOLTAGE)))
        self.state = JointState(t=now, position_rad=pos, velocity_rad_s=vel, load=load,
                                temperature_c=temp, voltage_v=volt,
                                hardware_error=self._hw_status.copy())

    def _check_silence(self, now: float) -> None:
        limit = self.profile.silence_timeout_ms / 1000.0
        for j in self.joints:
            if j.dxl_id in self._recover_at:
                continue
            quiet = now - self._last_valid.get(j.dxl_id, now)
            if quiet > limit:
                self.enter_safe_state(f"no valid status packet from servo {j.label} for "
                                      f"{quiet * 1000:.0f} ms (limit "
                                      f"{self.profile.silence_timeout_ms} ms)")
                return

    # --- safe state -----------------------------------------------------------------------

    def enter_safe_state(self, reason: str) -> None:
        """Stop sending goals and apply the shutdown policy; the driver's writes raise
        :class:`HeadFault` from now on."""
        with self.writer.lock:
            if self.fault is not None:
                return
            self.fault = reason
        log.error("head to safe state: %s", reason)
        if self.profile.shutdown == "torque_off":
            self.startup.broadcast_torque_off()
        self.fault_event.set()
