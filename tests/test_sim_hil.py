"""Hardware in the loop: the whole pipeline -> dynamixel-sdk -> pseudo-terminal -> emulator ->
MuJoCo head, against the same pipeline into the in-process MuJoCo head.

10 s of the shipped speech, in real time (the runtime's own clock, the WAV paced like a
microphone), with the XL430-W250 head tuned for tracking (tests/sim_helpers.py). The MuJoCo
physics behind the virtual bus records the head's joint angles at every 2 ms step.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.audio import open_input
from controller.config import JOINTS
from controller.driver import JOINT_ORDER
from controller.mapping import joints_to_rotvec
from controller.metrics import angular_speed
from controller.pipeline import build_pipeline, read_wav
from controller.runtime import Runtime
from controller.status import StatusLine
from controller.telemetry import read_telemetry
from sim.analysis import tracking_report
from sim.playback import HeadRun, head_metrics, run_head, targets_from_audio, windowed_sparc
from sim.servo_physics import MujocoServoPhysics
from tests.sim_helpers import shipped_models_config, speech_clip, tuned_xl430

SECONDS = 10.0
SPARC_REL_TOL = 0.05
RMS_MAX_DEG = 1.5
LAG_MAX_MS = 30.0
LIMIT_TOL_RAD = 2 * 2 * np.pi / 4096


@pytest.fixture(scope="module")
def hil(tmp_path_factory):
    pytest.importorskip("dynamixel_sdk")
    from firmware_bridge.driver import DynamixelHead
    from firmware_bridge.virtual_bus import VirtualBus

    d = tmp_path_factory.mktemp("hil")
    wav, _ = speech_clip(d / "speech.wav", start_s=0.3, seconds=SECONDS)
    config = shipped_models_config({"runtime": {"ramp_s": 0.3}})
    profile = tuned_xl430()
    physics = MujocoServoPhysics(profile, record=True)
    telemetry = d / "hil.csv"
    with VirtualBus(profile, physics=physics) as bus:
        driver = DynamixelHead(profile, config, bus.port_path)
        runtime = Runtime(config, profile, driver, build_pipeline(config, profile=profile),
                          open_input(str(wav), config.audio, realtime=True),
                          telemetry_path=telemetry, status=StatusLine(enabled=False))
        summary = runtime.run()
        bus_errors = list(bus.errors)
    tel = read_telemetry(telemetry)
    run = tel["phase"] == "run"
    t_rec, q_rec = physics.recording()
    t_write, frames = tel["t"][run], tel["frame"][run]
    head = np.column_stack([np.interp(t_write, t_rec, q_rec[:, j]) for j in range(3)])
    # The head at every frame's tick, also for a frame the runtime dropped as late (a loaded
    # machine): ticks are 10 ms apart, so a missing frame's tick time is interpolated.
    all_frames = np.arange(frames[-1] + 1)
    t_tick = np.interp(all_frames, frames, t_write)
    head_all = np.column_stack([np.interp(t_tick, t_rec, q_rec[:, j]) for j in range(3)])
    return {"summary": summary, "bus_errors": bus_errors, "frames": frames,
            "sent": tel.triple("sent")[run], "head": head, "head_all": head_all,
            "q_all": q_rec, "wav": wav, "config": config, "profile": profile}


def test_no_bus_errors_and_every_frame_written(hil) -> None:
    s = hil["summary"]
    assert hil["bus_errors"] == []
    assert s["bus_errors"] == 0
    assert s["driver"]["hardware_errors"] == 0
    frames = hil["frames"]
    assert np.all(np.diff(frames) >= 1), "frames repeated or out of order"
    # the runtime skips a frame that misses its tick; on a busy 2-core machine a few may
    assert len(frames) >= 0.99 * SECONDS * 100, f"{SECONDS * 100 - len(frames):.0f} dropped"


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
    assert len(JOINTS) == 3


def test_sparc_over_the_bus_matches_the_in_process_head(hil) -> None:
    config, profile = hil["config"], hil["profile"]
    source = targets_from_audio(read_wav(hil["wav"]), config, profile, None, None)
    # the same frames, the same 5 s windows: frame f of the bus run is row f in-process
    n = min(len(source["targets"]), len(hil["head_all"]))
    assert n >= SECONDS * 100 - 2
    sim_positions = hil["head_all"][:n]
    inproc = head_metrics(run_head("in-process", {**source, "targets": source["targets"][:n],
                                                  "filtered": source["filtered"][:n]},
                                   profile, config), profile)
    bus_run = HeadRun("bus", np.asarray(source["targets"][:n]), sim_positions,
                      source["filtered"][:n])
    over_bus = windowed_sparc(angular_speed(joints_to_rotvec(bus_run.positions), 100.0), 100.0)
    local = inproc["sparc_angular_speed"]
    assert over_bus < 0 and local < 0
    assert abs(over_bus - local) <= SPARC_REL_TOL * abs(local), (over_bus, local)
