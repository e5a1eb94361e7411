"""``headsync run`` and ``headsync telemetry plot`` as a user runs them: real subprocesses,
real-time WAV / text-to-speech input, the three backends (dry run, MuJoCo in-process, the
Dynamixel SDK over a pty to ``headsync emulate``), signals, and a kill -9."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile

from headsync.controller.config import load_config
from headsync.controller.dry_run import read_dry_run_record
from headsync.controller.telemetry import read_telemetry
from headsync.core.profile import load_profile
from headsync.core.resources import resolve_path
from tests.conftest import require_executable
from tests.helpers import REPO_ROOT
from tests.model_factory import speechlike, write_test_models_config

SR = 16000
REPO = REPO_ROOT
SUMMARY_KEYS = ("frames", "late_frames", "lookahead_ms", "latency_ms", "loop_jitter_ms",
                "bus_errors", "mode")


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> Path:
    """Test models of the real shapes: paper (51 frames, AE 50/25) and a low-latency pair."""
    d = tmp_path_factory.mktemp("cli_models")
    return write_test_models_config(d, extra="[runtime]\nramp_s = 0.3\nstatus_interval_s = 0.25\n")



def wav_file(path: Path, seconds: float, seed: int = 0) -> Path:
    wavfile.write(path, SR, np.round(speechlike(seconds, seed) * 32767).astype(np.int16))
    return path


def headsync(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "headsync.controller.cli", *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kwargs)


def neutral_pose(config: Path) -> np.ndarray:
    cfg = load_config(config)
    profile = load_profile(resolve_path(cfg.runtime.profile))
    return np.array([profile.joint(j).neutral_rad for j in ("pan", "tilt", "roll")])


def wait_for_frames(telemetry: Path, n: int, timeout: float = 30.0) -> None:
    """Wait until the running process has flushed ``n`` written frames to its telemetry."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if telemetry.exists():
            try:
                tel = read_telemetry(telemetry)
                if (tel["phase"] == "run").sum() >= n:
                    return
            except Exception:  # the header may not be flushed yet
                pass
        time.sleep(0.1)
    pytest.fail(f"{telemetry}: fewer than {n} frames after {timeout} s")


# --- a normal run ---------------------------------------------------------------------------


@pytest.mark.realtime  # a real-time run against the wall clock: see tests/conftest.py
def test_run_on_a_wav_is_paced_in_real_time_and_writes_the_summary(models, tmp_path):
    wav = wav_file(tmp_path / "speech.wav", 2.0)
    summary, tel, rec = tmp_path / "summary.json", tmp_path / "t.csv", tmp_path / "rec.csv"
    t0 = time.monotonic()
    p = headsync("run", "--config", str(models), "--backend", "dry-run", "--port", str(rec),
                 "--input", str(wav), "--summary-json", str(summary), "--telemetry", str(tel))
    out, err = p.communicate(timeout=60)
    elapsed = time.monotonic() - t0
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    for key in SUMMARY_KEYS:
        assert key in s, key
    for key in ("p50", "p99", "max"):
        assert s["latency_ms"][key] is not None
    assert s["loop_jitter_ms"]["p99"] is not None
    assert s["mode"] == "paper" and s["backend"] == "dry-run" and s["bus_errors"] == 0
    assert s["stopped_by"] == "end of input"
    # Real time: the file's 2 s plus the look-ahead and both ramps; every frame accounted.
    assert elapsed >= 2.0 + s["lookahead_ms"] / 1e3 + 0.6
    assert s["frames"] + s["dropped_frames"] == 1 + 2 * SR // 160
    assert s["lookahead_ms"] == pytest.approx(12.5 + 250 + 490)
    assert s["lookahead_ms"] <= s["latency_ms"]["p50"] <= s["latency_ms"]["p99"]
    assert s["latency_ms"]["p99"] <= s["lookahead_ms"] + 20.0
    # The one-line JSON on stdout and the live status line on stderr.
    assert json.loads(out.strip().splitlines()[-1])["frames"] == s["frames"]
    status = [line for line in err.splitlines() if "latency p50" in line]
    assert len(status) >= 4 and "loop" in status[-1] and "bus errors 0" in status[-1]
    # The head ramped to neutral, was stopped as the profile says, and the record is on disk.
    r = read_dry_run_record(rec)
    assert r.events[0] == "start" and r.events[-1] == "torque_off"
    np.testing.assert_allclose(r.positions()[-1], neutral_pose(models), atol=1e-6)
    t = read_telemetry(tel)
    assert t.summary is not None and not t.truncated
    assert (t["phase"] == "run").sum() == s["frames"]


def test_low_latency_mode_meets_120_ms(models, tmp_path):
    wav = wav_file(tmp_path / "speech.wav", 2.0)
    summary = tmp_path / "summary.json"
    p = headsync("run", "--config", str(models), "--mode", "low-latency", "--input", str(wav),
                 "--summary-json", str(summary), "--quiet")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["mode"] == "low-latency"
    assert s["lookahead_ms"] == pytest.approx(12.5 + 20 + 50)
    assert s["latency_ms"]["p99"] <= 120.0
    assert "latency p50" not in err  # --quiet


