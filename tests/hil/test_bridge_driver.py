"""Hardware-in-the-loop: ``DynamixelHead`` on the unmodified dynamixel-sdk, over a pty, against
the emulated servos (simple physics).

Each test opens a fresh virtual bus; the SDK opens its pseudo-terminal exactly as a U2D2.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import dynamixel_sdk
import numpy as np
import pytest

from headsync.core.errors import RuntimeFailure
from headsync.core.head import JOINT_ORDER
from headsync.core.profile import load_profile
from headsync.firmware_bridge.bus import DynamixelBus, EepromLockedError
from headsync.firmware_bridge.driver import DynamixelHead, HeadFault
from headsync.firmware_bridge.protocol import ErrorCode
from headsync.firmware_bridge.tables import HardwareError, Reg, rad_to_ticks, register
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT, head_motion

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

PROFILE = load_profile(REPO_ROOT / "config/robots/xl430_head.toml")
IDS = (1, 2, 3)


def profile_with(**changes) -> object:
    """The XL430 head profile with top-level keys and ``joint__key`` entries changed."""
    joints = dict(PROFILE.joints)
    top = {}
    for key, value in changes.items():
        if "__" in key:
            name, field = key.split("__")
            joints[name] = dataclasses.replace(joints[name], **{field: value})
        else:
            top[key] = value
    return dataclasses.replace(PROFILE, joints=joints, **top)


@pytest.fixture()
def vbus():
    with VirtualBus(PROFILE) as bus:
        yield bus


def torques(vbus: VirtualBus) -> list[bool]:
    with vbus.locked():
        return [vbus.servo(i).torque for i in IDS]


def all_limp(vbus: VirtualBus, timeout: float = 0.1) -> bool:
    """Torque off on every servo, allowing for the packet still on its way."""
    return vbus.wait_for(lambda: not any(vbus.servo(i).torque for i in IDS), timeout)


def run_for(head: DynamixelHead, seconds: float, target=lambda k: np.zeros(3)) -> int:
    """Write targets at 100 Hz for ``seconds``; returns the number of ticks written."""
    n = round(seconds * 100)
    t_next = time.monotonic()
    for k in range(n):
        head.write_targets(np.asarray(target(k), dtype=float))
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))
    return n


# --- start-up ------------------------------------------------------------------------------


def test_start_configures_eeprom_ram_watchdog_then_torque(vbus) -> None:
    # A servo left in a wrong state by another program: velocity mode, slow replies, torque on.
    with vbus.locked():
        for i in IDS:
            s = vbus.servo(i)
            s.set(Reg.OPERATING_MODE, 1)
            s.set(Reg.RETURN_DELAY_TIME, 250)
            s.set(Reg.STATUS_RETURN_LEVEL, 1)
        vbus.servo(2).set(Reg.TORQUE_ENABLE, 1)
    profile = profile_with(tilt__direction=-1)
    head = DynamixelHead(profile, None, vbus.port_path)
    state = head.start()
    try:
        np.testing.assert_allclose(state.position_rad, 0.0, atol=0.002)
        for name, i in zip(JOINT_ORDER, IDS, strict=True):
            j = profile.joint(name)
            reg = lambda n, i=i: vbus.register(i, n)  # noqa: E731
            assert reg(Reg.OPERATING_MODE) == 3, name
            assert reg(Reg.RETURN_DELAY_TIME) == 0, name
            assert reg(Reg.DRIVE_MODE) == (1 if j.direction < 0 else 0), name
            assert reg(Reg.MIN_POSITION_LIMIT) == rad_to_ticks(j.min_rad), name
            assert reg(Reg.MAX_POSITION_LIMIT) == rad_to_ticks(j.max_rad), name
            assert reg(Reg.POSITION_P_GAIN) == j.p_gain, name
            assert reg(Reg.STATUS_RETURN_LEVEL) == 2, name
            assert reg(Reg.BUS_WATCHDOG) == PROFILE.watchdog_ms // 20, name
            assert reg(Reg.TORQUE_ENABLE) == 1, name
        # The EEPROM of servo 2 was written only after its torque went off: no Access Error.
        assert vbus.errors_of(ErrorCode.ACCESS) == []
    finally:
        head.stop()


def test_wrong_model_stops_before_torque_and_names_servo_and_value(vbus) -> None:
    profile = profile_with(roll__model="XL330-M288")
    head = DynamixelHead(profile, None, vbus.port_path)
    with pytest.raises(RuntimeFailure, match=r"roll \(ID 3\) is XL430-W250 \(model number 1060\)"
                                             r".*XL330-M288 \(1200\)"):
        head.start()
    assert torques(vbus) == [False, False, False]


def test_hardware_error_at_start_stops_before_torque(vbus) -> None:
    vbus.raise_hardware_error(2, HardwareError.OVERHEATING)
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    with pytest.raises(RuntimeFailure, match=r"tilt \(ID 2\).*OVERHEATING.*headsync servo"):
        head.start()
    assert torques(vbus) == [False, False, False]


def test_hardware_error_at_start_with_reboot_policy_reboots_then_starts(vbus) -> None:
    vbus.raise_hardware_error(2, HardwareError.OVERHEATING)
    head = DynamixelHead(profile_with(hardware_error_policy="reboot"), None, vbus.port_path)
    head.start()
    try:
        assert vbus.stats.instructions["REBOOT"] == 1
        with vbus.locked():
            assert vbus.servo(2).hardware_error == 0
        assert torques(vbus) == [True, True, True]
    finally:
        head.stop()


def test_missing_servo_is_named(vbus) -> None:
    head = DynamixelHead(profile_with(roll__id=9), None, vbus.port_path)
    with pytest.raises(RuntimeFailure, match=r"roll \(ID 9\) did not answer.*found IDs 1, 2"):
        head.start()
    assert torques(vbus) == [False, False, False]


def test_no_servo_answers_says_what_was_tried_and_what_next(vbus) -> None:
    # The servos listen at 1 Mbps; the profile says 57600.
    head = DynamixelHead(profile_with(baud_rate=57600), None, vbus.port_path)
    with pytest.raises(RuntimeFailure) as info:
        head.start()
    msg = str(info.value)
    for part in (vbus.port_path, "57600 baud", "IDs 1, 2, 3", "power",
                 f"headsync scan --port {vbus.port_path} --all-bauds"):
        assert part in msg


def test_latency_timer_above_1ms_warns_with_command_and_udev_rule(vbus, tmp_path,
                                                                  caplog) -> None:
    # The adapter's sysfs entry as Linux lays it out: <sysfs>/<tty name>/latency_timer.
    name = os.path.basename(os.path.realpath(vbus.port_path))
    (tmp_path / name).mkdir()
    (tmp_path / name / "latency_timer").write_text("16\n")
    bus = DynamixelBus(vbus.port_path, 1_000_000, sysfs=tmp_path)
    with caplog.at_level(logging.WARNING, logger="headsync.firmware_bridge.bus"):
        bus.open()
    bus.close()
    text = caplog.text
    assert "latency timer is 16 ms" in text
    assert f"echo 1 | sudo tee /sys/bus/usb-serial/devices/{name}/latency_timer" in text
    assert 'ATTR{latency_timer}="1"' in text and "udev" in text
    (tmp_path / name / "latency_timer").write_text("1\n")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="headsync.firmware_bridge.bus"):
        bus.open()
    bus.close()
    assert "latency" not in caplog.text


def test_eeprom_write_with_torque_on_is_refused_by_servo_and_never_sent_by_driver(vbus) -> None:
    port = dynamixel_sdk.PortHandler(vbus.port_path)
    assert port.openPort() and port.setBaudRate(1_000_000)
    ph = dynamixel_sdk.PacketHandler(2.0)
    try:
        assert ph.write1ByteTxRx(port, 1, 64, 1)[0] == dynamixel_sdk.COMM_SUCCESS
        result, error = ph.write1ByteTxRx(port, 1, 11, 1)  # Operating Mode with torque on
        assert result == dynamixel_sdk.COMM_SUCCESS and error == ErrorCode.ACCESS
        assert vbus.register(1, Reg.OPERATING_MODE) == 3
    finally:
        port.closePort()
    bus = DynamixelBus(vbus.port_path, 1_000_000)
    bus.open()
    try:
        writes = vbus.stats.instructions["WRITE"]
        with pytest.raises(EepromLockedError, match="operating_mode"):
            bus.write(1, register("XL430-W250", Reg.OPERATING_MODE), 1)
        # The bus read the torque state and sent nothing.
        assert vbus.stats.instructions["WRITE"] == writes
    finally:
        bus.close()


# --- the control tick ----------------------------------------------------------------------


def test_ten_seconds_of_motion_every_goal_arrives_in_order(vbus) -> None:
    motion = head_motion(10.0, seed=3)[:, [1, 0, 2]]  # (yaw, pitch, roll) -> pan, tilt, roll
    # A longer watchdog: on a loaded test machine a 100 ms stall of this process would trip
    # it, and the servos would refuse goals until re-armed (tested separately).
    head = DynamixelHead(profile_with(watchdog_ms=1000), None, vbus.port_path)
    head.start()
    sent = []
    try:
        def target(k: int) -> np.ndarray:
            return motion[k]

        t_next = time.monotonic()
        for k in range(len(motion)):
            sent.append(head.write_targets(target(k)))
            t_next += 0.01
            time.sleep(max(0.0, t_next - time.monotonic()))
        time.sleep(0.1)
        state = head.read_state()
        writes, bus_errors = head.stats.writes, head.stats.bus_errors
    finally:
        head.stop()
    # State is read at the lower rate (20 Hz), not every tick, and follows the motion.
    reads = vbus.stats.instructions["SYNC_READ"]
    sent = np.array(sent)
    # The motion is slow and inside the limits: the envelope passes it (up to the speed limit
    # on a tick that comes early after a late one).
    np.testing.assert_allclose(sent, motion, atol=0.01)
    for idx, i in enumerate(IDS):
        got = [ticks for _, ticks in vbus.goal_log(i)]
        want = [rad_to_ticks(q) for q in sent[:, idx]]
        # After the start-up goal (= present position), exactly the ticks sent, in order.
        assert got[1:1 + len(want)] == want
    # Status timeouts on a loaded machine are retried; the goals do not depend on them.
    assert writes == len(motion) and bus_errors <= 0.05 * 3 * reads
    assert 150 <= reads <= 0.35 * len(motion)
    np.testing.assert_allclose(state.position_rad, sent[-1], atol=0.01)


def test_five_percent_dropped_and_corrupt_status_packets_are_counted_and_survived(vbus) -> None:
    vbus.drop_status(0.05)
    vbus.corrupt_crc(0.05)
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    try:
        run_for(head, 1.5, lambda k: [0.3 * math.sin(k / 50), 0.1, 0.0])
        assert head.fault is None
        bus_stats = head.bus.stats
        assert bus_stats.timeouts > 0 and bus_stats.corrupt > 0 and bus_stats.retries > 0
        assert head.stats.bus_errors == bus_stats.missing
        assert time.monotonic() - head.read_state().t < 0.2
    finally:
        head.stop()
    assert torques(vbus) == [False, False, False]


# --- faults --------------------------------------------------------------------------------


def _write_until_fault(head: DynamixelHead, seconds: float) -> HeadFault | None:
    try:
        run_for(head, seconds, lambda k: [0.2, 0.0, 0.0])
    except HeadFault as exc:
        return exc
    return None


def test_hardware_error_is_reported_within_100ms_and_stops_the_head(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    try:
        run_for(head, 0.3)
        t_fault = time.monotonic()
        poll = head.polls  # this state read may already have passed the servo
        vbus.raise_hardware_error(2, HardwareError.OVERLOAD)
        fault = _write_until_fault(head, 1.0)
        assert fault is not None and "OVERLOAD" in str(fault) and "tilt (ID 2)" in str(fault)
        (event,) = head.hardware_events
        assert (event.dxl_id, event.joint, event.bits) == (2, "tilt", "OVERLOAD")
        # Seen by the first state read after the fault: at 20 Hz that is within 50 ms plus a
        # read, inside the 100 ms budget (the latency itself is measured by bench_bridge).
        assert event.poll <= poll + 1
        assert event.t - t_fault <= 0.2
        assert head.stats.hardware_errors == 1
        assert head.fault_event.wait(1.0)
        assert all_limp(vbus)  # policy "stop", shutdown "torque_off"
    finally:
        head.stop()


def test_hardware_error_with_reboot_policy_holds_reboots_and_resumes(vbus) -> None:
    profile = profile_with(hardware_error_policy="reboot", cooldown_s=0.3)
    head = DynamixelHead(profile, None, vbus.port_path)
    head.start()
    try:
        run_for(head, 0.3, lambda k: [0.003 * k, 0.0, 0.0])
        vbus.raise_hardware_error(1, HardwareError.OVERLOAD)
        assert vbus.servo(1).hardware_error
        run_for(head, 1.5, lambda k: [0.1, 0.0, 0.0])
        assert head.fault is None
        assert [e.dxl_id for e in head.hardware_events] == [1]
        with vbus.locked():
            assert vbus.servo(1).hardware_error == 0 and vbus.servo(1).torque
        assert vbus.stats.instructions["REBOOT"] == 1
        # Following targets again after the reboot.
        assert abs(vbus.register(1, Reg.GOAL_POSITION) - rad_to_ticks(0.1)) <= 1
    finally:
        head.stop()


def test_bus_silence_puts_the_head_in_its_safe_state(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    try:
        run_for(head, 0.3)
        t0 = time.monotonic()
        vbus.go_silent(2.0)  # servos still hear, but no status packet comes back
        fault = _write_until_fault(head, 1.5)
        elapsed = time.monotonic() - t0
        assert fault is not None and "no valid status packet" in str(fault)
        assert "300 ms" in str(fault)
        # The silence counts from the last good read, up to one read period before t0.
        assert 0.3 - 1 / PROFILE.read_rate_hz <= elapsed <= 0.7
        assert head.fault_event.wait(1.0)
        assert all_limp(vbus)  # the broadcast torque off was heard
    finally:
        head.stop()


CHILD = textwrap.dedent("""
    import math, sys, time
    import numpy as np
    from headsync.core.profile import load_profile
    from headsync.firmware_bridge.driver import DynamixelHead
    head = DynamixelHead(load_profile(sys.argv[1]), None, sys.argv[2])
    head.start()
    k = 0
    while True:
        head.write_targets(np.array([0.8 * math.sin(k / 40), 0.0, 0.0]))
        if k == 30:
            print("moving", flush=True)
        k += 1
        time.sleep(0.01)
