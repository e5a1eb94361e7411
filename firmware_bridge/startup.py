"""Start-up configuration of a Dynamixel head, and its reverse at shutdown.

:class:`HeadStartup` does what must happen before the first goal, in this order: open the
port, ping every configured ID and check its model number, read Hardware Error Status,
configure EEPROM with torque off (position mode, return delay 0, drive mode for the direction,
homing offset 0, position limits), then RAM (gains, profile velocity/acceleration, status
return level, bus watchdog cleared), set each goal to the present position, enable torque and
arm the bus watchdog. Anything wrong stops *before* torque is enabled, with a message naming
the servo and the value. The same steps bring one servo back after a reboot (the monitor's
recovery), and :meth:`HeadStartup.release` undoes them at shutdown.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from headsync.core.errors import RuntimeFailure
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.bus import PORT_ERRORS, BusError, DynamixelBus
from headsync.firmware_bridge.head_joints import Joint
from headsync.firmware_bridge.shutdown import ShutdownReport, bring_to_safe_state
from headsync.firmware_bridge.tables import HardwareError, Reg

log = logging.getLogger(__name__)

# Drive Mode(10) bit 0: Normal/Reverse direction; the other bits stay 0 (velocity-based
# profile, torque not enabled by goal updates). e-manual, Drive Mode(10).
DRIVE_MODE_REVERSE = 0x01
# Status Return Level(68) = 2: every instruction is answered, so configuration writes are
# acknowledged; sync writes are never answered whatever the level. e-manual, (68).
STATUS_RETURN_ALL = 2
# A rebooted servo needs a moment before it answers again (e-manual: Reboot instruction).
REBOOT_WAIT_S = 2.0


class HeadStartup:
    """Connects to, checks, configures and arms the servos of one head; releases them.

    Args:
        profile: The robot profile (IDs, models, limits, gains, policies).
        bus: The bus the servos are on (opened by :meth:`connect`).
        joints: The profile's joints (:func:`headsync.firmware_bridge.head_joints.joints_of`).
        port_path: The serial path, for messages.
    """

    def __init__(self, profile, bus: DynamixelBus, joints: list[Joint], port_path: str) -> None:
        self.profile = profile
        self.bus = bus
        self.joints = joints
        self.ids = [j.dxl_id for j in joints]
        self.port_path = port_path

    # --- connect and check ----------------------------------------------------------------

    def connect(self) -> None:
        """Open the port and check every servo (answers, model, no hardware error).

        Torque is not touched.

        Raises:
            RuntimeFailure: The port cannot be opened or a servo is missing or wrong.
        """
        self.bus.open()
        try:
            self.check_servos()
        except BusError as exc:
            self.bus.close()
            raise RuntimeFailure(str(exc)) from exc
        except BaseException:
            self.bus.close()
            raise

    def check_servos(self) -> None:
        """Ping every joint's ID, check its model number and that it reports no hardware error.

        With the hardware-error policy "reboot", a servo reporting an error is rebooted once.

        Raises:
            RuntimeFailure: A servo is missing, of another model, or reports a hardware error.
            BusError: The bus failed while reading a servo.
        """
        p = self.profile
        answered: dict[int, int] = {}
        for j in self.joints:
            try:
                answered[j.dxl_id] = self.bus.ping(j.dxl_id)
            except BusError:
                continue
        ids = ", ".join(str(i) for i in self.ids)
        if not answered:
            raise RuntimeFailure(
                f"no servo answered on {self.port_path} at {p.baud_rate} baud (pinged IDs "
                f"{ids}, {p.max_retries} retries each). Check that the servos have power (the "
                "U2D2 does not power them), that the cable is in the adapter's TTL socket, "
                f"then look for them at every baud rate and ID: headsync scan --port "
                f"{self.port_path} --all-bauds")
        missing = [j for j in self.joints if j.dxl_id not in answered]
        if missing:
            names = ", ".join(j.label for j in missing)
            raise RuntimeFailure(
                f"servo {names} did not answer on {self.port_path} at {p.baud_rate} baud "
                f"(found IDs {', '.join(map(str, sorted(answered)))}); check its cable and "
                f"ID: headsync scan --port {self.port_path}")
        for j in self.joints:
            number = answered[j.dxl_id]
            want = tables.MODEL_NUMBERS[j.model]
            if number != want:
                found = tables.MODEL_BY_NUMBER.get(number, "an unknown model")
                raise RuntimeFailure(
                    f"servo {j.label} is {found} (model number {number}), but profile "
                    f"{p.name} says {j.model} ({want})")
        for j in self.joints:
            status = self.bus.read(j.dxl_id, j.reg(Reg.HARDWARE_ERROR_STATUS))
            if status and p.hardware_error_policy == "reboot":
                log.warning("servo %s: hardware error %s at start-up; rebooting it", j.label,
                            HardwareError.describe(status))
                self.reboot_and_wait(j)
                status = self.bus.read(j.dxl_id, j.reg(Reg.HARDWARE_ERROR_STATUS))
            if status:
                raise RuntimeFailure(
                    f"servo {j.label} reports hardware error {HardwareError.describe(status)} "
                    f"(status 0x{status:02X}); remove the cause (load, heat, supply voltage), "
                    f"then reboot it: headsync servo --port {self.port_path} --id {j.dxl_id} "
                    "reboot")

    # --- configure ------------------------------------------------------------------------

    def configure(self) -> None:
        """Status return level first, then EEPROM (torque off), then RAM, on every servo.

        Raises:
            RuntimeFailure: A servo does not keep the status return level written.
            BusError: A configuration write failed.
        """
        # Every write below waits for its acknowledgement, and a servo left at Status Return
        # Level 0 or 1 would never send one: set the level first, unacknowledged, and check it.
        for j in self.joints:
            reg = j.reg(Reg.STATUS_RETURN_LEVEL)
            self.bus.write_unacknowledged(j.dxl_id, reg, STATUS_RETURN_ALL)
            # An acknowledgement that came late would be read as the answer (the SDK does not
            # check the length): it holds no valid level, so read again.
            for _ in range(self.profile.max_retries + 1):
                level = self.bus.read(j.dxl_id, reg)
                if level == STATUS_RETURN_ALL:
                    break
            if level != STATUS_RETURN_ALL:
                raise RuntimeFailure(f"servo {j.label}: status_return_level reads {level} "
                                     f"after writing {STATUS_RETURN_ALL}")
        with self.bus.torque_disabled(self.ids, restore=False):
            for j in self.joints:
                lo, hi = j.ticks(j.min_rad), j.ticks(j.max_rad)
                self._write_if_changed(j, Reg.OPERATING_MODE, tables.OPERATING_MODES["position"])
                self._write_if_changed(j, Reg.RETURN_DELAY_TIME, 0)
                self._write_if_changed(j, Reg.DRIVE_MODE,
                                       DRIVE_MODE_REVERSE if j.direction < 0 else 0)
                self._write_if_changed(j, Reg.HOMING_OFFSET, 0)
                self._write_if_changed(j, Reg.MIN_POSITION_LIMIT, lo)
                self._write_if_changed(j, Reg.MAX_POSITION_LIMIT, hi)
            for j in self.joints:
                self.configure_ram(j)

    def configure_ram(self, j: Joint) -> None:
        """The RAM settings of joint ``j`` (lost on a reboot): gains, profile, watchdog off."""
        jp = self.profile.joint(j.name)
        w = self.bus.write
        w(j.dxl_id, j.reg(Reg.BUS_WATCHDOG), 0)   # also clears a watchdog trip of a dead host
        w(j.dxl_id, j.reg(Reg.STATUS_RETURN_LEVEL), STATUS_RETURN_ALL)
        w(j.dxl_id, j.reg(Reg.POSITION_P_GAIN), jp.p_gain)
        w(j.dxl_id, j.reg(Reg.POSITION_I_GAIN), jp.i_gain)
        w(j.dxl_id, j.reg(Reg.POSITION_D_GAIN), jp.d_gain)
        w(j.dxl_id, j.reg(Reg.PROFILE_ACCELERATION), jp.profile_acceleration)
        w(j.dxl_id, j.reg(Reg.PROFILE_VELOCITY), jp.profile_velocity)

    def prepare_limp(self) -> None:
        """Torque off on every joint and the EEPROM frame settings (drive mode for the
        direction, homing offset 0) applied, so positions read as the driver will use them.
        For calibration: the person moves the head by hand."""
        with self.bus.torque_disabled(self.ids, restore=False):
            for j in self.joints:
                self._write_if_changed(j, Reg.DRIVE_MODE,
                                       DRIVE_MODE_REVERSE if j.direction < 0 else 0)
                self._write_if_changed(j, Reg.HOMING_OFFSET, 0)

    def _write_if_changed(self, j: Joint, name: str, value: int) -> None:
        """Write a register only when it differs: EEPROM has a limited number of writes."""
        reg = j.reg(name)
        if self.bus.read(j.dxl_id, reg) != value:
            self.bus.write(j.dxl_id, reg, value)

    # --- torque ---------------------------------------------------------------------------

    def arm(self, j: Joint) -> float:
        """Goal = present position, torque on, watchdog armed; returns the joint angle."""
        present = self.bus.read(j.dxl_id, j.reg(Reg.PRESENT_POSITION))
        # Goal first: torque on drives the servo to whatever Goal Position holds.
        self.bus.write(j.dxl_id, j.reg(Reg.GOAL_POSITION), present)
        self.bus.write(j.dxl_id, j.reg(Reg.TORQUE_ENABLE), 1)
        if self.profile.watchdog_ms:
            self.bus.write(j.dxl_id, j.reg(Reg.BUS_WATCHDOG),
                           tables.watchdog_ms_to_units(self.profile.watchdog_ms))
        q = j.angle(present)
        if not j.min_rad - 0.05 <= q <= j.max_rad + 0.05:
            log.warning("servo %s starts at %.3f rad, outside its limits [%.3f, %.3f]; the "
                        "first goal is at the nearest limit", j.label, q, j.min_rad, j.max_rad)
        return q

    def enable_torque(self) -> np.ndarray:
        """Arm every joint (:meth:`arm`); returns the pose (pan, tilt, roll) they hold."""
        return np.array([self.arm(j) for j in self.joints])

    def broadcast_torque_off(self, context: str = "") -> None:
        """Torque off on every servo by one broadcast, unacknowledged: it must work even when
        status packets are lost. Never raises; a failure is logged (``context`` says when)."""
        try:
            self.bus.broadcast_write(self.joints[0].reg(Reg.TORQUE_ENABLE), 0)
        except (BusError, *PORT_ERRORS) as exc:
            log.error("could not send torque off%s: %s", context, exc)

    def abort(self) -> ShutdownReport:
        """Start-up failed part-way: torque off on every servo, read back until each confirms
        it or ``profile.shutdown_timeout_s`` passes (whatever ``profile.shutdown`` says: the
        head never reached a pose to hold); close the port and return the outcome."""
        report = bring_to_safe_state(self.bus, self.joints, "torque_off",
                                     self.profile.shutdown_timeout_s)
        _log_report(report, "after a failed start")
        self.bus.close()
        return report

    def reboot_and_wait(self, j: Joint) -> None:
        """Reboot the servo of joint ``j`` and wait until it answers a ping again.

        Raises:
            BusError: The reboot failed or the servo did not answer within REBOOT_WAIT_S.
        """
        self.bus.reboot(j.dxl_id)
        deadline = time.monotonic() + REBOOT_WAIT_S
        while True:
            try:
                self.bus.ping(j.dxl_id, retries=False)
                break
            except BusError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
        self.bus.forget_torque(j.dxl_id)

    def read_reported(self, j: Joint) -> float:
        """Present position of joint ``j`` as its reported angle (radians, no zero offset)."""
        return tables.ticks_to_rad(self.bus.read(j.dxl_id, j.reg(Reg.PRESENT_POSITION)))

    # --- shutdown -------------------------------------------------------------------------

    def release(self) -> ShutdownReport:
        """Bus watchdog cleared, then torque off or hold (``profile.shutdown``), re-sent until
        every servo reads it back or ``profile.shutdown_timeout_s`` passes
        (:func:`~headsync.firmware_bridge.shutdown.bring_to_safe_state`).

        Never raises on a bus failure: it runs on the way out of errors. Every servo not
        confirmed safe is logged by name; the returned report says the outcome of each.
        """
        report = bring_to_safe_state(self.bus, self.joints, self.profile.shutdown,
                                     self.profile.shutdown_timeout_s)
        _log_report(report, "at shutdown")
        return report


def _log_report(report: ShutdownReport, when: str) -> None:
    """One line per servo not confirmed, and one naming those that may still have torque."""
    for s in report.servos:
        if not s.confirmed:
            log.error("servo %s %s: %s", s.label, when, s.describe())
    if not report.safe:
        log.error("%s", report.message())
    elif report.policy == "torque_off":
        log.info("shutdown: torque off confirmed on every servo (%d attempt%s)", report.rounds,
                 "" if report.rounds == 1 else "s")
    else:
        log.info("shutdown 'hold': torque stays on at the last goal (%s)",
                 ", ".join(f"{k} {v}" for k, v in report.as_dict().items()))