def test_run_speaks_text_with_tts(models, tmp_path):
    require_executable("espeak-ng")
    summary = tmp_path / "summary.json"
    p = headsync("run", "--config", str(models), "--mode", "low-latency", "--quiet",
                 "--input", "tts:Hello there, I am a robot head.", "--summary-json",
                 str(summary), "--telemetry", str(tmp_path / "t.csv"))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["stopped_by"] == "end of input" and s["frames"] > 100
    tel = read_telemetry(tmp_path / "t.csv")
    assert np.nanmax(tel["energy"]) > -30.0  # speech, not silence


def test_run_drives_the_mujoco_head(models, tmp_path):
    pytest.importorskip("mujoco")
    wav = wav_file(tmp_path / "speech.wav", 1.5)
    summary = tmp_path / "summary.json"
    p = headsync("run", "--config", str(models), "--backend", "mujoco", "--mode", "low-latency",
                 "--input", str(wav), "--summary-json", str(summary), "--telemetry",
                 str(tmp_path / "t.csv"), "--quiet")
    _, err = p.communicate(timeout=90)
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["backend"] == "mujoco" and s["frames"] > 100
    tel = read_telemetry(tmp_path / "t.csv")
    run = tel["phase"] == "run"
    read, sent = tel.triple("read")[run], tel.triple("sent")[run]
    # The simulated head follows its targets (read-back from the physics, not an echo).
    assert np.isfinite(read).all()
    assert not np.array_equal(read, sent)
    assert np.max(np.abs(read - sent)) < 0.1


