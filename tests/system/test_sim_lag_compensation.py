"""Lag compensation on the simulated head: the head, not the command, arrives with the sound.

The real control loop (controller.runtime.Runtime, a real-time WAV source) drives the
in-process MuJoCo head of the default profile (xl430_head, P 900 D 600: about 50 ms of servo lag)
with a scripted pipeline whose joint targets are a chirp. Frame i's sound is played (with
--play-audio) at its capture time + the runtime's ``audio_delay_ms``; the head is measured
from the telemetry's read-back and compared with the chirp on that timeline: by
cross-correlation of the velocities and by the chirp's zero crossings. With the profile's
``lag_ms`` the head is there within 10 ms of the sound; with the lag unknown (0) it is
a whole servo lag late.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.controller.audio import open_input
from headsync.controller.config import load_config
from headsync.controller.runtime import Runtime
from headsync.controller.status import StatusLine
from headsync.controller.telemetry import read_telemetry
from headsync.core.head import JOINT_ORDER
from headsync.core.profile import load_profile
from headsync.core.servo_lag import chirp, fit_lag_s
from headsync.sim.backend import MujocoHead
from tests.scripted_pipeline import ScriptedPipeline
from tests.sim_helpers import XL430_PROFILE

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

TOLERANCE_MS = 10.0
LEAD_S = 0.5


def _script() -> np.ndarray:
    lead = np.zeros(round(LEAD_S * 100))
    cols = [np.concatenate([lead, chirp(100.0, seconds=5.0, f0_hz=0.3, f1_hz=2.5,
                                        phase=j * 2.1), lead]) for j in range(3)]
    return np.stack(cols, axis=1)


def _crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times where ``x`` crosses 0 (linear interpolation), ignoring the faded ends."""
    big = np.abs(x) > 0.0
    i = np.flatnonzero((np.sign(x[:-1]) != np.sign(x[1:])) & big[:-1] & big[1:])
    return t[i] - x[i] * (t[i + 1] - t[i]) / (x[i + 1] - x[i])


def _run(tmp_path, lags_ms: tuple[float, float, float] | None) -> dict:
    # A 20 ms margin (frames ready 20 ms before their first write, not 5) so that a loaded
    # machine does not make frames late; the sound is delayed by the same margin, so what is
    # measured, head against sound, is unchanged.
    config = load_config(overrides={"runtime": {"ramp_s": 0.2, "latency_margin_ms": 20.0}})
    profile = load_profile(XL430_PROFILE)
    if lags_ms is not None:
        profile = dataclasses.replace(profile, joints={
            n: dataclasses.replace(profile.joint(n), lag_ms=lag)
            for n, lag in zip(JOINT_ORDER, lags_ms, strict=True)})
    script = _script()
    wav = tmp_path / "silence.wav"
    wavfile.write(wav, 16000, np.zeros(int((len(script) / 100 + 1.0) * 16000), np.float32))
    telemetry = tmp_path / "telemetry.csv"
    runtime = Runtime(config, profile, MujocoHead(profile, config),
                      ScriptedPipeline(script, lookahead_frames=25),
                      open_input(str(wav), config.audio, realtime=True),
                      telemetry_path=telemetry, status=StatusLine(enabled=False))
    summary = runtime.run()
    tel = read_telemetry(telemetry)
    run = tel["phase"] == "run"
    frame, t_cap = tel["frame"][run], tel["t_capture"][run]
    t_cap0 = float(np.median(t_cap - frame * 0.01))
    # the lockstep head runs a tick's physics when it is written: the state read back at
    # write time t is the head at t + dt
    t_head = tel["t"][run] + 0.01
    head = tel.triple("read")[run]
    n = len(script)
    t_sound = t_cap0 + np.arange(n) * 0.01 + summary["audio_delay_ms"] / 1e3
    inside = (t_head > t_sound[0]) & (t_head < t_sound[-1])
    out = {"summary": summary, "lag_ms": [], "crossing_ms": []}
    for j in range(3):
        out["lag_ms"].append(1e3 * fit_lag_s(t_sound, script[:, j], t_head[inside],
                                             head[inside, j]))
        c_sound = _crossings(t_sound, script[:, j])
        c_head = _crossings(t_head[inside], head[inside, j])
        pairs = [c_head[np.argmin(np.abs(c_head - c))] - c for c in c_sound]
        out["crossing_ms"].append(1e3 * float(np.median(pairs)))
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    return {"compensated": _run(tmp_path_factory.mktemp("comp"), None),
            "unknown": _run(tmp_path_factory.mktemp("unknown"), (0.0, 0.0, 0.0))}


def test_compensated_head_crosses_the_chirp_within_10_ms_of_the_sound(runs) -> None:
    r = runs["compensated"]
    assert r["summary"]["late_frames"] == 0
    for j, name in enumerate(JOINT_ORDER):
        assert abs(r["lag_ms"][j]) <= TOLERANCE_MS, (name, r["lag_ms"], r["crossing_ms"])
        assert abs(r["crossing_ms"][j]) <= TOLERANCE_MS, (name, r["lag_ms"], r["crossing_ms"])
    # what the summary promises is what the head did
    s = r["summary"]
    assert abs(s["speech_to_motion_ms"] - s["audio_delay_ms"]) <= TOLERANCE_MS
    measured = s["audio_delay_ms"] + float(np.mean(r["lag_ms"]))
    assert s["speech_to_motion_ms"] == pytest.approx(measured, abs=TOLERANCE_MS)


def test_without_the_lag_the_head_is_a_servo_lag_behind_the_sound(runs) -> None:
    r = runs["unknown"]
    for j, name in enumerate(JOINT_ORDER):
        assert 40.0 <= r["lag_ms"][j] <= 80.0, (name, r["lag_ms"])
        assert r["crossing_ms"][j] >= 30.0, (name, r["crossing_ms"])


@pytest.mark.parametrize("name", ["xl430_head", "xl430_head_stiff", "xl330_head", "xm430_head"])
def test_shipped_profiles_carry_the_lag_the_simulation_measures(name) -> None:
    from headsync.sim.lag import measure_lag_ms
    from tests.helpers import CONFIG_DIR

    profile = load_profile(CONFIG_DIR / "robots" / f"{name}.toml")
    measured = measure_lag_ms(profile, load_config())
    for joint in JOINT_ORDER:
        assert profile.joint(joint).lag_ms == pytest.approx(measured[joint], abs=1.0), (
            name, joint, measured)
