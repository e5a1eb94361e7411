"""Property: whatever outage hits the bus, and whenever, the head ends in its safe state, or
the shutdown report names every servo that may not be.

Each example drives a ``DynamixelHead`` in-process against a fresh ``VirtualBus`` (untimed:
the timing of replies is not the point, the order of events is) through start-up, a short
run and a ramp out, and injects one outage (the emulator's ``deaf``, ``silent``, ``close``,
``drop`` and ``corrupt`` faults, through the same spec strings as ``headsync emulate
--fault``) at a random moment of a random phase. After ``stop()`` (or a failed start) the
emulator's register file is the truth:

- a servo the report calls confirmed is in the safe state (never a false "confirmed");
- a servo not in the safe state is named by the report (never a silent failure);
- when the outage ended well before the safe-state deadline, every servo is safe.

Hypothesis runs derandomized and without an example database, so CI sees the same outages
on every run.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from headsync.core.errors import RuntimeFailure
from headsync.firmware_bridge.driver import DynamixelHead
from headsync.firmware_bridge.fault_specs import apply_fault_spec
from headsync.firmware_bridge.tables import Reg
from headsync.firmware_bridge.virtual_bus import HOST_MARGIN_MS, VirtualBus
from tests.hil.test_bridge_driver import IDS, PROFILE

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

SHUTDOWN_TIMEOUT_S = 0.8
# An outage that ends this long before the deadline leaves time for one more round (two
# broadcasts and a sync read; a missing reply costs one reply timeout, about 25 ms here).
MARGIN_S = 0.15
RUN_S = 0.25
RAMP_S = 0.2

outages = st.fixed_dictionaries({
    "kind": st.sampled_from(["deaf", "silent", "close", "drop", "corrupt"]),
    "phase": st.sampled_from(["startup", "run", "ramp_out"]),
    # Start-up on an untimed bus takes about 30 ms: offsets there land inside it.
    "offset": st.floats(0.0, 1.0),
    "duration": st.floats(0.02, 1.2),
    "share": st.floats(0.3, 1.0),
    "shutdown": st.sampled_from(["torque_off", "hold"]),
})


def _spec(o: dict, at: float) -> str:
    """The ``--fault`` spec of outage ``o`` starting ``at`` seconds from now."""
    if o["kind"] in ("deaf", "silent"):
        return f"{o['kind']}={o['duration']:.3f}@{at:.3f}"
    if o["kind"] == "close":
        return f"close@{at:.3f}"
    return f"{o['kind']}={o['share']:.2f}@{at:.3f}+{o['duration']:.3f}"


def _servo_state(vbus: VirtualBus) -> dict[str, tuple[bool, int]]:
    """Per joint: (torque on, Bus Watchdog) as the emulated servo holds them."""
    names = {j.id: name for name, j in PROFILE.joints.items()}
    return {names[i]: (vbus.servo(i).torque, vbus.register(i, Reg.BUS_WATCHDOG)) for i in IDS}


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(o=outages)
def test_every_outage_ends_safe_or_named(o: dict) -> None:
    profile = dataclasses.replace(PROFILE, shutdown=o["shutdown"],
                                  shutdown_timeout_s=SHUTDOWN_TIMEOUT_S,
                                  reply_margin_ms=HOST_MARGIN_MS)
    with VirtualBus(profile, timed=False, seed=int(o["offset"] * 1e6)) as vbus:
        head = DynamixelHead(profile, None, vbus.port_path)
        window = {"startup": 0.03, "run": RUN_S, "ramp_out": RAMP_S}[o["phase"]]
        at = o["offset"] * window
        started = True
        outage_start = None
        if o["phase"] == "startup":
            outage_start = time.monotonic() + at
            apply_fault_spec(vbus, _spec(o, at))
        try:
            head.start()
        except RuntimeFailure as exc:
            started = False
            failed_start = str(exc)
        if started:
            if o["phase"] == "run":
                outage_start = time.monotonic() + at
                apply_fault_spec(vbus, _spec(o, at))
            try:
                t_next = time.monotonic()
                for k in range(round(RUN_S / 0.01)):
                    head.write_targets(np.array([0.3 * k / 25, 0.1, 0.0]))
                    t_next += 0.01
                    time.sleep(max(0.0, t_next - time.monotonic()))
                if o["phase"] == "ramp_out":
                    outage_start = time.monotonic() + at
                    apply_fault_spec(vbus, _spec(o, at))
                head.ramp_to(head.neutral, RAMP_S)
            except RuntimeFailure:
                pass  # the outage put the head in its safe state: stop() must still get there
            if outage_start is None:  # the run was cut short before the ramp-out began
                outage_start = time.monotonic() + at
                apply_fault_spec(vbus, _spec(o, at))
            head.stop()
        t_done = time.monotonic()
        report = head.shutdown_report
        time.sleep(0.05)  # a broadcast still on its way lands
        state = _servo_state(vbus)

    assert outage_start is not None
    if report is None:
        # The port or every servo failed before any was armed (connect): torque never went on.
        assert not started, o
        assert not any(torque for torque, _ in state.values()), state
        event(f"{o['kind']} in {o['phase']}, connect failed")
        return
    policy = o["shutdown"] if started else "torque_off"  # a failed start never holds
    outcomes = {s.joint: s for s in report.servos}
    named = {s.joint for s in report.unsafe}
    event(f"{o['kind']} in {o['phase']}, {'started' if started else 'start failed'}, "
          f"{'safe' if report.safe else 'named ' + str(len(named))}")

    def in_safe_state(name: str) -> bool:
        torque, watchdog = state[name]
        if policy == "torque_off":
            return not torque
        return torque and watchdog == 0

    for name, s in outcomes.items():
        if s.confirmed:  # what the report confirms is what the servo holds
            assert in_safe_state(name), (name, s.describe(), state[name], o)
            assert state[name][1] == 0
        if not in_safe_state(name):  # never a servo left driving and not named
            assert name in named, (name, s.describe(), state[name], o)
    if not started and not report.safe:
        assert report.message() in failed_start  # the start-up error says so too

    deadline = t_done - report.elapsed_s + SHUTDOWN_TIMEOUT_S
    ends = None if o["kind"] == "close" else outage_start + o["duration"]
    if ends is not None and ends + MARGIN_S < deadline:
        assert report.safe and not named, (report.as_dict(), o)
        assert all(in_safe_state(n) for n in state), (state, o)
