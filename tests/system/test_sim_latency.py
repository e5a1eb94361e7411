"""Latency on the simulated head: speech onset after silence -> measurable head motion.

The real control loop (controller.runtime.Runtime, real-time WAV source) drives the
in-process MuJoCo head in paper and low-latency mode, with 2 s of silence before the speech.
Measured, from its telemetry: the time from the speech onset (capture time of the onset's
audio frame) to the first tick where the simulated head has left its rest pose by
THRESHOLD.

Predicted, without real time: the same pipeline offline says at which frame the targets
leave rest and the deterministic in-process head says at which frame it follows; the
controller's own latency accounting says when that frame is written: each frame's first
write ``Runtime.command_delay_s`` (look-ahead + one audio block + margin) after capture, its
presentation (``Runtime.delay_s``, the sound with --play-audio) the longest servo lead later,
each joint written its own lead (the profile's ``lag_ms``) before that; the offline head is
driven the same way (``shift_early``). Measured and predicted must agree within 20 ms.
"""

from __future__ import annotations

import numpy as np
import pytest

from headsync.controller.audio import open_input
from headsync.controller.pipeline import build_pipeline
from headsync.controller.runtime import Runtime
from headsync.controller.status import StatusLine
from headsync.controller.telemetry import read_telemetry
from headsync.core.servo_lag import lead_ticks, shift_early
from headsync.sim.backend import MujocoHead
from headsync.sim.playback import simulate, targets_from_audio
from tests.sim_helpers import (
    shipped_models_config,
    speech_clip,
    speech_onsets,
    tuned_xl430,
)

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

LEAD_SILENCE_S = 2.0
THRESHOLD_RAD = np.radians(0.2)
TOLERANCE_MS = 20.0
# low-latency budget (docs/design.md): MFCC 15 + regressor <= 50 + filter <= 60 + a few ms
LOW_LATENCY_BUDGET_MS = 140.0


def _first_departure(x: np.ndarray, rest: slice, after: int) -> int:
    """First row from ``after`` on where ``x`` (n, 3) leaves its mean over ``rest``."""
    moved = np.abs(x - x[rest].mean(axis=0)).max(axis=1) > THRESHOLD_RAD
    moved[:after] = False
    assert moved.any(), "no motion after the speech onset"
    return int(np.argmax(moved))


def _run(tmp_path, mode: str) -> dict:
    wav, audio = speech_clip(tmp_path / "onset.wav", start_s=5.75, seconds=1.5,
                             lead_silence_s=LEAD_SILENCE_S)
    onset_s = speech_onsets(audio)[0]
    assert abs(onset_s - LEAD_SILENCE_S) < 0.1
    k_on = round(onset_s * 100)               # frame of the speech onset
    rest, after = slice(k_on - 150, k_on - 80), k_on - 80  # settled, before any anticipation
    # no idle sway and no gesture sway: the head rests until the speech moves it
    config = shipped_models_config({"mapping": {"idle": {"enabled": False}},
                                    "gestures": {"enabled": False},
                                    "runtime": {"ramp_s": 0.2}})
    profile = tuned_xl430()
    dt = 1.0 / config.runtime.control_rate_hz

    # offline: which frame the targets leave rest at, and which tick the head follows at
    offline = targets_from_audio(audio, config, profile, None, mode)["targets"]
    lead = lead_ticks(profile.lags_ms(), config.runtime.control_rate_hz)
    # row k: the head at tick k, each joint written its lead early (row k = frame k's
    # presentation time)
    positions, _, _ = simulate(shift_early(offline, lead), profile, config)
    k_cmd = _first_departure(offline, rest, after)
    k_head = _first_departure(positions, rest, after)

    telemetry = tmp_path / f"{mode}.csv"
    runtime = Runtime(config, profile, MujocoHead(profile, config),
                      build_pipeline(config, mode, profile=profile),
                      open_input(str(wav), config.audio, realtime=True),
                      telemetry_path=telemetry, status=StatusLine(enabled=False))
    summary = runtime.run()
    tel = read_telemetry(telemetry)
    run = tel["phase"] == "run"
    t, frame, t_cap = tel["t"][run], tel["frame"][run], tel["t_capture"][run]
    read, latency = tel.triple("read")[run], tel["latency_ms"][run]
    assert np.all(np.diff(frame) >= 1), "frames out of order"
    t0 = float(np.interp(k_on, frame, t_cap))   # capture time of the onset (its audio frame)
    # The lockstep head runs a tick's physics when it is written: the state read back at
    # write time t is the head at t + dt.
    i_m = _first_departure(read, rest, after)
    measured = t[i_m] + dt
    # frame k_head's tick comes (k_head - k_on) ticks after the onset frame's, which is
    # presented one presentation delay after the onset was captured
    predicted = t0 + runtime.delay_s + (k_head - k_on) * dt
    return {"summary": summary, "runtime": runtime, "latency_ms": latency,
            "measured": measured, "predicted": predicted,
            "onset_to_motion_ms": (measured - t0) * 1e3,
            "model_reaction_ms": (k_cmd - k_on) * dt * 1e3,
            "servo_ms": (k_head - k_cmd) * dt * 1e3}


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_head_moves_when_the_latency_accounting_says(tmp_path, mode) -> None:
    r = _run(tmp_path, mode)
    runtime = r["runtime"]
    # the accounting itself: every frame written one presentation delay after its capture
    assert np.median(r["latency_ms"]) == pytest.approx(runtime.command_delay_s * 1e3,
                                                       abs=TOLERANCE_MS)
    assert runtime.delay_s == pytest.approx(runtime.command_delay_s + 0.01)  # stiff: 13 ms
    assert 0.0 <= r["servo_ms"] < 60.0  # written its lag early, the head may leave on time
    error_ms = (r["measured"] - r["predicted"]) * 1e3
    assert abs(error_ms) <= TOLERANCE_MS, (
        f"{mode}: head moved {r['onset_to_motion_ms']:.0f} ms after the speech onset, "
        f"{error_ms:+.0f} ms off the accounting (presentation delay "
        f"{runtime.delay_s * 1e3:.0f} ms, model reaction {r['model_reaction_ms']:+.0f} ms, "
        f"servo {r['servo_ms']:.0f} ms)")
    if mode == "low-latency":
        assert runtime.lookahead_ms <= LOW_LATENCY_BUDGET_MS
        assert r["onset_to_motion_ms"] <= 400.0
