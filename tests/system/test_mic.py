"""The live microphone path for real: a private PulseAudio server with a null sink is the
microphone, a WAV is played into it with ``paplay`` in real time, and sounddevice (PortAudio
through the ALSA PulseAudio plugin) records its monitor. Skips only when PulseAudio or
PortAudio is not installed (HEADSYNC_NO_SKIP=1 turns that into a failure)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.controller.audio.base import AudioBlock
from headsync.controller.config import load_config
from headsync.controller.dry_run import DryRunHead
from headsync.controller.pipeline import build_pipeline, read_wav
from headsync.controller.runtime import Runtime
from headsync.controller.status import StatusLine
from headsync.controller.telemetry import read_telemetry
from headsync.core.errors import RuntimeFailure
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.helpers import REPO_ROOT
from tests.model_factory import speechlike, write_test_models_config
from tests.pulse import clients_of, start_pulse

pytestmark = [pytest.mark.system, pytest.mark.realtime]
SR = 16000
REPO = REPO_ROOT


def _portaudio():
    try:
        import sounddevice
    except OSError as exc:
        pytest.skip(f"PortAudio not installed ({exc}): apt-get install libportaudio2")
    return sounddevice


@pytest.fixture(scope="module")
def pulse(tmp_path_factory):
    _portaudio()
    server = start_pulse(tmp_path_factory.mktemp("pulse"))
    with clients_of(server):
        yield server
        server.stop()


@pytest.fixture(scope="module")
def model_config(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("mic_models")
    return write_test_models_config(
        d, extra="[runtime]\nramp_s = 0.2\n[mapping.idle]\nenabled = false\n")



def write_wav(path: Path, audio: np.ndarray) -> Path:
    wavfile.write(path, SR, np.round(np.clip(audio, -1, 1) * 32767).astype(np.int16))
    return path


def alignment(recorded: np.ndarray, original: np.ndarray) -> int:
    """Sample offset of ``original`` inside ``recorded`` (the correlation peak)."""
    n = min(len(original), 2 * SR)
    corr = np.correlate(recorded, original[:n], "valid")
    return int(np.argmax(corr))


class Tee:
    """Forwards a source's blocks and keeps them (the test needs what was recorded)."""

    def __init__(self, source, on_first=None) -> None:
        self.source, self.on_first = source, on_first
        self.blocks_seen: list[AudioBlock] = []
        self.arrivals: list[float] = []
        self.stats = source.stats
        self.delivery_margin_s = source.delivery_margin_s

    def blocks(self):
        for block in self.source.blocks():
            if not self.blocks_seen and self.on_first is not None:
                self.on_first()
            self.blocks_seen.append(block)
            self.arrivals.append(time.monotonic())
            yield block

    def close(self) -> None:
        self.source.close()

    @property
    def audio(self) -> np.ndarray:
        return np.concatenate([b.samples for b in self.blocks_seen])


# --- the source ------------------------------------------------------------------------------


def test_microphone_records_the_played_wav_in_real_time_with_causal_timestamps(pulse, tmp_path):
    from headsync.controller.audio.mic import MicSource

    x = speechlike(2.0)
    wav = write_wav(tmp_path / "speech.wav", x)
    mic = MicSource(block_ms=10)
    arrivals, blocks, started = [], [], []
    for block in mic.blocks():
        arrivals.append(time.monotonic())
        blocks.append(block)
        if not started:
            started.append(time.monotonic())
            player = pulse.play(wav)
        if arrivals[-1] - arrivals[0] > 3.0:
            break
    mic.close()
    player.wait(5)
    arrivals = np.array(arrivals)
    starts = np.array([b.start_sample for b in blocks])
    sizes = np.array([b.n for b in blocks])
    t_cap = np.array([b.t_capture for b in blocks])
    # 10 ms blocks, contiguous sample indices, nothing dropped or repaired.
    assert set(sizes.tolist()) == {160}
    assert np.array_equal(starts[1:], starts[:-1] + sizes[:-1])
    assert mic.stats.dropouts == 0 and mic.stats.overflows == 0
    # The real rate: 16000 samples per second of wall clock (after the start-up burst).
    late = arrivals > arrivals[0] + 0.5
    rate = np.polyfit(arrivals[late], starts[late], 1)[0]
    assert rate == pytest.approx(SR, rel=0.01)
    # Timestamps: never after the block arrived, at most 150 ms before it.
    age = arrivals - (t_cap + sizes / SR)
    assert age.min() >= -1e-6
    assert np.median(age[late]) < 0.15
    # Steady: capture times advance with the sample index; the ADC times of the sound
    # server may move them once, by at most one block.
    resid = t_cap - starts / SR
    assert np.ptp(resid) <= 0.0105
    # The recording is the WAV; its first sample was captured after paplay was started (up
    # to the one block the ADC times may shift the clock, plus the envelope's drift
    # allowance), within the server's latency.
    recorded = np.concatenate([b.samples for b in blocks])
    lag = alignment(recorded, x)
    seg = recorded[lag:lag + len(x)]
    assert np.corrcoef(seg, x[:len(seg)])[0, 1] > 0.99
    k = np.searchsorted(starts, lag, side="right") - 1
    t_first = t_cap[k] + (lag - starts[k]) / SR
    assert started[0] - 0.015 <= t_first <= started[0] + 0.3


