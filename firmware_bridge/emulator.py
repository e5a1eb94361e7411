"""Emulated Dynamixel X-series servos: register files and Protocol 2.0 instruction semantics.

This is the firmware half of the virtual bus: :class:`Emulator` takes decoded instruction
packets and returns the status packets the servos would send, with their return delays. It
knows nothing about ports or time on the wire (``virtual_bus`` does that) and nothing about
motion (a :class:`~firmware_bridge.physics.ServoPhysics` does that).

Behaviour follows the ROBOTIS e-manual (Protocol 2.0 and the X-series control tables):

- PING (unicast and broadcast), READ, WRITE, REG_WRITE/ACTION, REBOOT, FACTORY_RESET,
  SYNC_READ, SYNC_WRITE, BULK_READ, BULK_WRITE; unknown instructions -> Instruction Error.
- Status Return Level (68): 0 = PING only, 1 = PING and reads, 2 = all; broadcasts get no
  status except PING and the sync/bulk reads. Return Delay Time (9) in 2 us units.
- Writes are checked as a whole before anything changes: read-only or undefined address ->
  Access Error; EEPROM while Torque Enable is 1 -> Access Error; out of range (including the
  ranges that depend on other registers, e.g. Goal Position within the position limits) ->
  Data Range Error; a write that covers only part of a register -> Data Length Error.
- Hardware Error Status (70): set by faults (or the emulated stall overload); the bits named in
  Shutdown (63) switch torque off; every status packet then carries the alert bit 0x80; only
  REBOOT clears it.
- Bus Watchdog (98), in 20 ms units, active only with torque on: when no instruction reached
  the servo for longer, the servo stops where it is, 98 reads -1, and writes to the goal
  registers fail with Data Range Error until 0 is written to 98.
- Drive Mode bit 0 (reverse) and Homing Offset (20) map register ticks to shaft angles.

Emulator choices where the manual is silent (documented so tests can rely on them): a status
packet answering a write that changes the ID carries the old ID; writing Torque Enable 1 while a
shutdown error is latched fails with Result Fail; a rebooting servo is deaf for ``reboot_s``;
a stalled joint reports full load and latches Overload after ``overload_s``; a time-based
profile (Drive Mode bit 2) is treated as velocity-based; velocity/current/PWM operating modes
keep their registers but do not move the physics.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from headsync.firmware_bridge.physics import ServoPhysics
from headsync.firmware_bridge.protocol import (
    ALERT_BIT,
    BROADCAST_ID,
    ErrorCode,
    Instruction,
    Packet,
    build_packet,
    build_status,
    crc16,
)
from headsync.firmware_bridge.tables import (
    CENTRE_TICK,
    RAD_PER_TICK,
    RAD_S2_PER_ACCELERATION_UNIT,
    RAD_S_PER_VELOCITY_UNIT,
    HardwareError,
    Reg,
    Register,
    control_table,
    model_info,
    to_unsigned,
)

if TYPE_CHECKING:
    from headsync.core.profile import RobotProfile

log = logging.getLogger(__name__)

GOAL_REGISTERS = (Reg.GOAL_PWM, Reg.GOAL_CURRENT, Reg.GOAL_VELOCITY, Reg.GOAL_POSITION)
EXTENDED_POSITION_RANGE = 1_048_575      # Goal Position range in extended position modes
POSITION_MODES = (3, 4, 5)
AMBIENT_TEMPERATURE_C = 32
STALL_ERROR_TICKS = 20                   # a stalled joint "pushes" when this far from goal


class WriteRefused(Exception):
    """A write that the servo answers with an error code (nothing was changed)."""

    def __init__(self, code: ErrorCode, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


@dataclass
class Reply:
    """One status packet a servo sends, after ``delay_s`` (its Return Delay Time)."""

    servo_id: int
    data: bytes
    delay_s: float
    baud: int


@dataclass
class Outcome:
    """What an instruction did: replies to send and goal positions accepted (id -> ticks)."""

    replies: list[Reply] = field(default_factory=list)
    goals: dict[int, int] = field(default_factory=dict)
    errors: list[tuple[int, ErrorCode, str]] = field(default_factory=list)


class VirtualServo:
    """The register file and firmware state of one servo."""

    def __init__(self, model: str, dxl_id: int, index: int, baud: int) -> None:
        self.model = model
        self.info = model_info(model)
        self.table: dict[str, Register] = control_table(model)
        self.index = index
        self.size = max(r.address + r.size for r in self.table.values())
        self.cover: list[Register | None] = [None] * self.size
        for r in self.table.values():
            for a in range(r.address, r.address + r.size):
                self.cover[a] = r
        self.mem = bytearray(self.size)
        self.pending: tuple[int, bytes] | None = None
        self.last_rx = 0.0
        self.booting_until = 0.0
        self.stalled = False
        self.stall_pos = 0.0
        self.stall_since: float | None = None
        self.commanded_rad = 0.0
        self.temperature_c = AMBIENT_TEMPERATURE_C
        self.voltage_v = self.info.nominal_voltage_v
        self._factory(keep_id=False, keep_baud=False)
        self.set(Reg.ID, dxl_id)
        self.set(Reg.BAUD_RATE, _baud_code(self.info.baud_rates, baud))
        self.set(Reg.FIRMWARE_VERSION, self.info.emulator_firmware_version)

    # Register access -----------------------------------------------------------------------

    @property
    def id(self) -> int:
        """The servo's bus ID (ID register)."""
        return self.mem[self.table[Reg.ID].address]

    @property
    def baud(self) -> int:
        """Bit rate selected by the Baud Rate register (57600 for an unknown code)."""
        return self.info.baud_rates.get(self.get(Reg.BAUD_RATE), 57600)

    @property
    def torque(self) -> bool:
        """Whether Torque Enable is on."""
        return self.get(Reg.TORQUE_ENABLE) == 1

    @property
    def hardware_error(self) -> int:
        """The Hardware Error Status bits."""
        return self.get(Reg.HARDWARE_ERROR_STATUS)

    @property
    def watchdog_tripped(self) -> bool:
        """Whether the bus watchdog has expired (Bus Watchdog reads -1)."""
        return self.get(Reg.BUS_WATCHDOG) == -1

    def has(self, name: str) -> bool:
        """Whether this model's control table has register ``name``."""
        return name in self.table

    def get(self, name: str) -> int:
        """Decoded value of register ``name``."""
        r = self.table[name]
        return r.decode(self.mem[r.address:r.address + r.size])

    def set(self, name: str, value: int) -> None:
        """Encode ``value`` into register ``name`` (no access or range checks)."""
        r = self.table[name]
        self.mem[r.address:r.address + r.size] = r.encode(value)

    def return_delay_s(self) -> float:
        """Return Delay Time in seconds (the register counts 2 microsecond units)."""
        return self.get(Reg.RETURN_DELAY_TIME) * 2e-6

    def _factory(self, keep_id: bool, keep_baud: bool) -> None:
        dxl_id, baud = self.mem[7], self.mem[8]
        for r in self.table.values():
            if r.default is not None:
                self.set(r.name, r.default)
        if keep_id:
            self.mem[7] = dxl_id
        if keep_baud:
            self.mem[8] = baud
        self._ram_defaults()

    def _ram_defaults(self) -> None:
        for r in self.table.values():
            if r.area == "RAM" and r.default is not None:
                self.set(r.name, r.default)
        self.set(Reg.GOAL_PWM, self.get(Reg.PWM_LIMIT))
        if self.has(Reg.GOAL_CURRENT):
            self.set(Reg.GOAL_CURRENT, self.get(Reg.CURRENT_LIMIT))
        self.set(Reg.GOAL_VELOCITY, 0)
        self.pending = None

    # Angle mapping: register ticks <-> shaft radians (drive mode reverse, homing offset) ----

    def _sign(self) -> int:
        return -1 if self.get(Reg.DRIVE_MODE) & 0x01 else 1

    def ticks_to_shaft(self, ticks: int) -> float:
        """Shaft angle (rad) of position ``ticks``, undoing drive mode and homing offset."""
        return self._sign() * (ticks - self.get(Reg.HOMING_OFFSET) - CENTRE_TICK) * RAD_PER_TICK

    def shaft_to_ticks(self, rad: float) -> int:
        """Position ticks of shaft angle ``rad``, applying drive mode and homing offset."""
        return round(self._sign() * rad / RAD_PER_TICK) + CENTRE_TICK + self.get(Reg.HOMING_OFFSET)

    # Checks --------------------------------------------------------------------------------

    def check_read(self, address: int, length: int) -> None:
        """Validate a read of ``length`` bytes at ``address``.

        Raises:
            WriteRefused: with the error code the servo would answer.
        """
        if length <= 0:
            raise WriteRefused(ErrorCode.DATA_LENGTH, f"read of {length} bytes")
        if address < 0 or address + length > self.size:
            raise WriteRefused(ErrorCode.ACCESS,
                               f"read {address}+{length} beyond the control table ({self.size})")

    def check_write(self, address: int, data: bytes) -> list[tuple[Register, int]]:
        """Validate a write of ``data`` at ``address``; return (register, value) pairs.

        Raises:
            WriteRefused: with the error code the servo would answer.
        """
        if not data:
            raise WriteRefused(ErrorCode.DATA_LENGTH, "write without data")
        end = address + len(data)
        if address < 0 or end > self.size:
            raise WriteRefused(ErrorCode.ACCESS, f"write {address}+{len(data)} beyond the table")
        items: list[tuple[Register, int]] = []
        a = address
        while a < end:
            r = self.cover[a]
            if r is None:
                raise WriteRefused(ErrorCode.ACCESS, f"address {a} is not defined")
            if r.address < address or r.address + r.size > end:
                raise WriteRefused(ErrorCode.DATA_LENGTH,
                                   f"write covers part of {r.name} ({r.address}+{r.size})")
            items.append((r, r.decode(data[r.address - address:r.address - address + r.size])))
            a = r.address + r.size
        for r, value in items:
            self._check_value(r, value, items)
        return items

    def _check_value(self, r: Register, value: int, items: list[tuple[Register, int]]) -> None:
        if not r.writable:
            raise WriteRefused(ErrorCode.ACCESS, f"{r.name} is read-only")
        if r.eeprom and self.torque:
            raise WriteRefused(ErrorCode.ACCESS, f"{r.name} is EEPROM and torque is on")
        if r.name in GOAL_REGISTERS and self.watchdog_tripped:
            raise WriteRefused(ErrorCode.DATA_RANGE,
                               f"{r.name} refused: bus watchdog error (write 0 to bus_watchdog)")
        if r.name == Reg.BUS_WATCHDOG and self.watchdog_tripped and value != 0:
            raise WriteRefused(ErrorCode.DATA_RANGE, "bus watchdog error: only 0 clears it")
        if r.name == Reg.TORQUE_ENABLE and value == 1 and \
                self.hardware_error & self.get(Reg.SHUTDOWN):
            raise WriteRefused(ErrorCode.RESULT_FAIL,
                               f"torque refused: hardware error "
                               f"{HardwareError.describe(self.hardware_error)} (reboot)")
        lo: int | None
        hi: int | None
        if r.name == Reg.GOAL_POSITION and self.get(Reg.OPERATING_MODE) != 3:
            lo, hi = -EXTENDED_POSITION_RANGE, EXTENDED_POSITION_RANGE
        else:
            lo, hi = r.bounds(self.get)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise WriteRefused(ErrorCode.DATA_RANGE, f"{r.name} = {value} outside [{lo}, {hi}]")

    # Present values ------------------------------------------------------------------------

    def refresh(self, physics: ServoPhysics, now: float) -> None:
        """Copy the physics state into the present-value registers."""
        pos, vel, load = physics.state(self.index)
        if self.stalled:
            pos, vel = self.stall_pos, 0.0
            if self.torque:
                err = self.commanded_rad - pos
                load = 0.0 if abs(err) < STALL_ERROR_TICKS * RAD_PER_TICK else (
                    1.0 if err > 0 else -1.0)
        sign = self._sign()
        self.set(Reg.PRESENT_POSITION, self.shaft_to_ticks(pos))
        vel_units = round(sign * vel / RAD_S_PER_VELOCITY_UNIT)
        self.set(Reg.PRESENT_VELOCITY, vel_units)
        self.set(Reg.VELOCITY_TRAJECTORY, vel_units)
        self.set(Reg.POSITION_TRAJECTORY, self.get(Reg.GOAL_POSITION) if self.torque
                 else self.get(Reg.PRESENT_POSITION))
        if self.has(Reg.PRESENT_LOAD):
            self.set(Reg.PRESENT_LOAD, round(sign * load * 1000))
        else:
            stall_ma = self.info.stall_current_a * 1000.0
            self.set(Reg.PRESENT_CURRENT, round(sign * load * stall_ma /
                                                (self.info.current_unit_ma or 1.0)))
        self.set(Reg.PRESENT_PWM, round(sign * load * 885))
        moving = abs(vel_units) > self.get(Reg.MOVING_THRESHOLD)
        self.set(Reg.MOVING, int(moving))
        in_position = abs(self.get(Reg.GOAL_POSITION) - self.get(Reg.PRESENT_POSITION)) <= 1
        self.set(Reg.MOVING_STATUS, (0x01 if in_position and self.torque else 0) |
                 (0x02 if moving else 0))
        self.set(Reg.REALTIME_TICK, int(now * 1000) % 32768)
        self.set(Reg.PRESENT_INPUT_VOLTAGE, round(self.voltage_v * 10))
        self.set(Reg.PRESENT_TEMPERATURE, round(self.temperature_c))

    def read_bytes(self, address: int, length: int) -> bytes:
        """``length`` bytes of the control table from ``address``, indirect data resolved."""
        data = bytearray(self.mem[address:address + length])
        # Indirect Data k reads the byte at Indirect Address k.
        for i in range(length):
            r = self.cover[address + i]
            if r is not None and r.name.startswith("indirect_data_"):
                target = self.get("indirect_address_" + r.name.rsplit("_", 1)[1])
                if 0 <= target < self.size and not _is_indirect_data(self.cover[target]):
                    data[i] = self.mem[target]
        return bytes(data)


