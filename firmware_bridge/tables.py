"""Dynamixel X-series control tables (loaded from ``control_tables/*.json``) and unit conversions.

The register facts live in data files, one per model, each register citing its ROBOTIS
e-manual page; this module only loads and checks them. Register names are the members of
:class:`Reg`, so a typo is an ``AttributeError`` (and a linter warning) instead of a silent
``KeyError`` at run time; ``tests/unit/test_protocol.py`` checks that the enum and the data agree.

Example:
    >>> table = control_table("XL430-W250")
    >>> table[Reg.GOAL_POSITION].address, table[Reg.GOAL_POSITION].size
    (116, 4)
    >>> rad_to_ticks(0.0)
    2048

Ticks exist only inside ``firmware_bridge`` (docs/design.md): everything outside speaks radians.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntFlag, StrEnum
from pathlib import Path

from headsync.core.errors import InputError

TABLE_DIR = Path(__file__).resolve().parent / "control_tables"

# --- models --------------------------------------------------------------------------------

MODEL_FILES = {
    "XL330-M288": "xl330_m288.json",
    "XL430-W250": "xl430_w250.json",
    "XM430-W350": "xm430_w350.json",
}
# Model Number(0) as reported by PING (e-manual, each model's control table).
MODEL_NUMBERS: dict[str, int] = {"XL330-M288": 1200, "XL430-W250": 1060, "XM430-W350": 1020}
MODEL_BY_NUMBER: dict[int, str] = {v: k for k, v in MODEL_NUMBERS.items()}

# --- units (e-manual control-table "Unit" column) ------------------------------------------

TICKS_PER_TURN = 4096                          # 12-bit absolute encoder
CENTRE_TICK = 2048                             # 180 deg: the middle of the 0..4095 range
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_TURN  # 0.00153398 rad
VELOCITY_UNIT_RPM = 0.229                      # Velocity Limit, Goal/Present/Profile Velocity
RAD_S_PER_VELOCITY_UNIT = VELOCITY_UNIT_RPM * 2.0 * math.pi / 60.0  # 0.0239809 rad/s
ACCELERATION_UNIT_RPM2 = 214.577               # Profile Acceleration (velocity-based profile)
RAD_S2_PER_ACCELERATION_UNIT = ACCELERATION_UNIT_RPM2 * 2.0 * math.pi / 3600.0  # 0.374514 rad/s^2
VOLTAGE_UNIT_V = 0.1                           # Present Input Voltage, voltage limits
LOAD_UNIT_PERCENT = 0.1                        # XL430 Present Load
PWM_UNIT_PERCENT = 0.113                       # Goal/Present PWM, PWM Limit (885 = 100 %)
WATCHDOG_UNIT_MS = 20                          # Bus Watchdog(98)
RETURN_DELAY_UNIT_US = 2                       # Return Delay Time(9)

# Baud Rate(8) register value -> bits per second (X series; XL330 stops at 6 = 4 Mbps).
BAUD_RATES: dict[int, int] = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000,
                              5: 3_000_000, 6: 4_000_000, 7: 4_500_000}
BAUD_CODES: dict[int, int] = {v: k for k, v in BAUD_RATES.items()}

OPERATING_MODES = {"current": 0, "velocity": 1, "position": 3, "extended_position": 4,
                   "current_based_position": 5, "pwm": 16}


class HardwareError(IntFlag):
    """Bits of Hardware Error Status(70) and Shutdown(63) (e-manual, Shutdown(63))."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20

    @classmethod
    def describe(cls, value: int) -> str:
        """Name the set bits, e.g. ``"OVERLOAD|OVERHEATING"``; ``"none"`` for 0."""
        names = [m.name for m in cls if value & m.value and m.name]
        return "|".join(names) if names else "none"