""")


def test_killed_controller_leaves_servos_stopped_by_the_watchdog(vbus) -> None:
    child = subprocess.Popen([sys.executable, "-c", CHILD,
                              str(REPO_ROOT / "config/robots/xl430_head.toml"), vbus.port_path],
                             cwd=REPO_ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "moving"
        time.sleep(0.2)
        assert vbus.servo(1).torque and abs(vbus.register(1, Reg.PRESENT_VELOCITY)) > 0
        child.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        child.wait(5)
        period = PROFILE.watchdog_ms / 1000
        assert vbus.wait_for(lambda: all(vbus.servo(i).watchdog_tripped for i in IDS),
                             timeout=period + 0.1)
        assert time.monotonic() - t_kill <= period + 0.1
        time.sleep(0.15)  # the stop itself, then nothing moves any more
        p1 = vbus.register(1, Reg.PRESENT_POSITION)
        time.sleep(0.2)
        assert vbus.register(1, Reg.PRESENT_POSITION) == p1
        assert vbus.register(1, Reg.PRESENT_VELOCITY) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(5)


def test_a_host_stall_longer_than_the_watchdog_is_recovered(vbus) -> None:
    child = subprocess.Popen([sys.executable, "-c", CHILD,
                              str(REPO_ROOT / "config/robots/xl430_head.toml"), vbus.port_path],
                             cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout.readline().strip() == "moving"
        child.send_signal(signal.SIGSTOP)  # the whole controller stalls, reader included
        assert vbus.wait_for(lambda: all(vbus.servo(i).watchdog_tripped for i in IDS), 1.0)
        child.send_signal(signal.SIGCONT)
        # Back alive: the driver re-arms the watchdogs and the head follows goals again.
        assert vbus.wait_for(lambda: not any(vbus.servo(i).watchdog_tripped for i in IDS),
                             timeout=3.0)
        n = len(vbus.goal_log(1))
        time.sleep(0.3)
        assert len(vbus.goal_log(1)) >= n + 20
    finally:
        child.kill()
        _, err = child.communicate(timeout=5)
    assert "bus watchdog tripped" in err and "re-arming" in err


def test_next_start_clears_a_tripped_watchdog(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    # The host "dies" without stopping: its reader stops, the port closes, the watchdog trips.
    head._stop_reader.set()
    head._reader.join(2.0)
    head.bus.close()
    assert vbus.wait_for(lambda: vbus.servo(1).watchdog_tripped, timeout=1.0)
    head2 = DynamixelHead(PROFILE, None, vbus.port_path)
    head2.start()
    try:
        run_for(head2, 0.3, lambda k: [0.002 * k, 0.0, 0.0])
        assert abs(vbus.register(1, Reg.GOAL_POSITION) - rad_to_ticks(0.002 * 29)) <= 1
    finally:
        head2.stop()


# --- safety envelope on the wire -----------------------------------------------------------


def test_wild_targets_never_put_an_unsafe_goal_on_the_bus(vbus) -> None:
    rng = np.random.default_rng(7)
    wild = rng.choice([0.0, 0.3, -2.0, 5.0, 1e9, -1e9, math.nan, math.inf, -math.inf],
                      size=(200, 3))
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    try:
        run_for(head, 1.5, lambda k: wild[k])
        assert head.stats.rejected_targets > 0
    finally:
        head.stop()
    assert vbus.errors_of(ErrorCode.DATA_RANGE) == []
    for name, i in zip(JOINT_ORDER, IDS, strict=True):
        j = PROFILE.joint(name)
        ticks = np.array([t for _, t in vbus.goal_log(i)])
        assert ticks.min() >= rad_to_ticks(j.min_rad) and ticks.max() <= rad_to_ticks(j.max_rad)
        # One tick of the control loop at the velocity limit, plus rounding.
        step = j.max_velocity_rad_s * 0.01 / (2 * math.pi / 4096)
        assert np.abs(np.diff(ticks)).max() <= step + 1


# --- shutdown ------------------------------------------------------------------------------


def _assert_ramped_to_neutral(vbus: VirtualBus, dxl_id: int, start_ticks: int) -> None:
    ticks = [t for _, t in vbus.goal_log(dxl_id)]
    assert ticks[-1] == rad_to_ticks(0.0)
    tail = np.array(ticks[ticks.index(start_ticks):])
    assert len(tail) >= 10                          # a ramp of many ticks, not a jump
    assert np.all(np.diff(tail) <= 0)               # monotonic back to neutral


def test_stop_ramps_to_neutral_then_torque_off_and_clears_watchdog(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    head.ramp_to(np.array([0.5, 0.0, 0.0]), 0.3)
    head.stop()
    _assert_ramped_to_neutral(vbus, 1, rad_to_ticks(0.5))
    assert torques(vbus) == [False, False, False]
    assert [vbus.register(i, Reg.BUS_WATCHDOG) for i in IDS] == [0, 0, 0]


def test_shutdown_hold_keeps_torque_with_the_watchdog_cleared(vbus) -> None:
    head = DynamixelHead(profile_with(shutdown="hold"), None, vbus.port_path)
    head.start()
    head.ramp_to(np.array([0.4, 0.0, 0.0]), 0.2)
    head.stop()
    _assert_ramped_to_neutral(vbus, 1, rad_to_ticks(0.4))
    time.sleep(0.25)  # longer than the watchdog period: it must not trip
    assert torques(vbus) == [True, True, True]
    assert not any(vbus.servo(i).watchdog_tripped for i in IDS)


def test_an_exception_in_the_with_block_still_ramps_and_releases(vbus) -> None:
    with pytest.raises(ZeroDivisionError), DynamixelHead(PROFILE, None, vbus.port_path) as head:
        head.ramp_to(np.array([0.3, 0.0, 0.0]), 0.2)
        1 / 0  # noqa: B018
    _assert_ramped_to_neutral(vbus, 1, rad_to_ticks(0.3))
    assert torques(vbus) == [False, False, False]


# --- the MuJoCo head behind the bus ---------------------------------------------------------


def test_mujoco_head_behind_the_bus_follows_the_driver() -> None:
    pytest.importorskip("mujoco")
    from headsync.sim.servo_physics import MujocoServoPhysics

    with VirtualBus(PROFILE, physics=MujocoServoPhysics(PROFILE)) as vbus:
        head = DynamixelHead(PROFILE, None, vbus.port_path)
        head.start()
        try:
            goal = np.array([0.4, 0.2, -0.1])
            head.ramp_to(goal, 0.5)
            time.sleep(0.4)
            # A real head under gravity: it gets there, within the position loop's droop.
            np.testing.assert_allclose(head.read_state().position_rad, goal, atol=0.05)
            assert head.fault is None
        finally:
            head.stop()
        assert all_limp(vbus)


# --- more injected faults ------------------------------------------------------------------


def test_a_stalled_joint_ends_in_an_overload_report(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    try:
        vbus.stall(1)  # something blocks the pan joint; the servo keeps pushing
        fault = _write_until_fault(head, 2.0)  # overload latches after 0.5 s of pushing
        assert fault is not None and "OVERLOAD" in str(fault) and "pan (ID 1)" in str(fault)
        assert [(e.dxl_id, e.bits) for e in head.hardware_events] == [(1, "OVERLOAD")]
    finally:
        head.stop()


def test_an_unplugged_adapter_fails_the_run_without_hanging(vbus) -> None:
    head = DynamixelHead(PROFILE, None, vbus.port_path)
    head.start()
    run_for(head, 0.2)
    vbus.close_port()
    t0 = time.monotonic()
    with pytest.raises(RuntimeFailure):
        run_for(head, 2.0)
    assert time.monotonic() - t0 < 1.0
    head.stop()  # logs what it could not do, never raises
    assert not head.bus.is_open