def _is_indirect_data(r: Register | None) -> bool:
    return r is not None and r.name.startswith("indirect_data_")


def _baud_code(rates: dict[int, int], baud: int) -> int:
    for code, rate in rates.items():
        if rate == baud:
            return code
    raise ValueError(f"baud {baud} is not one of {sorted(rates.values())}")


class Emulator:
    """The servos of one bus. Not thread-safe: the virtual bus serialises calls with a lock.

    Args:
        profile: robot profile; its joints give the servos (ID, model) in JOINT_ORDER order and
            its baud rate is the servos' initial Baud Rate.
        physics: motion model, indexed like the profile's joints.
        clock: time source (seconds); the bus passes explicit times, this is the default.
        reboot_s: how long a rebooting servo ignores the bus.
        overload_s: how long a stalled joint pushes before Overload latches.
    """

    def __init__(self, profile: RobotProfile, physics: ServoPhysics,
                 clock: Callable[[], float] = time.monotonic, reboot_s: float = 0.05,
                 overload_s: float = 0.5) -> None:
        from headsync.core.joints import JOINT_ORDER

        self.profile = profile
        self.physics = physics
        self.clock = clock
        self.reboot_s = reboot_s
        self.overload_s = overload_s
        self.servos: list[VirtualServo] = []
        now = clock()
        for index, name in enumerate(JOINT_ORDER):
            j = profile.joint(name)
            s = VirtualServo(j.model, j.id, index, profile.baud_rate)
            s.last_rx = now
            pos = physics.state(index)[0]
            s.commanded_rad = pos
            s.set(Reg.GOAL_POSITION, s.shaft_to_ticks(pos))
            self._apply_profile(s)
            self.servos.append(s)
        self._last_step = now
        self.refresh(now)

    # Lookup --------------------------------------------------------------------------------

    def servo(self, dxl_id: int) -> VirtualServo:
        """The emulated servo with bus ID ``dxl_id``.

        Raises:
            KeyError: no emulated servo has that ID.
        """
        for s in self.servos:
            if s.id == dxl_id:
                return s
        raise KeyError(f"no emulated servo with id {dxl_id}")

    # Time ----------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Step physics to ``now`` and run the firmware timers (watchdog, stall overload)."""
        dt = now - self._last_step
        if dt > 0:
            self.physics.step(dt)
            self._last_step = now
        for s in self.servos:
            self._timers(s, now)

    def refresh(self, now: float) -> None:
        """Copy the physics state into every servo's present-value registers."""
        for s in self.servos:
            s.refresh(self.physics, now)

    def _timers(self, s: VirtualServo, now: float) -> None:
        wd = s.get(Reg.BUS_WATCHDOG)
        if wd > 0 and s.torque and now - s.last_rx > wd * 0.020:
            pos = self.physics.state(s.index)[0]
            log.info("servo %d: bus watchdog expired after %.0f ms without instructions; "
                     "stopping", s.id, (now - s.last_rx) * 1000)
            s.set(Reg.BUS_WATCHDOG, -1)
            # The servo stops where it is; profiles are applied as 0 (e-manual, Bus Watchdog).
            self.physics.set_profile(s.index, 0.0, 0.0)
            self._set_physics_goal(s, pos)
            s.set(Reg.GOAL_POSITION, s.shaft_to_ticks(pos))
        if s.stalled and s.torque:
            err = abs(s.commanded_rad - s.stall_pos)
            if err >= STALL_ERROR_TICKS * RAD_PER_TICK:
                if s.stall_since is None:
                    s.stall_since = now
                elif now - s.stall_since >= self.overload_s:
                    self.raise_hardware_error(s.id, HardwareError.OVERLOAD)
            else:
                s.stall_since = None
        else:
            s.stall_since = None

    # Faults (called by the virtual bus on behalf of tests / CLI) ---------------------------

    def raise_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Latch Hardware Error Status bits; shutdown bits switch torque off."""
        s = self.servo(dxl_id)
        new = s.hardware_error | int(bits)
        s.set(Reg.HARDWARE_ERROR_STATUS, new)
        if bits & HardwareError.OVERHEATING:
            s.temperature_c = s.get(Reg.TEMPERATURE_LIMIT) + 1
        if bits & HardwareError.INPUT_VOLTAGE:
            s.voltage_v = (s.get(Reg.MIN_VOLTAGE_LIMIT) - 5) / 10.0
        log.info("servo %d: hardware error %s", s.id, HardwareError.describe(new))
        if new & s.get(Reg.SHUTDOWN) and s.torque:
            s.set(Reg.TORQUE_ENABLE, 0)
            self.physics.set_torque(s.index, False)

    def set_stall(self, dxl_id: int, stalled: bool) -> None:
        """Block (or free) a joint: it stays where it is whatever the goal."""
        s = self.servo(dxl_id)
        if stalled and not s.stalled:
            s.stall_pos = self.physics.state(s.index)[0]
            s.stalled = True
            self.physics.set_goal(s.index, s.stall_pos)
        elif not stalled and s.stalled:
            s.stalled = False
            s.stall_since = None
            self.physics.set_goal(s.index, s.commanded_rad)

    # Instruction dispatch ------------------------------------------------------------------

    def handle(self, packet: Packet, now: float, host_baud: int | None = None) -> Outcome:
        """Process one instruction packet received (completely) at ``now``."""
        self.advance(now)
        out = Outcome()
        hearing = [s for s in self.servos
                   if now >= s.booting_until and (host_baud is None or s.baud == host_baud)]
        if packet.is_status:
            return out  # another device's status: servos ignore it
        targets = [s for s in hearing if packet.id in (BROADCAST_ID, s.id)]
        for s in targets:
            s.last_rx = now
        inst = packet.instruction
        handler = _HANDLERS.get(inst)
        if handler is None:
            for s in targets:
                if packet.id != BROADCAST_ID:
                    self._reply(out, s, ErrorCode.INSTRUCTION)
            return out
        handler(self, packet, targets, out, now)
        return out

    def handle_corrupt(self, dxl_id: int, instruction: int, now: float,
                       host_baud: int | None = None) -> Outcome:
        """A packet with a bad CRC: the addressed servo answers CRC Error."""
        self.advance(now)
        out = Outcome()
        if dxl_id == BROADCAST_ID:
            return out
        for s in self.servos:
            if s.id == dxl_id and now >= s.booting_until and \
                    (host_baud is None or s.baud == host_baud) and \
                    self._level_allows(s, instruction):
                self._reply(out, s, ErrorCode.CRC)
        return out

    # Helpers -------------------------------------------------------------------------------

    @staticmethod
    def _level_allows(s: VirtualServo, instruction: int) -> bool:
        level = s.get(Reg.STATUS_RETURN_LEVEL)
        if instruction == Instruction.PING:
            return True
        if instruction in (Instruction.READ, Instruction.SYNC_READ, Instruction.BULK_READ,
                           Instruction.FAST_SYNC_READ, Instruction.FAST_BULK_READ):
            return level >= 1
        return level >= 2

    def _reply(self, out: Outcome, s: VirtualServo, error: int, data: bytes = b"",
               reply_id: int | None = None) -> None:
        if s.hardware_error:
            error |= ALERT_BIT
        out.replies.append(Reply(s.id if reply_id is None else reply_id,
                                 build_status(s.id if reply_id is None else reply_id, error,
                                              data),
                                 s.return_delay_s(), s.baud))
        if error & 0x7F:
            out.errors.append((s.id, ErrorCode(error & 0x7F), ""))

    def _refuse(self, out: Outcome, s: VirtualServo, exc: WriteRefused, unicast: bool) -> None:
        log.debug("servo %d: %s", s.id, exc.detail)
        out.errors.append((s.id, exc.code, exc.detail))
        if unicast:
            error = int(exc.code) | (ALERT_BIT if s.hardware_error else 0)
            out.replies.append(Reply(s.id, build_status(s.id, error), s.return_delay_s(),
                                     s.baud))

    def _set_physics_goal(self, s: VirtualServo, rad: float) -> None:
        s.commanded_rad = rad
        if not s.stalled:
            self.physics.set_goal(s.index, rad)

    def _apply_profile(self, s: VirtualServo) -> None:
        vel_limit = s.get(Reg.VELOCITY_LIMIT)
        pv = s.get(Reg.PROFILE_VELOCITY)
        # Velocity Limit(44) caps Profile Velocity(112); 0 means "no profile" on the servo.
        v_units = vel_limit if pv == 0 else (min(pv, vel_limit) if vel_limit else pv)
        self.physics.set_profile(s.index, v_units * RAD_S_PER_VELOCITY_UNIT,
                                 s.get(Reg.PROFILE_ACCELERATION) * RAD_S2_PER_ACCELERATION_UNIT)

    def _write(self, s: VirtualServo, address: int, data: bytes, now: float,
               out: Outcome) -> None:
        """Check and apply a write (raises WriteRefused without changing anything)."""
        items = s.check_write(address, data)
        old_id, old_torque = s.id, s.torque
        for r, value in items:
            if _is_indirect_data(r):
                # Indirect Data k writes through to Indirect Address k (unchecked byte).
                target = s.get("indirect_address_" + r.name.rsplit("_", 1)[1])
                target_reg = s.cover[target] if 0 <= target < s.size else None
                if target_reg is not None and target_reg.writable:
                    s.mem[target] = to_unsigned(value, 1)
                continue
            s.set(r.name, value)
        for r, value in items:
            self._side_effect(s, r.name, value, now, out, old_id, old_torque)

    def _side_effect(self, s: VirtualServo, name: str, value: int, now: float, out: Outcome,
                     old_id: int, old_torque: bool) -> None:
        if name == Reg.TORQUE_ENABLE:
            self.physics.set_torque(s.index, bool(value))
            if value and not old_torque:
                # Torque on: the servo holds its present position (Goal := Present).
                pos = self.physics.state(s.index)[0] if not s.stalled else s.stall_pos
                s.set(Reg.GOAL_POSITION, s.shaft_to_ticks(pos))
                self._set_physics_goal(s, pos)
        elif name == Reg.GOAL_POSITION:
            if s.get(Reg.OPERATING_MODE) in POSITION_MODES:
                self._set_physics_goal(s, s.ticks_to_shaft(value))
            out.goals[s.id] = value
        elif name in (Reg.PROFILE_VELOCITY, Reg.PROFILE_ACCELERATION, Reg.VELOCITY_LIMIT):
            self._apply_profile(s)
        elif name == Reg.BUS_WATCHDOG:
            s.last_rx = now  # the period starts from this write
        elif name == Reg.ID and value != old_id:
            log.info("servo %d: id is now %d", old_id, value)

    # Instructions --------------------------------------------------------------------------

    def _ping(self, p: Packet, targets: list[VirtualServo], out: Outcome, now: float) -> None:
        for s in sorted(targets, key=lambda s: s.id):
            data = s.table[Reg.MODEL_NUMBER].encode(s.info.model_number) + \
                bytes([s.get(Reg.FIRMWARE_VERSION)])
            self._reply(out, s, 0, data)

    def _read(self, p: Packet, targets: list[VirtualServo], out: Outcome, now: float) -> None:
        if p.id == BROADCAST_ID:
            return
        for s in targets:
            if len(p.params) != 4:
                self._reply(out, s, ErrorCode.DATA_LENGTH)
                continue
            address = p.params[0] | p.params[1] << 8
            length = p.params[2] | p.params[3] << 8
            self._answer_read(s, Instruction.READ, address, length, out, now)

    def _answer_read(self, s: VirtualServo, instruction: Instruction, address: int,
                     length: int, out: Outcome, now: float) -> None:
        """One servo's status packet for a READ, SYNC_READ or BULK_READ of its registers."""
        if not self._level_allows(s, instruction):
            return
        try:
            s.check_read(address, length)
        except WriteRefused as exc:
            self._refuse(out, s, exc, True)
            return
        s.refresh(self.physics, now)
        self._reply(out, s, 0, s.read_bytes(address, length))

    def _write_inst(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                    now: float) -> None:
        unicast = p.id != BROADCAST_ID
        for s in targets:
            if len(p.params) < 3:
                if unicast:
                    self._reply(out, s, ErrorCode.DATA_LENGTH)
                continue
            address = p.params[0] | p.params[1] << 8
            old_id = s.id
            reply = unicast and self._level_allows(s, Instruction.WRITE)
            try:
                self._write(s, address, p.params[2:], now, out)
            except WriteRefused as exc:
                self._refuse(out, s, exc, reply)
                continue
            if reply:
                self._reply(out, s, 0, reply_id=old_id)

    def _reg_write(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                   now: float) -> None:
        unicast = p.id != BROADCAST_ID
        for s in targets:
            reply = unicast and self._level_allows(s, Instruction.REG_WRITE)
            if len(p.params) < 3:
                if reply:
                    self._reply(out, s, ErrorCode.DATA_LENGTH)
                continue
            address = p.params[0] | p.params[1] << 8
            try:
                s.check_write(address, p.params[2:])
            except WriteRefused as exc:
                self._refuse(out, s, exc, reply)
                continue
            s.pending = (address, bytes(p.params[2:]))
            s.set(Reg.REGISTERED_INSTRUCTION, 1)
            if reply:
                self._reply(out, s, 0)

    def _action(self, p: Packet, targets: list[VirtualServo], out: Outcome, now: float) -> None:
        unicast = p.id != BROADCAST_ID
        for s in targets:
            reply = unicast and self._level_allows(s, Instruction.ACTION)
            if s.pending is None:
                if reply:
                    self._reply(out, s, ErrorCode.RESULT_FAIL)
                continue
            address, data = s.pending
            s.pending = None
            s.set(Reg.REGISTERED_INSTRUCTION, 0)
            try:
                self._write(s, address, data, now, out)
            except WriteRefused as exc:  # state changed since REG_WRITE
                self._refuse(out, s, exc, reply)
                continue
            if reply:
                self._reply(out, s, 0)

    def _reboot(self, p: Packet, targets: list[VirtualServo], out: Outcome, now: float) -> None:
        for s in targets:
            # The status goes out before the servo restarts, so it still carries the alert bit.
            if p.id != BROADCAST_ID and self._level_allows(s, Instruction.REBOOT):
                self._reply(out, s, 0)
            self._do_reboot(s, now)

    def _do_reboot(self, s: VirtualServo, now: float) -> None:
        log.info("servo %d: reboot", s.id)
        self.physics.set_torque(s.index, False)
        s._ram_defaults()
        s.set(Reg.HARDWARE_ERROR_STATUS, 0)
        s.temperature_c = AMBIENT_TEMPERATURE_C
        s.voltage_v = s.info.nominal_voltage_v
        pos = self.physics.state(s.index)[0] if not s.stalled else s.stall_pos
        s.set(Reg.GOAL_POSITION, s.shaft_to_ticks(pos))
        s.commanded_rad = pos
        self._apply_profile(s)
        s.booting_until = now + self.reboot_s
        s.last_rx = now

    def _factory_reset(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                       now: float) -> None:
        option = p.params[0] if p.params else 0xFF
        for s in targets:
            if p.id == BROADCAST_ID and option == 0xFF:
                continue  # the e-manual: broadcast reset-all is not applied
            if p.id != BROADCAST_ID and self._level_allows(s, Instruction.FACTORY_RESET):
                self._reply(out, s, 0)
            self.physics.set_torque(s.index, False)
            s._factory(keep_id=option in (0x01, 0x02), keep_baud=option == 0x02)
            s.set(Reg.FIRMWARE_VERSION, s.info.emulator_firmware_version)
            self._do_reboot(s, now)

    def _sync_read(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                   now: float) -> None:
        if p.id != BROADCAST_ID or len(p.params) < 5:
            return
        address, length, servos = _sync_read_request(p, targets)
        for s in servos:
            if s is not None:
                self._answer_read(s, Instruction.SYNC_READ, address, length, out, now)

    def _fast_sync_read(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                        now: float) -> None:
        """Fast Sync Read (0x8A): one status packet (ID 0xFE) carrying every servo's data."""
        if p.id != BROADCAST_ID or len(p.params) < 5:
            return
        address, length, servos = _sync_read_request(p, targets)
        chunks: list[tuple[VirtualServo, int, bytes]] = []
        for s in servos:
            if s is None or not self._level_allows(s, Instruction.FAST_SYNC_READ):
                return  # a missing servo breaks the chain: no complete packet
            try:
                s.check_read(address, length)
            except WriteRefused:
                return
            s.refresh(self.physics, now)
            err = ALERT_BIT if s.hardware_error else 0
            chunks.append((s, err, s.read_bytes(address, length)))
        if chunks:
            out.replies.append(_fast_status(chunks))

    def _sync_write(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                    now: float) -> None:
        if p.id != BROADCAST_ID or len(p.params) < 4:
            return
        address = p.params[0] | p.params[1] << 8
        length = p.params[2] | p.params[3] << 8
        body = p.params[4:]
        by_id = {s.id: s for s in targets}
        if length == 0 or len(body) % (length + 1):
            log.debug("sync write with %d data bytes for length %d", len(body), length)
            return
        for k in range(0, len(body), length + 1):
            s = by_id.get(body[k])
            if s is None:
                continue
            try:
                self._write(s, address, body[k + 1:k + 1 + length], now, out)
            except WriteRefused as exc:
                self._refuse(out, s, exc, False)

    def _bulk_read(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                   now: float) -> None:
        if p.id != BROADCAST_ID or len(p.params) % 5:
            return
        by_id = {s.id: s for s in targets}
        for k in range(0, len(p.params), 5):
            dxl_id = p.params[k]
            address = p.params[k + 1] | p.params[k + 2] << 8
            length = p.params[k + 3] | p.params[k + 4] << 8
            s = by_id.get(dxl_id)
            if s is not None:
                self._answer_read(s, Instruction.BULK_READ, address, length, out, now)

    def _bulk_write(self, p: Packet, targets: list[VirtualServo], out: Outcome,
                    now: float) -> None:
        if p.id != BROADCAST_ID:
            return
        by_id = {s.id: s for s in targets}
        k, params = 0, p.params
        while k + 5 <= len(params):
            dxl_id = params[k]
            address = params[k + 1] | params[k + 2] << 8
            length = params[k + 3] | params[k + 4] << 8
            data = params[k + 5:k + 5 + length]
            k += 5 + length
            if len(data) != length:
                break
            s = by_id.get(dxl_id)
            if s is None:
                continue
            try:
                self._write(s, address, data, now, out)
            except WriteRefused as exc:
                self._refuse(out, s, exc, False)