def test_overflowing_capture_queue_drops_with_zeros_and_keeps_time(pulse):
    from headsync.controller.audio.mic import MicSource

    mic = MicSource(block_ms=10, queue_blocks=4)
    mic.start()
    time.sleep(2.5)  # a consumer that stalls (the server's start-up takes up to 1.7 s)
    blocks = []
    for block in mic.blocks():
        blocks.append(block)
        if len(blocks) >= 30:
            break
    mic.close()
    assert mic.stats.dropouts > 0
    # Sample indices stay contiguous: the lost audio became zeros, not a time warp.
    starts = [b.start_sample for b in blocks]
    assert starts == [blocks[0].start_sample + sum(b.n for b in blocks[:i])
                      for i in range(len(blocks))]
    t_cap = np.array([b.t_capture for b in blocks])
    # (the clock may move once by up to one block while the server's ADC times settle)
    np.testing.assert_allclose(np.diff(t_cap), np.diff(starts) / SR, atol=0.0105)


def test_unknown_device_names_the_available_ones(pulse):
    from headsync.controller.audio.mic import MicSource
    from headsync.core.errors import InputError

    with pytest.raises(InputError, match=r"audio\.device = 'no-such-mic'.*available"):
        MicSource("no-such-mic")


# --- the pipeline on the microphone -----------------------------------------------------------


def _runtime(config: Path, source, tmp_path: Path, mode: str, **kwargs):
    cfg = load_config(config)
    profile = load_profile(resolve_path(cfg.runtime.profile))
    head = DryRunHead(profile, cfg)
    pipe = build_pipeline(cfg, mode, profile=profile)
    rt = Runtime(cfg, profile, head, pipe, source, meta={"mode": mode, "input": "mic"},
                 telemetry_path=tmp_path / "telemetry.csv", status=StatusLine(enabled=False),
                 **kwargs)
    return rt, head, cfg


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_run_on_the_microphone_matches_predict_and_accounts_latency(pulse, model_config,
                                                                    tmp_path, mode):
    from headsync.controller.audio.mic import MicSource

    x = speechlike(2.5, seed=1)
    wav = write_wav(tmp_path / "speech.wav", x)
    players = []
    tee = Tee(MicSource(block_ms=10), on_first=lambda: players.append(pulse.play(wav)))
    rt, _, cfg = _runtime(model_config, tee, tmp_path, mode, duration_s=4.0)
    summary = rt.run()
    players[0].wait(5)
    recorded = tee.audio
    # Audio at the real rate, and a frame for every 10 ms of it once the look-ahead is met.
    arrivals = np.array(tee.arrivals)
    steady = arrivals > arrivals[0] + 0.5
    rate = np.polyfit(arrivals[steady], np.cumsum([b.n for b in tee.blocks_seen])[steady], 1)[0]
    assert rate == pytest.approx(SR, rel=0.01)
    la = summary["lookahead_ms"]
    expected = len(recorded) / 160 - la / 10
    assert expected - 2 <= summary["frames_produced"] <= expected + 26
    # Every frame written or accounted for. Late frames (a block that reached the loop more
    # than the microphone's delivery margin after its capture: the two cores are shared with
    # other jobs) are counted, dropped by the skip policy and never many.
    assert summary["frames"] + summary["dropped_frames"] == summary["frames_produced"]
    assert summary["dropped_by"].get("late", 0) == summary["late_frames"]
    assert summary["late_frames"] <= 0.15 * summary["frames_produced"]
    # Latency = write time - capture time of the frame's centre sample, measured: at least
    # the look-ahead, at most look-ahead + block + the microphone's delivery margin + margin
    # + scheduling.
    assert summary["latency_ms"]["p50"] >= la
    assert summary["latency_ms"]["p99"] <= la + 35.0
    if mode == "low-latency":
        assert summary["latency_ms"]["p99"] <= 120.0
    # The motion is what `headsync predict` computes: exactly (to the telemetry's 7 digits)
    # on the samples the microphone delivered ...
    tel = read_telemetry(tmp_path / "telemetry.csv")
    frames = (tel["phase"] == "run") | (tel["phase"] == "dropped")
    idx, live = tel["frame"][frames], tel.triple("filt")[frames]
    order = np.argsort(idx)
    idx, live = idx[order], live[order]
    offline = build_pipeline(cfg, mode).run(recorded).filtered
    np.testing.assert_allclose(live, offline[idx], rtol=1e-5, atol=1e-6)
    # ... and those samples are the WAV, from where the recording put it: predict on the
    # recording from that sample on equals predict on the WAV (after the DC blocker, which
    # started on silence instead of the WAV's first sample, has settled).
    lag = alignment(recorded, x)
    n = min(len(x), len(recorded) - lag)
    assert n > 1.5 * SR
    got = build_pipeline(cfg, mode).run(recorded[lag:lag + n]).filtered
    want = build_pipeline(cfg, mode).run(read_wav(wav)[:n]).filtered
    tail = slice(60, len(got) - 60)
    err = got[tail] - want[tail]
    assert np.sqrt(np.mean(err**2)) < 0.02 * np.std(want[tail])
    assert np.max(np.abs(err)) < 0.1 * np.std(want[tail])


