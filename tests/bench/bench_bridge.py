"""The Dynamixel bridge on the virtual bus at 1 Mbps (medians of repeats).

- controller CPU: ``DynamixelHead`` at 100 Hz GroupSyncWrite + 20 Hz state Sync Read, as % of
  one core. The emulator runs in its own process (``headsync emulate``), so the CPU time
  measured (``time.process_time`` of this process) is the driver's only. For comparison, the
  same loop with the SDK's own ``GroupSyncRead.txRxPacket`` (which busy-waits for replies).
- sync-write rate: back-to-back GroupSyncWrite packets of three goal positions, as the
  emulated bus accepts them, against the physical limit ``baud / (bytes * 10)``.
- sync-read round trip: one state Sync Read of three servos against its wire time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from headsync.core.profile import load_profile
from headsync.firmware_bridge.driver import DynamixelHead
from headsync.firmware_bridge.protocol import sync_read, sync_write, wire_time_s
from headsync.firmware_bridge.virtual_bus import VirtualBus
from tests.helpers import REPO_ROOT

PROFILE_PATH = REPO_ROOT / "config/robots/xl430_head.toml"
BAUD = 1_000_000
RUN_S = 5.0
REPEATS = 3
CPU_TARGET_PERCENT = 5.0


@contextlib.contextmanager
def emulator_process(link: Path):
    """``headsync emulate --link`` in its own process; yields once the link exists."""
    proc = subprocess.Popen([sys.executable, "-m", "headsync.controller.cli", "emulate",
                             "--profile", str(PROFILE_PATH), "--link", str(link)], cwd=REPO_ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        proc.stdout.readline()
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)


def _loop(head: DynamixelHead, seconds: float, sdk_reads: bool = False) -> tuple[float, float]:
    """100 Hz writes for ``seconds``; returns (cpu seconds, wall seconds) of the loop."""
    group = None
    if sdk_reads:
        import dynamixel_sdk

        group = dynamixel_sdk.GroupSyncRead(head.bus.port, head.bus._ph, head._state_start,
                                            head._state_len)
        for i in head.ids:
            group.addParam(i)
    n = round(seconds * 100)
    c0, w0 = time.process_time(), time.monotonic()
    t_next = w0
    for k in range(n):
        head.write_targets(np.array([0.3 * np.sin(k / 50), 0.1 * np.sin(k / 30), 0.0]))
        if group is not None and k % 5 == 0:   # 20 Hz, in the control thread like most code
            with head.bus.lock:
                group.txRxPacket()
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))
    return time.process_time() - c0, time.monotonic() - w0


def controller_cpu(sdk_reads: bool) -> tuple[float, list[float], list[int]]:
    # A loaded 2-core machine can delay the emulator process past a status timeout now and
    # then; a long silence limit keeps that from ending the run (timeouts are reported).
    profile = dataclasses.replace(load_profile(PROFILE_PATH), silence_timeout_ms=3000)
    if sdk_reads:  # the SDK's reads replace the driver's reader thread
        profile = dataclasses.replace(profile, read_rate_hz=0.0)
    percents: list[float] = []
    timeouts: list[int] = []
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "bus"
        with emulator_process(link):
            for _ in range(REPEATS):
                head = DynamixelHead(profile, None, str(link))
                head.start()
                try:
                    cpu, wall = _loop(head, RUN_S, sdk_reads)
                finally:
                    head.fault = "bench done"  # skip the ramp: not part of the measurement
                    head.stop()
                percents.append(100.0 * cpu / wall)
                timeouts.append(head.bus.stats.timeouts)
    return statistics.median(percents), percents, timeouts


def wire_rates() -> tuple[float, float, float, float]:
    """(sync writes/s, limit/s, sync-read round trip s, its wire time s) on an in-process bus."""
    profile = load_profile(PROFILE_PATH)
    with VirtualBus(profile) as vb:
        head = DynamixelHead(profile, None, vb.port_path)
        head.start()
        try:
            head._stop_reader.set()
            head._reader.join(2.0)
            n = 1000
            base = vb.goal_writes
            t0 = time.monotonic()
            ticks = [2048, 2048, 2048]
            for k in range(n):
                ticks[0] = 2000 + k % 100
                head._writer.send(ticks)
            vb.wait_for_writes(base + n, timeout=30.0)
            rate = n / (time.monotonic() - t0)
            rtts = []
            for _ in range(200):
                t = time.perf_counter()
                data, _ = head.bus.sync_read(head._state_start, head._state_len, head.ids)
                rtts.append(time.perf_counter() - t)
                assert len(data) == 3
            rtt = statistics.median(rtts)
        finally:
            head.fault = "bench done"
            head.stop()
    packet = len(sync_write(116, 4, {i: b"\0\0\0\0" for i in (1, 2, 3)}))
    limit = 1.0 / wire_time_s(packet, BAUD)
    request = len(sync_read(head._state_start, head._state_len, [1, 2, 3]))
    status = 11 + head._state_len
    rtt_wire = wire_time_s(request + 3 * status, BAUD)
    return rate, limit, rtt, rtt_wire


def hardware_error_latency(repeats: int = 10) -> list[float]:
    """Seconds from a hardware error latched on a servo to the driver's HardwareEvent, at a
    random phase of the 20 Hz read cycle each time (in-process bus)."""
    import random

    from headsync.firmware_bridge.tables import HardwareError

    profile = load_profile(PROFILE_PATH)
    rng = random.Random(1)
    out = []
    for _ in range(repeats):
        with VirtualBus(profile) as vb:
            head = DynamixelHead(profile, None, vb.port_path)
            head.start()
            try:
                deadline = time.monotonic() + 0.2 + rng.uniform(0.0, 0.05)
                while time.monotonic() < deadline:
                    head.write_targets(np.zeros(3))
                    time.sleep(0.01)
                t0 = time.monotonic()
                vb.raise_hardware_error(2, HardwareError.OVERLOAD)
                while not head.hardware_events and time.monotonic() - t0 < 1.0:
                    time.sleep(0.001)
                if head.hardware_events:
                    out.append(head.hardware_events[0].t - t0)
            finally:
                head.fault = "bench done"
                head.stop()
    return out


def run() -> list[dict]:
    cpu, runs, timeouts = controller_cpu(sdk_reads=False)
    cpu_sdk, runs_sdk, _ = controller_cpu(sdk_reads=True)
    rate, limit, rtt, rtt_wire = wire_rates()
    hw = hardware_error_latency()
    detail = (f"median of {REPEATS} runs of {RUN_S:.0f} s; runs "
              f"{', '.join(f'{x:.2f}' for x in runs)}; status timeouts {timeouts}")
    return [
        {"group": "bridge", "name": "controller CPU, 100 Hz writes + 20 Hz reads (DynamixelHead)",
         "value": cpu, "unit": "% of one core", "target": f"<= {CPU_TARGET_PERCENT:g}",
         "ok": cpu <= CPU_TARGET_PERCENT, "detail": detail + "; emulator in its own process"},
        {"group": "bridge", "name": "same loop, reads by SDK GroupSyncRead.txRxPacket",
         "value": cpu_sdk, "unit": "% of one core",
         "detail": f"median of {REPEATS}; runs {', '.join(f'{x:.2f}' for x in runs_sdk)}"},
        {"group": "bridge", "name": "sync write (3 goals) rate on the virtual bus",
         "value": rate, "unit": "packets/s",
         "detail": f"physical limit at 1 Mbps {limit:.0f}/s ({100 * rate / limit:.0f} %)"},
        {"group": "bridge", "name": "state sync read round trip (3 servos)",
         "value": 1e3 * rtt, "unit": "ms",
         "detail": f"median of 200; wire time at 1 Mbps {1e3 * rtt_wire:.2f} ms"},
        {"group": "bridge", "name": "hardware error -> driver event (20 Hz reads)",
         "value": 1e3 * statistics.median(hw), "unit": "ms", "target": "<= 100",
         "ok": len(hw) == 10 and max(hw) <= 0.1,
         "detail": f"median of {len(hw)} at random phases; max {1e3 * max(hw):.0f} ms"},
    ]


if __name__ == "__main__":
    for row in run():
        print(row)
