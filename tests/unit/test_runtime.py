"""The control loop of ``headsync run``, in process, on the dry-run head and real-time WAVs.

The pipeline is the real one (MFCC, onnxruntime regressor, autoencoder post-filter, mapper)
with small test models shaped like the paper's (51-frame context, 50-frame windows with a
25-frame hop), so the look-ahead and the post-filter's bursts of 25 frames are realistic.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.controller.audio.base import AudioBlock
from headsync.controller.audio.wav import WavSource
from headsync.controller.config import load_config
from headsync.controller.dry_run import DryRunHead
from headsync.controller.pipeline import Pipeline, build_pipeline
from headsync.controller.runtime import AudioFeeder, Runtime
from headsync.controller.status import StatusLine
from headsync.controller.telemetry import read_telemetry
from headsync.core.errors import InputError, RuntimeFailure
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.model_factory import speechlike, write_test_models_config

pytestmark = pytest.mark.realtime  # wall-clock timing: see tests/conftest.py

SR = 16000
START_POSE = np.array([0.3, -0.2, 0.1])


@pytest.fixture(scope="session")
def model_config(tmp_path_factory) -> Path:
    """A config whose paper and low-latency models are small test models of the real shapes."""
    d = tmp_path_factory.mktemp("runtime_models")
    return write_test_models_config(d, extra="[runtime]\nramp_s = 0.2\nstatus_interval_s = 0.25\n")



def write_wav(path: Path, audio: np.ndarray, rate: int = SR) -> Path:
    wavfile.write(path, rate, audio)
    return path


def make_runtime(config_path: Path, source, tmp_path: Path, *, mode: str = "paper",
                 overrides: dict | None = None, pipeline: Pipeline | None = None,
                 initial_pose: np.ndarray = START_POSE, **kwargs) -> tuple[Runtime, DryRunHead]:
    cfg = load_config(config_path, overrides)
    profile = load_profile(resolve_path(cfg.runtime.profile))
    head = DryRunHead(profile, cfg, initial_pose=initial_pose)
    pipe = pipeline or build_pipeline(cfg, mode, profile=profile)
    kwargs.setdefault("telemetry_path", tmp_path / "telemetry.csv")
    kwargs.setdefault("summary_path", tmp_path / "summary.json")
    rt = Runtime(cfg, profile, head, pipe, source, meta={"mode": mode, "backend": "dry-run",
                                                         "input": "test"},
                 status=StatusLine(enabled=False), **kwargs)
    return rt, head


def assert_safe_stop(head: DryRunHead) -> None:
    """The head was ramped to neutral (within the profile's neutral pose) and then stopped."""
    assert head.stopped
    assert head.record.events[-1] == "torque_off"
    last = head.record.positions("write")[-1]
    np.testing.assert_allclose(last, head.neutral, atol=1e-9)


# --- a normal run --------------------------------------------------------------------------


def test_realtime_wav_run_writes_every_frame_at_the_measured_latency(model_config, tmp_path):
    audio = speechlike(2.0)
    wav = write_wav(tmp_path / "speech.wav", audio)
    t0 = time.monotonic()
    rt, head = make_runtime(model_config, WavSource(wav, realtime=True), tmp_path)
    summary = rt.run()
    elapsed = time.monotonic() - t0

    n_frames = 1 + len(audio) // 160
    assert summary["frames_produced"] == n_frames
    assert summary["frames"] + summary["dropped_frames"] == n_frames
    assert summary["frames"] >= 0.9 * n_frames  # a loaded machine may drop a few, not many
    # Paced in real time: the file, plus the presentation delay, plus both ramps.
    assert elapsed >= 2.0 + summary["presentation_delay_ms"] / 1e3
    la = summary["lookahead_ms"]
    assert la == pytest.approx(12.5 + 250 + 490)
    assert set(summary["lookahead_breakdown_ms"]) >= {"mfcc", "regressor", "filter"}
    assert summary["latency_ms"]["p50"] >= la  # never earlier than the audio allows
    assert summary["latency_ms"]["p99"] <= la + 20.0
    assert summary["loop_jitter_ms"]["p99"] is not None
    for key in ("frames", "late_frames", "lookahead_ms", "latency_ms", "loop_jitter_ms",
                "bus_errors", "mode", "backend", "input"):
        assert key in summary
    assert summary["stopped_by"] == "end of input"

    # The head started where it was, ramped to neutral, moved, and ended at neutral.
    writes = head.record.positions("write")
    assert np.linalg.norm(writes[0] - START_POSE) < 0.05
    assert np.ptp(writes, axis=0).max() > 0
    assert_safe_stop(head)

    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert not tel.truncated and tel.summary["frames"] == summary["frames"]
    run = tel["phase"] == "run"
    assert run.sum() == summary["frames"]
    assert np.all(np.diff(tel["frame"][run]) > 0)  # frames in order
    np.testing.assert_allclose(tel["latency_ms"][run].max(), summary["latency_ms"]["max"])
    # Telemetry's sent targets are what the head got.
    np.testing.assert_allclose(tel.triple("sent")[tel["phase"] != "dropped"], writes, atol=1e-6)
    # Read-back is recorded (the dry run echoes the last target).
    assert np.isfinite(tel.triple("read")[run]).all()


def test_ticks_follow_absolute_deadlines_without_drift(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(1.5))
    rt, _ = make_runtime(model_config, WavSource(wav), tmp_path, mode="low-latency")
    rt.run()
    tel = read_telemetry(tmp_path / "telemetry.csv")
    written = tel["phase"] != "dropped"
    ticks, t = tel["tick"][written], tel["t"][written]
    stream = tel["phase"][written] != "ramp_in"
    # Residual of each write time against the grid t0 + k/100: bounded, not growing.
    k, ts = ticks[stream], t[stream]
    resid = ts - ts[0] - (k - k[0]) * 0.01
    resid -= np.median(resid)
    head, tail = np.median(resid[:40]), np.median(resid[-40:])
    assert abs(tail - head) < 0.002


def test_low_latency_mode_uses_the_low_latency_models(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(1.0))
    rt, _ = make_runtime(model_config, WavSource(wav), tmp_path, mode="low-latency")
    summary = rt.run()
    assert summary["lookahead_ms"] == pytest.approx(12.5 + 20 + 50)
    assert summary["latency_ms"]["p99"] <= 120.0


# --- late frames ---------------------------------------------------------------------------


class LaggingWav(WavSource):
    """A real-time WAV source that delivers blocks ``lag_s`` late for a while (a sound server
    under load), then catches up in a burst. The capture times stay true."""

    lag_blocks = range(60, 80)
    lag_s = 0.06

    def blocks(self):
        for k, block in enumerate(super().blocks()):
            if k in self.lag_blocks:
                time.sleep(max(0.0, block.t_capture + block.duration_s + self.lag_s
                               - time.monotonic()))
            yield block


@pytest.mark.parametrize("policy", ["skip", "hold"])
def test_late_frames_are_counted_and_handled_by_the_policy(model_config, tmp_path, policy):
    wav = write_wav(tmp_path / "speech.wav", speechlike(1.6))
    rt, _ = make_runtime(model_config, LaggingWav(wav), tmp_path, mode="low-latency",
                         overrides={"runtime": {"late_policy": policy}})
    summary = rt.run()
    assert summary["late_frames"] >= 10  # audio 60 ms late for 200 ms: frames miss their tick
    tel = read_telemetry(tmp_path / "telemetry.csv")
    written_late = ((tel["phase"] == "run") & (tel["late"] == 1)).sum()
    dropped_late = ((tel["phase"] == "dropped") & (tel["late"] == 1)).sum()
    assert written_late + dropped_late == summary["late_frames"]
    if policy == "skip":
        assert written_late == 0  # never shown after their tick
    else:
        # The newest late frame is shown at the next tick (the post-filter releases frames
        # four at a time in this mode, so one in four).
        assert written_late >= 3
    # Nothing lost from the record, nothing queued without bound.
    assert summary["frames"] + summary["dropped_frames"] == summary["frames_produced"]
    assert summary["latency_ms"]["max"] < summary["presentation_delay_ms"] + 100


def test_audio_queue_is_bounded_and_overflow_is_counted():
    class Burst:
        def blocks(self):
            for i in range(500):
                yield AudioBlock(np.zeros(160, np.float32), float(i) / 100, i * 160)

    feeder = AudioFeeder(Burst(), maxsize=16)
    feeder.start()
    assert feeder.finished.wait(5.0)
    assert feeder.queue.qsize() == 16
    assert feeder.overflows == 500 - 16
    blocks = feeder.drain()
    # The newest audio is kept.
    assert [b.start_sample for b in blocks] == [i * 160 for i in range(500 - 16, 500)]
    assert feeder.exhausted


# --- bad input at run time -----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["silence", "clipping", "dc", "nan"])
def test_bad_audio_keeps_the_head_within_limits_and_records_everything(model_config, tmp_path,
                                                                       kind):
    audio = speechlike(0.8, seed=3).astype(np.float64)
    if kind == "silence":
        audio[:] = 0.0
    elif kind == "clipping":
        audio = np.clip(audio * 40.0, -1.0, 1.0)
    elif kind == "dc":
        audio = audio + 0.6
    else:
        audio[::97] = np.nan
        audio[5::211] = np.inf
    wav = write_wav(tmp_path / f"{kind}.wav", audio.astype(np.float32))
    rt, head = make_runtime(model_config, WavSource(wav), tmp_path, mode="low-latency")
    summary = rt.run()
    n_frames = 1 + len(audio) // 160
    assert summary["frames_produced"] == n_frames
    writes = head.record.positions("write")
    assert np.isfinite(writes).all()
    assert (writes >= head.lower - 1e-12).all() and (writes <= head.upper + 1e-12).all()
    if kind == "nan":
        assert summary["bad_samples"] > 0
    assert_safe_stop(head)
    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert (tel["phase"] == "run").sum() + (tel["phase"] == "dropped").sum() == n_frames


class VanishingMic:
    """An audio source that delivers ``ok_blocks`` real-time blocks, then loses its device."""

    def __init__(self, audio: np.ndarray, ok_blocks: int) -> None:
        self.audio, self.ok_blocks = audio, ok_blocks
        self.closed = False

    def blocks(self):
        t0 = time.monotonic()
        for k in range(self.ok_blocks):
            t = t0 + k * 0.01
            time.sleep(max(0.0, t + 0.01 - time.monotonic()))
            yield AudioBlock(self.audio[k * 160:(k + 1) * 160], t, k * 160)
        raise OSError("[Errno 19] No such device: the USB microphone was unplugged")

    def close(self) -> None:
        self.closed = True


def test_microphone_disappearing_mid_run_goes_to_safe_pose_and_keeps_telemetry(model_config,
                                                                                tmp_path):
    mic = VanishingMic(speechlike(2.0), ok_blocks=60)
    rt, head = make_runtime(model_config, mic, tmp_path, mode="low-latency")
    with pytest.raises(RuntimeFailure, match=r"audio input failed.*unplugged"):
        rt.run()
    assert_safe_stop(head)
    assert mic.closed
    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert tel.summary["stopped_by"] == "error" and "unplugged" in tel.summary["error"]
    assert (tel["phase"] == "run").sum() >= 20  # what was recorded before the loss is kept
    assert (tel["phase"] == "ramp_out").sum() >= 10
    assert (tmp_path / "summary.json").is_file()


class FailingPipeline(Pipeline):
    """The real pipeline, until an internal error at the 50th block."""

    def push(self, samples, t_capture=None):
        self._pushes = getattr(self, "_pushes", 0) + 1
        if self._pushes == 50:
            raise ValueError("operands could not be broadcast together")
        return super().push(samples, t_capture)


def test_pipeline_exception_mid_run_goes_to_safe_pose_and_exits_as_failure(model_config,
                                                                           tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(2.0))
    cfg = load_config(model_config)
    pipe = build_pipeline(cfg, "low-latency")
    pipe.__class__ = FailingPipeline
    rt, head = make_runtime(model_config, WavSource(wav), tmp_path, pipeline=pipe,
                            mode="low-latency")
    with pytest.raises(RuntimeFailure, match="pipeline failed: ValueError"):
        rt.run()
    assert_safe_stop(head)
    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert (tel["phase"] == "ramp_out").sum() >= 10
    assert "broadcast" in tel.summary["error"]


def test_a_head_that_cannot_start_is_never_written_to(model_config, tmp_path):
    class Unplugged(DryRunHead):
        def start(self):
            raise RuntimeFailure("/dev/ttyUSB0: no servo answered ping at ids 1, 2, 3")

    wav = write_wav(tmp_path / "speech.wav", speechlike(0.5))
    cfg = load_config(model_config)
    profile = load_profile(resolve_path(cfg.runtime.profile))
    head = Unplugged(profile, cfg)
    rt = Runtime(cfg, profile, head, build_pipeline(cfg, "paper", profile=profile),
                 WavSource(wav), summary_path=tmp_path / "s.json",
                 status=StatusLine(enabled=False))
    with pytest.raises(RuntimeFailure, match="no servo answered"):
        rt.run()
    assert head.stats.writes == 0


# --- stop requests -------------------------------------------------------------------------


def test_stop_request_ramps_to_neutral_and_stops(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(5.0))
    rt, head = make_runtime(model_config, WavSource(wav), tmp_path, mode="low-latency")
    threading.Timer(1.0, rt.request_stop, args=("SIGTERM",)).start()
    t0 = time.monotonic()
    summary = rt.run()
    assert time.monotonic() - t0 < 2.5
    assert summary["stopped_by"] == "SIGTERM"
    assert_safe_stop(head)
    ramp = head.record.positions("write")[-20:]
    # A ramp, not a jump: consecutive writes differ by less than the velocity limit allows.
    assert np.abs(np.diff(ramp, axis=0)).max() <= head.max_step.max() + 1e-12


def test_duration_limits_the_run(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(5.0))
    rt, head = make_runtime(model_config, WavSource(wav), tmp_path, mode="low-latency",
                            duration_s=0.8)
    summary = rt.run()
    assert summary["stopped_by"] == "duration"
    assert math.isclose(summary["ticks"] * 0.01, 0.2 + 0.8 + 0.2, abs_tol=0.15)
    assert_safe_stop(head)


def test_missing_model_file_is_an_input_error_before_anything_runs(model_config, tmp_path):
    cfg = load_config(model_config, {"models": {"paper": {"regressor": str(tmp_path / "no.onnx"),
                                                           "postfilter": "x.onnx"}}})
    with pytest.raises(InputError, match=r"no\.onnx"):
        build_pipeline(cfg, "paper")


# --- lag compensation ----------------------------------------------------------------------


def _scripted_run(model_config, tmp_path, lags_ms):
    """Dry run of a scripted pipeline whose frame i has target i * 1 mrad on every joint (so
    each joint's telemetry says which frame it shows), with the profile's lags replaced."""
    import dataclasses

    from headsync.core.head import JOINT_ORDER
    from tests.scripted_pipeline import ScriptedPipeline

    cfg = load_config(model_config)
    base = load_profile(resolve_path(cfg.runtime.profile))
    profile = dataclasses.replace(base, joints={
        n: dataclasses.replace(base.joint(n), lag_ms=lag, neutral_rad=0.0)
        for n, lag in zip(JOINT_ORDER, lags_ms, strict=True)})
    n = 150
    script = np.repeat((np.arange(n) * 1e-3)[:, None], 3, axis=1)
    wav = write_wav(tmp_path / "silence.wav", np.zeros(int(1.0 * SR), np.float32))
    head = DryRunHead(profile, cfg, initial_pose=np.zeros(3))
    rt = Runtime(cfg, profile, head, ScriptedPipeline(script, lookahead_frames=20),
                 WavSource(wav), telemetry_path=tmp_path / "telemetry.csv",
                 status=StatusLine(enabled=False))
    summary = rt.run()
    tel = read_telemetry(tmp_path / "telemetry.csv")
    run = tel["phase"] == "run"
    frame, t, t_cap = tel["frame"][run], tel["t"][run], tel["t_capture"][run]
    shown = np.rint(tel.triple("target")[run] / 1e-3)  # the frame each joint shows
    t_cap0 = float(np.median(t_cap - frame * 0.01))     # capture time of frame 0
    # per joint: capture of the frame it shows -> its write, only where it shows a new frame
    late_ms = []
    for j in range(3):
        rows = np.flatnonzero(np.diff(shown[:, j], prepend=-1) > 0)
        rows = rows[(shown[rows, j] > 5) & (shown[rows, j] < n - 5)]
        late_ms.append(np.median(t[rows] - (t_cap0 + shown[rows, j] * 0.01)) * 1e3)
    return rt, summary, np.array(late_ms)


def test_each_joint_is_written_its_servo_lag_early_out_of_a_longer_presentation_delay(
        model_config, tmp_path):
    # 54 / 63 / 41 ms of lag -> 5 / 6 / 4 ticks early: the sound and the head at D, which
    # grows by the longest lead (no frame is ready earlier than the command delay)
    rt, summary, written_ms = _scripted_run(model_config, tmp_path, (54.4, 62.7, 41.0))
    assert rt.lead_ticks.tolist() == [5, 6, 4]
    d0 = rt.command_delay_s * 1e3
    assert d0 == pytest.approx(200.0 + 10.0 + 5.0)
    assert summary["audio_delay_ms"] == pytest.approx(d0 + 60.0)
    assert summary["presentation_delay_ms"] == summary["audio_delay_ms"]
    # each joint written (its lead) before the presentation time, to within the tick jitter
    expected = summary["audio_delay_ms"] - np.array([50.0, 60.0, 40.0])
    assert np.abs(written_ms - expected).max() <= 3.0, (written_ms, expected)
    # the measured command latency is the first write; the head arrives at the sound
    assert summary["latency_ms"]["p50"] == pytest.approx(d0, abs=3.0)
    assert summary["speech_to_motion_ms"] == pytest.approx(summary["audio_delay_ms"], abs=5.0)
    by_joint = summary["speech_to_motion_by_joint_ms"]
    assert by_joint["roll"] == pytest.approx(summary["latency_ms"]["p50"] + 20.0 + 41.0)
    assert summary["late_frames"] == 0
    assert summary["frames"] + summary["dropped_frames"] == summary["frames_produced"]


def test_without_a_known_lag_every_joint_is_written_at_the_presentation_time(
        model_config, tmp_path):
    rt, summary, written_ms = _scripted_run(model_config, tmp_path, (0.0, 0.0, 0.0))
    assert rt.lead_ticks.tolist() == [0, 0, 0]
    assert summary["audio_delay_ms"] == pytest.approx(rt.command_delay_s * 1e3)
    assert np.abs(written_ms - summary["audio_delay_ms"]).max() <= 3.0
    assert summary["servo_lag_known"] is False
    assert summary["frames"] + summary["dropped_frames"] == summary["frames_produced"]


# --- observers (dashboard, streaming sessions) ---------------------------------------------


class Watcher:
    def __init__(self, fail_after: int | None = None) -> None:
        self.rows: list = []
        self.states: list[tuple[str, str]] = []
        self.fail_after = fail_after

    def on_tick(self, row, runtime) -> None:
        if self.fail_after is not None and len(self.rows) >= self.fail_after:
            raise RuntimeError("watcher bug")
        self.rows.append(row)

    def on_state(self, state: str, detail: str) -> None:
        self.states.append((state, detail))


def test_observers_see_every_tick_and_each_state_change(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(1.0))
    watcher = Watcher()
    rt, _head = make_runtime(model_config, WavSource(wav), tmp_path, observers=[watcher])
    summary = rt.run()
    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert len(watcher.rows) == len(tel["phase"])
    assert [r.phase for r in watcher.rows].count("run") == summary["frames"]
    assert [s for s, _ in watcher.states] == ["starting", "ramp_in", "streaming", "ramp_out",
                                              "stopped"]
    assert watcher.states[-1][1] == "end of input"


def test_a_failing_observer_is_detached_and_the_run_goes_on(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(1.0))
    bad, good = Watcher(fail_after=5), Watcher()
    rt, head = make_runtime(model_config, WavSource(wav), tmp_path, observers=[bad, good])
    summary = rt.run()
    assert summary["stopped_by"] == "end of input"
    assert len(bad.rows) == 5 and bad not in rt.observers
    assert [r.phase for r in good.rows].count("run") == summary["frames"]
    assert_safe_stop(head)


def test_observers_are_told_of_a_fault(model_config, tmp_path):
    wav = write_wav(tmp_path / "speech.wav", speechlike(2.0))
    cfg = load_config(model_config)
    pipe = build_pipeline(cfg, "low-latency")
    pipe.__class__ = FailingPipeline
    watcher = Watcher()
    rt, _head = make_runtime(model_config, WavSource(wav), tmp_path, pipeline=pipe,
                             mode="low-latency", observers=[watcher])
    with pytest.raises(RuntimeFailure):
        rt.run()
    states = [s for s, _ in watcher.states]
    assert "fault" in states and states[-1] == "stopped"
    assert "pipeline failed" in dict(watcher.states)["fault"]
