"""Hardware in the loop: the whole pipeline -> dynamixel-sdk -> pseudo-terminal -> emulator ->
MuJoCo head, against the same pipeline into the in-process MuJoCo head.

10 s of the shipped speech, in real time (the runtime's own clock, the WAV paced like a
microphone), with the XL430-W250 head tuned for tracking (tests/sim_helpers.py). The MuJoCo
physics behind the virtual bus records the head's joint angles at every 2 ms step.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from headsync.controller.audio import open_input
from headsync.controller.mapping import joints_to_rotvec
from headsync.controller.metrics import angular_speed
from headsync.controller.pipeline import build_pipeline
from headsync.controller.runtime import Runtime
from headsync.controller.status import StatusLine
from headsync.controller.telemetry import read_telemetry
from headsync.core.head import JOINT_ORDER
from headsync.sim.analysis import tracking_report
from headsync.sim.playback import simulate, windowed_sparc
from headsync.sim.servo_physics import MujocoServoPhysics
from tests.sim_helpers import shipped_models_config, speech_clip, tuned_xl430

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

SECONDS = 10.0
# The replay below takes the same targets on the exact tick grid; the physics behind the bus
# takes each when it was written, up to the loop's wake-up jitter late, which roughens that
# head on a loaded machine: SPARC 5.1 % apart in a CI run, 6.5 % in the worst runs seen.
SPARC_REL_TOL = 0.08
RMS_MAX_DEG = 1.5
LAG_MAX_MS = 30.0
LIMIT_TOL_RAD = 2 * 2 * np.pi / 4096
MAX_DROPPED = 0.12  # frames (or ticks) the shared machine may cost: see the first test


@pytest.fixture(scope="module")
def hil(tmp_path_factory):
    pytest.importorskip("dynamixel_sdk")
    from headsync.firmware_bridge.driver import DynamixelHead
    from headsync.firmware_bridge.virtual_bus import VirtualBus

    d = tmp_path_factory.mktemp("hil")
    wav, _ = speech_clip(d / "speech.wav", start_s=0.3, seconds=SECONDS)
    # The emulated servos and their physics share this process and its two cores with the
    # pipeline: a wider scheduling margin keeps frames from coming late (a late or superseded
    # frame is a one-tick hold in the command, which the SPARC comparison below is sensitive
    # to; a CI run with the default 5 ms had 2 late frames and SPARC 5.1 % apart).
    config = shipped_models_config({"runtime": {"ramp_s": 0.3, "latency_margin_ms": 20.0}})
    profile = tuned_xl430()
    physics = MujocoServoPhysics(profile, record=True)
    telemetry = d / "hil.csv"
    with VirtualBus(profile, physics=physics) as bus:
        # The emulated servos run in this process: the bus says how long a host must wait
        # for their replies here.
        profile = dataclasses.replace(profile, reply_margin_ms=bus.reply_margin_ms)
        driver = DynamixelHead(profile, config, bus.port_path)
        runtime = Runtime(config, profile, driver, build_pipeline(config, profile=profile),
                          open_input(str(wav), config.audio, realtime=True),
                          telemetry_path=telemetry, status=StatusLine(enabled=False))
        summary = runtime.run()
        bus_errors = list(bus.errors)
    tel = read_telemetry(telemetry)
    # The streaming ticks: a frame written ("run") or, when its frame came late and was
    # skipped, the last target held ("hold"); from the first frame to the last.
    tick_rows = np.flatnonzero(np.isin(tel["phase"], ("run", "hold")))
    runs = np.flatnonzero(tel["phase"] == "run")
    tick_rows = tick_rows[(tick_rows >= runs[0]) & (tick_rows <= runs[-1])]
    ticks, t_write = tel["tick"][tick_rows], tel["t"][tick_rows]
    # The runtime's ticks are on absolute 10 ms deadlines; the write times scatter around
    # them by the scheduling jitter. Sample the head on the deadlines (a line fitted to the
    # write times), not on the jittered times, or the jitter shows up as speed noise.
    slope, intercept = np.polyfit(ticks, t_write, 1)
    # A tick the runtime missed altogether (an overrun) wrote nothing: the servos kept the
    # previous goal, so the command stream holds it there.
    all_ticks = np.arange(ticks[0], ticks[-1] + 1)
    sent = tel.triple("sent")[tick_rows][np.searchsorted(ticks, all_ticks, side="right") - 1]
    t_tick = intercept + slope * all_ticks
    t_rec, q_rec = physics.recording()
    head = np.column_stack([np.interp(t_tick, t_rec, q_rec[:, j]) for j in range(3)])
    return {"summary": summary, "bus_errors": bus_errors, "frames": tel["frame"][runs],
            "missed_ticks": len(all_ticks) - len(ticks), "tick_s": slope, "sent": sent,
            "head": head, "q_all": q_rec, "config": config, "profile": profile}


def test_no_bus_errors_and_every_frame_written(hil) -> None:
    s = hil["summary"]
    assert hil["bus_errors"] == []
    assert s["bus_errors"] == 0, s["driver"]
    assert s["driver"]["hardware_errors"] == 0
    frames = hil["frames"]
    assert np.all(np.diff(frames) >= 1), "frames repeated or out of order"
    assert frames[-1] >= SECONDS * 100 - 2
    # The runtime skips a frame that misses its tick. Here the emulated servos, their 500 Hz
    # physics and the controller share one interpreter on 2 cores, and a late tick passes a
    # frame over: 1.8-3.3 % of them in 6 local runs while the VM lost CPU to its host, 3-10 %
    # in the 4 attempts of 2 CI runs. The count is timing; this checks the loop kept up.
    assert len(frames) >= (1 - MAX_DROPPED) * SECONDS * 100, \
        f"{SECONDS * 100 - len(frames):.0f} dropped"


def test_tracking_over_the_bus_within_the_same_bounds(hil) -> None:
    profile = hil["profile"]
    lower = np.array([profile.joint(n).min_rad for n in JOINT_ORDER])
    upper = np.array([profile.joint(n).max_rad for n in JOINT_ORDER])
    report = tracking_report(hil["sent"], hil["head"], 100.0, lower, upper)
    for name in JOINT_ORDER:
        assert report[name]["rms_error_deg"] <= RMS_MAX_DEG, (name, report[name])
        assert 0.0 < report[name]["lag_ms"] <= LAG_MAX_MS, (name, report[name])
    q = hil["q_all"]
    assert np.all(q >= lower - LIMIT_TOL_RAD) and np.all(q <= upper + LIMIT_TOL_RAD)


def test_sparc_over_the_bus_matches_the_in_process_head(hil) -> None:
    # The targets the runtime wrote over the bus, tick by tick, into the in-process head:
    # the same command stream, so the difference is the bus path's (pty, emulator, physics
    # stepped at packet times, the writes' jitter: see SPARC_REL_TOL), not the frames'.
    config, profile = hil["config"], hil["profile"]
    assert hil["tick_s"] == pytest.approx(0.01, rel=0.01)
    # (a tick the loop missed holds the last target in both: the stream replayed is the one
    # the servos got)
    assert hil["missed_ticks"] <= MAX_DROPPED * len(hil["sent"])
    positions, _, _ = simulate(hil["sent"], profile, config)
    local = windowed_sparc(angular_speed(joints_to_rotvec(positions), 100.0), 100.0)
    over_bus = windowed_sparc(angular_speed(joints_to_rotvec(hil["head"]), 100.0), 100.0)
    assert over_bus < 0 and local < 0
    assert abs(over_bus - local) <= SPARC_REL_TOL * abs(local), (over_bus, local)