def test_run_drives_emulated_dynamixel_servos_over_a_pty(models, tmp_path):
    emu = subprocess.Popen([sys.executable, "-m", "headsync.controller.cli", "emulate"], cwd=REPO,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = emu.stdout.readline().strip()
        assert port.startswith("/dev/"), emu.stderr.read()
        wav = wav_file(tmp_path / "speech.wav", 1.5)
        summary = tmp_path / "summary.json"
        p = headsync("run", "--config", str(models), "--backend", "dynamixel", "--port", port,
                     "--mode", "low-latency", "--input", str(wav), "--summary-json",
                     str(summary), "--telemetry", str(tmp_path / "t.csv"), "--quiet")
        _, err = p.communicate(timeout=90)
        assert p.returncode == 0, err
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(10)
    s = json.loads(summary.read_text())
    assert s["backend"] == "dynamixel" and s["frames"] > 100
    # The SDK over a pty on two loaded cores misses a status packet now and then (counted,
    # retried); never many.
    assert s["bus_errors"] <= 0.05 * s["driver"]["writes"]
    assert s["driver"]["writes"] >= s["frames"]
    assert s["bus_ms"]["p50"] is not None
    tel = read_telemetry(tmp_path / "t.csv")
    read = tel.triple("read")[tel["phase"] == "run"]
    assert np.isfinite(read).mean() > 0.5  # positions read back from the servos


# --- stopping -------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_ramps_to_neutral_and_keeps_the_record(models, tmp_path, sig):
    wav = wav_file(tmp_path / "speech.wav", 20.0)
    summary, tel, rec = tmp_path / "summary.json", tmp_path / "t.csv", tmp_path / "rec.csv"
    p = headsync("run", "--config", str(models), "--mode", "low-latency", "--port", str(rec),
                 "--input", str(wav), "--summary-json", str(summary), "--telemetry", str(tel),
                 "--quiet")
    wait_for_frames(tel, 100)
    p.send_signal(sig)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["stopped_by"] == sig.name
    t = read_telemetry(tel)
    assert t.summary["stopped_by"] == sig.name and not t.truncated
    ramp = t.triple("sent")[t["phase"] == "ramp_out"]
    assert len(ramp) == 30  # runtime.ramp_s = 0.3 s at 100 Hz
    neutral = neutral_pose(models)
    np.testing.assert_allclose(ramp[-1], neutral, atol=1e-6)
    steps = np.abs(np.diff(ramp, axis=0)).max()
    assert steps < 0.05  # a ramp, not a jump
    r = read_dry_run_record(rec)
    assert r.events[-1] == "torque_off"


def test_telemetry_survives_kill_9_up_to_the_last_second(models, tmp_path):
    wav = wav_file(tmp_path / "speech.wav", 20.0)
    tel = tmp_path / "t.csv"
    p = headsync("run", "--config", str(models), "--mode", "low-latency", "--input", str(wav),
                 "--telemetry", str(tel), "--quiet")
    wait_for_frames(tel, 150)
    time.sleep(1.0)
    killed_at = time.monotonic()  # CLOCK_MONOTONIC is shared by the processes of a machine
    p.send_signal(signal.SIGKILL)
    p.communicate(timeout=10)
    assert p.returncode == -signal.SIGKILL
    t = read_telemetry(tel)
    assert t.summary is None  # no clean exit
    assert len(t) > 150
    # Rows up to within a second of the kill are on disk.
    assert killed_at - t["t"].max() <= 1.1
    assert np.all(np.diff(t["tick"]) >= 0)  # in order (a dropped frame shares its tick)
    # And the plot command reads it.
    png = tmp_path / "killed.png"
    p = headsync("telemetry", "plot", str(tel), "--out", str(png))
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert str(png) in out


def test_telemetry_plot_of_a_complete_run(models, tmp_path):
    wav = wav_file(tmp_path / "speech.wav", 1.0)
    tel = tmp_path / "t.csv"
    p = headsync("run", "--config", str(models), "--mode", "low-latency", "--input", str(wav),
                 "--telemetry", str(tel), "--quiet")
    assert p.wait(60) == 0
    p = headsync("telemetry", "plot", str(tel))
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    png = tel.with_suffix(".png")
    assert str(png) in out
    assert png.read_bytes()[:4] == b"\x89PNG"
    # Not a telemetry file: exit 2 naming it.
    bogus = tmp_path / "bogus.csv"
    bogus.write_text("time,rx,ry,rz\n0,0,0,0\n")
    p = headsync("telemetry", "plot", str(bogus))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and "bogus.csv" in err


# --- bad input ------------------------------------------------------------------------------


def test_bad_input_exits_2_naming_the_culprit_before_moving(models, tmp_path):
    rec = tmp_path / "rec.csv"
    cases = [
        (["--input", str(tmp_path / "none.wav")], "none.wav"),
        (["--input", "tts:   "], "tts"),
        (["--config", str(tmp_path / "missing.toml")], "missing.toml"),
        (["--duration", "-1"], "--duration"),
    ]
    trunc = tmp_path / "trunc.wav"
    trunc.write_bytes(wav_file(tmp_path / "ok.wav", 1.0).read_bytes()[:9000])
    cases.append((["--input", str(trunc)], "truncated"))
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(models.read_text() + "\n[features]\nn_mfcc = 20\n")
    cases.append((["--config", str(wrong), "--input", str(tmp_path / "ok.wav")], "n_mfcc"))
    gone = tmp_path / "gone.toml"
    gone.write_text(models.read_text().replace("reg.onnx", "gone.onnx"))
    cases.append((["--config", str(gone), "--input", str(tmp_path / "ok.wav")], "gone.onnx"))
    for extra, culprit in cases:
        args = ["run", "--config", str(models), "--port", str(rec), *extra]
        p = headsync(*args)
        _, err = p.communicate(timeout=60)
        assert p.returncode == 2, (extra, err)
        assert culprit in err, (extra, err)
        assert len(err.strip().splitlines()[-1]) < 400
        assert not rec.exists()  # the head was never touched


def test_a_missing_serial_adapter_is_a_runtime_failure_naming_the_port(models, tmp_path):
    wav = wav_file(tmp_path / "speech.wav", 1.0)
    p = headsync("run", "--config", str(models), "--backend", "dynamixel", "--port",
                 str(tmp_path / "ttyNOPE"), "--input", str(wav), "--quiet")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    assert "ttyNOPE" in err.strip().splitlines()[-1]


def test_profile_with_shutdown_hold_keeps_torque_at_neutral(models, tmp_path):
    src = REPO / "config" / "robots" / "xl430_head.toml"
    text = src.read_text()
    assert 'shutdown = "torque_off"' in text
    profile = tmp_path / "hold.toml"
    profile.write_text(text.replace('shutdown = "torque_off"', 'shutdown = "hold"'))
    wav = wav_file(tmp_path / "speech.wav", 0.5)
    rec = tmp_path / "rec.csv"
    p = headsync("run", "--config", str(models), "--profile", str(profile), "--mode",
                 "low-latency", "--port", str(rec), "--input", str(wav), "--quiet")
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    r = read_dry_run_record(rec)
    assert r.events[-1] == "hold"
    np.testing.assert_allclose(r.positions()[-1], neutral_pose(models), atol=1e-6)


@pytest.mark.parametrize("mode", ["paper", "low-latency"])
def test_shipped_models_run_with_the_default_config(tmp_path, mode):
    names = ("regressor", "postfilter") if mode == "paper" else (
        "regressor_lowlatency", "postfilter_lowlatency")
    missing = [n for n in names if not (REPO / "models" / f"{n}.onnx").exists()]
    if missing:
        pytest.skip(f"shipped model not trained yet: {', '.join(missing)}")
    summary = tmp_path / "summary.json"
    p = headsync("run", "--mode", mode, "--input", str(REPO / "sim/assets/sample_speech.wav"),
                 "--duration", "3", "--quiet", "--summary-json", str(summary))
    _, err = p.communicate(timeout=90)
    assert p.returncode == 0, err
    s = json.loads(summary.read_text())
    assert s["frames"] > 150 and s["bus_errors"] == 0
    # Shown at the first 10 ms tick at or after the presentation delay, never before the
    # look-ahead allows; the latency targets themselves are `make bench` rows (bench_latency).
    assert s["lookahead_ms"] <= s["latency_ms"]["p50"] <= s["presentation_delay_ms"] + 10.0
    assert s["latency_ms"]["p99"] <= s["presentation_delay_ms"] + 50.0
