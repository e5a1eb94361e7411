"""The emulated servos behind the virtual bus, driven by the unmodified dynamixel-sdk.

What a Protocol 2.0 X-series servo does (ROBOTIS e-manual), as seen from the SDK: the
instruction set, error codes, EEPROM lock, status return level, hardware error and reboot,
bus watchdog, and replies that take the time the wire takes. Plus ``headsync emulate``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import dynamixel_sdk as sdk
import pytest

from headsync.core.profile import load_profile
from headsync.firmware_bridge import protocol as p
from headsync.firmware_bridge.tables import HardwareError, Reg
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

PROFILE = load_profile(REPO_ROOT / "config/robots/xl430_head.toml")
OK = sdk.COMM_SUCCESS


@pytest.fixture()
def bus():
    with VirtualBus(PROFILE) as vb:
        port = sdk.PortHandler(vb.port_path)
        assert port.openPort() and port.setBaudRate(1_000_000)
        yield vb, port, sdk.PacketHandler(2.0)
        port.closePort()


def test_ping_reports_model_and_broadcast_ping_finds_all(bus) -> None:
    _vb, port, ph = bus
    assert ph.ping(port, 2) == (1060, OK, 0)
    found, result = ph.broadcastPing(port)
    assert result == OK and sorted(found) == [1, 2, 3]
    assert all(v[0] == 1060 for v in found.values())
    assert ph.ping(port, 7)[1] == sdk.COMM_RX_TIMEOUT


def test_access_range_and_length_errors(bus) -> None:
    vb, port, ph = bus
    # Present Position is read-only: Access Error; nothing changes.
    assert ph.write4ByteTxRx(port, 1, 132, 100) == (OK, p.ErrorCode.ACCESS)
    # Goal Position outside the position limits: Data Range Error.
    limit = vb.register(1, Reg.MAX_POSITION_LIMIT)
    assert ph.write4ByteTxRx(port, 1, 116, limit + 1) == (OK, p.ErrorCode.DATA_RANGE)
    # Two bytes into a four-byte register: Data Length Error.
    assert ph.write2ByteTxRx(port, 1, 116, 100) == (OK, p.ErrorCode.DATA_LENGTH)
    assert vb.register(1, Reg.GOAL_POSITION) != 100


def test_eeprom_is_locked_while_torque_is_on(bus) -> None:
    vb, port, ph = bus
    assert ph.write1ByteTxRx(port, 3, 11, 1) == (OK, 0)          # torque off: accepted
    assert ph.write1ByteTxRx(port, 3, 64, 1) == (OK, 0)
    assert ph.write1ByteTxRx(port, 3, 11, 3) == (OK, p.ErrorCode.ACCESS)
    assert vb.register(3, Reg.OPERATING_MODE) == 1
    assert vb.errors_of(p.ErrorCode.ACCESS)[-1][1] == 3


def test_status_return_level_decides_who_answers(bus) -> None:
    vb, port, ph = bus
    ph.write1ByteTxOnly(port, 1, 68, 1)      # reads only
    time.sleep(0.01)
    port.ser.reset_input_buffer()
    assert ph.write1ByteTxRx(port, 1, 65, 1)[0] == sdk.COMM_RX_TIMEOUT
    assert vb.register(1, Reg.LED) == 1      # heard, just not answered
    assert ph.read1ByteTxRx(port, 1, 65) == (1, OK, 0)
    ph.write1ByteTxOnly(port, 1, 68, 0)      # ping only
    time.sleep(0.01)
    assert ph.read1ByteTxRx(port, 1, 65)[1] == sdk.COMM_RX_TIMEOUT
    assert ph.ping(port, 1)[1] == OK


def test_reg_write_waits_for_action(bus) -> None:
    vb, port, ph = bus
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (OK, 0)
    goal = vb.register(1, Reg.GOAL_POSITION)
    assert ph.regWriteTxRx(port, 1, 116, 4, list((goal + 100).to_bytes(4, "little"))) == (OK, 0)
    assert vb.register(1, Reg.GOAL_POSITION) == goal
    assert ph.action(port, p.BROADCAST_ID) == OK
    assert vb.wait_for(lambda: vb.servo(1).get(Reg.GOAL_POSITION) == goal + 100, 0.1)


def test_sync_and_bulk_instructions_through_the_sdk_groups(bus) -> None:
    vb, port, ph = bus
    sw = sdk.GroupSyncWrite(port, ph, 65, 1)
    for i in (1, 2, 3):
        sw.addParam(i, [1])
    assert sw.txPacket() == OK
    sr = sdk.GroupSyncRead(port, ph, 65, 1)
    for i in (1, 2, 3):
        sr.addParam(i)
    assert sr.txRxPacket() == OK
    assert [sr.getData(i, 65, 1) for i in (1, 2, 3)] == [1, 1, 1]
    bw = sdk.GroupBulkWrite(port, ph)
    bw.addParam(1, 65, 1, [0])
    bw.addParam(2, 84, 2, [100, 0])
    assert bw.txPacket() == OK
    br = sdk.GroupBulkRead(port, ph)
    br.addParam(1, 65, 1)
    br.addParam(2, 84, 2)
    br.addParam(3, 146, 1)
    assert br.txRxPacket() == OK
    assert br.getData(1, 65, 1) == 0 and br.getData(2, 84, 2) == 100
    assert br.getData(3, 146, 1) == vb.register(3, Reg.PRESENT_TEMPERATURE)


def test_hardware_error_sets_alert_bit_and_only_reboot_clears_it(bus) -> None:
    vb, port, ph = bus
    assert ph.write1ByteTxRx(port, 2, 64, 1) == (OK, 0)
    vb.raise_hardware_error(2, HardwareError.OVERLOAD)
    value, result, error = ph.read1ByteTxRx(port, 2, 70)
    assert result == OK and error & p.ALERT_BIT and value == HardwareError.OVERLOAD
    assert ph.read1ByteTxRx(port, 2, 64)[0] == 0            # Shutdown bits: torque went off
    assert ph.write1ByteTxRx(port, 2, 64, 1)[1] == p.ErrorCode.RESULT_FAIL | p.ALERT_BIT
    assert ph.reboot(port, 2)[0] == OK
    time.sleep(0.08)                                         # the servo restarts
    assert ph.read1ByteTxRx(port, 2, 70) == (0, OK, 0)


def test_bus_watchdog_stops_the_servo_and_blocks_goals_until_cleared(bus) -> None:
    vb, port, ph = bus
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (OK, 0)
    assert ph.write1ByteTxRx(port, 1, 98, 3) == (OK, 0)     # 60 ms
    time.sleep(0.1)
    assert vb.servo(1).watchdog_tripped
    assert ph.read1ByteTxRx(port, 1, 98)[0] == 0xFF         # reads -1
    assert ph.write4ByteTxRx(port, 1, 116, 2100)[1] == p.ErrorCode.DATA_RANGE
    assert ph.write1ByteTxRx(port, 1, 98, 0) == (OK, 0)
    assert ph.write4ByteTxRx(port, 1, 116, 2100) == (OK, 0)


def test_a_corrupt_instruction_is_answered_with_crc_error(bus) -> None:
    _vb, port, _ph = bus
    bad = bytearray(p.read(1, 132, 4))
    bad[-1] ^= 0x5A
    port.writePort(list(bad))
    reply = b""
    deadline = time.monotonic() + 0.2
    while len(reply) < 11 and time.monotonic() < deadline:
        reply += bytes(port.readPort(64))
    status = p.decode(reply[:11])
    assert status.is_status and status.id == 1 and status.error == p.ErrorCode.CRC


def test_replies_take_at_least_the_wire_time(bus) -> None:
    vb, port, ph = bus
    port.setBaudRate(57600)
    vb.servo(1).set(Reg.BAUD_RATE, 1)  # the servo at 57600 too (register code 1)
    t0 = time.perf_counter()
    assert ph.ping(port, 1)[1] == OK
    elapsed = time.perf_counter() - t0
    assert elapsed >= p.wire_time_s(10 + 14, 57600)          # ping out, status back
    # At another baud rate the servo does not hear the host at all.
    port.setBaudRate(1_000_000)
    assert ph.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT


def test_headsync_emulate_serves_a_link_until_sigterm(tmp_path) -> None:
    link = tmp_path / "headsync-bus"
    proc = subprocess.Popen([sys.executable, "-m", "headsync.controller.cli", "emulate", "--link",
                             str(link), "--fault", "hwerror=3:overheating"], cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pty = proc.stdout.readline().strip()
        assert pty.startswith("/dev/") and os.path.realpath(link) == pty
        scan = subprocess.run([sys.executable, "-m", "headsync.controller.cli", "scan", "--port",
                               str(link)], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=30)
        assert scan.returncode == 0, scan.stderr
        assert "found 3 servo(s)" in scan.stdout
        info = subprocess.run([sys.executable, "-m", "headsync.controller.cli", "servo", "--port",
                               str(link), "--id", "3", "info"], cwd=REPO_ROOT,
                              capture_output=True, text=True, timeout=30)
        assert "OVERHEATING" in info.stdout
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10) == 0
        assert not link.exists() and not link.is_symlink()
        assert "instruction packets" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_fault_specs_delay_replies_schedule_and_name_bad_input(bus) -> None:
    from headsync.core.errors import InputError
    from headsync.firmware_bridge.fault_specs import apply_fault_spec

    vb, port, ph = bus
    apply_fault_spec(vb, "delay=0.004")
    t0 = time.perf_counter()
    assert ph.ping(port, 1)[1] == OK
    assert time.perf_counter() - t0 >= 0.004
    vb.clear_faults()
    apply_fault_spec(vb, "silent=0.3@0.05")            # scheduled: still answering now
    assert ph.ping(port, 1)[1] == OK
    time.sleep(0.1)
    assert ph.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT
    for spec in ("drop=2", "hwerror=9:overload", "explode=1"):
        with pytest.raises(InputError, match=re.escape(repr(spec))):
            apply_fault_spec(vb, spec)