def _fast_status(chunks: list[tuple[VirtualServo, int, bytes]]) -> Reply:
    """Build the chained Fast Sync Read status: [ERR ID DATA CRC]... in one packet.

    Each servo appends its segment and the running CRC of the packet so far; the last
    segment's CRC is the packet CRC. No byte stuffing (as the SDK expects for fast reads).
    """
    first = chunks[0][0]
    # Layout after the 7-byte header: INST, then for each servo ERR ID DATA CRC2.
    length = 1 + sum(1 + 1 + len(d) + 2 for _, _, d in chunks)
    pkt = bytearray(b"\xff\xff\xfd\x00" + bytes([BROADCAST_ID, length & 0xFF, length >> 8,
                                                 Instruction.STATUS]))
    for s, err, data in chunks:
        pkt += bytes([err, s.id]) + data
        crc = crc16(pkt)
        pkt += bytes([crc & 0xFF, crc >> 8])
    delay = sum(s.return_delay_s() for s, _, _ in chunks)
    return Reply(BROADCAST_ID, bytes(pkt), delay, first.baud)


_HANDLERS: dict[int, Callable[[Emulator, Packet, list[VirtualServo], Outcome, float], None]] = {
    Instruction.PING: Emulator._ping,
    Instruction.READ: Emulator._read,
    Instruction.WRITE: Emulator._write_inst,
    Instruction.REG_WRITE: Emulator._reg_write,
    Instruction.ACTION: Emulator._action,
    Instruction.REBOOT: Emulator._reboot,
    Instruction.FACTORY_RESET: Emulator._factory_reset,
    Instruction.SYNC_READ: Emulator._sync_read,
    Instruction.FAST_SYNC_READ: Emulator._fast_sync_read,
    Instruction.SYNC_WRITE: Emulator._sync_write,
    Instruction.BULK_READ: Emulator._bulk_read,
    Instruction.BULK_WRITE: Emulator._bulk_write,
}

__all__ = ["Emulator", "Outcome", "Reply", "VirtualServo", "WriteRefused", "build_packet"]


def _sync_read_request(p: Packet, targets: list[VirtualServo]
                       ) -> tuple[int, int, list[VirtualServo | None]]:
    """(address, length, the addressed servos in order, None where an ID is absent) of a
    (Fast) Sync Read."""
    by_id = {s.id: s for s in targets}
    return (p.params[0] | p.params[1] << 8, p.params[2] | p.params[3] << 8,
            [by_id.get(dxl_id) for dxl_id in p.params[4:]])