def test_microphone_that_disappears_mid_run_keeps_a_safe_pose_and_the_record(
        model_config, tmp_path):
    """The sound server dies (the USB microphone is pulled): safe pose, telemetry kept."""
    _portaudio()
    from headsync.controller.audio.mic import MicSource

    server = start_pulse(tmp_path / "pulse")
    with clients_of(server):
        try:
            mic = MicSource(block_ms=10)
            rt, head, _ = _runtime(model_config, mic, tmp_path, "low-latency")
            threading.Timer(4.0, server.stop).start()
            with pytest.raises(RuntimeFailure, match="audio input failed"):
                rt.run()
        finally:
            server.stop()
    assert head.stopped and head.record.events[-1] == "torque_off"
    np.testing.assert_allclose(head.record.positions("write")[-1], head.neutral, atol=1e-9)
    tel = read_telemetry(tmp_path / "telemetry.csv")
    assert tel.summary["stopped_by"] == "error"
    assert (tel["phase"] == "run").sum() >= 50  # what came before the loss is kept
    assert (tel["phase"] == "ramp_out").sum() >= 10


# --- audio-synchronous playback ---------------------------------------------------------------


def test_delayed_playback_lines_up_with_the_presentation_time(pulse):
    """A click played through ``--play-audio``'s player reaches the (virtual) loudspeaker at
    capture time + delay: measured by recording the sink's monitor (median within 2 ms)."""
    from headsync.controller.audio.mic import MicSource
    from headsync.controller.audio.playback import DelayedPlayer

    n = 3 * SR
    x = np.zeros(n, np.float32)
    clicks = np.arange(SR // 4, n - SR // 4, SR // 4)
    for c in clicks:  # 5 ms tone bursts every 250 ms
        x[c:c + 80] = 0.5 * np.sin(2 * np.pi * 1000 * np.arange(80) / SR)
    delay = 0.3
    mic = MicSource(block_ms=10)
    rec: list[AudioBlock] = []

    def record():
        for b in mic.blocks():
            rec.append(b)

    thread = threading.Thread(target=record, daemon=True)
    thread.start()
    time.sleep(2.5)  # past the capture start-up, whose timestamps may be a block off
    with DelayedPlayer(delay, block_ms=10) as player:
        t0 = time.monotonic()
        for k in range(0, n, 160):  # blocks delivered as a microphone would
            t = t0 + k / SR
            time.sleep(max(0.0, t + 0.01 - time.monotonic()))
            player.push(AudioBlock(x[k:k + 160], t, k))
        time.sleep(delay + 0.3)
    mic.close()
    thread.join(2)
    recorded = np.concatenate([b.samples for b in rec])
    times = np.concatenate([b.t_capture + np.arange(b.n) / SR for b in rec])
    loud = np.abs(recorded) > 0.1
    onsets = np.nonzero(loud[1:] & ~loud[:-1])[0] + 1
    onsets = [o for i, o in enumerate(onsets) if i == 0 or o - onsets[i - 1] > 1000]
    heard = times[onsets]
    due = t0 + clicks / SR + delay
    assert len(heard) == len(due)
    err_ms = (heard - due) * 1e3
    # Typically within 1 ms. On a loaded machine one click of the 10 may be heard one block
    # (10 ms) off, by the player's or the recorder's block timing: 10.1 ms in a CI run.
    assert abs(np.median(err_ms)) <= 2.0 and np.max(np.abs(err_ms)) <= 15.0, err_ms
    assert player.stats.underflows == 0 and player.stats.resyncs <= 1


# --- the command line -------------------------------------------------------------------------


def test_headsync_run_with_input_mic(pulse, model_config, tmp_path):
    x = speechlike(2.0, seed=2)
    wav = write_wav(tmp_path / "speech.wav", x)
    summary = tmp_path / "summary.json"
    cmd = [sys.executable, "-m", "headsync.controller.cli", "run", "--config", str(model_config),
           "--input", "mic", "--mode", "low-latency", "--duration", "5",
           "--summary-json", str(summary), "--telemetry", str(tmp_path / "t.csv")]
    proc = subprocess.Popen(cmd, cwd=REPO, env=pulse.env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(2.5)  # models loaded, ramp done, capture running
    pulse.play(wav).wait(10)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["input"] == "mic" and s["stopped_by"] == "duration"
    assert s["frames"] >= 250
    assert s["latency_ms"]["p99"] <= 120.0
    tel = read_telemetry(tmp_path / "t.csv")
    run = tel["phase"] == "run"
    # The played speech shows up in the recorded energy (the microphone heard it).
    assert np.nanmax(tel["energy"][run]) > -30.0
    assert "loop" in err and "latency p50" in err  # the status line


def test_play_audio_lines_up_sound_and_motion(pulse, model_config, tmp_path):
    """``headsync run --play-audio``: each click of the input is heard (recorded from the
    sink's monitor) when the motion frame centred on it is presented: its first write (to
    the joints with the longest servo lead) plus that lead, so the head arrives with it."""
    from headsync.controller.audio.mic import MicSource
    from headsync.core.servo_lag import lead_ticks

    cfg = load_config(model_config)
    rate = cfg.runtime.control_rate_hz
    lead_s = int(lead_ticks(load_profile(resolve_path(cfg.runtime.profile)).lags_ms(),
                            rate).max()) / rate

    n = 4 * SR
    x = np.zeros(n, np.float32)
    clicks = np.arange(SR // 2, n - SR // 2, SR // 4)  # on frame centres (multiples of 160)
    for c in clicks:
        x[c:c + 80] = 0.5 * np.sin(2 * np.pi * 1000 * np.arange(80) / SR)
    wav = write_wav(tmp_path / "clicks.wav", x)
    tel_path = tmp_path / "t.csv"
    mic = MicSource(block_ms=10)
    rec: list[AudioBlock] = []
    thread = threading.Thread(target=lambda: rec.extend(mic.blocks()), daemon=True)
    thread.start()
    time.sleep(2.5)  # the recorder's start-up is over
    cmd = [sys.executable, "-m", "headsync.controller.cli", "run", "--config", str(model_config),
           "--mode", "low-latency", "--input", str(wav), "--play-audio", "--quiet",
           "--telemetry", str(tel_path)]
    proc = subprocess.run(cmd, cwd=REPO, env=pulse.env, capture_output=True, text=True,
                          timeout=60)
    time.sleep(0.3)
    mic.close()
    thread.join(2)
    assert proc.returncode == 0, proc.stderr
    tel = read_telemetry(tel_path)
    run = tel["phase"] == "run"
    written = dict(zip(tel["frame"][run].tolist(), tel["t"][run].tolist(), strict=True))
    recorded = np.concatenate([b.samples for b in rec])
    times = np.concatenate([b.t_capture + np.arange(b.n) / SR for b in rec])
    loud = np.abs(recorded) > 0.1
    onsets = np.nonzero(loud[1:] & ~loud[:-1])[0] + 1
    heard = times[[o for i, o in enumerate(onsets) if i == 0 or o - onsets[i - 1] > 1000]]
    assert len(heard) == len(clicks)
    err_ms = np.array([(h - written[c // 160] - lead_s) * 1e3
                       for h, c in zip(heard, clicks, strict=True) if c // 160 in written])
    assert len(err_ms) >= len(clicks) - 1
    assert np.max(np.abs(err_ms)) <= 10.0, err_ms
