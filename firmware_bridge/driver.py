"""``DynamixelHead``: the head driver for a pan/tilt/roll neck of Dynamixel X servos.

Implements :class:`controller.driver.HeadDriver` on the unmodified ``dynamixel_sdk`` (through
:mod:`firmware_bridge.bus`). The life of a head:

1. :meth:`DynamixelHead.start`: open the port, ping every configured ID and check its model
   number, read Hardware Error Status, configure EEPROM with torque off (position mode, return
   delay 0, drive mode for the direction, homing offset 0, position limits), then RAM (gains,
   profile velocity/acceleration, status return level, bus watchdog cleared), set each goal to
   the present position, enable torque and arm the bus watchdog. Anything wrong stops *before*
   torque is enabled, with a message naming the servo and the value. The ramp to neutral
   after start is the runtime's (it writes targets; the safety envelope limits their speed);
   tools call :meth:`DynamixelHead.ramp_to` themselves.
2. :meth:`DynamixelHead.write_targets` every control tick: the safety envelope, then one
   GroupSyncWrite of the three goal positions (no status packets, no waiting).
3. A background reader thread at ``profile.read_rate_hz``: one Sync Read of present current or
   load, velocity, position, input voltage and temperature; Hardware Error Status when a status
   packet carries the alert bit (and once a second regardless); hardware errors handled by the
   profile's policy; bus silence longer than ``silence_timeout_ms`` -> safe state; a bus
   watchdog tripped by a stall of this (live) process is re-armed (checked once a second).
   The reader shares the port through the bus lock and sleeps rather than spins while it
   waits.
4. :meth:`DynamixelHead.stop`: a ramp to neutral (a no-op when the runtime already ramped
   out; skipped in the safe state), bus watchdog cleared, then torque off or hold
   (``profile.shutdown``), port closed.

Angles: a joint angle ``q`` (radians, profile frame) and the servo's reported angle ``r``
(radians from tick 2048, after the Drive Mode reversal) relate by ``r = q + d * z`` with
direction ``d`` and zero offset ``z``: the shaft sits at ``z + d * q`` and reverse mode
reports ``r = d * shaft`` (see :mod:`firmware_bridge.physics`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.head import JOINT_ORDER, DriverStats, JointState
from headsync.core.safety import SafetyEnvelope
from headsync.firmware_bridge import tables
from headsync.firmware_bridge.bus import ALERT_BIT, PORT_ERRORS, BusError, DynamixelBus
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
    poll: int = 0        # which state read (DynamixelHead.polls) saw it

    @property
    def bits(self) -> str:
        return HardwareError.describe(self.status)


@dataclass(frozen=True)
class Joint:
    """One joint of the profile with what the driver derives from it."""

    name: str
    index: int
    dxl_id: int
    model: str
    direction: int
    zero_offset_rad: float
    min_rad: float
    max_rad: float

    def to_reported(self, q: float) -> float:
        """Joint angle -> the servo's reported angle (after its Drive Mode reversal)."""
        return q + self.direction * self.zero_offset_rad

    def from_reported(self, r: float) -> float:
        return r - self.direction * self.zero_offset_rad

    def ticks(self, q: float) -> int:
        return tables.rad_to_ticks(self.to_reported(q))

    def angle(self, ticks: int) -> float:
        return self.from_reported(tables.ticks_to_rad(ticks))

    def reg(self, name: str) -> tables.Register:
        return tables.register(self.model, name)

    @property
    def label(self) -> str:
        return f"{self.name} (ID {self.dxl_id})"


def joints_of(profile) -> list[Joint]:
    """The profile's joints in (pan, tilt, roll) order, their tick limits checked.

    Raises:
        InputError: A limit falls outside the servo's 0..4095 position range.
    """
    out = []
    for i, name in enumerate(JOINT_ORDER):
        jp = profile.joint(name)
        j = Joint(name, i, jp.id, jp.model, jp.direction, jp.zero_offset_rad, jp.min_rad,
                  jp.max_rad)
        for what, q in (("min_rad", j.min_rad), ("max_rad", j.max_rad)):
            t = j.ticks(q)
            if not 0 <= t < tables.TICKS_PER_TURN:
                raise InputError(f"profile {profile.name}: joints.{name}.{what} = {q} with "
                                 f"zero_offset_rad {j.zero_offset_rad} is servo tick {t}, "
                                 f"outside 0..{tables.TICKS_PER_TURN - 1}")
        out.append(j)
    return out


