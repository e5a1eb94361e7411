"""The bus layer on the unmodified dynamixel-sdk over the virtual bus: a status packet is
taken as the answer only when it is one (ID, instruction 0x55, CRC, data length), and the
shutdown sequence succeeds even from a real-time thread, as the runtime calls it.

The late replies come from the emulator's fault injection (``delay_replies``): a reply later
than the host's timeout still arrives, and lands in the buffer while the host waits for the
answer to its next instruction (the SDK then took it for that answer).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from headsync.core.profile import load_profile
from headsync.firmware_bridge.bus import CommunicationError, DynamixelBus
from headsync.firmware_bridge.driver import DynamixelHead
from headsync.firmware_bridge.tables import RAD_PER_TICK, HardwareError, Reg, register
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

pytest.importorskip("dynamixel_sdk")

PROFILE = load_profile(REPO_ROOT / "config/robots/xl430_head.toml")
IDS = [1, 2, 3]
MODEL = "XL430-W250"
POSITION = register(MODEL, Reg.PRESENT_POSITION)
HW_STATUS = register(MODEL, Reg.HARDWARE_ERROR_STATUS)
# Present Position 2048 + 0x2C: its low byte read as Hardware Error Status is
# OVERHEATING | MOTOR_ENCODER | OVERLOAD, the spurious fault once seen in the HIL run.
SPURIOUS = HardwareError.OVERHEATING | HardwareError.MOTOR_ENCODER | HardwareError.OVERLOAD
LATE_S = 0.03       # well beyond the reply timeout (wire time + REPLY_MARGIN_MS)
REPLY_MARGIN_MS = 5.0
PATIENT_MS = 200.0  # the next instruction waits long enough for the late reply and its own


@pytest.fixture()
def vbus():
    with VirtualBus(PROFILE) as bus:
        # limp servos (torque off at power-up) moved by hand to tick 2048 + 0x2C
        for dxl_id in IDS:
            bus.set_position(dxl_id, SPURIOUS * RAD_PER_TICK)
        yield bus


@pytest.fixture()
def dbus(vbus):
    bus = DynamixelBus(vbus.port_path, PROFILE.baud_rate, max_retries=0,
                       reply_margin_ms=REPLY_MARGIN_MS)
    bus.open()
    yield bus
    bus.close()


def test_a_late_read_reply_is_not_taken_for_the_next_read(vbus, dbus) -> None:
    assert dbus.read(1, POSITION) == 2048 + SPURIOUS
    vbus.delay_replies(LATE_S)
    with pytest.raises(CommunicationError, match="no status packet"):
        dbus.read(1, POSITION)
    vbus.clear_faults()
    dbus.reply_margin_ms = PATIENT_MS
    # The late 4-byte position reply of servo 1 arrives while this 1-byte read waits.
    assert dbus.read(1, HW_STATUS) == 0
    assert dbus.stats.stale == 1
    assert vbus.stats.replies == 3   # the late reply was really sent, and discarded


def test_a_late_sync_read_reply_is_not_parsed_as_hardware_error_status(vbus, dbus) -> None:
    vbus.delay_replies(LATE_S)
    data, _ = dbus.sync_read(POSITION.address, POSITION.size, IDS)
    assert data == {}
    vbus.clear_faults()
    dbus.reply_margin_ms = PATIENT_MS
    data, errors = dbus.sync_read(HW_STATUS.address, HW_STATUS.size, IDS)
    assert {i: HW_STATUS.decode(d) for i, d in data.items()} == {1: 0, 2: 0, 3: 0}
    assert errors == {1: 0, 2: 0, 3: 0}
    assert dbus.stats.stale == 3
    # and the bus is in step again: the next read gets its own answer
    data, _ = dbus.sync_read(POSITION.address, POSITION.size, IDS)
    assert {i: POSITION.decode(d) for i, d in data.items()} == dict.fromkeys(IDS, 2048 + SPURIOUS)


def test_a_status_packet_of_another_servo_is_not_the_answer(vbus, dbus) -> None:
    vbus.delay_replies(LATE_S)
    with pytest.raises(CommunicationError):
        dbus.read(2, POSITION)
    vbus.clear_faults()
    dbus.reply_margin_ms = PATIENT_MS
    assert dbus.read(1, POSITION) == 2048 + SPURIOUS
    assert dbus.stats.stale == 1


def _in_realtime_thread(fn) -> bool:
    """Run ``fn`` in a SCHED_FIFO thread when the OS allows it (the runtime's control loop
    is one, and it calls ``driver.stop()``); returns whether it was real-time."""
    result: dict[str, object] = {}

    def run() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            result["rt"] = True
        except (OSError, AttributeError):
            result["rt"] = False
        try:
            fn()
        except BaseException as exc:  # re-raised in the test's thread
            result["exc"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(timeout=30)
    if "exc" in result:
        raise result["exc"]  # type: ignore[misc]
    return bool(result.get("rt"))


def test_shutdown_on_a_healthy_bus_succeeds_every_time(caplog) -> None:
    # With the SDK's busy-wait, a stop() from the real-time control thread starved the
    # emulator: "could not clear the bus watchdog" and "torque off failed" on every servo.
    caplog.set_level(logging.WARNING, logger="firmware_bridge")
    with VirtualBus(PROFILE) as vbus:
        # the emulated servos share this process: a host waits the bus's reply margin for them
        profile = dataclasses.replace(PROFILE, reply_margin_ms=vbus.reply_margin_ms)
        for _ in range(3):
            head = DynamixelHead(profile, None, vbus.port_path)
            head.start()
            head.ramp_to(np.array([0.3, -0.2, 0.1]), 0.1)
            _in_realtime_thread(head.stop)
            assert head.bus.stats.missing == 0 and head.bus.stats.retries == 0
            with vbus.locked():
                assert [vbus.servo(i).torque for i in IDS] == [False] * 3
            assert [vbus.register(i, Reg.BUS_WATCHDOG) for i in IDS] == [0, 0, 0]
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == []


# --- one controller per bus -------------------------------------------------------------------


def test_a_second_controller_on_the_same_port_is_refused_and_named(vbus, dbus) -> None:
    second = DynamixelBus(vbus.port_path, PROFILE.baud_rate)
    with pytest.raises(CommunicationError) as err:
        second.open()
    message = str(err.value)
    assert vbus.port_path in message and f"process {os.getpid()}" in message
    assert not second.is_open
    # the first controller still owns a working bus
    assert dbus.read(1, POSITION) == 2048 + SPURIOUS
    dbus.close()
    second.open()  # released with the first one: the next controller gets it
    try:
        assert second.read(1, POSITION) == 2048 + SPURIOUS
    finally:
        second.close()


def test_another_headsync_process_is_refused_while_a_controller_holds_the_bus(vbus,
                                                                              dbus) -> None:
    proc = subprocess.run([sys.executable, "-m", "headsync.controller.cli", "servo", "--port",
                           vbus.port_path, "--id", "1", "info"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and vbus.port_path in lines[0] and str(os.getpid()) in lines[0]
