"""Latency on the simulated head: speech onset after silence -> measurable head motion.

The real control loop (controller.runtime.Runtime, real-time WAV source) drives the
in-process MuJoCo head in paper and low-latency mode. From its telemetry:

- speech onset T0: capture time of the audio frame where the speech starts after silence;
- commanded motion: the first frame whose joint target leaves its rest pose by THRESHOLD;
  the controller's own accounting says it is written ``latency_ms`` after its audio was
  captured (capture + look-ahead + one block + margin);
- measurable head motion: the first tick where the simulated joint angle leaves its rest pose
  by THRESHOLD.

The head's motion must start when the controller's accounting says, plus the servo's own
tracking lag (measured on recorded motion, as in the tracking test), within 20 ms.
"""

from __future__ import annotations

import numpy as np
import pytest

from controller.audio import open_input
from controller.driver import JOINT_ORDER
from controller.pipeline import build_pipeline
from controller.runtime import Runtime
from controller.status import StatusLine
from controller.telemetry import read_telemetry
from sim.backend import MujocoHead
from sim.playback import playback
from tests.sim_helpers import (
    RECORDED_MOTION,
    shipped_models_config,
    speech_clip,
    speech_onsets,
    tuned_xl430,
)

LEAD_SILENCE_S = 2.0
THRESHOLD_RAD = np.radians(0.2)
TOLERANCE_MS = 20.0
# low-latency budget of DESIGN.md: MFCC 15 + regressor <= 50 + filter <= 60 + a few ms
LOW_LATENCY_BUDGET_MS = 140.0


def _servo_lag_s(profile, joint: str) -> float:
    """The head's own tracking lag on this joint, measured on recorded motion (the tracking
    test's): the delay between a target and the joint following it, bus tick included."""
    import tempfile

    from controller.config import load_config

    with tempfile.TemporaryDirectory() as out:
        result = playback(RECORDED_MOTION, load_config(), profile, filters=[None],
                          video=False, out_dir=out, progress=False)
    return result.metrics["heads"][0]["joints"][joint]["lag_ms"] / 1e3


def _run(tmp_path, mode: str) -> dict:
    wav, audio = speech_clip(tmp_path / "onset.wav", start_s=5.75, seconds=1.5,
                             lead_silence_s=LEAD_SILENCE_S)
    onset_s = speech_onsets(audio)[0]
    assert abs(onset_s - LEAD_SILENCE_S) < 0.1
    config = shipped_models_config({"mapping": {"idle": {"enabled": False}},
                                    "runtime": {"ramp_s": 0.2}})
    profile = tuned_xl430()
    telemetry = tmp_path / f"{mode}.csv"
    runtime = Runtime(config, profile, MujocoHead(profile, config),
                      build_pipeline(config, mode, profile=profile),
                      open_input(str(wav), config.audio, realtime=True),
                      telemetry_path=telemetry, status=StatusLine(enabled=False))
    summary = runtime.run()
    tel = read_telemetry(telemetry)
    run = tel["phase"] == "run"
    t, frame, t_cap = tel["t"][run], tel["frame"][run], tel["t_capture"][run]
    sent, read, latency = tel.triple("sent")[run], tel.triple("read")[run], tel["latency_ms"][run]
    dt = 1.0 / config.runtime.control_rate_hz
    # The lockstep head runs a tick's physics when it is written: the state read back at
    # write time t is the head at t + dt.
    t_read = t + dt
    t0 = float(np.interp(round(onset_s * 100), frame, t_cap))
    # rest pose: the head settled in the silence, before any anticipation of the speech
    rest = (t_cap > t0 - 1.5) & (t_cap < t0 - 0.8)
    assert rest.sum() > 50
    moved_cmd = np.abs(sent - sent[rest].mean(axis=0)).max(axis=1) > THRESHOLD_RAD
    moved_head = np.abs(read - read[rest].mean(axis=0)).max(axis=1) > THRESHOLD_RAD
    after = t_cap > t0 - 0.8
    i_c = int(np.argmax(moved_cmd & after))
    i_m = int(np.argmax(moved_head & after))
    assert moved_cmd[i_c] and moved_head[i_m], "the head never moved after the onset"
    j = int(np.argmax(np.abs(sent[i_c] - sent[rest].mean(axis=0))))
    servo_lag_s = _servo_lag_s(profile, JOINT_ORDER[j])
    predicted = t_cap[i_c] + latency[i_c] / 1e3 + servo_lag_s
    return {"summary": summary, "runtime": runtime, "t0": t0, "measured": t_read[i_m],
            "predicted": predicted, "latency_ms": latency, "servo_lag_ms": servo_lag_s * 1e3,
            "onset_to_motion_ms": (t_read[i_m] - t0) * 1e3}


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_head_moves_when_the_latency_accounting_says(tmp_path, mode) -> None:
    r = _run(tmp_path, mode)
    runtime = r["runtime"]
    # the accounting itself: every frame written one presentation delay after its capture
    assert np.median(r["latency_ms"]) == pytest.approx(runtime.delay_s * 1e3, abs=TOLERANCE_MS)
    assert 0.0 < r["servo_lag_ms"] < 60.0
    error_ms = (r["measured"] - r["predicted"]) * 1e3
    assert abs(error_ms) <= TOLERANCE_MS, (
        f"{mode}: head moved {r['onset_to_motion_ms']:.0f} ms after the speech onset, "
        f"{error_ms:+.0f} ms off the accounting (latency {np.median(r['latency_ms']):.0f} ms "
        f"+ servo lag {r['servo_lag_ms']:.0f} ms)")
    if mode == "low-latency":
        assert runtime.lookahead_ms <= LOW_LATENCY_BUDGET_MS
        assert r["onset_to_motion_ms"] <= 400.0