def state_block(models: Sequence[str]) -> tuple[int, int]:
    """Start address, length and register names of the state Sync Read (same on all models).

    Raises:
        ValueError: The models place those registers differently (no common Sync Read).
    """
    layouts = set()
    for model in models:
        regs = [tables.load_register(model), tables.register(model, Reg.PRESENT_VELOCITY),
                tables.register(model, Reg.PRESENT_POSITION),
                tables.register(model, Reg.PRESENT_INPUT_VOLTAGE),
                tables.register(model, Reg.PRESENT_TEMPERATURE)]
        start = min(r.address for r in regs)
        end = max(r.address + r.size for r in regs)
        layouts.add((start, end - start))
    if len(layouts) != 1:
        raise ValueError(f"servo models {sorted(set(models))} have different state layouts")
    return layouts.pop()


class DynamixelHead:
    """The Dynamixel backend of :class:`controller.driver.HeadDriver`.

    Args:
        profile: The robot profile (IDs, models, limits, gains, policies).
        config: The pipeline config (for the control rate); may be None in tools.
        port: Serial path overriding ``profile.port``.
    """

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
        self.fault: str | None = None
        self.polls = 0                    # state reads started by the reader thread
        self.watchdog_trips = 0           # bus watchdog trips seen (and re-armed) while alive
        self.hardware_events: list[HardwareEvent] = []
        self.fault_event = threading.Event()
        self._state: JointState | None = None
        self._state_start, self._state_len = state_block([j.model for j in self.joints])
        self._hold = False               # "reboot" policy cooling down: the head holds
        self._recover_at: dict[int, float] = {}
        self._reboots = 0
        self._last_valid: dict[int, float] = {}
        self._last_write_t = 0.0
        self._last_hw_read = 0.0
        self._hw_status = np.zeros(3, dtype=int)
        self._lock = threading.RLock()    # driver state shared with the reader thread
        self._reader: threading.Thread | None = None
        self._stop_reader = threading.Event()
        self._writer = None
        self._started = False
        self._stopped = False

    # --- context manager ------------------------------------------------------------------

    def __enter__(self) -> DynamixelHead:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- start-up -------------------------------------------------------------------------

    def start(self) -> JointState:
        """Connect, check and configure the head, enable torque; return the current pose.

        Raises:
            RuntimeFailure: The port, a servo or a value is wrong; torque stays off.
        """
        if self.profile.read_rate_hz <= 0:
            log.warning("read_rate_hz = 0: no state reads, so hardware errors and bus "
                        "silence go unnoticed (the bus watchdog still protects the head)")
        self.connect()
        try:
            self._configure()
            pose = self._enable_torque()
        except BusError as exc:
            self._abort_start()
            raise RuntimeFailure(f"{exc} (torque left off)") from exc
        except BaseException:
            self._abort_start()
            raise
        now = time.monotonic()
        self.envelope.reset(pose, now)
        for i in self.ids:
            self._last_valid[i] = now
        self._last_write_t = now
        self._last_hw_read = now
        self._state = JointState(t=now, position_rad=pose.copy())
        self._started = True
        if self.profile.read_rate_hz > 0:
            self._reader = threading.Thread(target=self._read_loop, name="dxl-reader",
                                            daemon=True)
            self._reader.start()
        log.info("head on %s ready: pan %.3f tilt %.3f roll %.3f rad", self.port_path, *pose)
        return JointState(t=now, position_rad=pose.copy())

    def _abort_start(self) -> None:
        """Start-up failed part-way: make sure no servo is left under torque."""
        try:
            self.bus.broadcast_write(self.joints[0].reg(Reg.TORQUE_ENABLE), 0)
        except (BusError, *PORT_ERRORS) as exc:
            log.error("could not send torque off after a failed start: %s", exc)
        self.bus.close()

    def connect(self) -> None:
        """Open the port and check every servo (answers, model, no hardware error).

        Torque is not touched. Used by :meth:`start` and by tools (calibration).

        Raises:
            RuntimeFailure: The port cannot be opened or a servo is missing or wrong.
        """
        self.bus.open()
        try:
            self._check_servos()
        except BusError as exc:
            self.bus.close()
            raise RuntimeFailure(str(exc)) from exc
        except BaseException:
            self.bus.close()
            raise

    def prepare_limp(self) -> None:
        """Torque off on every joint and the EEPROM frame settings (drive mode for the
        direction, homing offset 0) applied, so positions read as the driver will use them.
        For calibration: the person moves the head by hand."""
        with self.bus.torque_disabled(self.ids, restore=False):
            for j in self.joints:
                self._write_if_changed(j, Reg.DRIVE_MODE,
                                       DRIVE_MODE_REVERSE if j.direction < 0 else 0)
                self._write_if_changed(j, Reg.HOMING_OFFSET, 0)

    def read_reported(self, j: Joint) -> float:
        """Present position of joint ``j`` as its reported angle (radians, no zero offset)."""
        return tables.ticks_to_rad(self.bus.read(j.dxl_id, j.reg(Reg.PRESENT_POSITION)))

    def _check_servos(self) -> None:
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
                self._reboot_and_wait(j)
                status = self.bus.read(j.dxl_id, j.reg(Reg.HARDWARE_ERROR_STATUS))
            if status:
                raise RuntimeFailure(
                    f"servo {j.label} reports hardware error {HardwareError.describe(status)} "
                    f"(status 0x{status:02X}); remove the cause (load, heat, supply voltage), "
                    f"then reboot it: headsync servo --port {self.port_path} --id {j.dxl_id} "
                    "reboot")

    def _write_if_changed(self, j: Joint, name: str, value: int) -> None:
        """Write a register only when it differs: EEPROM has a limited number of writes."""
        reg = j.reg(name)
        if self.bus.read(j.dxl_id, reg) != value:
            self.bus.write(j.dxl_id, reg, value)

    def _configure(self) -> None:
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
                self._configure_ram(j)

    def _configure_ram(self, j: Joint) -> None:
        jp = self.profile.joint(j.name)
        w = self.bus.write
        w(j.dxl_id, j.reg(Reg.BUS_WATCHDOG), 0)   # also clears a watchdog trip of a dead host
        w(j.dxl_id, j.reg(Reg.STATUS_RETURN_LEVEL), STATUS_RETURN_ALL)
        w(j.dxl_id, j.reg(Reg.POSITION_P_GAIN), jp.p_gain)
        w(j.dxl_id, j.reg(Reg.POSITION_I_GAIN), jp.i_gain)
        w(j.dxl_id, j.reg(Reg.POSITION_D_GAIN), jp.d_gain)
        w(j.dxl_id, j.reg(Reg.PROFILE_ACCELERATION), jp.profile_acceleration)
        w(j.dxl_id, j.reg(Reg.PROFILE_VELOCITY), jp.profile_velocity)

    def _arm(self, j: Joint) -> float:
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

    def _enable_torque(self) -> np.ndarray:
        pose = np.array([self._arm(j) for j in self.joints])
        self._writer = self.bus.make_sync_write(self.joints[0].reg(Reg.GOAL_POSITION), self.ids)
        return pose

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
        now = time.monotonic()
        with self._lock:
            if self._hold:
                sent = self.envelope.last_sent
                res_rejected = False
            else:
                res = self.envelope.apply(targets_rad, now)
                sent, res_rejected = res.sent, res.rejected
            self._send(sent, now)
        self.stats.writes += 1
        if res_rejected:
            self.stats.rejected_targets += 1
        return sent

    def _send(self, sent: np.ndarray, now: float) -> None:
        ticks = [j.ticks(q) for j, q in zip(self.joints, sent, strict=True)]
        try:
            self._writer.send(ticks)
        except BusError as exc:
            self.stats.bus_errors += 1
            raise RuntimeFailure(f"goal write failed: {exc}") from exc
        self._last_write_t = now

    def read_state(self) -> JointState | None:
        """The latest state from the reader thread (never blocks on the bus)."""
        return self._state

    # --- the reader thread ----------------------------------------------------------------

    def _read_loop(self) -> None:
        period = 1.0 / self.profile.read_rate_hz
        next_t = time.monotonic()
        while not self._stop_reader.is_set():
            try:
                self._poll()
            except Exception:  # the reader must survive anything; it guards the head
                log.exception("state read failed")
            next_t += period
            now = time.monotonic()
            if next_t < now:   # late: skip the missed reads rather than bunch them
                next_t = now + period
            self._stop_reader.wait(next_t - now)

    def _poll(self) -> None:
        now = time.monotonic()
        if self.fault is not None:
            return
        self.polls += 1
        self._keepalive(now)
        data, errors = self.bus.sync_read(self._state_start, self._state_len, self.ids)
        now = time.monotonic()
        self._sync_stats()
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

    def _keepalive(self, now: float) -> None:
        """Re-send the held goal when the runtime has not written for half a watchdog period.

        Only a live process runs this thread, so the watchdog still catches a dead host; this
        keeps a live but busy one (loading models, a long pause) from tripping it.
        """
        wd = self.profile.watchdog_ms / 1000.0
        if wd and now - self._last_write_t > wd / 2:
            with self._lock:
                if self.fault is None and not self._stopped:
                    self._send(self.envelope.last_sent, now)

    def _sync_stats(self) -> None:
        self.stats.bus_errors = self.bus.stats.missing
        self.stats.retries = self.bus.stats.retries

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
            with self._lock:
                if self.fault is not None or self._stopped:
                    return
                self.bus.write(j.dxl_id, reg, 0)
                present = self.bus.read(j.dxl_id, j.reg(Reg.PRESENT_POSITION))
                self.envelope.reset_joint(j.index, j.angle(present))
                self.bus.write(j.dxl_id, j.reg(Reg.GOAL_POSITION), present)
                self.bus.write(j.dxl_id, reg,
                               tables.watchdog_ms_to_units(self.profile.watchdog_ms))

    def _on_hardware_error(self, j: Joint, status: int, now: float) -> None:
        event = HardwareEvent(now, j.name, j.dxl_id, status, self.polls)
        self.hardware_events.append(event)
        self.stats.hardware_errors += 1
        log.error("servo %s: hardware error %s (status 0x%02X)", j.label, event.bits, status)
        if self.profile.hardware_error_policy == "reboot" and self._reboots < MAX_REBOOTS:
            with self._lock:
                self._hold = True
                self._recover_at[j.dxl_id] = now + self.profile.cooldown_s
            log.warning("holding the head; servo %s reboots in %.1f s", j.label,
                        self.profile.cooldown_s)
        else:
            why = ("policy 'stop'" if self.profile.hardware_error_policy == "stop"
                   else f"{MAX_REBOOTS} reboots already")
            self._enter_safe_state(f"hardware error {event.bits} on servo {j.label} ({why})")

    def _recover(self, now: float) -> None:
        for j in self.joints:
            at = self._recover_at.get(j.dxl_id)
            if at is None or now < at:
                continue
            self._reboots += 1
            try:
                self._reboot_and_wait(j)
                status = self.bus.read(j.dxl_id, j.reg(Reg.HARDWARE_ERROR_STATUS))
                if status:
                    self._enter_safe_state(f"servo {j.label} still reports hardware error "
                                           f"{HardwareError.describe(status)} after a reboot")
                    return
                self._configure_ram(j)
                with self._lock:
                    q = self._arm(j)
                    self.envelope.reset_joint(j.index, q)
                    self._hw_status[j.index] = 0
                    del self._recover_at[j.dxl_id]
                    self._hold = bool(self._recover_at)
                self._last_valid[j.dxl_id] = time.monotonic()
                log.info("servo %s rebooted and back under torque at %.3f rad", j.label, q)
            except BusError as exc:
                self._enter_safe_state(f"reboot of servo {j.label} failed: {exc}")
                return

    def _reboot_and_wait(self, j: Joint) -> None:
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

    def _publish(self, data: dict[int, bytes], now: float) -> None:
        prev = self._state
        pos = prev.position_rad.copy() if prev is not None else np.full(3, np.nan)
        vel, load, temp, volt = (np.full(3, np.nan) for _ in range(4))
        start = self._state_start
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
        self._state = JointState(t=now, position_rad=pos, velocity_rad_s=vel, load=load,
                                 temperature_c=temp, voltage_v=volt,
                                 hardware_error=self._hw_status.copy())

    def _check_silence(self, now: float) -> None:
        limit = self.profile.silence_timeout_ms / 1000.0
        for j in self.joints:
            if j.dxl_id in self._recover_at:
                continue
            quiet = now - self._last_valid.get(j.dxl_id, now)
            if quiet > limit:
                self._enter_safe_state(f"no valid status packet from servo {j.label} for "
                                       f"{quiet * 1000:.0f} ms (limit "
                                       f"{self.profile.silence_timeout_ms} ms)")
                return

    # --- safe state and shutdown ----------------------------------------------------------

    def _enter_safe_state(self, reason: str) -> None:
        """Stop sending goals and apply the shutdown policy; write_targets raises from now."""
        with self._lock:
            if self.fault is not None:
                return
            self.fault = reason
        log.error("head to safe state: %s", reason)
        if self.profile.shutdown == "torque_off":
            # Broadcast, unacknowledged: it must work even when status packets are lost.
            try:
                self.bus.broadcast_write(self.joints[0].reg(Reg.TORQUE_ENABLE), 0)
            except (BusError, *PORT_ERRORS) as exc:
                log.error("could not send torque off: %s", exc)
        self.fault_event.set()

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
        self._stop_reader.set()
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        if not self.bus.is_open:
            return
        try:
            for j in self.joints:
                try:
                    self.bus.write(j.dxl_id, j.reg(Reg.BUS_WATCHDOG), 0)
                except BusError as exc:
                    log.error("servo %s: could not clear the bus watchdog: %s", j.label, exc)
            if self.profile.shutdown == "torque_off":
                for j in self.joints:
                    try:
                        self.bus.write(j.dxl_id, j.reg(Reg.TORQUE_ENABLE), 0)
                    except BusError as exc:
                        log.error("servo %s: torque off failed: %s; sending a broadcast",
                                  j.label, exc)
                        try:
                            self.bus.broadcast_write(j.reg(Reg.TORQUE_ENABLE), 0)
                        except (BusError, *PORT_ERRORS):
                            log.exception("broadcast torque off failed")
            else:
                log.info("shutdown 'hold': torque stays on at the last goal")
        finally:
            self._sync_stats()
            self.bus.close()