class Reg(StrEnum):
    """Register names shared by the three models (indirect registers are named by number)."""

    MODEL_NUMBER = "model_number"
    MODEL_INFORMATION = "model_information"
    FIRMWARE_VERSION = "firmware_version"
    ID = "id"
    BAUD_RATE = "baud_rate"
    RETURN_DELAY_TIME = "return_delay_time"
    DRIVE_MODE = "drive_mode"
    OPERATING_MODE = "operating_mode"
    SECONDARY_ID = "secondary_id"
    PROTOCOL_TYPE = "protocol_type"
    HOMING_OFFSET = "homing_offset"
    MOVING_THRESHOLD = "moving_threshold"
    TEMPERATURE_LIMIT = "temperature_limit"
    MAX_VOLTAGE_LIMIT = "max_voltage_limit"
    MIN_VOLTAGE_LIMIT = "min_voltage_limit"
    PWM_LIMIT = "pwm_limit"
    CURRENT_LIMIT = "current_limit"            # not on XL430-W250
    VELOCITY_LIMIT = "velocity_limit"
    MAX_POSITION_LIMIT = "max_position_limit"
    MIN_POSITION_LIMIT = "min_position_limit"
    STARTUP_CONFIGURATION = "startup_configuration"  # not on XM430-W350
    PWM_SLOPE = "pwm_slope"                    # XL330-M288 only
    SHUTDOWN = "shutdown"
    TORQUE_ENABLE = "torque_enable"
    LED = "led"
    STATUS_RETURN_LEVEL = "status_return_level"
    REGISTERED_INSTRUCTION = "registered_instruction"
    HARDWARE_ERROR_STATUS = "hardware_error_status"
    VELOCITY_I_GAIN = "velocity_i_gain"
    VELOCITY_P_GAIN = "velocity_p_gain"
    POSITION_D_GAIN = "position_d_gain"
    POSITION_I_GAIN = "position_i_gain"
    POSITION_P_GAIN = "position_p_gain"
    FEEDFORWARD_2ND_GAIN = "feedforward_2nd_gain"
    FEEDFORWARD_1ST_GAIN = "feedforward_1st_gain"
    BUS_WATCHDOG = "bus_watchdog"
    GOAL_PWM = "goal_pwm"
    GOAL_CURRENT = "goal_current"              # not on XL430-W250
    GOAL_VELOCITY = "goal_velocity"
    PROFILE_ACCELERATION = "profile_acceleration"
    PROFILE_VELOCITY = "profile_velocity"
    GOAL_POSITION = "goal_position"
    REALTIME_TICK = "realtime_tick"
    MOVING = "moving"
    MOVING_STATUS = "moving_status"
    PRESENT_PWM = "present_pwm"
    PRESENT_CURRENT = "present_current"        # XL330-M288, XM430-W350 (address 126)
    PRESENT_LOAD = "present_load"              # XL430-W250 (address 126)
    PRESENT_VELOCITY = "present_velocity"
    PRESENT_POSITION = "present_position"
    VELOCITY_TRAJECTORY = "velocity_trajectory"
    POSITION_TRAJECTORY = "position_trajectory"
    PRESENT_INPUT_VOLTAGE = "present_input_voltage"
    PRESENT_TEMPERATURE = "present_temperature"
    BACKUP_READY = "backup_ready"              # not on XM430-W350


@dataclass(frozen=True)
class Register:
    """One control-table entry.

    ``min``/``max`` are numbers, ``None`` (no range: read-only data) or the name of another
    register whose current value bounds this one, optionally negated (``"-velocity_limit"``),
    as the e-manual writes "-Velocity Limit(44) ~ Velocity Limit(44)".
    """

    name: str
    address: int
    size: int
    access: str           # "R" or "RW"
    area: str             # "EEPROM" or "RAM"
    min: int | str | None
    max: int | str | None
    unit: str
    default: int | None
    signed: bool
    page: str

    @property
    def writable(self) -> bool:
        """Whether the register can be written (access RW)."""
        return self.access == "RW"

    @property
    def eeprom(self) -> bool:
        """Whether the register is in the EEPROM area (written only with torque off)."""
        return self.area == "EEPROM"

    def bounds(self, lookup: Callable[[str], int]) -> tuple[int | None, int | None]:
        """The numeric range, resolving register references with ``lookup(name) -> value``."""
        return _resolve(self.min, lookup), _resolve(self.max, lookup)

    def encode(self, value: int) -> bytes:
        """Little-endian bytes of ``value`` (two's complement when negative)."""
        return to_unsigned(int(value), self.size).to_bytes(self.size, "little")

    def decode(self, data: bytes | bytearray | list[int]) -> int:
        """The value of ``size`` little-endian bytes, sign-extended for signed registers."""
        raw = int.from_bytes(bytes(data[: self.size]), "little")
        return to_signed(raw, self.size) if self.signed else raw


def _resolve(bound: int | str | None, lookup: Callable[[str], int]) -> int | None:
    if bound is None or isinstance(bound, int):
        return bound
    if bound.startswith("-"):
        return -lookup(bound[1:])
    return lookup(bound)


@dataclass(frozen=True)
class ModelInfo:
    """Per-model facts beside the control table (specification section of the e-manual)."""

    model: str
    model_number: int
    page: str
    nominal_voltage_v: float
    stall_torque_nm: float
    no_load_speed_rpm: float
    stall_current_a: float
    current_unit_ma: float | None
    emulator_firmware_version: int
    baud_rates: dict[int, int]

    @property
    def no_load_speed_rad_s(self) -> float:
        """No-load speed in rad/s."""
        return self.no_load_speed_rpm * 2.0 * math.pi / 60.0


_REGISTER_KEYS = {"name", "address", "size", "access", "area", "min", "max", "unit", "default",
                  "signed", "page"}


@functools.cache
def _load(model: str) -> tuple[ModelInfo, dict[str, Register]]:
    if model not in MODEL_FILES:
        raise InputError(f"unknown servo model {model!r}; known: {', '.join(MODEL_FILES)}")
    path = TABLE_DIR / MODEL_FILES[model]
    doc = json.loads(path.read_text())
    regs: dict[str, Register] = {}
    for row in doc["registers"]:
        if set(row) != _REGISTER_KEYS:
            raise ValueError(f"{path}: register {row.get('name')} has keys {sorted(row)}")
        reg = Register(**row)
        if reg.access not in ("R", "RW") or reg.area not in ("EEPROM", "RAM"):
            raise ValueError(f"{path}: register {reg.name}: bad access/area")
        if reg.size not in (1, 2, 4) or reg.name in regs:
            raise ValueError(f"{path}: register {reg.name}: bad size or duplicate")
        regs[reg.name] = reg
    info = ModelInfo(model=doc["model"], model_number=doc["model_number"], page=doc["page"],
                     nominal_voltage_v=doc["nominal_voltage_v"],
                     stall_torque_nm=doc["stall_torque_nm"],
                     no_load_speed_rpm=doc["no_load_speed_rpm"],
                     stall_current_a=doc["stall_current_a"],
                     current_unit_ma=doc["current_unit_ma"],
                     emulator_firmware_version=doc["emulator_firmware_version"],
                     baud_rates={int(k): v for k, v in doc["baud_rates"].items()})
    if info.model_number != MODEL_NUMBERS[model]:
        raise ValueError(f"{path}: model number {info.model_number} != {MODEL_NUMBERS[model]}")
    return info, regs


def control_table(model: str) -> dict[str, Register]:
    """Every register of ``model`` by name (a fresh dict; the Register objects are frozen).

    Raises:
        InputError: the model is not one of :data:`MODEL_NUMBERS`.
    """
    return dict(_load(model)[1])


def model_info(model: str) -> ModelInfo:
    """Specification facts of ``model`` (model number, stall torque, no-load speed, bauds)."""
    return _load(model)[0]


def register(model: str, name: str) -> Register:
    """One register of ``model``; raises KeyError naming the model when it lacks ``name``."""
    table = _load(model)[1]
    if name not in table:
        raise KeyError(f"{model} has no register {name!r}")
    return table[name]


def load_register(model: str) -> Register:
    """Address 126: Present Current on XL330/XM430, Present Load on XL430."""
    table = _load(model)[1]
    return table.get(Reg.PRESENT_CURRENT) or table[Reg.PRESENT_LOAD]


# --- conversions ---------------------------------------------------------------------------


def to_signed(raw: int, size: int) -> int:
    """Interpret ``size`` bytes of an unsigned value as two's complement."""
    bits = 8 * size
    raw &= (1 << bits) - 1
    return raw - (1 << bits) if raw >= 1 << (bits - 1) else raw


def to_unsigned(value: int, size: int) -> int:
    """Two's complement of ``value`` in ``size`` bytes (what goes on the wire)."""
    return value & ((1 << (8 * size)) - 1)


def rad_to_ticks(rad: float) -> int:
    """Servo angle in radians from the centre -> Goal Position ticks (2048 = centre)."""
    return round(CENTRE_TICK + float(rad) / RAD_PER_TICK)


def ticks_to_rad(ticks: int) -> float:
    """Present/Goal Position ticks -> radians from the centre."""
    return (ticks - CENTRE_TICK) * RAD_PER_TICK


def rad_s_to_velocity_units(rad_s: float) -> int:
    """Angular speed -> 0.229 rev/min units (Profile Velocity, Velocity Limit)."""
    return round(float(rad_s) / RAD_S_PER_VELOCITY_UNIT)


def velocity_units_to_rad_s(units: int) -> float:
    """0.229 rev/min units (Present Velocity etc.) -> rad/s."""
    return units * RAD_S_PER_VELOCITY_UNIT


def rad_s2_to_acceleration_units(rad_s2: float) -> int:
    """Angular acceleration -> 214.577 rev/min^2 units (Profile Acceleration)."""
    return round(float(rad_s2) / RAD_S2_PER_ACCELERATION_UNIT)


def acceleration_units_to_rad_s2(units: int) -> float:
    """214.577 rev/min^2 units -> rad/s^2."""
    return units * RAD_S2_PER_ACCELERATION_UNIT


def voltage_units_to_v(units: int) -> float:
    return units * VOLTAGE_UNIT_V


def watchdog_ms_to_units(ms: int) -> int:
    """Bus Watchdog period in ms (a multiple of 20, <= 2540) -> register value."""
    if ms % WATCHDOG_UNIT_MS or not 0 <= ms <= 127 * WATCHDOG_UNIT_MS:
        raise InputError(f"watchdog {ms} ms: must be a multiple of 20 in 0..2540")
    return ms // WATCHDOG_UNIT_MS


def baud_code(baud: int, model: str | None = None) -> int:
    """Baud Rate(8) register value for ``baud`` bit/s (checked against ``model`` if given)."""
    rates = model_info(model).baud_rates if model else BAUD_RATES
    for code, rate in rates.items():
        if rate == baud:
            return code
    raise InputError(f"baud rate {baud} not supported"
                     f"{' by ' + model if model else ''}; choose one of "
                     f"{', '.join(str(r) for r in rates.values())}")


__all__ = [
    "BAUD_RATES", "CENTRE_TICK", "MODEL_BY_NUMBER", "MODEL_NUMBERS", "RAD_PER_TICK",
    "TICKS_PER_TURN", "HardwareError", "ModelInfo", "Reg", "Register", "baud_code",
    "control_table", "model_info", "rad_to_ticks", "register", "ticks_to_rad",
]
